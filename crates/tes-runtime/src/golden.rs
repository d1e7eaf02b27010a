//! Golden clips (`golden.safetensors`, docs/contract.md) and the comparison of traced runs
//! against them or against each other: per-tensor maximum errors and the first divergence.

use crate::error::{Result, RuntimeError};
use crate::model::{Model, NAMED_INTERMEDIATES, OFFICIAL_NAMED_INTERMEDIATES};
use ndarray::{ArrayD, IxDyn};
use std::collections::BTreeMap;
use std::path::Path;

/// Tensors of one frame, by name.
pub type Frame = BTreeMap<String, ArrayD<f32>>;

/// A golden clip: frame `i`'s tensors under `f{i:03d}/{name}`.
#[derive(Debug, Clone)]
pub struct GoldenClip {
    pub frames: Vec<Frame>,
    pub metadata: BTreeMap<String, String>,
}

impl GoldenClip {
    pub fn load(path: &Path) -> Result<GoldenClip> {
        let err = |message: String| RuntimeError::Golden { path: path.to_path_buf(), message };
        let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| err(e.to_string()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| err(e.to_string()))?;
        let mut frames: Vec<Frame> = Vec::new();
        for (key, view) in st.tensors() {
            let Some((f, name)) = key.split_once('/') else { continue };
            let Some(i) = f.strip_prefix('f').and_then(|n| n.parse::<usize>().ok()) else { continue };
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(err(format!("`{key}` is {:?}, expected F32", view.dtype())));
            }
            let data: Vec<f32> =
                view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            let a = ArrayD::from_shape_vec(IxDyn(view.shape()), data).map_err(|e| err(format!("`{key}`: {e}")))?;
            if frames.len() <= i {
                frames.resize_with(i + 1, BTreeMap::new);
            }
            frames[i].insert(name.to_string(), a);
        }
        if frames.is_empty() {
            return Err(err("no `f000/...` tensors".into()));
        }
        for (i, f) in frames.iter().enumerate() {
            for k in ["voxel_left", "voxel_right", "disparity"] {
                if !f.contains_key(k) {
                    return Err(err(format!("frame {i} has no `{k}`")));
                }
            }
        }
        Ok(GoldenClip { frames, metadata: meta.metadata().clone().unwrap_or_default().into_iter().collect() })
    }

    /// The package's golden clip.
    pub fn of_package(dir: &Path) -> Result<GoldenClip> {
        let pkg = tes_model::Package::load(dir)?;
        let path = pkg.golden_path().ok_or_else(|| RuntimeError::Golden {
            path: dir.to_path_buf(),
            message: "the package has no golden clip (convert with the exporter's golden.safetensors)".into(),
        })?;
        GoldenClip::load(&path)
    }
}

/// Runs the clip's voxel grids through a fresh stream of `model` (state carried from frame 0)
/// and returns every tensor of every frame. The golden `prev_*` of frame 0 are zeros by the
/// contract; they are not fed, the stream starts from its own zero state.
pub fn run_clip(model: &Model, clip: &GoldenClip) -> Result<Vec<Frame>> {
    let mut stream = model.stream();
    let mut out = Vec::with_capacity(clip.frames.len());
    for f in &clip.frames {
        let t = stream.step_traced(f["voxel_left"].view(), f["voxel_right"].view())?;
        out.push(t.tensors);
    }
    Ok(out)
}

/// The order tensors are produced in one step (for "first divergence").
pub fn dataflow_order() -> Vec<&'static str> {
    // Graph inputs of either family (a family without a state simply lacks it).
    let mut v = vec!["voxel_left", "voxel_right", "prev_feat_left", "prev_feat_right", "prev_cost", "prev_entropy", "prev_valid"];
    v.extend(NAMED_INTERMEDIATES.iter().copied());
    // The other family's names, each after the last name before it that both share.
    for (i, n) in OFFICIAL_NAMED_INTERMEDIATES.iter().enumerate() {
        if !v.contains(n) {
            let after = OFFICIAL_NAMED_INTERMEDIATES[..i].iter().rev().find_map(|p| v.iter().position(|x| x == p));
            v.insert(after.map_or(0, |p| p + 1), n);
        }
    }
    v.extend(["next_valid"]);
    v
}

/// Error of one tensor over a clip.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TensorError {
    pub name: String,
    /// Largest |a - b| over every frame.
    pub max_abs: f64,
    /// Largest |a - b| / (1 + |b|)-style scale: |a - b| / max(1, max |b|) of the frame.
    pub max_rel: f64,
    /// Frame of `max_abs`.
    pub frame: usize,
    /// Frames in which both sides hold the tensor.
    pub frames: usize,
    /// Within tolerance in every frame.
    pub ok: bool,
}

/// Where two runs first disagree (in frame order, then data-flow order within a frame).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Divergence {
    pub frame: usize,
    pub tensor: String,
    pub max_abs: f64,
    pub tolerance: f64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Comparison {
    pub tensors: Vec<TensorError>,
    pub first_divergence: Option<Divergence>,
    /// Names compared in every frame (both sides had them).
    pub compared: usize,
    /// Tensors of the reference that the candidate lacks (or whose shapes differ), by frame.
    pub missing: Vec<String>,
}

/// Tolerances: `|a - b| <= abs + rel * max|b|` per frame and tensor; disparity has its own
/// absolute bound (pixels).
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Tolerance {
    pub abs: f64,
    pub rel: f64,
    pub disparity: f64,
}

impl Default for Tolerance {
    fn default() -> Self {
        Tolerance { abs: 1e-4, rel: 1e-4, disparity: 1e-4 }
    }
}

impl Tolerance {
    pub fn bound(&self, name: &str, ref_max: f64) -> f64 {
        if name == "disparity" {
            self.disparity
        } else {
            self.abs + self.rel * ref_max
        }
    }
}

/// Compares `candidate` against `reference`, frame by frame, over the tensors both hold.
pub fn compare(reference: &[Frame], candidate: &[Frame], tol: Tolerance) -> Comparison {
    let order = dataflow_order();
    let rank = |n: &str| order.iter().position(|o| *o == n).unwrap_or(order.len());
    let mut per: BTreeMap<String, TensorError> = BTreeMap::new();
    let mut first: Option<Divergence> = None;
    let mut missing = Vec::new();
    for (i, (r, c)) in reference.iter().zip(candidate).enumerate() {
        let mut names: Vec<&String> = r.keys().collect();
        names.sort_by_key(|n| (rank(n), n.to_string()));
        for name in names {
            let a = &r[name];
            let Some(b) = c.get(name) else {
                missing.push(format!("f{i:03}/{name}"));
                continue;
            };
            if a.shape() != b.shape() {
                missing.push(format!("f{i:03}/{name} (shape {:?} vs {:?})", a.shape(), b.shape()));
                continue;
            }
            let mut max_abs = 0f64;
            let mut ref_max = 0f64;
            for (x, y) in a.iter().zip(b.iter()) {
                let d = (*x as f64 - *y as f64).abs();
                // NaN on either side is an infinite error.
                let d = if d.is_nan() { f64::INFINITY } else { d };
                max_abs = max_abs.max(d);
                ref_max = ref_max.max((*x as f64).abs());
            }
            let bound = tol.bound(name, ref_max);
            let ok = max_abs <= bound;
            let e = per.entry(name.clone()).or_insert(TensorError {
                name: name.clone(),
                max_abs: 0.0,
                max_rel: 0.0,
                frame: i,
                frames: 0,
                ok: true,
            });
            e.frames += 1;
            if max_abs > e.max_abs || e.frames == 1 {
                e.max_abs = e.max_abs.max(max_abs);
                e.frame = i;
            }
            e.max_rel = e.max_rel.max(max_abs / ref_max.max(1.0));
            e.ok &= ok;
            if !ok && first.is_none() {
                first = Some(Divergence { frame: i, tensor: name.clone(), max_abs, tolerance: bound });
            }
        }
    }
    let mut tensors: Vec<TensorError> = per.into_values().collect();
    tensors.sort_by_key(|t| (rank(&t.name), t.name.clone()));
    let compared = tensors.len();
    Comparison { tensors, first_divergence: first, compared, missing }
}

/// The golden clip's frames as "reference runs": frame 0's `prev_*` are stored, frame i+1's are
/// frame i's `next_*` (docs/contract.md), filled in here so every frame holds its inputs.
pub fn golden_frames(clip: &GoldenClip, states: &[tes_model::StateSpec]) -> Vec<Frame> {
    let mut frames = clip.frames.clone();
    for i in 1..frames.len() {
        for s in states {
            if !frames[i].contains_key(&s.input) {
                if let Some(prev) = frames[i - 1].get(&s.output).cloned() {
                    frames[i].insert(s.input.clone(), prev);
                }
            }
        }
    }
    frames
}
