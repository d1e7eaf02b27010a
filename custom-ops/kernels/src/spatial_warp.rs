use rayon::prelude::*;

use crate::{KernelError, Taps, check_len, element_count, output_slots};

/// Rows per task.
const BAND_ROWS: usize = 4;
/// Columns whose taps are computed together (a stack buffer).
const COLS: usize = 64;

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
    // One task per band of rows of one sample: the taps of each pixel are computed once and
    // applied to all C channels.
    let bands = h.div_ceil(BAND_ROWS);
    let mut slots = output_slots(out, plane, BAND_ROWS * w, n * bands, c, |p, b| ((p / c) * bands + b, p % c));
    slots.par_chunks_mut(c).enumerate().for_each(|(task, outs)| {
        let (ni, band) = (task / bands, task % bands);
        let x_n = &x[ni * c * plane..(ni + 1) * c * plane];
        let (fx, fy) = flow[ni * 2 * plane..(ni + 1) * 2 * plane].split_at(plane);
        let mut taps = [Taps::default(); COLS];
        let row0 = band * BAND_ROWS;
        for r in 0..BAND_ROWS.min(h - row0) {
            let row = row0 + r;
            for col0 in (0..w).step_by(COLS) {
                let cols = COLS.min(w - col0);
                for (k, t) in taps[..cols].iter_mut().enumerate() {
                    let i = row * w + col0 + k;
                    *t = Taps::new(h, w, (col0 + k) as f32 + fx[i], row as f32 + fy[i]);
                }
                for (ci, o) in outs.iter_mut().enumerate() {
                    let Some(o) = o.as_deref_mut() else { continue };
                    let x_plane = &x_n[ci * plane..(ci + 1) * plane];
                    for (dst, t) in o[r * w + col0..][..cols].iter_mut().zip(&taps[..cols]) {
                        *dst = t.gather(x_plane);
                    }
                }
            }
        }
    });
    Ok(())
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
