use std::cell::RefCell;

use crate::gather::{store_fence, LerpRun, TapRun, MAX_PLANE};
use crate::parallel::{for_each_task, row_bands};
use crate::{check_len, element_count, DisjointOut, KernelError};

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
///
/// The spatial sample point of Eq. 3 does not depend on `d`, so the trilinear sample is the
/// linear interpolation along `d` of bilinear samples of whole disparity planes: per band of
/// rows, each plane is sampled once (4 reads) and each output is a lerp of two of those (2 reads
/// from the band's buffer), instead of 8 scattered reads per output.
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
    // One task per band of rows of one sample: the band's taps and disparity coordinates are
    // computed once and applied to every channel; each disparity plane is read band by band.
    let bands = row_bands(h, BAND_ROWS);
    if (d + 2).saturating_mul(bands.max_rows() * w) > MAX_PLANE || h * w > MAX_PLANE {
        return Err(KernelError::ShapeOverflow { shape: cost_shape.to_vec() });
    }
    let out = DisjointOut::new(out);
    for_each_task(n * bands.len(), |task| {
        SCRATCH.with_borrow_mut(|scratch| {
            let (ni, band) = (task / bands.len(), task % bands.len());
            let plane = h * w;
            let volumes = &cost[ni * c * d * plane..][..c * d * plane];
            let s = &sf[ni * 4 * plane..][..4 * plane];
            let flow = StereoFlow {
                dx_left: &s[..plane],
                dx_right: &s[plane..2 * plane],
                dy_left: &s[2 * plane..3 * plane],
            };
            let rows = bands.rows(band);
            let out_band = |ci: usize, di: usize| {
                // SAFETY: these rows of sample `ni` are this task's band and no other's.
                unsafe { out.slice((((ni * c + ci) * d + di) * h + rows.start) * w, rows.len() * w) }
            };
            warp_band(volumes, [d, h, w], rows.clone(), &flow, scratch, out_band);
        })
    });
    Ok(())
}

thread_local! {
    /// Each thread's band buffers, kept between calls (about 1 MB at the DSEC state shape):
    /// allocated per task they were mapped and faulted in afresh on every call.
    static SCRATCH: RefCell<BandScratch> = RefCell::default();
}

/// Rows per task, about (`parallel::row_bands` evens the bands out over the threads): enough
/// that the rows a band's bilinear taps read around it are mostly read once, few enough that
/// the band's buffers stay in L2.
const BAND_ROWS: usize = 8;

struct StereoFlow<'a> {
    dx_left: &'a [f32],
    dx_right: &'a [f32],
    dy_left: &'a [f32],
}

/// Per-task buffers, reused across the bands a thread takes.
#[derive(Default)]
struct BandScratch {
    /// Bilinear taps of each pixel of the band, `[B, W]`.
    taps: TapRun,
    /// Disparity coordinate `d + Δd` of each output of the band, `[D, B, W]` (Eq. 2).
    coords: Vec<f32>,
    /// Its interpolation between the planes of `sampled`.
    disparity: LerpRun,
    /// Bilinear samples of each disparity plane over the band, `[D + 2, B, W]`. The two last
    /// planes are zeros: plane `D` is the upper neighbour of plane `D - 1` (always with weight 0,
    /// as the coordinate is clamped to `D - 1`), and a NaN disparity coordinate reads `D, D + 1`.
    sampled: Vec<f32>,
}

/// The band `rows` of every channel and disparity plane: `volumes` holds one sample's
/// `[C, D, H, W]`, `out_band(c, d)` is where the band of output plane `(c, d)` goes.
fn warp_band<'a>(
    volumes: &[f32],
    [d, h, w]: [usize; 3],
    rows: std::ops::Range<usize>,
    flow: &StereoFlow<'_>,
    scratch: &mut BandScratch,
    out_band: impl Fn(usize, usize) -> &'a mut [f32],
) {
    let plane = h * w;
    let band = rows.len() * w; // values per plane of the band
    let BandScratch { taps, coords, disparity, sampled } = scratch;
    taps.build(h, w, rows.clone(), flow.dx_left, flow.dy_left);
    coords.resize(d * band, 0.0);
    for (di, plane_coords) in coords.chunks_exact_mut(band).enumerate() {
        for (row, out) in rows.clone().zip(plane_coords.chunks_exact_mut(w)) {
            let left = &flow.dx_left[row * w..][..w];
            let right = &flow.dx_right[row * w..][..w];
            // Eq. 2: Δx^R is read at the matching right-image column w - d, clamped to 0.
            let clamped = di.min(w);
            let (edge, rest) = out.split_at_mut(clamped);
            for (o, &l) in edge.iter_mut().zip(&left[..clamped]) {
                *o = di as f32 + l - right[0];
            }
            for ((o, &l), &r) in rest.iter_mut().zip(&left[clamped..]).zip(right) {
                *o = di as f32 + l - r;
            }
        }
    }
    // Outputs far larger than the caches go out with streaming stores (no read of each line
    // before it is written: a third of the memory traffic); smaller ones stay in cache for the
    // next operator.
    let stream = volumes.len() * 4 >= STREAM_BYTES;
    let phase = (out_band(0, 0).as_ptr() as usize / 4) % 16;
    disparity.build(coords, d, band, phase);
    sampled.resize((d + 2) * band, 0.0);
    sampled[d * band..].fill(0.0);
    for (ci, volume) in volumes.chunks_exact(d * plane).enumerate() {
        // Eq. 3 in space: every disparity plane sampled at the band's taps.
        // SAFETY: `sampled` is this task's.
        unsafe { taps.sample_planes(volume, DisjointOut::new(&mut sampled[..d * band]), 0, band) };
        // Eq. 3 along disparity.
        for di in 0..d {
            disparity.lerp(di, sampled, out_band(ci, di), stream);
        }
    }
    if stream {
        store_fence();
    }
}

/// Output size from which the warped volume is written with streaming stores.
const STREAM_BYTES: usize = 64 << 20;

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
        let shape = [2, 3, 5, 4, 70]; // W = 70: full and partial 16-pixel groups per row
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
