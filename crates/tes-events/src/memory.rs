//! Stereo streams held in memory (npz / npy files), and the back-to-back window source over
//! any two time-ordered event buffers.

use std::io::Read;
use std::path::Path;

use crate::error::{format_err, io_err, Camera, EventsError, Result};
use crate::events::{DropCounts, Events, SensorSize, StereoWindow, WindowSource};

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
        if window_us <= 0 {
            return Err(EventsError::InvalidArgument("window length must be > 0".into()));
        }
        let mut drops = DropCounts::default();
        let left = sanitize(left, Camera::Left, sensor, &mut drops.outside_sensor)?;
        let right = sanitize(right, Camera::Right, sensor, &mut drops.outside_sensor)?;
        let (t_first, t_last) = match (left.t.first(), left.t.last(), right.t.first(), right.t.last()) {
            (Some(&fl), Some(&ll), Some(&fr), Some(&lr)) => (fl.max(fr), ll.min(lr)),
            _ => (0, -1), // no windows
        };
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

/// A numeric npy array read as f64, with its shape (C order).
pub(crate) struct Array {
    pub(crate) shape: Vec<u64>,
    pub(crate) data: Vec<f64>,
}

pub(crate) fn read_npy<R: Read>(npy: npyz::NpyFile<R>, path: &Path, name: &str) -> Result<Array> {
    use npyz::TypeChar::*;
    let bad = |what: String| format_err(path, format!("{name}: {what}"));
    let shape = npy.shape().to_vec();
    let fortran = npy.order() == npyz::Order::Fortran;
    let dtype = npy.dtype();
    let ts = match &dtype {
        npyz::DType::Plain(ts) => ts.clone(),
        other => return Err(bad(format!("unsupported dtype {}", other.descr()))),
    };
    let io = |e: std::io::Error| bad(format!("{e}"));
    let data: Vec<f64> = match (ts.type_char(), ts.size_field()) {
        (Float, 8) => npy.into_vec::<f64>().map_err(io)?,
        (Float, 4) => npy.into_vec::<f32>().map_err(io)?.into_iter().map(f64::from).collect(),
        (Int, 8) => npy.into_vec::<i64>().map_err(io)?.into_iter().map(|v| v as f64).collect(),
        (Int, 4) => npy.into_vec::<i32>().map_err(io)?.into_iter().map(f64::from).collect(),
        (Int, 2) => npy.into_vec::<i16>().map_err(io)?.into_iter().map(f64::from).collect(),
        (Int, 1) => npy.into_vec::<i8>().map_err(io)?.into_iter().map(f64::from).collect(),
        (Uint, 8) => npy.into_vec::<u64>().map_err(io)?.into_iter().map(|v| v as f64).collect(),
        (Uint, 4) => npy.into_vec::<u32>().map_err(io)?.into_iter().map(f64::from).collect(),
        (Uint, 2) => npy.into_vec::<u16>().map_err(io)?.into_iter().map(f64::from).collect(),
        (Uint, 1) => npy.into_vec::<u8>().map_err(io)?.into_iter().map(f64::from).collect(),
        (Bool, 1) => npy.into_vec::<bool>().map_err(io)?.into_iter().map(|b| b as u8 as f64).collect(),
        _ => return Err(bad(format!("unsupported dtype {}", dtype.descr()))),
    };
    let data = if fortran && shape.len() == 2 {
        let (r, c) = (shape[0] as usize, shape[1] as usize);
        let mut out = vec![0.0; data.len()];
        for i in 0..r {
            for j in 0..c {
                out[i * c + j] = data[j * r + i];
            }
        }
        out
    } else {
        data
    };
    Ok(Array { shape, data })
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
            let bytes = std::fs::read(path).map_err(io_err(path))?;
            let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| format_err(path, format!("npy: {e}")))?;
            let a = read_npy(npy, path, "array")?;
            if a.shape.len() != 2 || a.shape[1] != 4 {
                return Err(format_err(path, format!("shape {:?}, expected [N, 4] (x, y, t, p)", a.shape)));
            }
            let col = |j: usize| a.data.iter().skip(j).step_by(4).copied().collect::<Vec<f64>>();
            events_from_columns(path, &col(0), &col(1), &col(2), &col(3))
        }
        Some("npz") => {
            let mut npz = npyz::npz::NpzArchive::open(path).map_err(io_err(path))?;
            let mut get = |k: &str| -> Result<Vec<f64>> {
                let name = format!("{prefix}{k}");
                let npy = npz
                    .by_name(&name)
                    .map_err(|e| format_err(path, format!("{name}: {e}")))?
                    .ok_or_else(|| EventsError::Missing { path: path.into(), what: format!("array `{name}`") })?;
                let a = read_npy(npy, path, &name)?;
                if a.shape.len() != 1 {
                    return Err(format_err(path, format!("{name} has shape {:?}, expected [N]", a.shape)));
                }
                Ok(a.data)
            };
            let (x, y, t, p) = (get("x")?, get("y")?, get("t")?, get("p")?);
            events_from_columns(path, &x, &y, &t, &p)
        }
        _ => Err(format_err(path, "expected a .npy or .npz file")),
    }
}

/// Sensor size stored in a pair npz as scalar arrays `height`, `width`, if present.
pub fn npz_sensor_size(path: &Path) -> Result<Option<SensorSize>> {
    let mut npz = npyz::npz::NpzArchive::open(path).map_err(io_err(path))?;
    let mut get = |k: &str| -> Result<Option<f64>> {
        match npz.by_name(k).map_err(|e| format_err(path, format!("{k}: {e}")))? {
            None => Ok(None),
            Some(npy) => {
                let a = read_npy(npy, path, k)?;
                match a.data.as_slice() {
                    [v] if *v >= 1.0 => Ok(Some(*v)),
                    _ => Err(format_err(path, format!("{k} must be one positive number"))),
                }
            }
        }
    };
    match (get("height")?, get("width")?) {
        (Some(h), Some(w)) => Ok(Some(SensorSize { height: h as usize, width: w as usize })),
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
