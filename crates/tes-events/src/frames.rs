//! Disparity frames on disk for evaluation: a folder of uint16 PNGs (disparity * 256, DSEC
//! encoding), a folder of `.npy` maps `[H, W]` (float, px), or one `.npy` stack `[N, H, W]`.
//! Frames are keyed by file stem (folders) or by `%06d` of the index (stacks), so a folder of
//! `000012.png` matches frame 12 of a stack.

use std::path::{Path, PathBuf};

use crate::error::{format_err, io_err, EventsError, Result};
use crate::events::Disparity;
use crate::memory::read_npy;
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
        let header = read_npy_file(path)?;
        match header.shape.as_slice() {
            [n, _, _] => Ok((0..*n as usize)
                .map(|i| (format!("{i:06}"), FrameRef::Stack { path: path.into(), index: i }))
                .collect()),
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

fn read_npy_file(path: &Path) -> Result<crate::memory::Array> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| format_err(path, format!("npy: {e}")))?;
    read_npy(npy, path, "array")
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
            let a = read_npy_file(p)?;
            match a.shape.as_slice() {
                [h, w] => Disparity::new(*h as usize, *w as usize, a.data.iter().map(|&v| v as f32).collect()),
                s => Err(format_err(p, format!("shape {s:?}, expected [H, W]"))),
            }
        }
        FrameRef::Stack { path, index } => {
            // A stack is read whole per frame only through `FrameStackCache`; keep this simple path
            // for single use.
            let a = read_npy_file(path)?;
            stack_frame(&a, path, *index)
        }
    }
}

fn stack_frame(a: &crate::memory::Array, path: &Path, index: usize) -> Result<Disparity> {
    match a.shape.as_slice() {
        [n, h, w] if index < *n as usize => {
            let (h, w) = (*h as usize, *w as usize);
            let v = a.data[index * h * w..(index + 1) * h * w].iter().map(|&v| v as f32).collect();
            Disparity::new(h, w, v)
        }
        s => Err(format_err(path, format!("frame {index} outside shape {s:?}"))),
    }
}

/// Loads frames, reading each `.npy` stack from disk once.
#[derive(Default)]
pub struct FrameLoader {
    cached: Option<(PathBuf, crate::memory::Array)>,
}

impl FrameLoader {
    pub fn load(&mut self, frame: &FrameRef, gt: bool) -> Result<Disparity> {
        match frame {
            FrameRef::Stack { path, index } => {
                if let Some((p, a)) = &self.cached {
                    if p == path {
                        return stack_frame(a, path, *index);
                    }
                }
                let (_, a) = self.cached.insert((path.clone(), read_npy_file(path)?));
                stack_frame(a, path, *index)
            }
            other => load_frame(other, gt),
        }
    }
}
