//! Prophesee RAW recordings (Metavision / OpenEB `.raw`) in EVT 2.0 and EVT 3.0, one file per
//! camera, decoded incrementally.
//!
//! A file is an ASCII header of lines starting with `%` (`% format EVT3;height=720;width=1280`,
//! or the older `% evt 3.0` with `% geometry 1280x720`; optionally closed by `% end`), then
//! little-endian words whose 4 most significant bits are the word type:
//!
//! EVT 2.0 (32-bit words): `CD_OFF` 0x0 / `CD_ON` 0x1 carry the 6 low time bits [27:22], x [21:11]
//! and y [10:0]; `EVT_TIME_HIGH` 0x8 the 28 high time bits [27:0] (time = high << 6 | low, us);
//! `EXT_TRIGGER` 0xA, `OTHERS` 0xE and `CONTINUED` 0xF carry no CD event.
//!
//! EVT 3.0 (16-bit words, a state machine): `EVT_ADDR_Y` 0x0 sets y [10:0]; `EVT_ADDR_X` 0x2 is
//! one event at x [10:0] with polarity [11]; `VECT_BASE_X` 0x3 sets the base x and polarity of
//! vector events; `VECT_12` 0x4 / `VECT_8` 0x5 are 12 / 8 events at base x + i for each set bit i,
//! then advance the base by 12 / 8; `EVT_TIME_LOW` 0x6 / `EVT_TIME_HIGH` 0x8 set the low / high 12
//! bits of the 24-bit time (us; a changed high part starts the low part from 0); `CONTINUED_4` 0x7, `EXT_TRIGGER` 0xA, `OTHERS` 0xE,
//! `CONTINUED_12` 0xF carry no CD event.
//!
//! The time counters wrap (EVT 2.0 after 2^34 us, EVT 3.0 after 2^24 us, about 16.8 s): a time
//! high that falls by more than half its range is a wrap and the decoder adds one period, so
//! timestamps keep increasing. Bad input:
//! - counted skips (`DropCounts::skipped_words`): words of a reserved type, CD words before the
//!   first time high (no time base yet), EVT 3.0 events before their `EVT_ADDR_Y` or vector
//!   words before their `VECT_BASE_X`, and a partial last word (a recording cut mid-word);
//! - counted drops (`DropCounts::outside_sensor`): events outside the header's geometry;
//! - errors: a time high that falls by less than half its range, or any event earlier than the
//!   one before it (timestamps going backwards), a header without a supported format or size,
//!   and read errors.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};

use crate::error::{format_err, io_err, Camera, Result};
use crate::events::SensorSize;
use crate::stream::{EventChunks, Stream, StreamPair};

/// The event encodings this reader decodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawFormat {
    Evt2,
    Evt3,
}

/// What a RAW file's header says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RawHeader {
    pub format: RawFormat,
    pub size: SensorSize,
    /// Byte offset of the first event word.
    pub data_offset: u64,
}

/// Parses the `%` header of a RAW file.
pub fn read_header(path: &Path) -> Result<RawHeader> {
    let file = std::fs::File::open(path).map_err(io_err(path))?;
    let mut r = BufReader::new(file);
    let (mut format, mut evt, mut width, mut height) = (None::<String>, None::<String>, None, None);
    let mut offset = 0u64;
    loop {
        let starts_header = r.fill_buf().map_err(io_err(path))?.first() == Some(&b'%');
        if !starts_header {
            break;
        }
        let mut line = Vec::new();
        let n = r.read_until(b'\n', &mut line).map_err(io_err(path))?;
        offset += n as u64;
        let text = String::from_utf8_lossy(&line);
        let text = text.trim_start_matches('%').trim();
        let (key, value) = text.split_once(char::is_whitespace).map_or((text, ""), |(k, v)| (k, v.trim()));
        match key.to_ascii_lowercase().as_str() {
            "end" => break,
            "format" => {
                // `EVT3;height=720;width=1280`
                let mut parts = value.split(';');
                format = parts.next().map(|f| f.trim().to_ascii_uppercase());
                for kv in parts {
                    match kv.split_once('=').map(|(k, v)| (k.trim(), v.trim().parse::<usize>().ok())) {
                        Some(("height", Some(v))) => height = Some(v),
                        Some(("width", Some(v))) => width = Some(v),
                        _ => {}
                    }
                }
            }
            "evt" => evt = Some(value.to_string()),
            "geometry" => {
                if let Some((w, h)) = value.split_once('x') {
                    width = width.or(w.trim().parse().ok());
                    height = height.or(h.trim().parse().ok());
                }
            }
            "width" => width = width.or(value.parse().ok()),
            "height" => height = height.or(value.parse().ok()),
            _ => {}
        }
    }
    let format = match (format.as_deref(), evt.as_deref()) {
        (Some("EVT2"), _) | (None, Some("2.0")) => RawFormat::Evt2,
        (Some("EVT3"), _) | (None, Some("3.0")) => RawFormat::Evt3,
        (None, None) => {
            return Err(format_err(path, "Prophesee RAW: the header names no event format (`% format EVT2|EVT3` or `% evt 2.0|3.0`)"))
        }
        (f, e) => {
            return Err(format_err(
                path,
                format!("Prophesee RAW: event format {} is not supported (EVT 2.0 and EVT 3.0 are)", f.or(e).unwrap_or("?")),
            ))
        }
    };
    let (Some(width), Some(height)) = (width, height) else {
        return Err(format_err(path, "Prophesee RAW: the header gives no sensor size (`% geometry WxH` or `;width=..;height=..`)"));
    };
    if width == 0 || height == 0 || width > 2048 || height > 2048 {
        return Err(format_err(path, format!("Prophesee RAW: sensor size {width}x{height} outside 1..2048")));
    }
    Ok(RawHeader { format, size: SensorSize { height, width }, data_offset: offset })
}

/// Where a word sequence stopped making sense: the decoder's error text.
fn time_backwards(path: &Path, word: u64, prev: u64, next: u64, bits: u32) -> crate::EventsError {
    format_err(
        path,
        format!(
            "Prophesee RAW: time high goes backwards at word {word} ({prev} then {next}, {bits}-bit counter; a wrap would fall by more than half its range)"
        ),
    )
}

/// The decoder state of one file.
pub struct RawDecoder {
    path: PathBuf,
    reader: BufReader<std::fs::File>,
    format: RawFormat,
    /// Bytes read but not yet decoded (less than one word).
    pending: Vec<u8>,
    /// Index of the next word in the file (for messages).
    word: u64,
    skipped: u64,
    /// Time high counter, once seen; `epoch`: the wraps so far times the counter's period.
    time_high: Option<u64>,
    epoch: u64,
    /// EVT 3.0 state.
    time_low: u64,
    y: Option<u16>,
    base_x: Option<u16>,
    vect_pol: i8,
}

const CHUNK_BYTES: usize = 1 << 16;

impl RawDecoder {
    pub fn open(path: &Path) -> Result<(Self, RawHeader)> {
        let header = read_header(path)?;
        let mut file = std::fs::File::open(path).map_err(io_err(path))?;
        std::io::Seek::seek(&mut file, std::io::SeekFrom::Start(header.data_offset)).map_err(io_err(path))?;
        let decoder = RawDecoder {
            path: path.into(),
            reader: BufReader::with_capacity(CHUNK_BYTES, file),
            format: header.format,
            pending: Vec::new(),
            word: 0,
            skipped: 0,
            time_high: None,
            epoch: 0,
            time_low: 0,
            y: None,
            base_x: None,
            vect_pol: 1,
        };
        Ok((decoder, header))
    }

    /// A new time high `high` of a `bits`-bit counter: a fall by more than half the range is a
    /// wrap, a smaller fall an error.
    fn set_time_high(&mut self, high: u64, bits: u32, low_bits: u32) -> Result<()> {
        if let Some(prev) = self.time_high {
            if high < prev {
                if prev - high > (1 << (bits - 1)) {
                    self.epoch += 1 << (bits + low_bits);
                } else {
                    return Err(time_backwards(&self.path, self.word, prev, high, bits));
                }
            }
        }
        self.time_high = Some(high);
        Ok(())
    }

    fn evt2(&mut self, w: u32, out: &mut Vec<(i32, i32, i64, i8)>) -> Result<()> {
        match w >> 28 {
            ty @ (0x0 | 0x1) => {
                let Some(high) = self.time_high else {
                    self.skipped += 1;
                    return Ok(());
                };
                let t = self.epoch + (high << 6 | u64::from((w >> 22) & 0x3f));
                let (x, y) = ((w >> 11) & 0x7ff, w & 0x7ff);
                out.push((x as i32, y as i32, t as i64, if ty == 1 { 1 } else { -1 }));
            }
            0x8 => self.set_time_high(u64::from(w & 0x0fff_ffff), 28, 6)?,
            0xA | 0xE | 0xF => {}
            _ => self.skipped += 1,
        }
        Ok(())
    }

    fn evt3(&mut self, w: u16, out: &mut Vec<(i32, i32, i64, i8)>) -> Result<()> {
        let t = self.time_high.map(|h| (self.epoch + (h << 12 | self.time_low)) as i64);
        match w >> 12 {
            0x0 => self.y = Some(w & 0x7ff),
            0x2 => match (t, self.y) {
                (Some(t), Some(y)) => out.push(((w & 0x7ff) as i32, y as i32, t, if w & 0x800 != 0 { 1 } else { -1 })),
                _ => self.skipped += 1,
            },
            0x3 => {
                self.base_x = Some(w & 0x7ff);
                self.vect_pol = if w & 0x800 != 0 { 1 } else { -1 };
            }
            ty @ (0x4 | 0x5) => {
                let n = if ty == 0x4 { 12 } else { 8 };
                match (t, self.y, self.base_x) {
                    (Some(t), Some(y), Some(base)) => {
                        for i in 0..n {
                            if w & (1 << i) != 0 {
                                out.push((i32::from(base) + i, y as i32, t, self.vect_pol));
                            }
                        }
                        self.base_x = Some(base.wrapping_add(n as u16));
                    }
                    _ => self.skipped += 1,
                }
            }
            0x6 => self.time_low = u64::from(w & 0xfff),
            0x8 => {
                let high = u64::from(w & 0xfff);
                let changed = self.time_high != Some(high);
                self.set_time_high(high, 12, 12)?;
                // The low bits count from zero again under a new high part (so the time never runs
                // ahead of the next EVT_TIME_LOW); a repeated high part keeps them.
                if changed {
                    self.time_low = 0;
                }
            }
            0x7 | 0xA | 0xE | 0xF => {}
            _ => self.skipped += 1,
        }
        Ok(())
    }
}

impl EventChunks for RawDecoder {
    fn next_chunk(&mut self, out: &mut Vec<(i32, i32, i64, i8)>) -> Result<bool> {
        let word_bytes = match self.format {
            RawFormat::Evt2 => 4,
            RawFormat::Evt3 => 2,
        };
        let mut buf = std::mem::take(&mut self.pending);
        let had = buf.len();
        buf.resize(had + CHUNK_BYTES, 0);
        let n = loop {
            match self.reader.read(&mut buf[had..]) {
                Ok(n) => break n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(io_err(&self.path)(e)),
            }
        };
        buf.truncate(had + n);
        if n == 0 {
            // End of file: a partial last word is a recording cut mid-word.
            if !buf.is_empty() {
                self.skipped += 1;
            }
            return Ok(false);
        }
        let whole = buf.len() / word_bytes * word_bytes;
        for c in buf[..whole].chunks_exact(word_bytes) {
            match self.format {
                RawFormat::Evt2 => self.evt2(u32::from_le_bytes([c[0], c[1], c[2], c[3]]), out)?,
                RawFormat::Evt3 => self.evt3(u16::from_le_bytes([c[0], c[1]]), out)?,
            }
            self.word += 1;
        }
        self.pending = buf[whole..].to_vec();
        Ok(true)
    }

    fn skipped(&self) -> u64 {
        self.skipped
    }
}

/// A left and a right Prophesee RAW file (EVT 2.0 or 3.0, each its own) as back-to-back windows
/// on the cameras' shared clock, from the later first event until one file runs out.
pub type RawPair = StreamPair<RawDecoder>;

impl StreamPair<RawDecoder> {
    pub fn open(left: &Path, right: &Path, window_us: i64) -> Result<Self> {
        let (l, lh) = RawDecoder::open(left)?;
        let (r, rh) = RawDecoder::open(right)?;
        StreamPair::new(
            Stream::new(Camera::Left, l, lh.size),
            Stream::new(Camera::Right, r, rh.size),
            window_us,
        )
    }
}
