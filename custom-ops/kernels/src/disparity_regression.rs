use crate::entropy::{Z_MIN, exp_le0};
use crate::parallel::{for_each_task, row_bands};
use crate::{DisjointOut, KernelError, check_len, element_count};

/// Output rows per task, about (`parallel::row_bands` evens the bands out over the threads).
const BAND_ROWS: usize = 8;
/// Output pixels computed side by side on the AVX2 path.
const LANES: usize = 8;

/// Disparity regression (paper Sec. 3.1, "Disparity Regression"; supplement Table B1,
/// Output2 "bilinear interpolate & regression"): the final logits `P [N,1,d,h,w]` at 1/4
/// resolution are upsampled trilinearly by 4 on every axis to `U [N,1,4d,4h,4w]` and regressed
/// with the soft argmin of Kendall et al.:
///
/// `out(n,y,x) = Σ_k k softmax_k(U(n,0,·,y,x))`, `k = 0 .. 4d-1` (disparity in pixels).
///
/// The upsampling is torch's `interpolate(mode="trilinear", align_corners=False)`: on each
/// axis of size `s`, output `o` reads inputs `i0 = floor(c)` and `i1 = min(i0 + 1, s - 1)`
/// with weights `1 - (c - i0)` and `c - i0`, `c = max(0, (o + 0.5) / 4 - 0.5)`.
///
/// The `[4d, 4h, 4w]` volume is never built: for each output row the logits are interpolated
/// to that row's `d x 4w` values (a few kB, in L1), and each pixel's `4d` upsampled logits are
/// interpolated from those on the fly, their maximum taken and the softmax accumulated as
/// `Σ k e_k / Σ e_k` with `e_k = exp(U_k - max U)`.
///
/// * `logits`: `[N,1,d,h,w]` row-major, shape `logits_shape`;
/// * `out`: `[N,4h,4w]`, overwritten.
///
/// Non-finite logits follow IEEE arithmetic as the reference does: a NaN or `+inf` among the
/// logits a pixel reads makes its disparity NaN; `d = 0` gives NaN everywhere. Errors:
/// [`KernelError::Shape`] when `logits_shape[1] != 1`, [`KernelError::BufferLength`],
/// [`KernelError::ShapeOverflow`]. The inner loop has an AVX2+FMA version, chosen at run
/// time, and a portable one; they agree to rounding (`vector_and_scalar_paths_agree`).
pub fn disparity_regression(logits: &[f32], logits_shape: [usize; 5], out: &mut [f32]) -> Result<(), KernelError> {
    run(logits, logits_shape, out, simd_available())
}

fn simd_available() -> bool {
    crate::cpu::level() >= crate::cpu::Level::Avx2
}

fn run(logits: &[f32], logits_shape: [usize; 5], out: &mut [f32], simd: bool) -> Result<(), KernelError> {
    let [n, one, d, h, w] = logits_shape;
    if one != 1 {
        return Err(KernelError::Shape {
            op: "DisparityRegression",
            input: "logits",
            expected: format!("[{n}, 1, {d}, {h}, {w}]"),
            got: crate::operators::to_i64(&logits_shape),
        });
    }
    check_len("DisparityRegression logits", element_count(&logits_shape)?, logits.len())?;
    let overflow = || KernelError::ShapeOverflow { shape: logits_shape.to_vec() };
    let (hh, ww) = (h.checked_mul(4).ok_or_else(overflow)?, w.checked_mul(4).ok_or_else(overflow)?);
    d.checked_mul(4).ok_or_else(overflow)?;
    check_len("DisparityRegression output", element_count(&[n, hh, ww])?, out.len())?;
    if n * h * w == 0 {
        return Ok(());
    }
    if d == 0 {
        // Softmax over an empty axis is undefined.
        out.fill(f32::NAN);
        return Ok(());
    }
    let (taps_d, taps_y, taps_x) = (taps(d), taps(h), taps(w));
    let volume = d * h * w;
    let bands = row_bands(hh, BAND_ROWS);
    let out = DisjointOut::new(out);
    // One task per band of output rows of one sample.
    for_each_task(n * bands.len(), |task| {
        let (ni, band) = (task / bands.len(), task % bands.len());
        let rows = bands.rows(band);
        // SAFETY: these output rows of sample `ni` are this task's band and no other's.
        let o = unsafe { out.slice((ni * hh + rows.start) * ww, rows.len() * ww) };
        let planes = Planes { logits: &logits[ni * volume..][..volume], d, h, w };
        regress_rows(planes, &taps_d, &taps_y[rows], &taps_x, o, simd);
    });
    Ok(())
}

/// One output index's two source indices and weights on one axis (see [`disparity_regression`]).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Tap {
    i0: usize,
    i1: usize,
    l0: f32,
    l1: f32,
}

/// The taps of the `4 s` outputs of an axis of `s >= 1` inputs, computed as torch does (the
/// coordinates are multiples of 1/8, exact in f32).
fn taps(s: usize) -> Vec<Tap> {
    (0..4 * s)
        .map(|o| {
            let c = (0.25f32 * (o as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (c as usize).min(s - 1);
            let i1 = if i0 + 1 < s { i0 + 1 } else { i0 };
            let l1 = c - i0 as f32;
            Tap { i0, i1, l0: 1.0 - l1, l1 }
        })
        .collect()
}

/// One sample's logits, `[d, h, w]`.
#[derive(Clone, Copy)]
struct Planes<'a> {
    logits: &'a [f32],
    d: usize,
    h: usize,
    w: usize,
}

/// Output rows `taps_y` (`out`: those rows, `4w` each) of one sample.
fn regress_rows(p: Planes<'_>, taps_d: &[Tap], taps_y: &[Tap], taps_x: &[Tap], out: &mut [f32], simd: bool) {
    let Planes { logits, d, h, w } = p;
    let ww = 4 * w;
    // Row stride of `cols`, a whole number of vectors; the padding lanes stay 0 (finite,
    // computed and dropped).
    let stride = ww.div_ceil(LANES) * LANES;
    let mut rows = vec![0.0f32; d * w];
    let mut cols = vec![0.0f32; d * stride];
    let mut upsampled = vec![0.0f32; taps_d.len() * LANES];
    for (ty, out_row) in taps_y.iter().zip(out.chunks_exact_mut(ww)) {
        // The row interpolated vertically, then horizontally: `cols[j][x]` is level j's logit
        // at output pixel x of this row.
        for j in 0..d {
            let (a, b) = (&logits[(j * h + ty.i0) * w..][..w], &logits[(j * h + ty.i1) * w..][..w]);
            for ((r, &a), &b) in rows[j * w..][..w].iter_mut().zip(a).zip(b) {
                *r = ty.l0 * a + ty.l1 * b;
            }
            let r = &rows[j * w..][..w];
            for (c, tx) in cols[j * stride..][..ww].iter_mut().zip(taps_x) {
                *c = tx.l0 * r[tx.i0] + tx.l1 * r[tx.i1];
            }
        }
        #[cfg(target_arch = "x86_64")]
        if simd {
            for x in (0..ww).step_by(LANES) {
                let mut disp = [0.0f32; LANES];
                // SAFETY: AVX2 and FMA are present (`simd`); `cols` has `d` rows of `stride`
                // values, so lanes `x .. x + 8` of every level are in it.
                unsafe { soft_argmin_avx2(&cols, stride, x, taps_d, &mut upsampled, &mut disp) };
                let len = LANES.min(ww - x);
                out_row[x..x + len].copy_from_slice(&disp[..len]);
            }
            continue;
        }
        let _ = simd;
        for (x, o) in out_row.iter_mut().enumerate() {
            *o = soft_argmin_scalar(&cols, stride, x, taps_d, &mut upsampled);
        }
    }
}

/// The regression of output pixel `x` of the current row (portable path, and the reference of
/// the AVX2 one).
fn soft_argmin_scalar(cols: &[f32], stride: usize, x: usize, taps_d: &[Tap], upsampled: &mut [f32]) -> f32 {
    let mut max = f32::NEG_INFINITY;
    for (u, t) in upsampled.iter_mut().zip(taps_d) {
        *u = t.l0 * cols[t.i0 * stride + x] + t.l1 * cols[t.i1 * stride + x];
        // `f32::max` ignores NaN; a NaN still reaches the sums below and poisons the pixel.
        max = max.max(*u);
    }
    let (mut s, mut sd) = (0.0f32, 0.0f32);
    for (k, &u) in upsampled[..taps_d.len()].iter().enumerate() {
        let z = u - max;
        // Comparison (not `max`) so that NaN stays NaN.
        let e = exp_le0(if z < Z_MIN { Z_MIN } else { z });
        s += e;
        sd += k as f32 * e;
    }
    sd / s
}

/// [`soft_argmin_scalar`] for output pixels `x .. x + 8` into `disp`; `upsampled` holds `8`
/// values per disparity. Fused multiply-adds: the bits differ from the scalar path's by rounding.
///
/// # Safety
/// AVX2 and FMA must be present, and lanes `x .. x + 8` of every level's row of `cols` in it.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn soft_argmin_avx2(
    cols: &[f32],
    stride: usize,
    x: usize,
    taps_d: &[Tap],
    upsampled: &mut [f32],
    disp: &mut [f32; LANES],
) {
    use std::arch::x86_64::*;
    assert!(upsampled.len() >= taps_d.len() * LANES);
    let at = |level: usize| {
        assert!(level * stride + x + LANES <= cols.len());
        cols.as_ptr().wrapping_add(level * stride + x)
    };
    // SAFETY: (the whole block) every load reads 8 values checked to be in `cols` (`at`) or in
    // `upsampled` (asserted), every store writes into `upsampled` or `disp`.
    unsafe {
        let mut max = _mm256_set1_ps(f32::NEG_INFINITY);
        for (k, t) in taps_d.iter().enumerate() {
            let u = _mm256_fmadd_ps(
                _mm256_set1_ps(t.l0),
                _mm256_loadu_ps(at(t.i0)),
                _mm256_mul_ps(_mm256_set1_ps(t.l1), _mm256_loadu_ps(at(t.i1))),
            );
            _mm256_storeu_ps(upsampled.as_mut_ptr().add(k * LANES), u);
            // max(u, m) keeps m when u is NaN, as f32::max does.
            max = _mm256_max_ps(u, max);
        }
        let z_min = _mm256_set1_ps(Z_MIN);
        let (mut s, mut sd) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        for k in 0..taps_d.len() {
            let z = _mm256_sub_ps(_mm256_loadu_ps(upsampled.as_ptr().add(k * LANES)), max);
            // max(Z_MIN, z) is z when z is NaN: NaN stays NaN.
            let e = crate::entropy::avx2::exp_le0_avx2(_mm256_max_ps(z_min, z));
            s = _mm256_add_ps(s, e);
            sd = _mm256_fmadd_ps(_mm256_set1_ps(k as f32), e, sd);
        }
        _mm256_storeu_ps(disp.as_mut_ptr(), _mm256_div_ps(sd, s));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (*seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    }

    /// Trilinear upsampling and soft argmin in f64, straight from the definition: each output
    /// voxel's eight corners, then the softmax over the whole column.
    fn reference(logits: &[f32], [n, _, d, h, w]: [usize; 5]) -> Vec<f64> {
        let src = |o: usize, s: usize| {
            let c = ((o as f64 + 0.5) / 4.0 - 0.5).max(0.0);
            let i0 = (c.floor() as usize).min(s - 1);
            (i0, (i0 + 1).min(s - 1), c - i0 as f64)
        };
        let at = |ni: usize, j: usize, y: usize, x: usize| logits[((ni * d + j) * h + y) * w + x] as f64;
        let mut out = vec![];
        for ni in 0..n {
            for oy in 0..4 * h {
                for ox in 0..4 * w {
                    let (y0, y1, ly) = src(oy, h);
                    let (x0, x1, lx) = src(ox, w);
                    let col: Vec<f64> = (0..4 * d)
                        .map(|k| {
                            let (j0, j1, lj) = src(k, d);
                            let mut v = 0.0;
                            for (j, wj) in [(j0, 1.0 - lj), (j1, lj)] {
                                for (y, wy) in [(y0, 1.0 - ly), (y1, ly)] {
                                    for (x, wx) in [(x0, 1.0 - lx), (x1, lx)] {
                                        v += wj * wy * wx * at(ni, j, y, x);
                                    }
                                }
                            }
                            v
                        })
                        .collect();
                    let m = col.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = col.iter().map(|v| (v - m).exp()).collect();
                    let s: f64 = e.iter().sum();
                    out.push(e.iter().enumerate().map(|(k, e)| k as f64 * e).sum::<f64>() / s);
                }
            }
        }
        out
    }

    fn random(len: usize, scale: f32, seed: u64) -> Vec<f32> {
        let mut seed = seed;
        (0..len).map(|_| lcg(&mut seed) * scale).collect()
    }

    fn both_paths(logits: &[f32], shape: [usize; 5]) -> Vec<Vec<f32>> {
        let len = shape[0] * 16 * shape[3] * shape[4];
        let mut paths = vec![];
        for simd in [false, simd_available()] {
            let mut out = vec![0.0; len];
            run(logits, shape, &mut out, simd).unwrap();
            paths.push(out);
        }
        paths
    }

    #[test]
    fn matches_f64_reference() {
        // w = 5: rows of 20 pixels, a 4-lane tail on the vector path; n = 2; peaky and flat
        // logits.
        for (shape, scale) in [([2, 1, 3, 4, 5], 4.0), ([1, 1, 12, 3, 7], 40.0), ([1, 1, 1, 2, 2], 3.0)] {
            let logits = random(shape.iter().product(), scale, 7 + shape[2] as u64);
            let want = reference(&logits, shape);
            for got in both_paths(&logits, shape) {
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    assert!((*g as f64 - w).abs() < 2e-5 * shape[2] as f64, "{shape:?} pixel {i}: {g} vs {w}");
                }
            }
        }
    }

    #[test]
    #[cfg_attr(not(tes_host_avx2), ignore = "not run: this CPU has no AVX2 + FMA")]
    fn vector_and_scalar_paths_agree() {
        // 12 levels, 300 output pixels per row (a 4-lane tail), NaN and +-inf logits. (Huge
        // finite logits are left out: there the rounding of the interpolation, which differs
        // between the paths, decides which disparity wins.)
        let shape = [1, 1, 12, 2, 75];
        let mut logits = random(shape.iter().product(), 60.0, 3);
        for (k, v) in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY].into_iter().enumerate() {
            logits[(5 * 2 + 1) * 75 + 10 * k + 3] = v;
        }
        let paths = both_paths(&logits, shape);
        let nans = paths[0].iter().filter(|v| v.is_nan()).count();
        assert!(nans > 0 && nans < paths[0].len() / 4, "{nans} NaN pixels");
        for (i, (a, b)) in paths[0].iter().zip(&paths[1]).enumerate() {
            assert!((a - b).abs() <= 2e-5 || (a.is_nan() && b.is_nan()), "pixel {i}: {a} vs {b}");
        }
    }

    #[test]
    fn hand_computed_cases() {
        // Flat logits: uniform over 4d disparities, mean (4d - 1) / 2.
        for paths in both_paths(&[2.5; 3 * 2 * 2], [1, 1, 3, 2, 2]) {
            assert!(paths.iter().all(|&v| (v - 5.5).abs() < 1e-5), "{paths:?}");
        }
        // One level far above the others everywhere: the upsampled column peaks equally at
        // 4j + 1 and 4j + 2 (weights 7/8 on level j), so the disparity is 4j + 1.5; at j = 0
        // the clamped coordinates put weight 1 on level 0 at k = 0 and 1: disparity 0.5.
        for (j, want) in [(0, 0.5), (1, 5.5), (2, 9.5)] {
            let mut logits = vec![0.0; 4 * 3];
            logits[j * 3..][..3].fill(1000.0);
            for paths in both_paths(&logits, [1, 1, 4, 1, 3]) {
                assert!(paths.iter().all(|&v| (v - want).abs() < 1e-4), "level {j}: {paths:?}");
            }
        }
    }

    #[test]
    fn taps_match_the_definition() {
        let t = taps(3);
        assert_eq!(t.len(), 12);
        assert_eq!(t[0], Tap { i0: 0, i1: 1, l0: 1.0, l1: 0.0 });
        assert_eq!(t[2], Tap { i0: 0, i1: 1, l0: 0.875, l1: 0.125 });
        assert_eq!(t[5], Tap { i0: 0, i1: 1, l0: 0.125, l1: 0.875 });
        assert_eq!(t[11], Tap { i0: 2, i1: 2, l0: 0.625, l1: 0.375 });
        assert_eq!(taps(1), vec![Tap { i0: 0, i1: 0, l0: 1.0, l1: 0.0 }, Tap { i0: 0, i1: 0, l0: 1.0, l1: 0.0 },
            Tap { i0: 0, i1: 0, l0: 0.875, l1: 0.125 }, Tap { i0: 0, i1: 0, l0: 0.625, l1: 0.375 }]);
    }

    #[test]
    fn empty_axes_and_errors() {
        let mut out = vec![1.0; 16];
        disparity_regression(&[], [1, 1, 0, 1, 1], &mut out).unwrap();
        assert!(out.iter().all(|v| v.is_nan()));
        disparity_regression(&[], [1, 1, 3, 0, 2], &mut []).unwrap();
        let e = disparity_regression(&[0.0; 8], [1, 2, 1, 2, 2], &mut out);
        assert!(matches!(e, Err(KernelError::Shape { op: "DisparityRegression", .. })));
        let e = disparity_regression(&[0.0; 7], [1, 1, 2, 2, 2], &mut vec![0.0; 64]);
        assert!(matches!(e, Err(KernelError::BufferLength { name: "DisparityRegression logits", .. })));
        let e = disparity_regression(&[0.0; 8], [1, 1, 2, 2, 2], &mut vec![0.0; 63]);
        assert!(matches!(e, Err(KernelError::BufferLength { name: "DisparityRegression output", .. })));
        let e = disparity_regression(&[], [1, 1, 1, usize::MAX / 2, 1], &mut []);
        assert!(matches!(e, Err(KernelError::ShapeOverflow { .. }) | Err(KernelError::BufferLength { .. })));
    }

    #[test]
    fn bands_on_several_threads_match_one_thread() {
        let shape = [2, 1, 12, 9, 11];
        let logits = random(shape.iter().product(), 20.0, 99);
        let mut one = vec![0.0; 2 * 36 * 44];
        rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| {
            disparity_regression(&logits, shape, &mut one).unwrap()
        });
        let mut three = vec![0.0; one.len()];
        rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap().install(|| {
            disparity_regression(&logits, shape, &mut three).unwrap()
        });
        assert_eq!(one, three);
    }
}
