//! Disparity frames on disk for evaluation: a folder of uint16 PNGs (disparity * 256, DSEC
//! encoding), a folder of `.npy` maps `[H, W]` (float, px), or one `.npy` stack `[N, H, W]`.
//! Frames are keyed by file stem (folders) or by `%06d` of the index (stacks), so a folder of
//! `000012.png` matches frame 12 of a stack.

use std::path::{Path, PathBuf};

use crate::error::{format_err, io_err, EventsError, Result};
use crate::events::Disparity;
use crate::npy::NpyFile;
use crate::png_io::read_u16_png;

#[derive(Debug, Clone, PartialEq)]
pub enum FrameRef {
    Png(PathBuf),
    Npy(PathBuf),
    Stack { path: PathBuf, index: usize },
}

/// One frame list: `(key, frame)` sorted by key.
pub fn list_frames(path: &Path) -> Result<Vec<(String, FrameRef)>> {
    if path.is_dir() {
        let mut out = Vec::new();
        for e in std::fs::read_dir(path).map_err(io_err(path))? {
            let p = e.map_err(io_err(path))?.path();
            let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            match p.extension().and_then(|e| e.to_str()) {
                Some("png") => out.push((stem, FrameRef::Png(p))),
                Some("npy") => out.push((stem, FrameRef::Npy(p))),
                _ => {}
            }
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        if let Some(w) = out.windows(2).find(|w| w[0].0 == w[1].0) {
            return Err(format_err(path, format!("two files for frame `{}`", w[0].0)));
        }
        if out.is_empty() {
            return Err(EventsError::Missing { path: path.into(), what: "disparity frames (*.png or *.npy)".into() });
        }
        Ok(out)
    } else if path.extension().is_some_and(|e| e == "npy") {
        let f = NpyFile::open(path)?;
        match f.header().shape.as_slice() {
            [_, h, w] | [h, w] if h * w == 0 => Err(format_err(path, format!("shape {:?}: empty frames", f.header().shape))),
            [n, _, _] => Ok((0..*n).map(|i| (format!("{i:06}"), FrameRef::Stack { path: path.into(), index: i })).collect()),
            [_, _] => Ok(vec![("000000".into(), FrameRef::Npy(path.into()))]),
            s => Err(format_err(path, format!("shape {s:?}, expected [N, H, W] or [H, W]"))),
        }
    } else if path.is_file() && path.extension().is_some_and(|e| e == "png") {
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        Ok(vec![(stem, FrameRef::Png(path.into()))])
    } else {
        Err(EventsError::Missing { path: path.into(), what: "a folder of PNG/npy disparity maps or an .npy".into() })
    }
}

/// Load a frame. PNGs decode as DSEC (`v / 256`); as ground truth (`gt`), PNG 0 is NaN
/// (invalid), while a predicted 0 stays 0. npy values are disparities in px as stored.
pub fn load_frame(frame: &FrameRef, gt: bool) -> Result<Disparity> {
    match frame {
        FrameRef::Png(p) => {
            let (h, w, v) = read_u16_png(p)?;
            let values = v.iter().map(|&x| if gt && x == 0 { f32::NAN } else { x as f32 / 256.0 }).collect();
            Disparity::new(h, w, values)
        }
        FrameRef::Npy(p) => {
            let f = NpyFile::open(p)?;
            match f.header().shape[..] {
                [h, w] => Disparity::new(h, w, f.read_all_f32()?),
                ref s => Err(format_err(p, format!("shape {s:?}, expected [H, W]"))),
            }
        }
        FrameRef::Stack { .. } => FrameLoader::default().load(frame, gt),
    }
}

/// One frame of an open `[N, H, W]` stack: a positioned read of C-order files; Fortran-order
/// stacks are reordered whole once (their frames are spread over the file).
fn stack_frame(f: &NpyFile, whole: &mut Option<Vec<f32>>, path: &Path, index: usize) -> Result<Disparity> {
    match f.header().shape[..] {
        [n, h, w] if index < n => {
            let len = h * w;
            if !f.header().fortran_order {
                return Disparity::new(h, w, f.read_f32(index * len, len)?);
            }
            if whole.is_none() {
                *whole = Some(f.read_all_f32()?);
            }
            let v = whole.as_ref().map(|v| v[index * len..(index + 1) * len].to_vec()).unwrap_or_default();
            Disparity::new(h, w, v)
        }
        ref s => Err(format_err(path, format!("frame {index} outside shape {s:?}"))),
    }
}

/// Loads frames, keeping the last `.npy` stack open (one read per frame).
#[derive(Default)]
pub struct FrameLoader {
    open: Option<(PathBuf, NpyFile, Option<Vec<f32>>)>,
}

impl FrameLoader {
    pub fn load(&mut self, frame: &FrameRef, gt: bool) -> Result<Disparity> {
        match frame {
            FrameRef::Stack { path, index } => {
                let (p, f, mut whole) = match self.open.take() {
                    Some(o) if &o.0 == path => o,
                    _ => (path.clone(), NpyFile::open(path)?, None),
                };
                let r = stack_frame(&f, &mut whole, path, *index);
                self.open = Some((p, f, whole));
                r
            }
            other => load_frame(other, gt),
        }
    }
}
