//! Event batches, ground-truth disparity maps and the stereo window a reader yields.

use crate::error::{Camera, EventsError, Result};

/// The most windows one input may plan: 1,000,000 windows of 50 ms are 13.9 hours of
/// recording. A larger plan is nearly always a wrong clock (two events 1e13 us apart) or a
/// wrong window length, and would write PNGs until the disk fills.
pub const MAX_WINDOWS: usize = 1_000_000;
/// Shortest window accepted (1 ms): shorter windows hold too few events for a voxel grid.
pub const MIN_WINDOW_US: i64 = 1_000;
/// Longest window accepted (10 s).
pub const MAX_WINDOW_US: i64 = 10_000_000;
/// Largest sensor side accepted (pixels); event cameras are at most 1280 x 720 today.
pub const MAX_SENSOR_SIDE: usize = 16_384;

/// Refuses a window length outside [`MIN_WINDOW_US`]..=[`MAX_WINDOW_US`].
pub fn check_window_us(window_us: i64) -> Result<()> {
    if !(MIN_WINDOW_US..=MAX_WINDOW_US).contains(&window_us) {
        return Err(EventsError::InvalidArgument(format!(
            "window length {window_us} us is outside {MIN_WINDOW_US}..={MAX_WINDOW_US} us"
        )));
    }
    Ok(())
}

/// Refuses a sensor size with a zero side or a side above [`MAX_SENSOR_SIDE`].
pub fn check_sensor_size(s: SensorSize, what: &str) -> Result<()> {
    let ok = |v: usize| (1..=MAX_SENSOR_SIDE).contains(&v);
    if !(ok(s.height) && ok(s.width)) {
        return Err(EventsError::InvalidArgument(format!(
            "{what} is {}x{}; each side must be 1..={MAX_SENSOR_SIDE} pixels",
            s.height, s.width
        )));
    }
    Ok(())
}

pub(crate) fn too_many_windows(n: u128, period_us: i64, t0: i64, t1: i64) -> EventsError {
    EventsError::InvalidArgument(format!(
        "the events span [{t0}, {t1}] us: {n} windows of {period_us} us, more than the limit of {MAX_WINDOWS} \
         (a timestamp far from the others, or a too short window)"
    ))
}

/// `t_end - window_us`, the start of a window, or an error when it leaves the i64 clock.
pub(crate) fn window_start(t_end: i64, window_us: i64) -> Result<i64> {
    t_end.checked_sub(window_us).ok_or_else(|| {
        EventsError::InvalidArgument(format!("a window ending at {t_end} us starts before the clock's range"))
    })
}

/// Sensor size in pixels (of the rectified frame where the reader rectifies).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SensorSize {
    pub height: usize,
    pub width: usize,
}

/// A batch of events, structure of arrays, time-ordered.
///
/// `x`, `y` are pixel coordinates, fractional after rectification (integer coordinates are
/// pixel centres); `t` is in microseconds on the reader's clock (DSEC: `t + t_offset`,
/// MVSEC: `round(t_s * 1e6)`); `p` is the polarity, -1 or +1.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Events {
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub t: Vec<i64>,
    pub p: Vec<i8>,
}

impl Events {
    pub fn with_capacity(n: usize) -> Self {
        Events {
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            t: Vec::with_capacity(n),
            p: Vec::with_capacity(n),
        }
    }

    /// Build from four arrays; an error if their lengths differ or a polarity is not +-1.
    pub fn from_arrays(x: Vec<f32>, y: Vec<f32>, t: Vec<i64>, p: Vec<i8>) -> Result<Self> {
        if x.len() != y.len() || x.len() != t.len() || x.len() != p.len() {
            return Err(EventsError::LengthMismatch {
                what: "events x, y, t, p".into(),
                lengths: format!("{}, {}, {}, {}", x.len(), y.len(), t.len(), p.len()),
            });
        }
        if let Some(i) = p.iter().position(|&v| v != 1 && v != -1) {
            return Err(EventsError::InvalidArgument(format!(
                "polarity of event {i} is {}, expected -1 or +1",
                p[i]
            )));
        }
        Ok(Events { x, y, t, p })
    }

    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    pub fn push(&mut self, x: f32, y: f32, t: i64, p: i8) {
        self.x.push(x);
        self.y.push(y);
        self.t.push(t);
        self.p.push(p);
    }

    /// Error at the first timestamp smaller than its predecessor; `first_index` is the index of
    /// `t[0]` in the whole stream (for the message).
    pub fn check_time_order(&self, camera: Camera, first_index: u64) -> Result<()> {
        check_time_order(&self.t, camera, first_index)
    }

    /// Keep the events with `t` in `[t0, t1)` (the batch is time-ordered).
    pub fn slice_time(&self, t0: i64, t1: i64) -> Events {
        let a = self.t.partition_point(|&t| t < t0);
        let b = self.t.partition_point(|&t| t < t1);
        Events {
            x: self.x[a..b].to_vec(),
            y: self.y[a..b].to_vec(),
            t: self.t[a..b].to_vec(),
            p: self.p[a..b].to_vec(),
        }
    }
}

pub(crate) fn check_time_order(t: &[i64], camera: Camera, first_index: u64) -> Result<()> {
    if let Some(i) = t.windows(2).position(|w| w[1] < w[0]) {
        return Err(EventsError::TimeNotMonotonic {
            camera,
            index: first_index + i as u64 + 1,
            prev: t[i],
            next: t[i + 1],
        });
    }
    Ok(())
}

/// A dense disparity map of the left rectified frame, pixels; NaN where there is no ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Disparity {
    pub height: usize,
    pub width: usize,
    /// Row-major `[height, width]`.
    pub values: Vec<f32>,
}

impl Disparity {
    pub fn new(height: usize, width: usize, values: Vec<f32>) -> Result<Self> {
        if values.len() != height * width {
            return Err(EventsError::LengthMismatch {
                what: "disparity map".into(),
                lengths: format!("{} values for {height}x{width}", values.len()),
            });
        }
        Ok(Disparity {
            height,
            width,
            values,
        })
    }

    /// Number of pixels with ground truth (finite and > 0).
    pub fn valid_count(&self) -> usize {
        self.values.iter().filter(|v| v.is_finite() && **v > 0.0).count()
    }
}

/// Events a reader dropped instead of failing, reported so a caller can print them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DropCounts {
    /// Raw coordinates outside the sensor (or the rectify map), or not finite.
    pub outside_sensor: u64,
    /// Windows where the left or right camera had no event at all (the window is still yielded,
    /// its voxel grid is zeros).
    pub empty_left_windows: u64,
    pub empty_right_windows: u64,
    /// Words or records of an event file the decoder skipped (Prophesee RAW: see
    /// `prophesee`'s documentation for which).
    pub skipped_words: u64,
}

/// One time step of a stereo stream: the events of both cameras in `[t_start_us, t_end_us)`.
#[derive(Debug, Clone)]
pub struct StereoWindow {
    /// Position of the window in the reader's plan, from 0.
    pub index: usize,
    pub t_start_us: i64,
    pub t_end_us: i64,
    pub left: Events,
    pub right: Events,
    /// Ground truth for the window's end time, where the dataset has one.
    pub gt: Option<Disparity>,
    /// DSEC test sequences: the `file_index` of the test csv row this window answers.
    pub file_index: Option<u32>,
    /// The dataset's name of the frame this window answers, where it has one (DSEC: the
    /// ground-truth PNG's stem, `000002`; test rows: the file index, six digits).
    pub name: Option<String>,
}

/// A source of time-ordered stereo windows (DSEC sequence, MVSEC hdf5, AEDAT4 pair, npz).
pub trait WindowSource {
    /// Size of the (rectified) frame the events and the ground truth live in.
    fn sensor_size(&self) -> SensorSize;
    /// Number of windows the source will yield, where known up front.
    fn len_hint(&self) -> Option<usize>;
    /// The next window, `Ok(None)` at the end of the stream.
    fn next_window(&mut self) -> Result<Option<StereoWindow>>;
    /// What was dropped so far.
    fn drops(&self) -> DropCounts;
}

/// Box any source into an iterator of windows.
pub struct Windows<'a>(pub &'a mut dyn WindowSource);

impl Iterator for Windows<'_> {
    type Item = Result<StereoWindow>;
    fn next(&mut self) -> Option<Self::Item> {
        self.0.next_window().transpose()
    }
}

/// The window end times a reader yields and what each one answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowSpec {
    pub t_end_us: i64,
    /// Index into the reader's ground-truth list, if this window has ground truth.
    pub gt_index: Option<usize>,
    pub file_index: Option<u32>,
}

/// Which windows a reader with target times (ground truth or test rows) yields.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Schedule {
    /// One window ending at each target time.
    Targets,
    /// Back-to-back windows of `period_us`, laid out so that every target time is a window end:
    /// between two targets the gap is filled with windows ending at `target - k * period_us`
    /// (later than the previous target); before the first target, `warmup` extra windows.
    /// For a temporal model: the state sees the stream between ground-truth frames.
    Dense { period_us: i64, warmup: usize },
}

/// Lay out window ends for sorted `targets` `(t_us, gt_index, file_index)`.
pub fn plan_windows(targets: &[(i64, Option<usize>, Option<u32>)], schedule: Schedule) -> Result<Vec<WindowSpec>> {
    if let Some(w) = targets.windows(2).find(|w| w[1].0 <= w[0].0) {
        return Err(EventsError::InvalidArgument(format!(
            "target timestamps must increase: {} then {}",
            w[0].0, w[1].0
        )));
    }
    let mut plan = Vec::new();
    match schedule {
        Schedule::Targets => {
            if targets.len() > MAX_WINDOWS {
                return Err(EventsError::InvalidArgument(format!(
                    "{} target times, more than the limit of {MAX_WINDOWS} windows",
                    targets.len()
                )));
            }
            for &(t, g, f) in targets {
                plan.push(WindowSpec { t_end_us: t, gt_index: g, file_index: f });
            }
        }
        Schedule::Dense { period_us, warmup } => {
            if period_us <= 0 {
                return Err(EventsError::InvalidArgument("window period must be > 0".into()));
            }
            let mut prev: Option<i64> = None;
            for &(t, g, f) in targets {
                let mut fill = Vec::new();
                let mut k = 1i64;
                while let Some(te) = k.checked_mul(period_us).and_then(|d| t.checked_sub(d)) {
                    match prev {
                        Some(p) if te <= p => break,
                        None if k as usize > warmup => break,
                        _ => {}
                    }
                    fill.push(te);
                    if plan.len() + fill.len() > MAX_WINDOWS {
                        let first = plan.first().map_or(te, |w: &WindowSpec| w.t_end_us);
                        return Err(too_many_windows(MAX_WINDOWS as u128 + 1, period_us, first, t));
                    }
                    k += 1;
                }
                for &te in fill.iter().rev() {
                    plan.push(WindowSpec { t_end_us: te, gt_index: None, file_index: None });
                }
                plan.push(WindowSpec { t_end_us: t, gt_index: g, file_index: f });
                prev = Some(t);
            }
        }
    }
    Ok(plan)
}

/// Back-to-back windows of `period_us` covering `[t_first, t_last]` (no targets).
pub fn plan_continuous(t_first: i64, t_last: i64, period_us: i64) -> Result<Vec<WindowSpec>> {
    if period_us <= 0 {
        return Err(EventsError::InvalidArgument("window period must be > 0".into()));
    }
    if t_last < t_first {
        return Ok(Vec::new());
    }
    // The last window still holds t_last: n windows, the last ending after t_last.
    let n = (t_last as i128 - t_first as i128) / period_us as i128 + 1;
    if n > MAX_WINDOWS as i128 {
        return Err(too_many_windows(n as u128, period_us, t_first, t_last));
    }
    let last_end = t_first as i128 + n * period_us as i128;
    if last_end > i64::MAX as i128 {
        return Err(EventsError::InvalidArgument(format!("windows after {t_last} us leave the i64 microsecond clock")));
    }
    Ok((1..=n as i64).map(|k| WindowSpec { t_end_us: t_first + k * period_us, gt_index: None, file_index: None }).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dense_plan_fills_gaps_and_hits_every_target() {
        let targets = [(1000, Some(0), None), (1200, Some(1), None), (1250, Some(2), None)];
        let plan = plan_windows(&targets, Schedule::Dense { period_us: 50, warmup: 2 }).unwrap();
        let ends: Vec<i64> = plan.iter().map(|s| s.t_end_us).collect();
        assert_eq!(ends, vec![900, 950, 1000, 1050, 1100, 1150, 1200, 1250]);
        assert_eq!(plan[2].gt_index, Some(0));
        assert_eq!(plan[6].gt_index, Some(1));
        assert_eq!(plan[3].gt_index, None);
    }

    #[test]
    fn plan_rejects_unsorted_targets() {
        let targets = [(1000, None, Some(0)), (900, None, Some(1))];
        assert!(plan_windows(&targets, Schedule::Targets).is_err());
    }

    #[test]
    fn continuous_plan_covers_last_event() {
        let plan = plan_continuous(0, 100, 50).unwrap();
        let ends: Vec<i64> = plan.iter().map(|s| s.t_end_us).collect();
        assert_eq!(ends, vec![50, 100, 150]);
    }

    #[test]
    fn plans_are_bounded_and_never_overflow() {
        let e = plan_continuous(0, 10_000_000_000_000, 50_000).unwrap_err().to_string();
        assert!(e.contains("200000001 windows") && e.contains("limit of 1000000"), "{e}");
        assert!(plan_continuous(i64::MAX - 10, i64::MAX - 1, 50_000).is_err());
        assert!(plan_continuous(5, 4, 10).unwrap().is_empty());
        let targets = [(0, None, None), (1_000_000_000_000, None, None)];
        let e = plan_windows(&targets, Schedule::Dense { period_us: 1000, warmup: 0 }).unwrap_err().to_string();
        assert!(e.contains("limit of 1000000"), "{e}");
        let near_min = [(i64::MIN + 5, None, None)];
        assert_eq!(plan_windows(&near_min, Schedule::Dense { period_us: 50, warmup: 3 }).unwrap().len(), 1);
        assert!(check_window_us(1).unwrap_err().to_string().contains("1000..=10000000"));
        assert!(check_sensor_size(SensorSize { height: 200_000, width: 4 }, "x").is_err());
    }

    #[test]
    fn time_order_error_names_the_index() {
        let e = Events::from_arrays(vec![0.; 3], vec![0.; 3], vec![5, 7, 6], vec![1, -1, 1]).unwrap();
        match e.check_time_order(Camera::Right, 10) {
            Err(EventsError::TimeNotMonotonic { index, prev, next, .. }) => {
                assert_eq!((index, prev, next), (12, 7, 6))
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn from_arrays_rejects_mismatched_lengths_and_bad_polarity() {
        assert!(Events::from_arrays(vec![0.; 2], vec![0.; 3], vec![0; 3], vec![1; 3]).is_err());
        assert!(Events::from_arrays(vec![0.; 1], vec![0.; 1], vec![0; 1], vec![0; 1]).is_err());
    }
}
