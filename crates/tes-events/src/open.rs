//! One place that turns the paths a user gives into a window source: `tes run`, `tes demo` and
//! the `dump_windows` example all open their inputs here, so a new reader is one new arm.

use std::path::{Path, PathBuf};

use crate::error::{EventsError, Result};
use crate::events::{Schedule, SensorSize, WindowSource};
use crate::{aedat4, dsec, memory, mvsec, prophesee};

/// The inputs [`open`] understands, told apart by the number of paths and their form.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputKind {
    /// One folder: a DSEC sequence (`events/{left,right}/events.h5`, optional ground truth).
    Dsec,
    /// One `*_data.hdf5` (its `*_gt.hdf5` beside it, else the same file).
    Mvsec,
    /// One `.npz` with `left_x, left_y, left_t, left_p, right_...`.
    NpzPair,
    /// Two AEDAT4 files, left then right.
    Aedat4,
    /// Two Prophesee RAW files (EVT 2.0 / 3.0), left then right.
    PropheseeRaw,
    /// Two per-camera `.npy` `[N, 4]` / `.npz` (`x, y, t, p`) files, left then right.
    CameraFiles,
}

/// What the readers need beyond the paths.
#[derive(Debug, Clone)]
pub struct OpenOptions {
    /// Window length, microseconds.
    pub window_us: i64,
    /// Frame size for inputs that carry none (per-camera files, an npz pair without `height`,
    /// `width`, a DSEC sequence read without rectify maps).
    pub sensor: Option<SensorSize>,
    /// Windows around the ground-truth (or test) times of DSEC and MVSEC.
    pub schedule: Schedule,
    /// DSEC: a test csv to end the windows at (default `SEQ/test_timestamps.csv` when present).
    pub test_csv: Option<PathBuf>,
    /// DSEC: rectify the events through `rectify_map.h5`.
    pub rectify: bool,
    /// MVSEC: the depth frames `[start, end)` to yield.
    pub frames: Option<(usize, usize)>,
}

impl Default for OpenOptions {
    fn default() -> Self {
        OpenOptions { window_us: 50_000, sensor: None, schedule: Schedule::Targets, test_csv: None, rectify: true, frames: None }
    }
}

fn extension(p: &Path) -> String {
    p.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default()
}

/// The accepted forms, for error messages.
pub const ACCEPTED: &str = "a DSEC sequence folder, an MVSEC *_data.hdf5, an .npz event pair, or two files (left, right): \
     .aedat4, Prophesee .raw (EVT 2.0 / 3.0), or per-camera .npy [N, 4] / .npz";

/// Which reader `paths` call for, or `None` when they are not an event input.
pub fn input_kind(paths: &[PathBuf]) -> Option<InputKind> {
    match paths {
        [one] if one.is_dir() => Some(InputKind::Dsec),
        [one] => match extension(one).as_str() {
            "h5" | "hdf5" => Some(InputKind::Mvsec),
            "npz" => Some(InputKind::NpzPair),
            _ => None,
        },
        [l, r] => match (extension(l).as_str(), extension(r).as_str()) {
            ("aedat4", "aedat4") => Some(InputKind::Aedat4),
            ("raw", "raw") => Some(InputKind::PropheseeRaw),
            ("npy" | "npz", "npy" | "npz") => Some(InputKind::CameraFiles),
            _ => None,
        },
        _ => None,
    }
}

/// The MVSEC ground truth of `data`: `X_gt.hdf5` beside `X_data.hdf5`, else `data` itself.
pub fn mvsec_gt_path(data: &Path) -> PathBuf {
    let name = data.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    for (a, b) in [("_data.hdf5", "_gt.hdf5"), ("_data.h5", "_gt.h5")] {
        if let Some(stem) = name.strip_suffix(a) {
            let gt = data.with_file_name(format!("{stem}{b}"));
            if gt.exists() {
                return gt;
            }
        }
    }
    data.to_path_buf()
}

/// A window source over `paths` (see [`InputKind`]).
pub fn open(paths: &[PathBuf], opts: &OpenOptions) -> Result<Box<dyn WindowSource>> {
    let kind = input_kind(paths).ok_or_else(|| {
        let given: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
        EventsError::InvalidArgument(format!("cannot read events from {}: expected {ACCEPTED}", given.join(", ")))
    })?;
    let w = opts.window_us;
    Ok(match kind {
        InputKind::Dsec => {
            let root = &paths[0];
            let sensor = match dsec::sequence_sensor_size(root) {
                Ok(s) => s,
                Err(e) if opts.rectify => return Err(e),
                Err(_) => opts.sensor.unwrap_or(dsec::DSEC_SIZE),
            };
            let dopts = dsec::DsecOptions {
                window_us: w,
                schedule: opts.schedule,
                test_csv: opts.test_csv.clone(),
                rectify: opts.rectify,
                sensor,
            };
            Box::new(dsec::DsecSequence::open(root, &dopts)?)
        }
        InputKind::Mvsec => {
            let mopts = mvsec::MvsecOptions { window_us: w, schedule: opts.schedule, frames: opts.frames };
            Box::new(mvsec::MvsecSequence::open(&paths[0], &mvsec_gt_path(&paths[0]), &mopts)?)
        }
        InputKind::NpzPair => {
            let sensor = memory::npz_sensor_size(&paths[0])?.or(opts.sensor);
            Box::new(memory::open_pair_npz(&paths[0], sensor, w)?)
        }
        InputKind::Aedat4 => Box::new(aedat4::Aedat4Pair::open(&paths[0], &paths[1], w)?),
        InputKind::PropheseeRaw => Box::new(prophesee::RawPair::open(&paths[0], &paths[1], w)?),
        InputKind::CameraFiles => {
            let sensor = opts.sensor.ok_or_else(|| {
                EventsError::InvalidArgument("per-camera .npy / .npz events carry no sensor size: give one".into())
            })?;
            Box::new(memory::open_camera_files(&paths[0], &paths[1], sensor, w)?)
        }
    })
}
