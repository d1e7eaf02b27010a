use rayon::prelude::*;

use crate::{KernelError, Taps, check_len, element_count, output_slots};

/// Columns whose taps and disparity coordinates are computed together (stack buffers).
const COLS: usize = 64;
/// Channels per task (see below).
const CHANNELS: usize = 8;

/// Cost-volume warping function `W_c` (paper Eq. 3) with the disparity flow of Eq. 2.
///
/// For stereoscopic flow `sf = [Δx^L, Δx^R, Δy^L, Δy^R]` (backward `t -> t-1`, pixels of this
/// grid), the disparity flow is (Eq. 2)
/// `Δd(d,h,w) = Δx^L(h,w) - Δx^R(h, clamp(w-d, 0, W-1))`
/// and the warped cost is (Eq. 3) the trilinear sample
/// `out(n,c,d,h,w) = cost(n, c, d + Δd(d,h,w), h + Δy^L(h,w), w + Δx^L(h,w))`.
/// Integer coordinates are cell centres; spatial neighbours outside `H x W` contribute 0; the
/// disparity coordinate is clamped to `[0, D-1]` (border). `Δy^R` is not used.
///
/// * `cost`: `[N,C,D,H,W]` row-major, shape `cost_shape`;
/// * `sf`: `[N,4,H,W]`;
/// * `out`: `[N,C,D,H,W]`, overwritten.
///
/// A NaN or infinite spatial coordinate, or a NaN disparity coordinate, gives 0; an infinite
/// disparity coordinate is clamped like any other.
pub fn cost_volume_warp(
    cost: &[f32],
    cost_shape: [usize; 5],
    sf: &[f32],
    out: &mut [f32],
) -> Result<(), KernelError> {
    let [n, c, d, h, w] = cost_shape;
    let total = element_count(&cost_shape)?;
    check_len("CostVolumeWarp cost", total, cost.len())?;
    check_len("CostVolumeWarp sf", element_count(&[n, 4, h, w])?, sf.len())?;
    check_len("CostVolumeWarp output", total, out.len())?;
    if total == 0 {
        return Ok(());
    }
    let plane = h * w;
    // One task per (sample, disparity plane, block of CHANNELS channels): the spatial taps and
    // the disparity coordinate of each pixel are computed once per task and applied to every
    // channel of the block. Blocks bound the number of input planes a task reads at once
    // (2 per channel), which keeps large volumes cache- and TLB-friendly.
    let blocks = c.div_ceil(CHANNELS);
    let mut slots = output_slots(out, plane, plane, n * d * blocks, CHANNELS, |p, _| {
        let (ni, ci, di) = (p / (c * d), (p / d) % c, p % d);
        ((ni * d + di) * blocks + ci / CHANNELS, ci % CHANNELS)
    });
    slots.par_chunks_mut(CHANNELS).enumerate().for_each(|(task, outs)| {
        let (ni, di, block) = (task / (d * blocks), (task / blocks) % d, task % blocks);
        let s = &sf[ni * 4 * plane..(ni + 1) * 4 * plane];
        let flow = StereoFlow { dx_left: &s[..plane], dx_right: &s[plane..2 * plane], dy_left: &s[2 * plane..3 * plane] };
        let c0 = block * CHANNELS;
        let cost_block = &cost[(ni * c + c0) * d * plane..(ni * c + (c0 + CHANNELS).min(c)) * d * plane];
        warp_disparity_plane(cost_block, [d, h, w], di, &flow, outs);
    });
    Ok(())
}

struct StereoFlow<'a> {
    dx_left: &'a [f32],
    dx_right: &'a [f32],
    dy_left: &'a [f32],
}

/// Marks a NaN disparity coordinate (output 0).
const NO_PLANE: usize = usize::MAX;

/// Disparity plane `di` of a block of channels of one sample: `cost` holds the block's
/// `[D, H, W]` volumes, `outs[k]` is the output plane `di` of the block's channel `k`.
fn warp_disparity_plane(
    cost: &[f32],
    [d, h, w]: [usize; 3],
    di: usize,
    flow: &StereoFlow<'_>,
    outs: &mut [Option<&mut [f32]>],
) {
    let plane = h * w;
    let d_max = (d - 1) as f32;
    let mut taps = [Taps::default(); COLS];
    let mut lo = [0usize; COLS];
    let mut hi = [0usize; COLS];
    let mut frac = [0f32; COLS];
    for row in 0..h {
        let row_start = row * w;
        for col0 in (0..w).step_by(COLS) {
            let cols = COLS.min(w - col0);
            for k in 0..cols {
                let col = col0 + k;
                let i = row_start + col;
                let dx_l = flow.dx_left[i];
                taps[k] = Taps::new(h, w, col as f32 + dx_l, row as f32 + flow.dy_left[i]);
                // Eq. 2: Δx^R is read at the matching right-image column w - d, clamped.
                let right_col = col.saturating_sub(di).min(w - 1);
                let pd = (di as f32 + dx_l - flow.dx_right[row_start + right_col]).clamp(0.0, d_max);
                if pd.is_nan() {
                    lo[k] = NO_PLANE;
                    continue;
                }
                let d0 = pd as usize; // pd >= 0: truncation is floor
                lo[k] = d0 * plane;
                hi[k] = (d0 + 1).min(d - 1) * plane; // differs from d0 + 1 only where frac == 0
                frac[k] = pd - d0 as f32;
            }
            for (vol, o) in cost.chunks_exact(d * plane).zip(outs.iter_mut()) {
                let Some(o) = o.as_deref_mut() else { continue };
                let dst = &mut o[row_start + col0..][..cols];
                for k in 0..cols {
                    dst[k] = if lo[k] == NO_PLANE {
                        0.0
                    } else {
                        let a = taps[k].gather(&vol[lo[k]..lo[k] + plane]);
                        let b = taps[k].gather(&vol[hi[k]..hi[k] + plane]);
                        a * (1.0 - frac[k]) + b * frac[k]
                    };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Straightforward per-element reference of Eq. 2-3 (no shared taps).
    fn reference(cost: &[f32], [n, c, d, h, w]: [usize; 5], sf: &[f32]) -> Vec<f32> {
        let at = |ni: usize, ci: usize, di: usize, y: isize, x: isize| -> f32 {
            if y < 0 || x < 0 || y >= h as isize || x >= w as isize {
                return 0.0;
            }
            cost[(((ni * c + ci) * d + di) * h + y as usize) * w + x as usize]
        };
        let mut out = vec![0.0; n * c * d * h * w];
        for ni in 0..n {
            for ci in 0..c {
                for di in 0..d {
                    for y in 0..h {
                        for x in 0..w {
                            let f = |k: usize, yy: usize, xx: usize| sf[((ni * 4 + k) * h + yy) * w + xx];
                            let xr = (x as isize - di as isize).clamp(0, w as isize - 1) as usize;
                            let pd = (di as f32 + f(0, y, x) - f(1, y, xr)).clamp(0.0, (d - 1) as f32);
                            let px = x as f32 + f(0, y, x);
                            let py = y as f32 + f(2, y, x);
                            let (d0, x0, y0) = (pd.floor(), px.floor(), py.floor());
                            let (td, tx, ty) = (pd - d0, px - x0, py - y0);
                            let mut v = 0.0;
                            for (dd, wd) in [(0, 1.0 - td), (1, td)] {
                                let di2 = (d0 as usize + dd).min(d - 1);
                                for (yy, wy) in [(0, 1.0 - ty), (1, ty)] {
                                    for (xx, wx) in [(0, 1.0 - tx), (1, tx)] {
                                        v += wd * wy * wx * at(ni, ci, di2, y0 as isize + yy, x0 as isize + xx);
                                    }
                                }
                            }
                            out[(((ni * c + ci) * d + di) * h + y) * w + x] = v;
                        }
                    }
                }
            }
        }
        out
    }

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    #[test]
    fn matches_per_element_reference() {
        let shape = [2, 3, 5, 4, 70]; // W > COLS exercises the column runs
        let mut seed = 7;
        let cost: Vec<f32> = (0..shape.iter().product()).map(|_| lcg(&mut seed)).collect();
        let sf: Vec<f32> = (0..2 * 4 * 4 * 70).map(|_| 3.0 * lcg(&mut seed)).collect();
        let mut out = vec![0.0; cost.len()];
        cost_volume_warp(&cost, shape, &sf, &mut out).unwrap();
        let want = reference(&cost, shape, &sf);
        for (a, b) in out.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }

    #[test]
    fn zero_flow_is_identity() {
        let shape = [1, 2, 3, 4, 5];
        let cost: Vec<f32> = (0..120).map(|v| v as f32).collect();
        let mut out = vec![0.0; 120];
        cost_volume_warp(&cost, shape, &[0.0; 80], &mut out).unwrap();
        assert_eq!(out, cost);
    }

    #[test]
    fn disparity_flow_shifts_planes_and_clamps() {
        // dxL = 0, dxR = -1 everywhere: dd = +1, so out(d) = cost(d+1), last plane clamped.
        let shape = [1, 1, 3, 1, 4];
        let cost: Vec<f32> = (0..12).map(|v| v as f32).collect();
        let mut sf = vec![0.0; 16];
        sf[4..8].fill(-1.0);
        let mut out = vec![0.0; 12];
        cost_volume_warp(&cost, shape, &sf, &mut out).unwrap();
        assert_eq!(out, vec![4., 5., 6., 7., 8., 9., 10., 11., 8., 9., 10., 11.]);
        // A huge disparity flow reads the border plane.
        sf[4..8].fill(-1e30);
        cost_volume_warp(&cost, shape, &sf, &mut out).unwrap();
        assert_eq!(out, vec![8., 9., 10., 11., 8., 9., 10., 11., 8., 9., 10., 11.]);
    }

    #[test]
    fn non_finite_flow_gives_zero() {
        let shape = [1, 1, 2, 1, 2];
        let cost = [1.0f32; 4];
        // column 0: dxL NaN (spatial NaN); column 1: dxR NaN at both columns (disparity NaN).
        let sf = [f32::NAN, 0.0, f32::NAN, f32::NAN, 0.0, 0.0, 0.0, 0.0];
        let mut out = [5.0; 4];
        cost_volume_warp(&cost, shape, &sf, &mut out).unwrap();
        assert_eq!(out, [0.0; 4]);
        let sf = [0.0, 0.0, 0.0, 0.0, 0.0, f32::INFINITY, 0.0, 0.0];
        cost_volume_warp(&cost, shape, &sf, &mut out).unwrap();
        assert_eq!(out, [1.0, 0.0, 1.0, 0.0]);
    }

    #[test]
    fn length_mismatches_are_errors() {
        let cost = [0.0f32; 24];
        let mut out = [0.0f32; 24];
        assert!(matches!(
            cost_volume_warp(&cost, [1, 2, 3, 2, 2], &[0.0; 15], &mut out),
            Err(KernelError::BufferLength { .. })
        ));
        assert!(matches!(
            cost_volume_warp(&cost, [1, 2, 3, 2, 2], &[0.0; 16], &mut out[..23]),
            Err(KernelError::BufferLength { .. })
        ));
    }
}
