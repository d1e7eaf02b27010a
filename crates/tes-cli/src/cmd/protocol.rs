//! `tes run --protocol`: which windows each output disparity sees (docs/official-model.md
//! "Input and protocol").
//!
//! - `stream` (default): one stream through the whole sequence, one window per output, the
//!   state carried from window to window and reset where the time between two windows exceeds
//!   the stream's gap (200 ms) or goes back.
//! - `clip:N`: each output sees exactly the N windows that end at it, from a zero state: the
//!   reader is asked for windows N times as long, and each is cut here into its N windows,
//!   oldest first. The authors evaluate their DSEC model this way (N = 4), with the windows
//!   ending at the image timestamps of files `file_index - 3 ..= file_index`: where a DSEC
//!   folder has `images/timestamps.txt`, the clip's windows end there (DSEC's image times are
//!   ~50 ms apart, not exactly), else at `t - k * window`.

use std::str::FromStr;

use anyhow::{bail, Result};
use tes_events::{Events, Representation, StereoWindow};

/// The voxel grid a package's network takes: `representation` of its configuration (absent or
/// null: `tes`); a name this build does not know is refused, not guessed.
pub fn representation_of(config: &serde_json::Value) -> Result<Representation> {
    match config.get("representation") {
        None | Some(serde_json::Value::Null) => Ok(Representation::Tes),
        Some(serde_json::Value::String(s)) => Ok(Representation::from_config(Some(s))?),
        Some(v) => bail!("the package's `representation` is {v}, expected a name such as \"tes\""),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    Stream,
    Clip(usize),
}

impl FromStr for Protocol {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        if s == "stream" {
            return Ok(Protocol::Stream);
        }
        match s.strip_prefix("clip:").map(str::parse::<usize>) {
            Some(Ok(n)) if (1..=1000).contains(&n) => Ok(Protocol::Clip(n)),
            _ => Err(format!("`{s}`: expected `stream` or `clip:N` with N from 1 to 1000 (e.g. clip:4)")),
        }
    }
}

impl std::fmt::Display for Protocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Protocol::Stream => f.write_str("stream"),
            Protocol::Clip(n) => write!(f, "clip:{n}"),
        }
    }
}

impl Protocol {
    /// The window length to ask the reader for, given one window's `window_us`.
    /// Windows each output sees.
    pub fn windows(self) -> usize {
        match self {
            Protocol::Stream => 1,
            Protocol::Clip(n) => n,
        }
    }

    pub fn reader_window_us(self, window_us: i64) -> Option<i64> {
        match self {
            Protocol::Stream => Some(window_us),
            Protocol::Clip(n) => window_us.checked_mul(n as i64),
        }
    }
}

/// One window of a clip: `[t_start_us, t_end_us)` and both cameras' events in it.
pub struct ClipWindow {
    pub t_start_us: i64,
    pub t_end_us: i64,
    pub left: Events,
    pub right: Events,
}

/// Where the `frames` windows of the clip of reader window `w` end, oldest first: the image
/// timestamps of files `file_index - frames + 1 ..= file_index` when `image_ts` (a DSEC
/// folder's `images/timestamps.txt`) has them and its entry for `file_index` is `w`'s end;
/// else `w`'s end minus multiples of `window_us`.
pub fn clip_ends(w: &StereoWindow, frames: usize, window_us: i64, image_ts: Option<&[i64]>) -> Vec<i64> {
    if let (Some(ts), Some(fi)) = (image_ts, w.file_index) {
        let fi = fi as usize;
        if fi + 1 >= frames && ts.get(fi) == Some(&w.t_end_us) {
            return ts[fi + 1 - frames..=fi].to_vec();
        }
    }
    (0..frames as i64).rev().map(|k| w.t_end_us - k * window_us).collect()
}

/// Cuts reader window `w` into the windows `[end - window_us, end)` of `ends` (which must lie
/// inside `w`).
pub fn clip_windows(w: &StereoWindow, ends: &[i64], window_us: i64) -> Result<Vec<ClipWindow>> {
    let mut out = Vec::with_capacity(ends.len());
    for &t_end_us in ends {
        let t_start_us = t_end_us - window_us;
        if t_start_us < w.t_start_us || t_end_us > w.t_end_us {
            bail!(
                "the clip window [{t_start_us}, {t_end_us}) us is outside the read window [{}, {}) (image timestamps more than one window apart?)",
                w.t_start_us,
                w.t_end_us
            );
        }
        out.push(ClipWindow {
            t_start_us,
            t_end_us,
            left: w.left.slice_time(t_start_us, t_end_us),
            right: w.right.slice_time(t_start_us, t_end_us),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn representation_from_the_package_config() {
        let cfg = |v: serde_json::Value| representation_of(&v);
        assert_eq!(cfg(serde_json::json!({"bins": 5})).unwrap(), Representation::Tes);
        assert_eq!(cfg(serde_json::Value::Null).unwrap(), Representation::Tes);
        assert_eq!(cfg(serde_json::json!({"representation": "dsec-official"})).unwrap(), Representation::DsecOfficial);
        let e = cfg(serde_json::json!({"representation": "time-surface"})).unwrap_err().to_string();
        assert!(e.contains("time-surface"), "{e}");
        assert!(cfg(serde_json::json!({"representation": 3})).is_err());
    }

    #[test]
    fn parses_stream_and_clips() {
        assert_eq!("stream".parse::<Protocol>().unwrap(), Protocol::Stream);
        assert_eq!("clip:4".parse::<Protocol>().unwrap(), Protocol::Clip(4));
        for bad in ["clip", "clip:0", "clip:-1", "clip:x", "Stream", "clip:4:1"] {
            assert!(bad.parse::<Protocol>().is_err(), "{bad}");
        }
        assert_eq!(Protocol::Clip(4).reader_window_us(50_000), Some(200_000));
        assert_eq!(Protocol::Stream.reader_window_us(50_000), Some(50_000));
    }

    #[test]
    fn a_clip_is_its_windows_oldest_first() {
        let t: Vec<i64> = vec![0, 49, 50, 120, 199, 200];
        let n = t.len();
        let left = Events::from_arrays(vec![0.0; n], vec![0.0; n], t.clone(), vec![1; n]).unwrap();
        let w = StereoWindow {
            index: 0,
            t_start_us: 0,
            t_end_us: 200,
            left: left.slice_time(0, 200),
            right: Events::default(),
            gt: None,
            file_index: Some(7),
            name: None,
        };
        let ends = clip_ends(&w, 4, 50, None);
        assert_eq!(ends, vec![50, 100, 150, 200]);
        let c = clip_windows(&w, &ends, 50).unwrap();
        let bounds: Vec<(i64, i64)> = c.iter().map(|c| (c.t_start_us, c.t_end_us)).collect();
        assert_eq!(bounds, vec![(0, 50), (50, 100), (100, 150), (150, 200)]);
        let times: Vec<Vec<i64>> = c.iter().map(|c| c.left.t.clone()).collect();
        assert_eq!(times, vec![vec![0, 49], vec![50], vec![120], vec![199]]);
        assert!(c.iter().all(|c| c.right.is_empty()));
        // Image timestamps (jittered): used when the entry of file_index is the window's end.
        let ts: Vec<i64> = vec![0, 48, 99, 151, 200, 251];
        assert_eq!(clip_ends(&w, 4, 50, Some(&ts[..5])), vec![50, 100, 150, 200]); // ts[7] missing
        let w7 = StereoWindow { file_index: Some(4), ..w.clone() };
        assert_eq!(clip_ends(&w7, 4, 50, Some(&ts)), vec![48, 99, 151, 200]);
        let early = clip_windows(&w7, &[48, 99, 151, 200], 50);
        assert!(early.is_err(), "[-2, 48) is outside the read window [0, 200)");
        let wide = StereoWindow { t_start_us: -50, ..w7.clone() };
        assert_eq!(clip_windows(&wide, &[48, 99, 151, 200], 50).unwrap()[0].t_start_us, -2);
        assert_eq!(clip_ends(&StereoWindow { file_index: Some(2), ..w.clone() }, 4, 50, Some(&ts)), vec![50, 100, 150, 200]);
    }
}
