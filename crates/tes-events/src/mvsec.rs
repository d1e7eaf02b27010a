//! MVSEC hdf5 (docs/spec.md section 6): `davis/{left,right}/events` `Nx4` float64 `[x, y, t(s), p]`,
//! depth `davis/left/depth_image_rect` (m, NaN invalid) with `depth_image_rect_ts` (s).
//! Windows end at the depth timestamps; ground truth is `19.941772 / depth`.

use std::path::{Path, PathBuf};

use crate::dsec::check_storage;
use crate::error::{format_err, h5_err, Camera, EventsError, Result};
use crate::events::{
    check_time_order, check_window_us, window_start, plan_windows, Disparity, DropCounts, Events, Schedule, SensorSize, StereoWindow, WindowSource,
    WindowSpec,
};

/// MVSEC DAVIS frame.
pub const MVSEC_SIZE: SensorSize = SensorSize { height: 260, width: 346 };
/// Focal length x baseline of indoor_flying (px * m): disparity = this / depth.
pub const MVSEC_FOCAL_BASELINE: f64 = 19.941772;

/// Seconds (f64) to the reader's microsecond clock, ties to even like numpy's `np.round` (the
/// Python reader), so both readers cut windows at the same events.
pub fn seconds_to_us(t: f64) -> i64 {
    (t * 1e6).round_ties_even() as i64
}

#[derive(Debug, Clone)]
pub struct MvsecOptions {
    pub window_us: i64,
    pub schedule: Schedule,
    /// Depth frames `[start, end)` to yield (e.g. indoor_flying1 test 140..1200); `None`: all.
    pub frames: Option<(usize, usize)>,
}

impl Default for MvsecOptions {
    fn default() -> Self {
        MvsecOptions { window_us: 50_000, schedule: Schedule::Targets, frames: None }
    }
}

struct MvsecCamera {
    camera: Camera,
    path: PathBuf,
    events: hdf5::Dataset,
    n: usize,
}

impl MvsecCamera {
    fn t_at(&self, i: usize) -> Result<i64> {
        let v = self.events.read_slice_2d::<f64, _>((i..i + 1, 2..3)).map_err(h5_err(&self.path))?;
        Ok(seconds_to_us(v[[0, 0]]))
    }

    /// First index with time >= t (binary search on the file; the events are time-ordered).
    fn lower_bound(&self, t: i64) -> Result<usize> {
        let (mut lo, mut hi) = (0usize, self.n);
        while lo < hi {
            let mid = lo + (hi - lo) / 2;
            if self.t_at(mid)? < t {
                lo = mid + 1;
            } else {
                hi = mid;
            }
        }
        Ok(lo)
    }

    fn read_window(&self, t0: i64, t1: i64, size: SensorSize, dropped: &mut u64) -> Result<Events> {
        let a = self.lower_bound(t0)?;
        let b = self.lower_bound(t1)?.max(a);
        if a == b {
            return Ok(Events::default());
        }
        let rows = self.events.read_slice_2d::<f64, _>((a..b, 0..4)).map_err(h5_err(&self.path))?;
        let mut ev = Events::with_capacity(b - a);
        let mut ts = Vec::with_capacity(b - a);
        for r in rows.rows() {
            ts.push(seconds_to_us(r[2]));
        }
        check_time_order(&ts, self.camera, a as u64)?;
        for (i, r) in rows.rows().into_iter().enumerate() {
            let (x, y) = (r[0], r[1]);
            if !(x >= 0.0 && y >= 0.0 && x < size.width as f64 && y < size.height as f64) {
                *dropped += 1;
                continue;
            }
            // MVSEC stores polarity as -1/+1 (some conversions as 0/1): > 0 is ON.
            let p = if r[3] > 0.0 { 1 } else { -1 };
            ev.push(x as f32, y as f32, ts[i], p);
        }
        Ok(ev)
    }
}

/// An MVSEC `*_data.hdf5` (with the depth of the matching `*_gt.hdf5` merged in, or the
/// `davis/left/depth_image_rect*` datasets in the same file) as a [`WindowSource`].
pub struct MvsecSequence {
    left: MvsecCamera,
    right: MvsecCamera,
    gt: MvsecGroundTruth,
    plan: Vec<WindowSpec>,
    next: usize,
    window_us: i64,
    drops: DropCounts,
}

fn open_events(file: &hdf5::File, path: &Path, camera: Camera) -> Result<MvsecCamera> {
    let name = format!("davis/{camera}/events");
    let events = file
        .dataset(&name)
        .map_err(|_| EventsError::Missing { path: path.into(), what: format!("dataset `{name}`") })?;
    let n = match events.shape().as_slice() {
        [n, 4] => *n,
        s => return Err(format_err(path, format!("`{name}` has shape {s:?}, expected [N, 4]"))),
    };
    check_storage(&events, path, &name)?;
    Ok(MvsecCamera { camera, path: path.into(), events, n })
}

impl MvsecSequence {
    /// `data` holds the events; `gt` the depth (may be the same file).
    pub fn open(data: &Path, gt: &Path, opts: &MvsecOptions) -> Result<Self> {
        check_window_us(opts.window_us)?;
        let f = hdf5::File::open(data).map_err(h5_err(data))?;
        let left = open_events(&f, data, Camera::Left)?;
        let right = open_events(&f, data, Camera::Right)?;
        let gt = MvsecGroundTruth::open(gt)?;
        let n = gt.len();
        let (start, end) = opts.frames.unwrap_or((0, n));
        if start > end || end > n {
            return Err(EventsError::InvalidArgument(format!("frames {start}..{end} outside the {n} depth frames")));
        }
        let targets: Vec<(i64, Option<usize>, Option<u32>)> =
            (start..end).map(|i| (gt.timestamps_us[i], Some(i), None)).collect();
        let plan = plan_windows(&targets, opts.schedule)?;
        Ok(MvsecSequence {
            left,
            right,
            gt,
            plan,
            next: 0,
            window_us: opts.window_us,
            drops: DropCounts::default(),
        })
    }
}

/// The depth ground truth of an MVSEC `*_gt.hdf5` (`davis/left/depth_image_rect` with
/// `depth_image_rect_ts`), as disparity, one frame at a time.
pub struct MvsecGroundTruth {
    depth: hdf5::Dataset,
    path: PathBuf,
    /// Each depth frame's time on the reader's clock ([`seconds_to_us`]).
    pub timestamps_us: Vec<i64>,
}

impl MvsecGroundTruth {
    pub fn open(gt: &Path) -> Result<Self> {
        let g = hdf5::File::open(gt).map_err(h5_err(gt))?;
        let missing = |what: &str| EventsError::Missing { path: gt.into(), what: format!("dataset `{what}`") };
        let depth = g.dataset("davis/left/depth_image_rect").map_err(|_| missing("davis/left/depth_image_rect"))?;
        let ts_ds = g.dataset("davis/left/depth_image_rect_ts").map_err(|_| missing("davis/left/depth_image_rect_ts"))?;
        if ts_ds.ndim() != 1 {
            return Err(format_err(gt, format!("depth_image_rect_ts has shape {:?}, expected [N]", ts_ds.shape())));
        }
        check_storage(&ts_ds, gt, "davis/left/depth_image_rect_ts")?;
        check_storage(&depth, gt, "davis/left/depth_image_rect")?;
        let ts: Vec<f64> = ts_ds.read_raw::<f64>().map_err(h5_err(gt))?;
        match depth.shape().as_slice() {
            [n, h, w] if *n == ts.len() && (*h, *w) == (MVSEC_SIZE.height, MVSEC_SIZE.width) => {}
            s => {
                return Err(format_err(
                    gt,
                    format!("depth_image_rect has shape {s:?}, expected [{}, 260, 346]", ts.len()),
                ))
            }
        }
        Ok(MvsecGroundTruth { depth, path: gt.into(), timestamps_us: ts.iter().map(|&t| seconds_to_us(t)).collect() })
    }

    pub fn len(&self) -> usize {
        self.timestamps_us.len()
    }

    pub fn is_empty(&self) -> bool {
        self.timestamps_us.is_empty()
    }

    /// Frame `i` as disparity `19.941772 / depth` (NaN where there is no ground truth).
    pub fn disparity(&self, i: usize) -> Result<Disparity> {
        let (h, w) = (MVSEC_SIZE.height, MVSEC_SIZE.width);
        let d = self.depth.read_slice::<f64, _, ndarray::Ix3>((i..i + 1, 0..h, 0..w)).map_err(h5_err(&self.path))?;
        let values = d
            .iter()
            .map(|&z| {
                let disp = MVSEC_FOCAL_BASELINE / z;
                // NaN depth (no lidar return) and non-positive depth are "no ground truth".
                if z.is_finite() && z > 0.0 && disp.is_finite() { disp as f32 } else { f32::NAN }
            })
            .collect();
        Disparity::new(h, w, values)
    }
}

impl WindowSource for MvsecSequence {
    fn sensor_size(&self) -> SensorSize {
        MVSEC_SIZE
    }

    fn len_hint(&self) -> Option<usize> {
        Some(self.plan.len())
    }

    fn next_window(&mut self) -> Result<Option<StereoWindow>> {
        let Some(spec) = self.plan.get(self.next).copied() else { return Ok(None) };
        let (t0, t1) = (window_start(spec.t_end_us, self.window_us)?, spec.t_end_us);
        let left = self.left.read_window(t0, t1, MVSEC_SIZE, &mut self.drops.outside_sensor)?;
        let right = self.right.read_window(t0, t1, MVSEC_SIZE, &mut self.drops.outside_sensor)?;
        let gt = spec.gt_index.map(|i| self.gt.disparity(i)).transpose()?;
        self.drops.empty_left_windows += left.is_empty() as u64;
        self.drops.empty_right_windows += right.is_empty() as u64;
        let w = StereoWindow { index: self.next, t_start_us: t0, t_end_us: t1, left, right, gt, file_index: None, name: None };
        self.next += 1;
        Ok(Some(w))
    }

    fn drops(&self) -> DropCounts {
        self.drops
    }
}
