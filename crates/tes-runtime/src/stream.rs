//! A stream: one stereo camera pair's carried state, stepped once per 50 ms window.

use crate::error::{Result, RuntimeError};
use crate::model::{try_zeros, zeros, Model, StreamOptions};
use ndarray::{s, Array2, ArrayD, ArrayViewD, Axis, IxDyn};
use std::collections::{BTreeMap, HashMap};
use std::time::{Duration, Instant};

/// Every tensor of one step by name: the graph inputs (padded voxel grids, `prev_*` state),
/// the outputs of every plan step, and (for a model loaded with `trace`) every named
/// intermediate of docs/contract.md.
#[derive(Debug, Clone)]
pub struct Trace {
    pub disparity: Array2<f32>,
    pub tensors: BTreeMap<String, ArrayD<f32>>,
}

/// Wall time of each plan step of one frame, in plan order.
#[derive(Debug, Clone)]
pub struct StepTimes {
    pub steps: Vec<(String, Duration)>,
    pub total: Duration,
}

/// One stream of stereo voxel grids through a [`Model`].
///
/// A stream owns its state and its padded input buffers; it is `Send`, so it can move between
/// threads, and any number of streams can run at once on one model.
pub struct Stream {
    model: Model,
    options: StreamOptions,
    /// State tensors in the model's state order (`prev_*` values for the next step).
    state: Vec<ArrayD<f32>>,
    voxels: [ArrayD<f32>; 2],
    last_t_us: Option<i64>,
    frames: u64,
    resets: u64,
}

impl Stream {
    pub(crate) fn new(model: Model, options: StreamOptions) -> Stream {
        let inner = &model.inner;
        let state = inner.states.iter().map(|s| zeros(&s.shape)).collect();
        let (b, h, w) = (inner.bins, inner.input.padded_height as usize, inner.input.padded_width as usize);
        let voxels = [ArrayD::zeros(IxDyn(&[1, b, h, w])), ArrayD::zeros(IxDyn(&[1, b, h, w]))];
        Stream { model, options, state, voxels, last_t_us: None, frames: 0, resets: 0 }
    }

    pub(crate) fn with_buffers(model: Model, options: StreamOptions, state: Vec<ArrayD<f32>>, voxels: [ArrayD<f32>; 2]) -> Stream {
        Stream { model, options, state, voxels, last_t_us: None, frames: 0, resets: 0 }
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Zeros the carried state: the next step is a first frame.
    pub fn reset(&mut self) {
        for (t, s) in self.state.iter_mut().zip(&self.model.inner.states) {
            debug_assert_eq!(t.len(), s.shape.iter().product::<i64>() as usize);
            t.fill(0.0);
        }
        self.last_t_us = None;
        self.resets += 1;
    }

    /// Steps taken since creation.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Resets so far (explicit and automatic).
    pub fn resets(&self) -> u64 {
        self.resets
    }

    /// The carried state, by `prev_*` input name.
    pub fn state(&self) -> impl Iterator<Item = (&str, &ArrayD<f32>)> {
        self.model.inner.states.iter().map(|s| s.input.as_str()).zip(&self.state)
    }

    /// One time step: voxel grids `[B,H,W]` or `[1,B,H,W]`, at the sensor size (zero-padded
    /// bottom and right here) or already at the padded size. Returns the disparity (pixels) at
    /// the sensor size. A refused input leaves the state untouched.
    pub fn step(&mut self, left: ArrayViewD<'_, f32>, right: ArrayViewD<'_, f32>) -> Result<Array2<f32>> {
        self.load_inputs(left, right)?;
        let mut store = self.run(None)?;
        self.finish(&mut store)
    }

    /// [`Stream::step`] for the window ending at `t_us` (microseconds): resets first when the
    /// gap since the previous step exceeds [`StreamOptions::max_gap_us`] or time went back.
    pub fn step_at(&mut self, t_us: i64, left: ArrayViewD<'_, f32>, right: ArrayViewD<'_, f32>) -> Result<Array2<f32>> {
        self.load_inputs(left, right)?;
        if let (Some(last), Some(max)) = (self.last_t_us, self.options.max_gap_us) {
            if t_us < last || t_us - last > max {
                self.reset();
            }
        }
        let mut store = self.run(None)?;
        let d = self.finish(&mut store)?;
        self.last_t_us = Some(t_us);
        Ok(d)
    }

    /// [`Stream::step`], returning every tensor of the step by name.
    pub fn step_traced(&mut self, left: ArrayViewD<'_, f32>, right: ArrayViewD<'_, f32>) -> Result<Trace> {
        self.load_inputs(left, right)?;
        let inputs: Vec<(String, ArrayD<f32>)> = self.input_names().into_iter().zip(self.input_values().cloned()).collect();
        let mut store = self.run(None)?;
        let mut tensors: BTreeMap<String, ArrayD<f32>> = store.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        tensors.extend(inputs);
        let disparity = self.finish(&mut store)?;
        Ok(Trace { disparity, tensors })
    }

    /// [`Stream::step`], with the wall time of each plan step.
    pub fn step_timed(&mut self, left: ArrayViewD<'_, f32>, right: ArrayViewD<'_, f32>) -> Result<(Array2<f32>, StepTimes)> {
        let t0 = Instant::now();
        self.load_inputs(left, right)?;
        let mut times = Vec::new();
        let mut store = self.run(Some(&mut times))?;
        let d = self.finish(&mut store)?;
        Ok((d, StepTimes { steps: times, total: t0.elapsed() }))
    }

    fn input_names(&self) -> Vec<String> {
        let inner = &self.model.inner;
        inner.voxel_names.iter().cloned().chain(inner.states.iter().map(|s| s.input.clone())).collect()
    }

    fn input_values(&self) -> impl Iterator<Item = &ArrayD<f32>> {
        self.voxels.iter().chain(&self.state)
    }

    /// Checks and pads both voxel grids into the stream's buffers (both checked before either
    /// buffer is written).
    fn load_inputs(&mut self, left: ArrayViewD<'_, f32>, right: ArrayViewD<'_, f32>) -> Result<()> {
        let inner = &self.model.inner;
        let names = &inner.voxel_names;
        let l = check_voxel(&names[0], left, inner.bins, &inner.input)?;
        let r = check_voxel(&names[1], right, inner.bins, &inner.input)?;
        for (buf, src) in self.voxels.iter_mut().zip([l, r]) {
            let (h, w) = (src.shape()[1], src.shape()[2]);
            let mut b = buf.index_axis_mut(Axis(0), 0);
            if h != b.shape()[1] || w != b.shape()[2] {
                b.fill(0.0);
            }
            b.slice_mut(s![.., ..h, ..w]).assign(&src);
        }
        Ok(())
    }

    /// Runs the plan on the stream's inputs and state. The state tensors are moved into the
    /// tensor store (no copy) and the `next_*` outputs moved back into the state by `finish`.
    fn run(&mut self, mut times: Option<&mut Vec<(String, Duration)>>) -> Result<HashMap<String, ArrayD<f32>>> {
        let model = self.model.clone();
        let inner = &model.inner;
        let mut store: HashMap<String, ArrayD<f32>> = HashMap::with_capacity(64);
        for (name, buf) in inner.voxel_names.iter().zip(self.voxels.iter_mut()) {
            store.insert(name.clone(), std::mem::take(buf));
        }
        for (spec, buf) in inner.states.iter().zip(self.state.iter_mut()) {
            store.insert(spec.input.clone(), std::mem::take(buf));
        }
        let result = inner.plan.run(&inner.pool, &mut store, &mut times);
        // Inputs and the previous state go back to the stream whatever happened.
        for (name, buf) in inner.voxel_names.iter().zip(self.voxels.iter_mut()) {
            if let Some(v) = store.remove(name) {
                *buf = v;
            }
        }
        let mut prev = Vec::with_capacity(inner.states.len());
        for spec in &inner.states {
            prev.push(store.remove(&spec.input));
        }
        match result {
            Ok(()) => {
                // Keep the previous state until `finish` swaps in the new one.
                for (buf, p) in self.state.iter_mut().zip(prev) {
                    if let Some(p) = p {
                        *buf = p;
                    }
                }
                Ok(store)
            }
            Err(e) => {
                for ((buf, p), spec) in self.state.iter_mut().zip(prev).zip(&inner.states) {
                    *buf = p.unwrap_or_else(|| zeros(&spec.shape));
                }
                Err(e)
            }
        }
    }

    /// Moves the `next_*` outputs into the state and crops the disparity.
    fn finish(&mut self, store: &mut HashMap<String, ArrayD<f32>>) -> Result<Array2<f32>> {
        let inner = &self.model.inner;
        // Check all first, so a bad output leaves the old state in place.
        for spec in &inner.states {
            let t = store
                .get(&spec.output)
                .ok_or_else(|| RuntimeError::MissingTensor { step: "state".into(), name: spec.output.clone() })?;
            let want: Vec<usize> = spec.shape.iter().map(|&d| d as usize).collect();
            if t.shape() != want.as_slice() {
                return Err(RuntimeError::OutputShape {
                    step: "state".into(),
                    name: spec.output.clone(),
                    expected: spec.shape.clone(),
                    got: t.shape().to_vec(),
                });
            }
        }
        let disp = store
            .get("disparity")
            .ok_or_else(|| RuntimeError::MissingTensor { step: "output".into(), name: "disparity".into() })?;
        let (ph, pw) = (inner.input.padded_height as usize, inner.input.padded_width as usize);
        if disp.shape() != [1, ph, pw] {
            return Err(RuntimeError::OutputShape {
                step: "output".into(),
                name: "disparity".into(),
                expected: vec![1, ph as i64, pw as i64],
                got: disp.shape().to_vec(),
            });
        }
        let (h, w) = (inner.input.height as usize, inner.input.width as usize);
        let cropped = disp.slice(s![0, ..h, ..w]).to_owned();
        for (buf, spec) in self.state.iter_mut().zip(&inner.states) {
            *buf = store.remove(&spec.output).expect("checked above");
        }
        self.frames += 1;
        Ok(cropped)
    }
}

/// `[B,h,w]` view of a voxel grid given as `[B,h,w]` or `[1,B,h,w]`, at the sensor or the
/// padded size, every element finite.
fn check_voxel<'a>(
    name: &str,
    v: ArrayViewD<'a, f32>,
    bins: usize,
    size: &tes_model::InputSize,
) -> Result<ndarray::ArrayView3<'a, f32>> {
    let shape = v.shape().to_vec();
    let (hs, ws, hp, wp) =
        (size.height as usize, size.width as usize, size.padded_height as usize, size.padded_width as usize);
    let expected = || {
        if (hs, ws) == (hp, wp) {
            format!("[{bins}, {hs}, {ws}] or [1, {bins}, {hs}, {ws}]")
        } else {
            format!("[{bins}, H, W] or [1, {bins}, H, W] with H x W = {hs} x {ws} (sensor) or {hp} x {wp} (padded)")
        }
    };
    let v3 = match shape.len() {
        3 => v.into_dimensionality::<ndarray::Ix3>().expect("rank 3"),
        4 if shape[0] == 1 => v.index_axis_move(Axis(0), 0).into_dimensionality::<ndarray::Ix3>().expect("rank 3"),
        _ => return Err(RuntimeError::InputShape { name: name.into(), expected: expected(), got: shape }),
    };
    let (b, h, w) = v3.dim();
    if b != bins {
        return Err(RuntimeError::Bins { name: name.into(), expected: bins, got: b });
    }
    if !((h, w) == (hs, ws) || (h, w) == (hp, wp)) {
        return Err(RuntimeError::InputShape { name: name.into(), expected: expected(), got: shape });
    }
    if let Some((index, &value)) = v3.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        return Err(RuntimeError::NonFinite { name: name.into(), index, value });
    }
    Ok(v3)
}

/// Streams are made by the model they run.
impl Model {
    /// A new stream with zero state and the model's default stream options.
    pub fn stream(&self) -> Stream {
        Stream::new(self.clone(), self.inner.stream_options.clone())
    }

    /// [`Model::stream`], with its state and input buffers reserved fallibly: memory that is not
    /// there is an error, not an abort.
    pub fn try_stream(&self) -> Result<Stream> {
        let inner = &self.inner;
        let (b, h, w) = (inner.bins, inner.input.padded_height as usize, inner.input.padded_width as usize);
        let state = inner.states.iter().map(|s| try_zeros(&s.shape, &s.input)).collect::<Result<Vec<_>>>()?;
        let dims = [1, b as i64, h as i64, w as i64];
        let voxels = [try_zeros(&dims, "voxel_left")?, try_zeros(&dims, "voxel_right")?];
        Ok(Stream::with_buffers(self.clone(), inner.stream_options.clone(), state, voxels))
    }

    /// A new stream with its own options.
    pub fn stream_with(&self, options: StreamOptions) -> Stream {
        Stream::new(self.clone(), options)
    }
}

/// Compile-time proof of the thread-safety the docs promise.
#[allow(dead_code)]
fn assert_send_sync() {
    fn is<T: Send + Sync>() {}
    is::<Model>();
    fn send<T: Send>() {}
    send::<Stream>();
}

