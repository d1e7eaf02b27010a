//! Stereo streams held in memory (npz / npy files), and the back-to-back window source over
//! any two time-ordered event buffers.

use std::path::Path;

use crate::error::{format_err, Camera, EventsError, Result};
use crate::npy;
use crate::events::{
    check_sensor_size, check_window_us, plan_continuous, DropCounts, Events, SensorSize, StereoWindow, WindowSource,
};

/// Back-to-back windows over two in-memory streams, from the later first event to the earlier
/// last event (windows exist only where both cameras have data).
pub struct MemoryPair {
    left: Events,
    right: Events,
    sensor: SensorSize,
    window_us: i64,
    t_first: i64,
    t_last: i64,
    next_t0: i64,
    index: usize,
    cursor: (usize, usize),
    drops: DropCounts,
}

/// Drop events outside the sensor (counted) and check the time order.
fn sanitize(ev: Events, camera: Camera, sensor: SensorSize, dropped: &mut u64) -> Result<Events> {
    ev.check_time_order(camera, 0)?;
    let (w, h) = (sensor.width as f32, sensor.height as f32);
    let keep = |i: usize| ev.x[i] >= 0.0 && ev.y[i] >= 0.0 && ev.x[i] < w && ev.y[i] < h;
    if (0..ev.len()).all(keep) {
        return Ok(ev);
    }
    let mut out = Events::with_capacity(ev.len());
    for i in 0..ev.len() {
        if keep(i) {
            out.push(ev.x[i], ev.y[i], ev.t[i], ev.p[i]);
        } else {
            *dropped += 1;
        }
    }
    Ok(out)
}

impl MemoryPair {
    pub fn new(left: Events, right: Events, sensor: SensorSize, window_us: i64) -> Result<Self> {
        check_window_us(window_us)?;
        check_sensor_size(sensor, "the sensor")?;
        let mut drops = DropCounts::default();
        let left = sanitize(left, Camera::Left, sensor, &mut drops.outside_sensor)?;
        let right = sanitize(right, Camera::Right, sensor, &mut drops.outside_sensor)?;
        let (t_first, t_last) = match (left.t.first(), left.t.last(), right.t.first(), right.t.last()) {
            (Some(&fl), Some(&ll), Some(&fr), Some(&lr)) => (fl.max(fr), ll.min(lr)),
            _ => (0, -1), // no windows
        };
        if t_last >= t_first {
            // The same bounds as a planned reader: count, and the last window's end on the clock.
            plan_continuous(t_first, t_last, window_us)?;
        }
        Ok(MemoryPair {
            left,
            right,
            sensor,
            window_us,
            t_first,
            t_last,
            next_t0: t_first,
            index: 0,
            cursor: (0, 0),
            drops,
        })
    }

    fn take(ev: &Events, cursor: &mut usize, t0: i64, t1: i64) -> Events {
        let a = *cursor + ev.t[*cursor..].partition_point(|&t| t < t0);
        let b = a + ev.t[a..].partition_point(|&t| t < t1);
        *cursor = a;
        Events { x: ev.x[a..b].to_vec(), y: ev.y[a..b].to_vec(), t: ev.t[a..b].to_vec(), p: ev.p[a..b].to_vec() }
    }
}

impl WindowSource for MemoryPair {
    fn sensor_size(&self) -> SensorSize {
        self.sensor
    }

    fn len_hint(&self) -> Option<usize> {
        if self.t_last < self.t_first {
            return Some(0);
        }
        Some(((self.t_last - self.t_first) / self.window_us + 1) as usize)
    }

    fn next_window(&mut self) -> Result<Option<StereoWindow>> {
        let t0 = self.next_t0;
        if t0 > self.t_last {
            return Ok(None);
        }
        let t1 = t0 + self.window_us;
        let left = Self::take(&self.left, &mut self.cursor.0, t0, t1);
        let right = Self::take(&self.right, &mut self.cursor.1, t0, t1);
        self.drops.empty_left_windows += left.is_empty() as u64;
        self.drops.empty_right_windows += right.is_empty() as u64;
        let w = StereoWindow { index: self.index, t_start_us: t0, t_end_us: t1, left, right, gt: None, file_index: None, name: None };
        self.index += 1;
        self.next_t0 = t1;
        Ok(Some(w))
    }

    fn drops(&self) -> DropCounts {
        self.drops
    }
}

/// Events from four columns: x, y (px), t (us; fractional values are rounded), p (> 0 is ON).
fn events_from_columns(path: &Path, x: &[f64], y: &[f64], t: &[f64], p: &[f64]) -> Result<Events> {
    if x.len() != y.len() || x.len() != t.len() || x.len() != p.len() {
        return Err(EventsError::LengthMismatch {
            what: format!("{}: x, y, t, p", path.display()),
            lengths: format!("{}, {}, {}, {}", x.len(), y.len(), t.len(), p.len()),
        });
    }
    if let Some(i) = t.iter().position(|v| !v.is_finite()) {
        return Err(format_err(path, format!("timestamp of event {i} is not finite")));
    }
    let mut ev = Events::with_capacity(x.len());
    for i in 0..x.len() {
        ev.push(x[i] as f32, y[i] as f32, t[i].round_ties_even() as i64, if p[i] > 0.0 { 1 } else { -1 });
    }
    Ok(ev)
}

/// Read one camera: a `.npy` of shape `[N, 4]` (columns x, y, t, p) or a `.npz` with `x`, `y`,
/// `t`, `p` (or `{prefix}x`, ... when `prefix` is given).
pub fn read_camera_file(path: &Path, prefix: &str) -> Result<Events> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("npy") => {
            let f = npy::NpyFile::open(path)?;
            let shape = f.header().shape.clone();
            if shape.len() != 2 || shape[1] != 4 {
                return Err(format_err(path, format!("shape {shape:?}, expected [N, 4] (x, y, t, p)")));
            }
            let data = f.read_all_f64()?;
            let col = |j: usize| data.iter().skip(j).step_by(4).copied().collect::<Vec<f64>>();
            events_from_columns(path, &col(0), &col(1), &col(2), &col(3))
        }
        Some("npz") => {
            let mut npz = npy::open_npz(path)?;
            let mut get = |k: &str| -> Result<Vec<f64>> {
                let name = format!("{prefix}{k}");
                let (h, data) = npy::npz_member(&mut npz, path, &name)?
                    .ok_or_else(|| EventsError::Missing { path: path.into(), what: format!("array `{name}`") })?;
                if h.shape.len() != 1 {
                    return Err(format_err(path, format!("{name} has shape {:?}, expected [N]", h.shape)));
                }
                Ok(data)
            };
            let (x, y, t, p) = (get("x")?, get("y")?, get("t")?, get("p")?);
            events_from_columns(path, &x, &y, &t, &p)
        }
        _ => Err(format_err(path, "expected a .npy or .npz file")),
    }
}

/// Sensor size stored in a pair npz as scalar arrays `height`, `width`, if present.
pub fn npz_sensor_size(path: &Path) -> Result<Option<SensorSize>> {
    let mut npz = npy::open_npz(path)?;
    let mut get = |k: &str| -> Result<Option<usize>> {
        match npy::npz_member(&mut npz, path, k)? {
            None => Ok(None),
            Some((_, data)) => match data.as_slice() {
                [v] if *v >= 1.0 && *v <= crate::events::MAX_SENSOR_SIDE as f64 && v.fract() == 0.0 => Ok(Some(*v as usize)),
                _ => Err(format_err(
                    path,
                    format!("{k} must be one whole number in 1..={}", crate::events::MAX_SENSOR_SIDE),
                )),
            },
        }
    };
    match (get("height")?, get("width")?) {
        (Some(h), Some(w)) => Ok(Some(SensorSize { height: h, width: w })),
        (None, None) => Ok(None),
        _ => Err(format_err(path, "npz has only one of `height`, `width`")),
    }
}

/// One npz holding both cameras: `left_x, left_y, left_t, left_p, right_x, ...`; `sensor`
/// overrides the npz's `height` / `width`.
pub fn open_pair_npz(path: &Path, sensor: Option<SensorSize>, window_us: i64) -> Result<MemoryPair> {
    let sensor = match sensor {
        Some(s) => s,
        None => npz_sensor_size(path)?.ok_or_else(|| EventsError::Missing {
            path: path.into(),
            what: "arrays `height`, `width` (or pass the sensor size)".into(),
        })?,
    };
    let left = read_camera_file(path, "left_")?;
    let right = read_camera_file(path, "right_")?;
    MemoryPair::new(left, right, sensor, window_us)
}

/// Two files, one per camera (`.npy` `[N, 4]` or `.npz` with `x, y, t, p`).
pub fn open_camera_files(left: &Path, right: &Path, sensor: SensorSize, window_us: i64) -> Result<MemoryPair> {
    MemoryPair::new(read_camera_file(left, "")?, read_camera_file(right, "")?, sensor, window_us)
}
