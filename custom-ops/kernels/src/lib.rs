//! Rust kernels of the four TES operators (domain `tes`, version 1).
//!
//! The semantics are those of `DESIGN.md` ("Operator semantics"); each kernel's doc comment
//! gives the paper equation it implements (Cho, Kang, Yoon, ECCV 2024, "Temporal Event Stereo
//! via Joint Learning with Stereoscopic Flow").
//!
//! | kernel | paper | shapes |
//! |---|---|---|
//! | [`spatial_warp`] | Eq. 1, spatial warping function W_s | `x [N,C,H,W]`, `flow [N,2,H,W]` -> `[N,C,H,W]` |
//! | [`cost_volume_warp`] | Eq. 2-3, disparity flow and cost-volume warping W_c | `cost [N,C,D,H,W]`, `sf [N,4,H,W]` -> `[N,C,D,H,W]` |
//! | [`entropy`] | Eq. 4, entropy map | `logits [N,1,D,H,W]` -> `[N,1,H,W]` |
//! | [`entropy_fusion`] | Sec. 3.3, weighted sum of the cost volumes | `cost`, `warped_cost [N,C,D,H,W]`, `w [N,2,H,W]` -> `[N,C,D,H,W]` |
//!
//! Every kernel takes plain row-major `f32` slices plus the shape of its first input, checks
//! every length against that shape ([`KernelError`] on a mismatch, never a panic), and writes
//! into a caller-provided output buffer: nothing is allocated per call. Work is split over
//! planes with rayon (the global pool, or whatever pool the caller installs).
//!
//! The runtimes' adapters see shapes of any rank; the functions in [`shapes`] validate those
//! and give the output shape, so that ONNX Runtime, tract and Python onnxruntime refuse the same
//! inputs with the same message.
//!
//! # Non-finite and out-of-range inputs
//!
//! * Sample coordinates (pixel index plus flow) that are NaN or infinite give an output of 0
//!   (as if every neighbour were outside the image). Coordinates far outside the image give 0
//!   by the zeros-padding rule. No input makes a kernel read outside its input slices.
//! * In [`cost_volume_warp`] the disparity coordinate is clamped to `[0, D-1]` (border), so a
//!   huge disparity flow reads the first or last disparity plane; a NaN disparity coordinate
//!   gives 0.
//! * [`entropy`] is finite for any finite logits (log-softmax with the maximum subtracted);
//!   a NaN or infinite logit in a pixel's column makes that pixel's entropy NaN.
//! * [`entropy_fusion`] is plain IEEE arithmetic: NaN or infinity in an input propagates.

mod cost_volume_warp;
mod entropy;
mod entropy_fusion;
mod error;
pub mod shapes;
mod spatial_warp;

pub use cost_volume_warp::cost_volume_warp;
pub use entropy::entropy;
pub use entropy_fusion::entropy_fusion;
pub use error::KernelError;
pub use spatial_warp::spatial_warp;

/// Element count of a shape, or [`KernelError::ShapeOverflow`] if it does not fit `usize`.
pub(crate) fn element_count(shape: &[usize]) -> Result<usize, KernelError> {
    shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| KernelError::ShapeOverflow { shape: shape.to_vec() })
}

/// Checks that `buffer` holds exactly `expected` elements.
pub(crate) fn check_len(name: &'static str, expected: usize, got: usize) -> Result<(), KernelError> {
    if expected == got {
        Ok(())
    } else {
        Err(KernelError::BufferLength { name, expected, got })
    }
}

/// Bilinear taps of one sample point in an `h x w` plane: four in-plane indices and their
/// weights. Integer coordinates are pixel centres; a neighbour outside the plane gets weight 0
/// (and index 0, any valid index), so [`Taps::gather`] needs no branch. Computed once per pixel
/// and reused for every channel (and disparity plane) that samples there.
#[derive(Clone, Copy, Default)]
pub(crate) struct Taps {
    idx: [usize; 4],
    wt: [f32; 4],
}

impl Taps {
    /// Taps of the point `(sx, sy)`. A NaN or infinite coordinate fails the range test and gives
    /// all-zero weights, so the integer conversions only ever see values in `(-1, w)` / `(-1, h)`.
    #[inline(always)]
    pub(crate) fn new(h: usize, w: usize, sx: f32, sy: f32) -> Taps {
        let mut t = Taps::default();
        if !(sx > -1.0 && sx < w as f32 && sy > -1.0 && sy < h as f32) {
            return t;
        }
        let (x0, y0) = (floor(sx), floor(sy));
        let tx = sx - x0 as f32;
        let ty = sy - y0 as f32;
        let corners = [
            (y0, x0, (1.0 - ty) * (1.0 - tx)),
            (y0, x0 + 1, (1.0 - ty) * tx),
            (y0 + 1, x0, ty * (1.0 - tx)),
            (y0 + 1, x0 + 1, ty * tx),
        ];
        for (k, (y, x, wt)) in corners.into_iter().enumerate() {
            if x >= 0 && (x as usize) < w && y >= 0 && (y as usize) < h {
                t.idx[k] = y as usize * w + x as usize;
                t.wt[k] = wt;
            }
        }
        t
    }

    /// The bilinear sample of `plane` (`h * w` values) at these taps.
    #[inline(always)]
    pub(crate) fn gather(&self, plane: &[f32]) -> f32 {
        plane[self.idx[0]] * self.wt[0]
            + plane[self.idx[1]] * self.wt[1]
            + plane[self.idx[2]] * self.wt[2]
            + plane[self.idx[3]] * self.wt[3]
    }
}

/// `floor` of a finite `v` in `(-1, isize::MAX)`, without a libm call (baseline x86-64 has no
/// rounding instruction): truncate, then step down for negative fractions.
#[inline(always)]
fn floor(v: f32) -> isize {
    let t = v as isize;
    if (t as f32) > v { t - 1 } else { t }
}

/// Per-task output slots: `out` split into `planes` planes of `plane` values, each plane into
/// `bands` row bands of `band` values, regrouped so that slot chunk `g` (of `per_group` slots)
/// holds the pieces one task writes. `group(p, b)` gives the `(group, index in group)` of band
/// `b` of plane `p`. One allocation of slice handles per call, none per element.
pub(crate) fn output_slots<'a>(
    out: &'a mut [f32],
    plane: usize,
    band: usize,
    groups: usize,
    per_group: usize,
    group: impl Fn(usize, usize) -> (usize, usize),
) -> Vec<Option<&'a mut [f32]>> {
    let mut slots: Vec<Option<&'a mut [f32]>> = Vec::new();
    slots.resize_with(groups * per_group, || None);
    for (p, plane_out) in out.chunks_mut(plane).enumerate() {
        for (b, piece) in plane_out.chunks_mut(band).enumerate() {
            let (g, i) = group(p, b);
            slots[g * per_group + i] = Some(piece);
        }
    }
    slots
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(p: &[f32], h: usize, w: usize, sx: f32, sy: f32) -> f32 {
        Taps::new(h, w, sx, sy).gather(p)
    }

    #[test]
    fn bilinear_hand_computed() {
        // plane [[1, 2], [3, 4]]
        let p = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(sample(&p, 2, 2, 0.0, 0.0), 1.0);
        assert_eq!(sample(&p, 2, 2, 1.0, 1.0), 4.0);
        assert!((sample(&p, 2, 2, 0.5, 0.5) - 2.5).abs() < 1e-7);
        // Half a pixel left of the image: half of column 0, half zeros.
        assert!((sample(&p, 2, 2, -0.5, 0.0) - 0.5).abs() < 1e-7);
        // Half a pixel below the last row.
        assert!((sample(&p, 2, 2, 1.0, 1.5) - 2.0).abs() < 1e-7);
        assert_eq!(sample(&p, 2, 2, -1.0, 0.0), 0.0);
        assert_eq!(sample(&p, 2, 2, 2.0, 0.0), 0.0);
        assert_eq!(sample(&p, 2, 2, f32::NAN, 0.0), 0.0);
        assert_eq!(sample(&p, 2, 2, 0.0, f32::INFINITY), 0.0);
        assert_eq!(sample(&p, 2, 2, -1e30, 1e30), 0.0);
    }

    #[test]
    fn floor_matches_std() {
        for v in [-0.999f32, -0.5, -1e-9, 0.0, 1e-9, 0.5, 1.0, 1.5, 86.999, 1e6 + 0.5] {
            assert_eq!(floor(v), v.floor() as isize, "{v}");
        }
    }
}
