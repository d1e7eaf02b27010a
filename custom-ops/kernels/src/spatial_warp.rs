use std::cell::RefCell;

use crate::gather::{TapRun, MAX_PLANE};
use crate::parallel::{for_each_task, row_bands};
use crate::{check_len, element_count, DisjointOut, KernelError};

/// Rows per task, about (`parallel::row_bands` evens the bands out over the threads).
const BAND_ROWS: usize = 8;

/// Spatial warping function `W_s` (paper Eq. 1): backward warp of a feature map by a flow.
///
/// `out(n,c,h,w) = x(n, c, h + flow(n,1,h,w), w + flow(n,0,h,w))`, sampled bilinearly, where
/// integer coordinates are pixel centres (torch `grid_sample` with `align_corners=True`) and
/// neighbours outside the `H x W` image contribute 0 (`padding_mode='zeros'`).
///
/// * `x`: `[N,C,H,W]` row-major, shape `x_shape`;
/// * `flow`: `[N,2,H,W]`, channel 0 the horizontal (`Δx`), channel 1 the vertical (`Δy`)
///   backward flow `t -> t-1` in pixels of this grid;
/// * `out`: `[N,C,H,W]`, overwritten.
///
/// A NaN or infinite sample coordinate gives 0. Tasks are bands of rows; each pixel's bilinear
/// taps are computed once and applied to every channel. Errors: [`KernelError::BufferLength`] when a
/// slice does not match `x_shape`, [`KernelError::ShapeOverflow`].
pub fn spatial_warp(
    x: &[f32],
    x_shape: [usize; 4],
    flow: &[f32],
    out: &mut [f32],
) -> Result<(), KernelError> {
    let [n, c, h, w] = x_shape;
    let total = element_count(&x_shape)?;
    check_len("SpatialWarp x", total, x.len())?;
    check_len("SpatialWarp flow", element_count(&[n, 2, h, w])?, flow.len())?;
    check_len("SpatialWarp output", total, out.len())?;
    if total == 0 {
        return Ok(());
    }
    let plane = h * w; // no overflow: every dimension is non-zero and the product fits
    if plane > MAX_PLANE {
        return Err(KernelError::ShapeOverflow { shape: x_shape.to_vec() });
    }
    // One task per band of rows of one sample: the taps of each pixel are computed once and
    // applied to all C channels, plane by plane.
    let bands = row_bands(h, BAND_ROWS);
    let out = DisjointOut::new(out);
    for_each_task(n * bands.len(), |task| {
        TAPS.with_borrow_mut(|taps| {
            let (ni, band) = (task / bands.len(), task % bands.len());
            let x_n = &x[ni * c * plane..][..c * plane];
            let (fx, fy) = flow[ni * 2 * plane..][..2 * plane].split_at(plane);
            let rows = bands.rows(band);
            let first = rows.start * w;
            taps.build(h, w, rows, fx, fy);
            // SAFETY: this band of every channel of sample `ni` is this task's and no other's.
            unsafe { taps.sample_planes(x_n, out, ni * c * plane + first, plane) };
        })
    });
    Ok(())
}

thread_local! {
    /// Each thread's taps buffers, kept between calls (a few tens of kB): allocating them per
    /// task was a tenth of a small warp's time.
    static TAPS: RefCell<TapRun> = RefCell::default();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integer_shift_moves_plane() {
        // x: one plane 3x4 with values 0..12; flow (+1, 0): out(h,w) = x(h, w+1), last column 0.
        let x: Vec<f32> = (0..12).map(|v| v as f32).collect();
        let mut flow = vec![0.0; 24];
        flow[..12].fill(1.0);
        let mut out = vec![f32::NAN; 12];
        spatial_warp(&x, [1, 1, 3, 4], &flow, &mut out).unwrap();
        assert_eq!(out, vec![1., 2., 3., 0., 5., 6., 7., 0., 9., 10., 11., 0.]);
    }

    #[test]
    fn fractional_vertical_flow() {
        // 2x1 plane [a; b] = [2; 6], flow dy = 0.25 on row 0 -> 0.75*2 + 0.25*6 = 3.
        let x = [2.0, 6.0];
        let flow = [0.0, 0.0, 0.25, -0.5];
        let mut out = [0.0; 2];
        spatial_warp(&x, [1, 1, 2, 1], &flow, &mut out).unwrap();
        assert!((out[0] - 3.0).abs() < 1e-6);
        assert!((out[1] - 4.0).abs() < 1e-6); // 0.5*2 + 0.5*6
    }

    #[test]
    fn non_finite_and_huge_flow_give_zero() {
        let x = [1.0f32; 4];
        let flow = [f32::NAN, f32::INFINITY, 1e30, -1e30, 0.0, 0.0, 0.0, 0.0];
        let mut out = [9.0; 4];
        spatial_warp(&x, [1, 1, 2, 2], &flow, &mut out).unwrap();
        assert_eq!(out, [0.0; 4]);
    }

    #[test]
    fn length_mismatches_are_errors() {
        let x = [0.0f32; 8];
        let mut out = [0.0f32; 8];
        assert!(matches!(
            spatial_warp(&x, [1, 2, 2, 2], &[0.0; 7], &mut out),
            Err(KernelError::BufferLength { .. })
        ));
        assert!(matches!(
            spatial_warp(&x[..7], [1, 2, 2, 2], &[0.0; 8], &mut out),
            Err(KernelError::BufferLength { .. })
        ));
        assert!(matches!(
            spatial_warp(&x, [1, 2, 2, 2], &[0.0; 8], &mut out[..4]),
            Err(KernelError::BufferLength { .. })
        ));
        assert!(matches!(
            spatial_warp(&x, [usize::MAX, 2, 2, 2], &[0.0; 8], &mut out),
            Err(KernelError::ShapeOverflow { .. })
        ));
    }

    #[test]
    fn empty_tensor_is_fine() {
        spatial_warp(&[], [1, 0, 3, 3], &[0.0; 18], &mut []).unwrap();
        spatial_warp(&[], [0, 4, 3, 3], &[], &mut []).unwrap();
    }
}
