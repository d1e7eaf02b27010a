//! Back-to-back stereo windows over two event files read incrementally, chunk by chunk
//! (AEDAT4 packets, Prophesee RAW blocks): only the events of the current window stay in memory.

use std::collections::VecDeque;
use crate::error::{Camera, EventsError, Result};
use crate::events::{check_window_us, DropCounts, Events, SensorSize, StereoWindow, WindowSource, MAX_WINDOWS};

/// One camera's decoder: yields the file's events in chunks, in file order.
pub trait EventChunks {
    /// Appends the next chunk's events `(x, y, t_us, polarity ±1)` to `out`; `Ok(false)` at the
    /// end of the file. Coordinates are raw (checked against the sensor by the caller).
    fn next_chunk(&mut self, out: &mut Vec<(i32, i32, i64, i8)>) -> Result<bool>;
    /// Words or records the decoder skipped (counted, documented per format).
    fn skipped(&self) -> u64 {
        0
    }
}

/// One camera: its decoder and the decoded events not yet handed out, time-ordered.
pub(crate) struct Stream<D> {
    camera: Camera,
    decoder: D,
    size: SensorSize,
    buf: VecDeque<(f32, f32, i64, i8)>,
    chunk: Vec<(i32, i32, i64, i8)>,
    last_t: Option<i64>,
    read: u64,
    eof: bool,
}

impl<D: EventChunks> Stream<D> {
    pub(crate) fn new(camera: Camera, decoder: D, size: SensorSize) -> Self {
        Stream { camera, decoder, size, buf: VecDeque::new(), chunk: Vec::new(), last_t: None, read: 0, eof: false }
    }

    /// Decode chunks until an event at or after `t` is buffered, or the file ends. Events
    /// outside the sensor are counted in `dropped`; a timestamp smaller than the one before is
    /// an error.
    fn fill_until(&mut self, t: i64, dropped: &mut u64) -> Result<()> {
        while !self.eof && self.last_t.is_none_or(|l| l < t) {
            self.chunk.clear();
            if !self.decoder.next_chunk(&mut self.chunk)? {
                self.eof = true;
            }
            for &(x, y, te, p) in &self.chunk {
                if let Some(prev) = self.last_t {
                    if te < prev {
                        return Err(EventsError::TimeNotMonotonic { camera: self.camera, index: self.read, prev, next: te });
                    }
                }
                self.last_t = Some(te);
                self.read += 1;
                if x < 0 || y < 0 || x as usize >= self.size.width || y as usize >= self.size.height {
                    *dropped += 1;
                    continue;
                }
                self.buf.push_back((x as f32, y as f32, te, p));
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

/// A left and a right event file as back-to-back windows, from the later first event until one
/// stream has no events left at a window's start.
pub struct StreamPair<D> {
    left: Stream<D>,
    right: Stream<D>,
    window_us: i64,
    next_t0: Option<i64>,
    index: usize,
    drops: DropCounts,
}

impl<D: EventChunks> StreamPair<D> {
    pub(crate) fn new(mut left: Stream<D>, mut right: Stream<D>, window_us: i64) -> Result<Self> {
        check_window_us(window_us)?;
        if left.size != right.size {
            return Err(EventsError::InvalidArgument(format!(
                "left is {}x{}, right is {}x{}",
                left.size.height, left.size.width, right.size.height, right.size.width
            )));
        }
        let mut drops = DropCounts::default();
        let fl = left.first_time(&mut drops.outside_sensor)?;
        let fr = right.first_time(&mut drops.outside_sensor)?;
        let next_t0 = match (fl, fr) {
            (Some(a), Some(b)) => Some(a.max(b)),
            _ => None,
        };
        Ok(StreamPair { left, right, window_us, next_t0, index: 0, drops })
    }
}

impl<D: EventChunks> WindowSource for StreamPair<D> {
    fn sensor_size(&self) -> SensorSize {
        self.left.size
    }

    fn len_hint(&self) -> Option<usize> {
        None
    }

    fn next_window(&mut self) -> Result<Option<StereoWindow>> {
        let Some(t0) = self.next_t0 else { return Ok(None) };
        if self.index >= MAX_WINDOWS {
            return Err(EventsError::InvalidArgument(format!(
                "more than {MAX_WINDOWS} windows of {} us (the limit): a timestamp far from the others, or a too short window",
                self.window_us
            )));
        }
        let Some(t1) = t0.checked_add(self.window_us) else { return Ok(None) };
        let left = self.left.take(t0, t1, &mut self.drops.outside_sensor)?;
        let right = self.right.take(t0, t1, &mut self.drops.outside_sensor)?;
        if left.is_empty() && self.left.finished_before(t0) || right.is_empty() && self.right.finished_before(t0) {
            self.next_t0 = None;
            return Ok(None);
        }
        // A gap in both streams that alone would take more windows than the limit (two events
        // 1e13 us apart) is refused when it is first seen, not after a million empty windows.
        let ahead = [self.left.buf.front(), self.right.buf.front()].into_iter().flatten().map(|e| e.2).min();
        if let Some(a) = ahead {
            let gap = (a as i128 - t1 as i128) / self.window_us as i128;
            if self.index as i128 + gap >= MAX_WINDOWS as i128 {
                return Err(EventsError::InvalidArgument(format!(
                    "the next events after {t1} us are at {a} us: {gap} windows of {} us on the way, more than the \
                     limit of {MAX_WINDOWS} (a timestamp far from the others, or a too short window)",
                    self.window_us
                )));
            }
        }
        self.drops.empty_left_windows += left.is_empty() as u64;
        self.drops.empty_right_windows += right.is_empty() as u64;
        let w = StereoWindow { index: self.index, t_start_us: t0, t_end_us: t1, left, right, gt: None, file_index: None, name: None };
        self.index += 1;
        self.next_t0 = Some(t1);
        Ok(Some(w))
    }

    fn drops(&self) -> DropCounts {
        DropCounts { skipped_words: self.left.decoder.skipped() + self.right.decoder.skipped(), ..self.drops }
    }
}
