//! DSEC sequence folders (docs/contract.md "Sequence folders"): `events.h5` per camera with
//! Blosc-ZSTD (HDF5 filter 32001), `ms_to_idx` slicing, `t_offset`, `rectify_map.h5`,
//! disparity PNGs with `disparity/timestamps.txt`, and the test csv.

use std::path::{Path, PathBuf};

use crate::error::{format_err, h5_err, io_err, Camera, EventsError, Result};
use crate::events::{
    check_sensor_size, check_time_order, check_window_us, window_start, plan_continuous, plan_windows, DropCounts, Events, Schedule, SensorSize, StereoWindow,
    WindowSource, WindowSpec,
};
use crate::png_io::read_disparity_png;

/// DSEC's frame, the rectified left frame the disparity lives in.
pub const DSEC_SIZE: SensorSize = SensorSize { height: 480, width: 640 };

/// How a DSEC sequence is read.
#[derive(Debug, Clone)]
pub struct DsecOptions {
    /// Window length (docs/spec.md: 50 ms).
    pub window_us: i64,
    /// Which windows to yield around the target times (ground truth or test rows).
    pub schedule: Schedule,
    /// A test csv (`# timestamp_us, file_index`); `None` uses `SEQ/test_timestamps.csv` when it
    /// exists. With a test csv the windows end at its timestamps and carry `file_index`.
    pub test_csv: Option<PathBuf>,
    /// Rectify events through `rectify_map.h5` (DSEC's disparity lives in the rectified frame).
    pub rectify: bool,
    /// Raw sensor size (the rectify map must have it).
    pub sensor: SensorSize,
}

impl Default for DsecOptions {
    fn default() -> Self {
        DsecOptions {
            window_us: 50_000,
            schedule: Schedule::Targets,
            test_csv: None,
            rectify: true,
            sensor: DSEC_SIZE,
        }
    }
}

/// One row of a DSEC test csv.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TestRow {
    pub timestamp_us: i64,
    pub file_index: u32,
}

/// Read a DSEC test csv: `# timestamp_us, file_index` header (any `#` line is skipped), then
/// one `timestamp, file_index` row per line.
pub fn read_test_csv(path: &Path) -> Result<Vec<TestRow>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut parts = line.split(',').map(str::trim);
        let parse = |s: Option<&str>| s.and_then(|v| v.parse::<i64>().ok());
        match (parse(parts.next()), parse(parts.next()), parts.next()) {
            (Some(t), Some(f), None) if (0..=u32::MAX as i64).contains(&f) => {
                rows.push(TestRow { timestamp_us: t, file_index: f as u32 })
            }
            _ => return Err(format_err(path, format!("line {}: expected `timestamp_us, file_index`", i + 1))),
        }
    }
    Ok(rows)
}

/// Read `disparity/timestamps.txt`: one integer timestamp (us) per line.
pub fn read_timestamps(path: &Path) -> Result<Vec<i64>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'))
        .map(|(i, l)| {
            l.trim()
                .parse::<i64>()
                .map_err(|_| format_err(path, format!("line {}: not an integer timestamp", i + 1)))
        })
        .collect()
}

/// The frame size of a `rectify_map.h5` (`rectify_map` `[H, W, 2]`), without reading the map.
pub fn rectify_map_size(path: &Path) -> Result<SensorSize> {
    if !path.is_file() {
        return Err(EventsError::Missing { path: path.into(), what: "file (rectify_map.h5)".into() });
    }
    let f = hdf5::File::open(path).map_err(h5_err(path))?;
    let ds = dataset(&f, path, "rectify_map")?;
    match ds.shape().as_slice() {
        [h, w, 2] if *h > 0 && *w > 0 => {
            let s = SensorSize { height: *h, width: *w };
            check_sensor_size(s, &format!("{}: rectify_map", path.display()))?;
            check_storage(&ds, path, "rectify_map")?;
            Ok(s)
        }
        s => Err(format_err(path, format!("rectify_map has shape {s:?}, expected [H, W, 2]"))),
    }
}

/// Refuses a dataset whose declared elements are not in the file (a 1.4 KB file may declare
/// terabytes: HDF5 would hand back fill values, or the reader would allocate them): a
/// contiguous dataset must store every byte, a chunked one every chunk. Returns the element count.
pub(crate) fn check_storage(ds: &hdf5::Dataset, path: &Path, name: &str) -> Result<u64> {
    let shape = ds.shape();
    let n = shape.iter().try_fold(1u64, |a, &d| a.checked_mul(d as u64));
    let elem = ds.dtype().map(|t| t.size() as u64).unwrap_or(1);
    let Some(bytes) = n.and_then(|n| n.checked_mul(elem)) else {
        return Err(format_err(path, format!("`{name}` declares shape {shape:?}, which overflows")));
    };
    let n = n.unwrap_or(0);
    match ds.chunk() {
        None => {
            let stored = ds.storage_size();
            if stored < bytes {
                return Err(format_err(
                    path,
                    format!("`{name}` declares shape {shape:?} ({bytes} bytes), the file stores {stored} bytes of it"),
                ));
            }
        }
        Some(chunk) => {
            let needed = shape
                .iter()
                .zip(&chunk)
                .try_fold(1u64, |a, (&d, &c)| a.checked_mul((d as u64).div_ceil(c.max(1) as u64)))
                .unwrap_or(u64::MAX);
            let have = ds.num_chunks().unwrap_or(0) as u64;
            if have < needed {
                return Err(format_err(
                    path,
                    format!("`{name}` declares shape {shape:?} in {needed} chunks, the file holds {have}"),
                ));
            }
        }
    }
    Ok(n)
}

/// The most events one window may hold (1 GiB of columns): more is a corrupt index.
pub const MAX_WINDOW_EVENTS: u64 = 1 << 26;

/// The sensor size of a sequence folder: its left `rectify_map.h5` (DSEC: 480 x 640).
pub fn sequence_sensor_size(root: &Path) -> Result<SensorSize> {
    let map = root.join("events").join("left").join("rectify_map.h5");
    // Named from the folder the user gave, which is what they can check.
    if !map.is_file() {
        return Err(EventsError::Missing { path: root.into(), what: "events/left/rectify_map.h5".into() });
    }
    rectify_map_size(&map)
}

/// One camera's `events.h5` (and rectify map), read lazily window by window.
pub struct DsecCamera {
    camera: Camera,
    path: PathBuf,
    x: hdf5::Dataset,
    y: hdf5::Dataset,
    t: hdf5::Dataset,
    p: hdf5::Dataset,
    /// `ms_to_idx[m]`: the first event at or after `m` ms; read two entries per window.
    ms_to_idx: hdf5::Dataset,
    ms_len: u64,
    t_offset: i64,
    n: u64,
    sensor: SensorSize,
    /// `[H, W, 2]` rectified (x, y) of each raw pixel.
    rectify_map: Option<Vec<f32>>,
}

fn dataset(file: &hdf5::File, path: &Path, name: &str) -> Result<hdf5::Dataset> {
    file.dataset(name).map_err(|_| EventsError::Missing { path: path.into(), what: format!("dataset `{name}`") })
}

fn one_dim_len(ds: &hdf5::Dataset, path: &Path, name: &str) -> Result<u64> {
    match ds.shape().as_slice() {
        [_] => check_storage(ds, path, name),
        s => Err(format_err(path, format!("`{name}` has shape {s:?}, expected one dimension"))),
    }
}

impl DsecCamera {
    /// Open `events.h5` of one camera; `rectify_map` is the path of its `rectify_map.h5`.
    pub fn open(camera: Camera, events_h5: &Path, rectify_map: Option<&Path>, sensor: SensorSize) -> Result<Self> {
        let path = events_h5.to_path_buf();
        let file = hdf5::File::open(&path).map_err(h5_err(&path))?;
        let x = dataset(&file, &path, "events/x")?;
        let y = dataset(&file, &path, "events/y")?;
        let t = dataset(&file, &path, "events/t")?;
        let p = dataset(&file, &path, "events/p")?;
        let lens = [
            one_dim_len(&x, &path, "events/x")?,
            one_dim_len(&y, &path, "events/y")?,
            one_dim_len(&t, &path, "events/t")?,
            one_dim_len(&p, &path, "events/p")?,
        ];
        if lens.iter().any(|&l| l != lens[0]) {
            return Err(EventsError::LengthMismatch {
                what: format!("{}: events/x, y, t, p", path.display()),
                lengths: format!("{lens:?}"),
            });
        }
        let n = lens[0];
        check_sensor_size(sensor, "the sensor")?;
        let ms_to_idx = dataset(&file, &path, "ms_to_idx")?;
        let ms_len = one_dim_len(&ms_to_idx, &path, "ms_to_idx")?;
        let t_offset = {
            let ds = dataset(&file, &path, "t_offset")?;
            if ds.shape().iter().try_fold(1usize, |a, &d| a.checked_mul(d)) != Some(1) {
                return Err(format_err(&path, format!("t_offset has shape {:?}, must hold one value", ds.shape())));
            }
            check_storage(&ds, &path, "t_offset")?;
            let v = ds.read_raw::<i64>().map_err(h5_err(&path))?;
            match v.as_slice() {
                [o] => *o,
                _ => return Err(format_err(&path, "t_offset must hold one value")),
            }
        };
        let rectify_map = match rectify_map {
            None => None,
            Some(rp) => {
                let f = hdf5::File::open(rp).map_err(h5_err(rp))?;
                let ds = dataset(&f, rp, "rectify_map")?;
                let shape = ds.shape();
                if shape != [sensor.height, sensor.width, 2] {
                    return Err(format_err(
                        rp,
                        format!("rectify_map has shape {shape:?}, expected [{}, {}, 2]", sensor.height, sensor.width),
                    ));
                }
                check_storage(&ds, rp, "rectify_map")?;
                Some(ds.read_raw::<f32>().map_err(h5_err(rp))?)
            }
        };
        let cam = DsecCamera { camera, path, x, y, t, p, ms_to_idx, ms_len, t_offset, n, sensor, rectify_map };
        // Both ends of the clock must survive `+ t_offset`.
        cam.time_range()?;
        Ok(cam)
    }

    pub fn len(&self) -> u64 {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    pub fn t_offset(&self) -> i64 {
        self.t_offset
    }

    /// First and last event time (us, `t + t_offset`), `None` without events.
    pub fn time_range(&self) -> Result<Option<(i64, i64)>> {
        if self.n == 0 {
            return Ok(None);
        }
        let first = self.read_t(0, 1)?[0];
        let last = self.read_t(self.n - 1, self.n)?[0];
        match (first.checked_add(self.t_offset), last.checked_add(self.t_offset)) {
            (Some(a), Some(b)) => Ok(Some((a, b))),
            _ => Err(format_err(&self.path, format!("events/t + t_offset ({}) leaves the i64 microsecond clock", self.t_offset))),
        }
    }

    /// `ms_to_idx[m]`, or the event count past its end; an index beyond the events is an error.
    fn ms_index(&self, m: u64) -> Result<u64> {
        if m >= self.ms_len {
            return Ok(self.n);
        }
        let v = self.ms_to_idx.read_slice_1d::<u64, _>(m as usize..m as usize + 1).map_err(h5_err(&self.path))?;
        match v.first() {
            Some(&i) if i <= self.n => Ok(i),
            Some(&i) => Err(format_err(&self.path, format!("ms_to_idx[{m}] = {i}, beyond the {} events", self.n))),
            None => Err(format_err(&self.path, format!("ms_to_idx[{m}] could not be read"))),
        }
    }

    fn read_t(&self, a: u64, b: u64) -> Result<Vec<i64>> {
        Ok(self.t.read_slice_1d::<i64, _>(a as usize..b as usize).map_err(h5_err(&self.path))?.to_vec())
    }

    /// Events with `t + t_offset` in `[t0, t1)`, rectified when the camera has a map; raw
    /// coordinates outside the sensor are dropped and counted in `dropped`.
    pub fn read_window(&self, t0: i64, t1: i64, dropped: &mut u64) -> Result<Events> {
        let (Some(r0), Some(r1)) = (t0.checked_sub(self.t_offset), t1.checked_sub(self.t_offset)) else {
            return Ok(Events::default()); // a window the file's clock cannot reach
        };
        if r1 <= 0 || self.n == 0 || t1 <= t0 {
            return Ok(Events::default());
        }
        // ms_to_idx[m] is the first event with t >= m ms; bound the read by whole milliseconds.
        let lo_ms = r0.max(0).div_euclid(1000) as u64;
        let hi_ms = (r1 / 1000 + (r1 % 1000 != 0) as i64) as u64;
        let lo = self.ms_index(lo_ms)?;
        let hi = self.ms_index(hi_ms)?;
        if hi <= lo {
            return Ok(Events::default());
        }
        if hi - lo > MAX_WINDOW_EVENTS {
            return Err(format_err(
                &self.path,
                format!(
                    "ms_to_idx puts {} events in the window [{t0}, {t1}) us (limit {MAX_WINDOW_EVENTS}): corrupt index or window",
                    hi - lo
                ),
            ));
        }
        let t = self.read_t(lo, hi)?;
        check_time_order(&t, self.camera, lo)?;
        let a = t.partition_point(|&v| v < r0);
        let b = t.partition_point(|&v| v < r1);
        if a == b {
            return Ok(Events::default());
        }
        let (ia, ib) = ((lo as usize) + a, (lo as usize) + b);
        let err = h5_err(&self.path);
        let x = self.x.read_slice_1d::<u16, _>(ia..ib).map_err(err)?;
        let y = self.y.read_slice_1d::<u16, _>(ia..ib).map_err(h5_err(&self.path))?;
        let p = self.p.read_slice_1d::<u8, _>(ia..ib).map_err(h5_err(&self.path))?;
        let mut ev = Events::with_capacity(b - a);
        let (w, h) = (self.sensor.width, self.sensor.height);
        for i in 0..(b - a) {
            let (xi, yi) = (x[i] as usize, y[i] as usize);
            if xi >= w || yi >= h {
                *dropped += 1;
                continue;
            }
            let pol = match p[i] {
                0 => -1,
                1 => 1,
                v => {
                    return Err(format_err(
                        &self.path,
                        format!("events/p[{}] = {v}, expected 0 or 1", ia + i),
                    ))
                }
            };
            let (xr, yr) = match &self.rectify_map {
                Some(m) => {
                    let k = (yi * w + xi) * 2;
                    (m[k], m[k + 1])
                }
                None => (xi as f32, yi as f32),
            };
            if !(xr.is_finite() && yr.is_finite()) {
                *dropped += 1;
                continue;
            }
            ev.push(xr, yr, t[a + i] + self.t_offset, pol);
        }
        Ok(ev)
    }
}

/// A DSEC sequence folder as a [`WindowSource`].
/// A sequence's ground truth: `disparity/timestamps.txt` paired in order with the sorted PNGs
/// of `disparity/event/` (DSEC numbers them by camera frame, `000000.png, 000002.png, ...`).
pub fn ground_truth_frames(root: &Path) -> Result<Vec<(i64, PathBuf)>> {
    let ts_path = root.join("disparity").join("timestamps.txt");
    if !ts_path.is_file() {
        return Err(EventsError::Missing { path: root.into(), what: "disparity/timestamps.txt".into() });
    }
    let ts = read_timestamps(&ts_path)?;
    let png_dir = root.join("disparity").join("event");
    let mut pngs: Vec<PathBuf> = std::fs::read_dir(&png_dir)
        .map_err(io_err(&png_dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .collect();
    pngs.sort();
    if pngs.len() != ts.len() {
        return Err(format_err(&ts_path, format!("{} timestamps but {} PNGs in {}", ts.len(), pngs.len(), png_dir.display())));
    }
    Ok(ts.into_iter().zip(pngs).collect())
}

pub struct DsecSequence {
    root: PathBuf,
    left: DsecCamera,
    right: DsecCamera,
    gt_pngs: Vec<PathBuf>,
    plan: Vec<WindowSpec>,
    next: usize,
    window_us: i64,
    drops: DropCounts,
    sensor: SensorSize,
}

impl DsecSequence {
    pub fn open(root: &Path, opts: &DsecOptions) -> Result<Self> {
        check_window_us(opts.window_us)?;
        let cam = |c: Camera| -> Result<DsecCamera> {
            let dir = root.join("events").join(c.to_string());
            let ev = dir.join("events.h5");
            if !ev.is_file() {
                return Err(EventsError::Missing { path: root.into(), what: format!("events/{c}/events.h5") });
            }
            let rect = dir.join("rectify_map.h5");
            if opts.rectify && !rect.is_file() {
                return Err(EventsError::Missing { path: root.into(), what: format!("events/{c}/rectify_map.h5") });
            }
            DsecCamera::open(c, &ev, opts.rectify.then_some(rect.as_path()), opts.sensor)
        };
        let left = cam(Camera::Left)?;
        let right = cam(Camera::Right)?;

        let test_csv = opts.test_csv.clone().or_else(|| {
            let p = root.join("test_timestamps.csv");
            p.is_file().then_some(p)
        });
        let ts_path = root.join("disparity").join("timestamps.txt");
        let mut gt_pngs = Vec::new();
        let targets: Vec<(i64, Option<usize>, Option<u32>)> = if let Some(csv) = &test_csv {
            read_test_csv(csv)?.iter().map(|r| (r.timestamp_us, None, Some(r.file_index))).collect()
        } else if ts_path.is_file() {
            let frames = ground_truth_frames(root)?;
            let targets = frames.iter().enumerate().map(|(i, &(t, _))| (t, Some(i), None)).collect();
            gt_pngs = frames.into_iter().map(|(_, p)| p).collect();
            targets
        } else {
            Vec::new()
        };
        let plan = if targets.is_empty() {
            match (left.time_range()?, right.time_range()?) {
                (Some((fl, ll)), Some((fr, lr))) if fl.max(fr) <= ll.min(lr) => {
                    plan_continuous(fl.max(fr), ll.min(lr), opts.window_us)?
                }
                _ => Vec::new(),
            }
        } else {
            plan_windows(&targets, opts.schedule)?
        };
        Ok(DsecSequence {
            root: root.into(),
            left,
            right,
            gt_pngs,
            plan,
            next: 0,
            window_us: opts.window_us,
            drops: DropCounts::default(),
            sensor: opts.sensor,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The windows this sequence will yield.
    pub fn plan(&self) -> &[WindowSpec] {
        &self.plan
    }
}

impl WindowSource for DsecSequence {
    fn sensor_size(&self) -> SensorSize {
        self.sensor
    }

    fn len_hint(&self) -> Option<usize> {
        Some(self.plan.len())
    }

    fn next_window(&mut self) -> Result<Option<StereoWindow>> {
        let Some(spec) = self.plan.get(self.next).copied() else { return Ok(None) };
        let (t0, t1) = (window_start(spec.t_end_us, self.window_us)?, spec.t_end_us);
        let left = self.left.read_window(t0, t1, &mut self.drops.outside_sensor)?;
        let right = self.right.read_window(t0, t1, &mut self.drops.outside_sensor)?;
        let name = match (spec.gt_index, spec.file_index) {
            (Some(i), _) => self.gt_pngs[i].file_stem().map(|s| s.to_string_lossy().into_owned()),
            (None, Some(f)) => Some(format!("{f:06}")),
            (None, None) => None,
        };
        let gt = match spec.gt_index {
            Some(i) => {
                let d = read_disparity_png(&self.gt_pngs[i])?;
                if (d.height, d.width) != (self.sensor.height, self.sensor.width) {
                    return Err(format_err(
                        &self.gt_pngs[i],
                        format!("disparity is {}x{}, expected {}x{}", d.height, d.width, self.sensor.height, self.sensor.width),
                    ));
                }
                Some(d)
            }
            None => None,
        };
        self.drops.empty_left_windows += left.is_empty() as u64;
        self.drops.empty_right_windows += right.is_empty() as u64;
        let w = StereoWindow {
            index: self.next,
            t_start_us: t0,
            t_end_us: t1,
            left,
            right,
            gt,
            file_index: spec.file_index,
            name,
        };
        self.next += 1;
        Ok(Some(w))
    }

    fn drops(&self) -> DropCounts {
        self.drops
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_events(path: &Path, x: &[u16], y: &[u16], t: &[i64], p: &[u8], t_offset: i64) {
        let f = hdf5::File::create(path).unwrap();
        let g = f.create_group("events").unwrap();
        let n = t.len().max(1);
        // Blosc-ZSTD (filter 32001), as DSEC ships its events.
        g.new_dataset_builder().chunk(n).blosc_zstd(5, true).with_data(x).create("x").unwrap();
        g.new_dataset_builder().chunk(n).blosc_zstd(5, true).with_data(y).create("y").unwrap();
        g.new_dataset_builder().chunk(n).blosc_zstd(5, true).with_data(t).create("t").unwrap();
        g.new_dataset_builder().chunk(n).blosc_zstd(5, true).with_data(p).create("p").unwrap();
        let last_ms = t.last().map_or(0, |&v| v / 1000) + 2;
        let ms: Vec<u64> = (0..=last_ms).map(|m| t.partition_point(|&v| v < m * 1000) as u64).collect();
        f.new_dataset_builder().with_data(&ms[..]).create("ms_to_idx").unwrap();
        f.new_dataset::<i64>().create("t_offset").unwrap().write_scalar(&t_offset).unwrap();
    }

    fn write_map(path: &Path, h: usize, w: usize, dx: f32) {
        let mut m = Vec::with_capacity(h * w * 2);
        for y in 0..h {
            for x in 0..w {
                m.push(x as f32 + dx);
                m.push(y as f32 * 0.5);
            }
        }
        let a = ndarray::Array3::from_shape_vec((h, w, 2), m).unwrap();
        let f = hdf5::File::create(path).unwrap();
        f.new_dataset_builder().with_data(&a).create("rectify_map").unwrap();
    }

    #[test]
    fn reads_blosc_zstd_sequence_with_ms_to_idx_and_rectification() {
        let dir = tempfile::tempdir().unwrap();
        let size = SensorSize { height: 4, width: 6 };
        let t_offset = 1_000_000;
        for (side, dx) in [("left", 0.25f32), ("right", -0.5)] {
            let d = dir.path().join("events").join(side);
            std::fs::create_dir_all(&d).unwrap();
            // 40 events 2.5 ms apart; one raw x outside the sensor.
            let t: Vec<i64> = (0..40).map(|i| i * 2500).collect();
            let mut x: Vec<u16> = (0..40).map(|i| (i % 6) as u16).collect();
            x[5] = 9;
            let y: Vec<u16> = (0..40).map(|i| (i % 4) as u16).collect();
            let p: Vec<u8> = (0..40).map(|i| (i % 2) as u8).collect();
            write_events(&d.join("events.h5"), &x, &y, &t, &p, t_offset);
            write_map(&d.join("rectify_map.h5"), 4, 6, dx);
        }
        std::fs::write(dir.path().join("test_timestamps.csv"), "# timestamp_us, file_index\n1050000, 3\n1097500, 5\n").unwrap();
        let opts = DsecOptions { sensor: size, ..Default::default() };
        let mut seq = DsecSequence::open(dir.path(), &opts).unwrap();
        assert_eq!(seq.len_hint(), Some(2));
        let w = seq.next_window().unwrap().unwrap();
        assert_eq!((w.t_start_us, w.t_end_us, w.file_index), (1_000_000, 1_050_000, Some(3)));
        // events 0..20 are in [0, 50 ms); event 5 is dropped (x = 9)
        assert_eq!(w.left.len(), 19);
        assert_eq!(w.left.t[0], 1_000_000);
        assert_eq!(*w.left.t.last().unwrap(), 1_000_000 + 19 * 2500);
        // event 1: raw (1, 1) -> rectified (1.25, 0.5), p 1 -> +1
        assert_eq!((w.left.x[1], w.left.y[1], w.left.p[1]), (1.25, 0.5, 1));
        assert_eq!((w.right.x[1], w.right.p[0]), (0.5, -1));
        let w2 = seq.next_window().unwrap().unwrap();
        // [47.5 ms, 97.5 ms): events 19..39
        assert_eq!(w2.right.t.first(), Some(&(t_offset + 19 * 2500)));
        assert_eq!(w2.right.len(), 20);
        assert!(seq.next_window().unwrap().is_none());
        assert_eq!(seq.drops().outside_sensor, 2);
    }

    #[test]
    fn missing_datasets_and_files_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("events").join("left");
        std::fs::create_dir_all(&d).unwrap();
        let f = hdf5::File::create(d.join("events.h5")).unwrap();
        f.create_group("events").unwrap();
        drop(f);
        let size = SensorSize { height: 4, width: 6 };
        match DsecCamera::open(Camera::Left, &d.join("events.h5"), None, size) {
            Err(EventsError::Missing { what, .. }) => assert!(what.contains("events/x"), "{what}"),
            other => panic!("{:?}", other.err()),
        }
        let e = DsecSequence::open(dir.path(), &DsecOptions { sensor: size, ..Default::default() });
        assert!(matches!(e, Err(EventsError::Missing { .. })));
        std::fs::write(d.join("garbage.h5"), b"not hdf5 at all").unwrap();
        assert!(matches!(
            DsecCamera::open(Camera::Left, &d.join("garbage.h5"), None, size),
            Err(EventsError::Hdf5 { .. })
        ));
    }

    #[test]
    fn sensor_size_comes_from_the_rectify_map() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("events").join("left");
        std::fs::create_dir_all(&d).unwrap();
        assert!(matches!(sequence_sensor_size(dir.path()), Err(EventsError::Missing { .. })));
        write_map(&d.join("rectify_map.h5"), 5, 7, 0.0);
        assert_eq!(sequence_sensor_size(dir.path()).unwrap(), SensorSize { height: 5, width: 7 });
        let f = hdf5::File::create(d.join("rectify_map.h5")).unwrap();
        f.new_dataset_builder().with_data(&ndarray::Array2::<f32>::zeros((5, 7))).create("rectify_map").unwrap();
        drop(f);
        let e = sequence_sensor_size(dir.path()).unwrap_err().to_string();
        assert!(e.contains("expected [H, W, 2]"), "{e}");
    }
}
