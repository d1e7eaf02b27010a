//! AEDAT4 (iniVation DV) recordings, one file per camera, read packet by packet with the
//! `aedat` crate. Only the first event stream (`EVTS`) of each file is used; timestamps are us.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use crate::error::{format_err, Camera, EventsError, Result};
use crate::events::{check_time_order, DropCounts, Events, SensorSize, StereoWindow, WindowSource};

struct Stream {
    camera: Camera,
    path: PathBuf,
    decoder: aedat::base::Decoder,
    stream_id: u32,
    size: SensorSize,
    /// Buffered events (x, y, t, p), time-ordered.
    buf: VecDeque<(f32, f32, i64, i8)>,
    last_t: Option<i64>,
    read: u64,
    eof: bool,
}

impl Stream {
    fn open(camera: Camera, path: &Path) -> Result<Self> {
        // The aedat crate parses the header flatbuffer unchecked; a corrupt header may panic
        // inside it, which is turned into an error here.
        let decoder = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| aedat::base::Decoder::new_from_file(path)))
            .map_err(|_| format_err(path, "AEDAT4: corrupt file header"))?
            .map_err(|e| format_err(path, format!("AEDAT4: {e}")))?;
        let (stream_id, size) = decoder
            .id_to_stream
            .iter()
            .filter(|(_, s)| matches!(s.content, aedat::base::StreamContent::Events))
            .min_by_key(|(id, _)| **id)
            .map(|(id, s)| (*id, SensorSize { height: s.height as usize, width: s.width as usize }))
            .ok_or_else(|| EventsError::Missing { path: path.into(), what: "an event stream (EVTS)".into() })?;
        Ok(Stream { camera, path: path.into(), decoder, stream_id, size, buf: VecDeque::new(), last_t: None, read: 0, eof: false })
    }

    /// Decode packets until an event at or after `t` is buffered, or the file ends.
    fn fill_until(&mut self, t: i64, dropped: &mut u64) -> Result<()> {
        while !self.eof && self.last_t.is_none_or(|l| l < t) {
            let packet = match self.decoder.next() {
                None => {
                    self.eof = true;
                    break;
                }
                Some(Err(e)) => {
                    // The crate's Io variant prints only "IO error": add the cause and where.
                    let cause = match &e {
                        aedat::base::ParseError::Io(io) => format!("{e}: {io}"),
                        _ => e.to_string(),
                    };
                    return Err(format_err(
                        &self.path,
                        format!("AEDAT4: {cause} (reading the packet after event {}; truncated or corrupt file)", self.read),
                    ));
                }
                Some(Ok(p)) => p,
            };
            if packet.stream_id != self.stream_id {
                continue;
            }
            let ep = aedat::events_generated::size_prefixed_root_as_event_packet(&packet.buffer)
                .map_err(|e| format_err(&self.path, format!("AEDAT4 event packet: {e}")))?;
            let Some(elems) = ep.elements() else { continue };
            let mut ts = Vec::with_capacity(elems.len() + 1);
            ts.extend(self.last_t);
            ts.extend(elems.iter().map(|e| e.t()));
            check_time_order(&ts, self.camera, self.read.saturating_sub(self.last_t.is_some() as u64))?;
            for e in elems {
                self.read += 1;
                let (x, y) = (e.x(), e.y());
                if x < 0 || y < 0 || x as usize >= self.size.width || y as usize >= self.size.height {
                    *dropped += 1;
                    continue;
                }
                self.buf.push_back((x as f32, y as f32, e.t(), if e.on() { 1 } else { -1 }));
            }
            if let Some(e) = elems.iter().last() {
                self.last_t = Some(e.t());
            }
        }
        Ok(())
    }

    fn first_time(&mut self, dropped: &mut u64) -> Result<Option<i64>> {
        self.fill_until(i64::MIN + 1, dropped)?;
        while self.buf.is_empty() && !self.eof {
            let next = self.last_t.map_or(i64::MIN + 1, |l| l + 1);
            self.fill_until(next, dropped)?;
        }
        Ok(self.buf.front().map(|e| e.2))
    }

    /// Events in `[t0, t1)`; earlier buffered events are discarded.
    fn take(&mut self, t0: i64, t1: i64, dropped: &mut u64) -> Result<Events> {
        self.fill_until(t1, dropped)?;
        while self.buf.front().is_some_and(|e| e.2 < t0) {
            self.buf.pop_front();
        }
        let mut ev = Events::default();
        while let Some(&(x, y, t, p)) = self.buf.front() {
            if t >= t1 {
                break;
            }
            ev.push(x, y, t, p);
            self.buf.pop_front();
        }
        Ok(ev)
    }

    /// True when the file is exhausted and nothing at or after `t0` remains.
    fn finished_before(&self, t0: i64) -> bool {
        self.eof && self.buf.back().is_none_or(|e| e.2 < t0)
    }
}

/// A left and a right AEDAT4 file as back-to-back windows, from the later first event until one
/// stream has no events left at a window's start.
pub struct Aedat4Pair {
    left: Stream,
    right: Stream,
    window_us: i64,
    next_t0: Option<i64>,
    index: usize,
    drops: DropCounts,
}

impl Aedat4Pair {
    pub fn open(left: &Path, right: &Path, window_us: i64) -> Result<Self> {
        if window_us <= 0 {
            return Err(EventsError::InvalidArgument("window length must be > 0".into()));
        }
        let mut l = Stream::open(Camera::Left, left)?;
        let mut r = Stream::open(Camera::Right, right)?;
        if l.size != r.size {
            return Err(EventsError::InvalidArgument(format!(
                "left is {}x{}, right is {}x{}",
                l.size.height, l.size.width, r.size.height, r.size.width
            )));
        }
        let mut drops = DropCounts::default();
        let fl = l.first_time(&mut drops.outside_sensor)?;
        let fr = r.first_time(&mut drops.outside_sensor)?;
        let next_t0 = match (fl, fr) {
            (Some(a), Some(b)) => Some(a.max(b)),
            _ => None,
        };
        Ok(Aedat4Pair { left: l, right: r, window_us, next_t0, index: 0, drops })
    }
}

impl WindowSource for Aedat4Pair {
    fn sensor_size(&self) -> SensorSize {
        self.left.size
    }

    fn len_hint(&self) -> Option<usize> {
        None
    }

    fn next_window(&mut self) -> Result<Option<StereoWindow>> {
        let Some(t0) = self.next_t0 else { return Ok(None) };
        let t1 = t0 + self.window_us;
        let left = self.left.take(t0, t1, &mut self.drops.outside_sensor)?;
        let right = self.right.take(t0, t1, &mut self.drops.outside_sensor)?;
        if left.is_empty() && self.left.finished_before(t0) || right.is_empty() && self.right.finished_before(t0) {
            self.next_t0 = None;
            return Ok(None);
        }
        self.drops.empty_left_windows += left.is_empty() as u64;
        self.drops.empty_right_windows += right.is_empty() as u64;
        let w = StereoWindow { index: self.index, t_start_us: t0, t_end_us: t1, left, right, gt: None, file_index: None, name: None };
        self.index += 1;
        self.next_t0 = Some(t1);
        Ok(Some(w))
    }

    fn drops(&self) -> DropCounts {
        self.drops
    }
}
