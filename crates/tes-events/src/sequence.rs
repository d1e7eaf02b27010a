//! Voxel-grid sequences on disk, read one frame at a time so memory does not grow with the
//! number of frames: an `.npy` `[T, 2, B, H, W]` (left, right) or a `.safetensors` with
//! `voxel_left`, `voxel_right` `[T, B, H, W]` and optionally `t_us` `[T]` (int64).
//!
//! Both formats keep a frame contiguous (C order), so frame `t` is one positioned read. A
//! Fortran-order `.npy` is read whole and reordered when it is small
//! ([`FORTRAN_WHOLE_LIMIT`]), and refused otherwise (its frames are spread over the file).

use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use crate::error::{format_err, io_err, Result};
use crate::npy::{check_regular, NpyFile};

/// The largest Fortran-order voxel `.npy` read whole (bytes of data).
pub const FORTRAN_WHOLE_LIMIT: u64 = 1 << 30;
/// The largest safetensors header accepted (bytes).
const MAX_ST_HEADER: u64 = 100 << 20;

/// One frame: both voxel grids `[B, H, W]` row-major and the window's end time if stored.
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelFrame {
    pub left: Vec<f32>,
    pub right: Vec<f32>,
    pub t_us: Option<i64>,
}

enum Source {
    /// C-order `[T, 2, B, H, W]`: frame `t` is elements `[t * 2n, (t + 1) * 2n)`.
    Npy(NpyFile),
    /// A small Fortran-order `.npy`, reordered to C order.
    Whole(Vec<f32>),
    /// Byte offsets of `voxel_left` and `voxel_right` data (little-endian f32).
    Safetensors { file: File, left: u64, right: u64 },
}

/// A voxel-grid sequence read frame by frame.
pub struct VoxelSequence {
    path: PathBuf,
    source: Source,
    frames: usize,
    bins: usize,
    height: usize,
    width: usize,
    t_us: Option<Vec<i64>>,
    next: usize,
}

fn elems(dims: &[usize]) -> Option<usize> {
    dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d))
}

impl VoxelSequence {
    /// Opens `.npy` or `.safetensors` (by extension), checking every declared size against the file.
    pub fn open(path: &Path) -> Result<Self> {
        match path.extension().map(|e| e.to_string_lossy().to_lowercase()).as_deref() {
            Some("npy") => Self::open_npy(path),
            Some("safetensors") => Self::open_safetensors(path),
            _ => Err(format_err(path, "expected a .npy or .safetensors voxel sequence")),
        }
    }

    fn open_npy(path: &Path) -> Result<Self> {
        let f = NpyFile::open(path)?;
        let h = f.header().clone();
        let [t, 2, b, hh, w] = h.shape[..] else {
            return Err(format_err(
                path,
                format!("shape {:?}, expected [T, 2, B, H, W] (left and right voxel grids)", h.shape),
            ));
        };
        let source = if h.fortran_order {
            if h.data_len() > FORTRAN_WHOLE_LIMIT {
                return Err(format_err(
                    path,
                    format!(
                        "a Fortran-order voxel sequence of {} MiB cannot be read frame by frame (limit {} MiB \
                         for reading it whole); save it in C order (numpy.ascontiguousarray)",
                        h.data_len() >> 20,
                        FORTRAN_WHOLE_LIMIT >> 20
                    ),
                ));
            }
            Source::Whole(f.read_all_f32()?)
        } else {
            Source::Npy(f)
        };
        Ok(VoxelSequence { path: path.into(), source, frames: t, bins: b, height: hh, width: w, t_us: None, next: 0 })
    }

    fn open_safetensors(path: &Path) -> Result<Self> {
        check_regular(path)?;
        let file = File::open(path).map_err(io_err(path))?;
        let file_len = file.metadata().map_err(io_err(path))?.len();
        let mut n8 = [0u8; 8];
        file.read_exact_at(&mut n8, 0).map_err(|_| format_err(path, "not a safetensors file (shorter than 8 bytes)"))?;
        let n = u64::from_le_bytes(n8);
        if n > MAX_ST_HEADER || n > file_len - 8 {
            return Err(format_err(
                path,
                format!("not a safetensors file (header of {n} bytes in a file of {file_len})"),
            ));
        }
        let mut text = vec![0u8; n as usize];
        file.read_exact_at(&mut text, 8).map_err(io_err(path))?;
        let header: serde_json::Value =
            serde_json::from_slice(&text).map_err(|e| format_err(path, format!("not a safetensors file: {e}")))?;
        let data_start = 8 + n;
        let data_len = file_len - data_start;
        let tensor = |name: &str, dtype: &str, size: u64| -> Result<Option<(Vec<usize>, u64)>> {
            let Some(t) = header.get(name) else { return Ok(None) };
            let bad = |what: String| format_err(path, format!("`{name}`: {what}"));
            let got = t.get("dtype").and_then(|d| d.as_str()).unwrap_or("?");
            if got != dtype {
                return Err(bad(format!("is {got}, expected {dtype}")));
            }
            let shape: Option<Vec<usize>> = t
                .get("shape")
                .and_then(|s| s.as_array())
                .and_then(|a| a.iter().map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok())).collect());
            let shape = shape.ok_or_else(|| bad("no valid shape".into()))?;
            let offs: Option<Vec<u64>> =
                t.get("data_offsets").and_then(|s| s.as_array()).and_then(|a| a.iter().map(|d| d.as_u64()).collect());
            let [a, b] = offs.as_deref().unwrap_or(&[]) else { return Err(bad("no valid data_offsets".into())) };
            let want = elems(&shape).and_then(|e| (e as u64).checked_mul(size));
            if a > b || *b > data_len || want != Some(b - a) {
                return Err(bad(format!(
                    "shape {shape:?} needs {} bytes, data_offsets [{a}, {b}] in {data_len} bytes of data",
                    want.map_or("too many".into(), |w| w.to_string())
                )));
            }
            Ok(Some((shape, data_start + a)))
        };
        let missing = |name: &str| format_err(path, format!("no tensor `{name}` (expected voxel_left, voxel_right [T,B,H,W])"));
        let (ls, lo) = tensor("voxel_left", "F32", 4)?.ok_or_else(|| missing("voxel_left"))?;
        let (rs, ro) = tensor("voxel_right", "F32", 4)?.ok_or_else(|| missing("voxel_right"))?;
        if ls.len() != 4 || ls != rs {
            return Err(format_err(path, format!("voxel_left {ls:?} and voxel_right {rs:?} must both be [T, B, H, W]")));
        }
        let t_us = match tensor("t_us", "I64", 8)? {
            None => None,
            Some((ts, off)) => {
                if ts != [ls[0]] {
                    return Err(format_err(path, format!("t_us has shape {ts:?} for {} frames", ls[0])));
                }
                let mut b = vec![0u8; ls[0] * 8];
                file.read_exact_at(&mut b, off).map_err(io_err(path))?;
                Some(b.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect())
            }
        };
        Ok(VoxelSequence {
            path: path.into(),
            source: Source::Safetensors { file, left: lo, right: ro },
            frames: ls[0],
            bins: ls[1],
            height: ls[2],
            width: ls[3],
            t_us,
            next: 0,
        })
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames
    }

    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    /// `(B, H, W)` of one voxel grid.
    pub fn grid_shape(&self) -> (usize, usize, usize) {
        (self.bins, self.height, self.width)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The next frame, `None` after the last.
    pub fn next_frame(&mut self) -> Result<Option<VoxelFrame>> {
        if self.next >= self.frames {
            return Ok(None);
        }
        let i = self.next;
        let n = self.bins * self.height * self.width; // <= the file's data, checked at open
        let (left, right) = match &self.source {
            Source::Npy(f) => {
                let mut both = f.read_f32(i * 2 * n, 2 * n)?;
                let right = both.split_off(n);
                (both, right)
            }
            Source::Whole(v) => (v[i * 2 * n..i * 2 * n + n].to_vec(), v[i * 2 * n + n..(i + 1) * 2 * n].to_vec()),
            Source::Safetensors { file, left, right } => {
                let read = |base: u64| -> Result<Vec<f32>> {
                    let mut b = vec![0u8; n * 4];
                    file.read_exact_at(&mut b, base + (i * n * 4) as u64).map_err(io_err(&self.path))?;
                    Ok(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
                };
                (read(*left)?, read(*right)?)
            }
        };
        self.next += 1;
        Ok(Some(VoxelFrame { left, right, t_us: self.t_us.as_ref().map(|t| t[i]) }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::npy::tests::npy_bytes;

    #[test]
    fn npy_sequences_read_frame_by_frame_in_any_layout() {
        let d = tempfile::tempdir().unwrap();
        let shape = [3usize, 2, 1, 2, 2];
        // value = 1000 t + 100 side + 10 h + w
        let val = |t: usize, s: usize, h: usize, w: usize| (1000 * t + 100 * s + 10 * h + w) as f32;
        let mut c = Vec::new();
        for t in 0..3 {
            for s in 0..2 {
                for h in 0..2 {
                    for w in 0..2 {
                        c.push(val(t, s, h, w));
                    }
                }
            }
        }
        let mut f = Vec::new();
        for w in 0..2 {
            for h in 0..2 {
                for s in 0..2 {
                    for t in 0..3 {
                        f.push(val(t, s, h, w));
                    }
                }
            }
        }
        for (name, descr, fortran, vals) in [("c.npy", "<f4", false, &c), ("b.npy", ">f4", false, &c), ("f.npy", "<f4", true, &f)] {
            let big = descr.starts_with('>');
            let data: Vec<u8> = vals.iter().flat_map(|v| if big { v.to_be_bytes() } else { v.to_le_bytes() }).collect();
            let p = d.path().join(name);
            std::fs::write(&p, npy_bytes(descr, fortran, &shape, &data)).unwrap();
            let mut seq = VoxelSequence::open(&p).unwrap();
            assert_eq!((seq.len(), seq.grid_shape()), (3, (1, 2, 2)));
            for t in 0..3 {
                let fr = seq.next_frame().unwrap().unwrap();
                assert_eq!(fr.left, vec![val(t, 0, 0, 0), val(t, 0, 0, 1), val(t, 0, 1, 0), val(t, 0, 1, 1)], "{name}");
                assert_eq!(fr.right[3], val(t, 1, 1, 1), "{name}");
            }
            assert!(seq.next_frame().unwrap().is_none());
        }
    }

    #[test]
    fn safetensors_offsets_are_checked() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("v.safetensors");
        let write = |header: &str, data: &[u8]| {
            let mut b = (header.len() as u64).to_le_bytes().to_vec();
            b.extend_from_slice(header.as_bytes());
            b.extend_from_slice(data);
            std::fs::write(&p, b).unwrap();
        };
        let mut data = Vec::new();
        for v in [1.0f32, 2.0, 3.0, 4.0] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&7i64.to_le_bytes());
        data.extend_from_slice(&9i64.to_le_bytes());
        write(
            r#"{"voxel_left":{"dtype":"F32","shape":[2,1,1,1],"data_offsets":[0,8]},"voxel_right":{"dtype":"F32","shape":[2,1,1,1],"data_offsets":[8,16]},"t_us":{"dtype":"I64","shape":[2],"data_offsets":[16,32]}}"#,
            &data,
        );
        let mut s = VoxelSequence::open(&p).unwrap();
        assert_eq!(s.next_frame().unwrap().unwrap(), VoxelFrame { left: vec![1.0], right: vec![3.0], t_us: Some(7) });
        assert_eq!(s.next_frame().unwrap().unwrap().t_us, Some(9));
        write(
            r#"{"voxel_left":{"dtype":"F32","shape":[2000000000,1,1,1],"data_offsets":[0,8]},"voxel_right":{"dtype":"F32","shape":[2,1,1,1],"data_offsets":[8,16]}}"#,
            &data,
        );
        let e = VoxelSequence::open(&p).err().unwrap().to_string();
        assert!(e.contains("needs 8000000000 bytes"), "{e}");
        std::fs::write(&p, u64::MAX.to_le_bytes()).unwrap();
        assert!(VoxelSequence::open(&p).err().unwrap().to_string().contains("not a safetensors file"));
    }
}
