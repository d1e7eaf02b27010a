//! Entropy map (Eq. 4): the portable path here; the AVX-512 one in `avx512.rs`; `avx2.rs`
//! holds the AVX2 exponential of the disparity regression's vector path.

use crate::parallel::for_each_task;
use crate::{DisjointOut, KernelError, check_len, element_count};

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;

/// Pixels whose softmax statistics are accumulated together (stack arrays, vectorised loops).
const BLOCK: usize = 256;

/// Logits further than this below the column maximum have `p < e^-88`, i.e. `p log p` below
/// f32 resolution of any entropy; clamping there keeps `-inf` logits (`p = 0`, `0 log 0 = 0`) and
/// overflowing differences finite.
pub(crate) const Z_MIN: f32 = -88.0;

/// Entropy map (paper Eq. 4): `E(n,h,w) = -Σ_d p_d log p_d` with `p = softmax_d(logits(n,0,·,h,w))`.
///
/// Computed with log-softmax: with `z_d = l_d - max_d l_d`, `s = Σ e^{z_d}` and
/// `t = Σ z_d e^{z_d}`, `E = log s - t / s`, finite for any finite logits.
///
/// * `logits`: `[N,1,D,H,W]` row-major, shape `logits_shape`;
/// * `out`: `[N,1,H,W]`, overwritten.
///
/// A `-inf` logit is a zero probability (contributes 0); a NaN or `+inf` logit makes its
/// pixel's entropy NaN. Errors: [`KernelError::Shape`] when `logits_shape[1] != 1`,
/// [`KernelError::BufferLength`].
pub fn entropy(logits: &[f32], logits_shape: [usize; 5], out: &mut [f32]) -> Result<(), KernelError> {
    let [n, one, d, h, w] = logits_shape;
    if one != 1 {
        return Err(KernelError::Shape {
            op: "Entropy",
            input: "logits",
            expected: format!("[{n}, 1, {d}, {h}, {w}]"),
            got: crate::operators::to_i64(&logits_shape),
        });
    }
    let total = element_count(&logits_shape)?;
    check_len("Entropy logits", total, logits.len())?;
    check_len("Entropy output", element_count(&[n, 1, h, w])?, out.len())?;
    if n * h * w == 0 {
        return Ok(());
    }
    let plane = h * w;
    if d == 0 {
        // Softmax over an empty axis is undefined.
        out.fill(f32::NAN);
        return Ok(());
    }
    // One task per block of pixels of one sample.
    let blocks = plane.div_ceil(BLOCK);
    let out = DisjointOut::new(out);
    for_each_task(n * blocks, |task| {
        let (ni, start) = (task / blocks, task % blocks * BLOCK);
        let len = BLOCK.min(plane - start);
        // SAFETY: these pixels of sample `ni` are this task's block and no other's.
        let out_block = unsafe { out.slice(ni * plane + start, len) };
        entropy_block(&logits[ni * d * plane..][..d * plane], d, plane, start, out_block);
    });
    Ok(())
}

/// Entropy of pixels `start .. start + out.len()` of one `[D, H*W]` logit volume.
fn entropy_block(volume: &[f32], d: usize, plane: usize, start: usize, out: &mut [f32]) {
    assert!(out.len() <= BLOCK && (d - 1) * plane + start + out.len() <= volume.len());
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::level() >= crate::cpu::Level::Avx512 {
        // SAFETY: AVX-512F is present; every plane's pixels `start .. start + len` are in
        // `volume` (asserted above).
        return unsafe { avx512::entropy_block_avx512(volume, d, plane, start, out) };
    }
    entropy_block_scalar(volume, d, plane, start, out);
}

/// The portable path, and the reference of the AVX-512 one (which agrees to rounding:
/// `vector_and_scalar_paths_agree`).
fn entropy_block_scalar(volume: &[f32], d: usize, plane: usize, start: usize, out: &mut [f32]) {
    let len = out.len();
    let mut max = [f32::NEG_INFINITY; BLOCK];
    let mut s = [0.0f32; BLOCK];
    let mut t = [0.0f32; BLOCK];
    let (max, s, t) = (&mut max[..len], &mut s[..len], &mut t[..len]);
    // `f32::max` ignores NaN; a NaN logit still reaches `t` below and poisons that pixel.
    for di in 0..d {
        let l = &volume[di * plane + start..][..len];
        for (m, &v) in max.iter_mut().zip(l) {
            *m = m.max(v);
        }
    }
    for di in 0..d {
        let l = &volume[di * plane + start..][..len];
        for (((&v, &m), s), t) in l.iter().zip(max.iter()).zip(s.iter_mut()).zip(t.iter_mut()) {
            let z = v - m;
            // Comparison (not `max`) so that NaN stays NaN.
            let z = if z < Z_MIN { Z_MIN } else { z };
            let e = exp_le0(z);
            *s += e;
            *t += z * e;
        }
    }
    for ((o, &s), &t) in out.iter_mut().zip(s.iter()).zip(t.iter()) {
        *o = s.ln() - t / s;
    }
}

/// Adding 1.5 * 2^23 rounds to an integer, which then sits in the low mantissa bits.
const ROUND: f32 = 12_582_912.0;
/// ln 2 in two parts (Cephes), so that `k ln 2` is exact enough for the reduction.
#[allow(clippy::excessive_precision)]
const LN2_HI: f32 = 0.693_359_375;
const LN2_LO: f32 = -2.121_944_4e-4;
/// Cephes' `expf` polynomial, highest degree first (its published digits).
#[allow(clippy::excessive_precision)]
const EXP_POLY: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 5.000_000_1e-1];

/// `e^x` for `x` in `[-88, 0]` (or NaN, which gives NaN), to about 1 ulp: Cephes' `expf`
/// range reduction and polynomial, written branch-free so the loop above vectorises.
#[inline(always)]
pub(crate) fn exp_le0(x: f32) -> f32 {
    let kr = x * std::f32::consts::LOG2_E + ROUND;
    let k = kr - ROUND;
    let ki = (kr.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let r = x - k * LN2_HI - k * LN2_LO;
    let mut p = EXP_POLY[0];
    for &coef in &EXP_POLY[1..] {
        p = p * r + coef;
    }
    let p = p * r * r + r + 1.0;
    // k >= -127 here, so the biased exponent is in [0, 127]; 0 gives a scale of 0 (e^-88 ~ 0).
    let scale = f32::from_bits((ki.wrapping_add(127).clamp(0, 255) as u32) << 23);
    p * scale
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(col: &[f64]) -> f64 {
        let m = col.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let s: f64 = col.iter().map(|v| (v - m).exp()).sum();
        col.iter()
            .map(|v| {
                let lp = v - m - s.ln();
                -lp.exp() * lp
            })
            .sum()
    }

    #[test]
    fn exp_is_accurate() {
        let mut x = -88.0f32;
        while x <= 0.0 {
            let want = (x as f64).exp();
            let got = exp_le0(x) as f64;
            assert!((got - want).abs() <= 4e-7 * want + 1e-38, "{x}: {got} vs {want}");
            x += 0.0137;
        }
        assert_eq!(exp_le0(0.0), 1.0);
        assert!(exp_le0(f32::NAN).is_nan());
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    #[cfg_attr(not(tes_host_avx512), ignore = "not run: this CPU has no AVX-512")]
    fn vector_exp_and_ln_are_accurate() {
        assert!(crate::cpu::level() >= crate::cpu::Level::Avx512, "built on a CPU with AVX-512: rebuild");
        use std::arch::x86_64::*;
        let lanes = |f: &dyn Fn(__m512) -> __m512, x: [f32; 16]| {
            let mut out = [0.0f32; 16];
            // SAFETY: AVX-512F is present; `x` and `out` hold 16 values.
            unsafe { _mm512_storeu_ps(out.as_mut_ptr(), f(_mm512_loadu_ps(x.as_ptr()))) };
            out
        };
        // SAFETY: AVX-512F is present.
        let exp = |v| unsafe { avx512::exp_le0_avx512(v) };
        // SAFETY: AVX-512F is present.
        let ln = |v| unsafe { avx512::ln_avx512(v) };
        for i in 0..400 {
            let x: [f32; 16] = std::array::from_fn(|j| -88.0 * ((i * 16 + j) as f32 / 6400.0));
            for (x, e) in x.iter().zip(lanes(&exp, x)) {
                let want = (*x as f64).exp();
                assert!((e as f64 - want).abs() <= 4e-7 * want + 1e-38, "exp {x}: {e} vs {want}");
            }
            // s in [1, D] in the kernel; wider here.
            let s: [f32; 16] = std::array::from_fn(|j| 1.0 + 0.37 * (i * 16 + j) as f32);
            for (s, l) in s.iter().zip(lanes(&ln, s)) {
                assert!((l as f64 - (*s as f64).ln()).abs() <= 3e-7 * (*s as f64).ln().max(1.0), "ln {s}: {l}");
            }
        }
        assert!(lanes(&ln, [f32::NAN; 16])[0].is_nan() && lanes(&exp, [f32::NAN; 16])[0].is_nan());
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    #[cfg_attr(not(tes_host_avx2), ignore = "not run: this CPU has no AVX2 + FMA")]
    fn avx2_exp_is_accurate() {
        assert!(crate::cpu::level() >= crate::cpu::Level::Avx2, "built on a CPU with AVX2: rebuild");
        use std::arch::x86_64::*;
        for i in 0..800 {
            let x: [f32; 8] = std::array::from_fn(|j| -88.0 * ((i * 8 + j) as f32 / 6400.0));
            let mut e = [0.0f32; 8];
            // SAFETY: AVX2 and FMA are present; `x` and `e` hold 8 values.
            unsafe { _mm256_storeu_ps(e.as_mut_ptr(), avx2::exp_le0_avx2(_mm256_loadu_ps(x.as_ptr()))) };
            for (x, e) in x.iter().zip(e) {
                let want = (*x as f64).exp();
                assert!((e as f64 - want).abs() <= 4e-7 * want + 1e-38, "exp {x}: {e} vs {want}");
            }
        }
        let mut e = [0.0f32; 8];
        // SAFETY: as above.
        unsafe { _mm256_storeu_ps(e.as_mut_ptr(), avx2::exp_le0_avx2(_mm256_set1_ps(f32::NAN))) };
        assert!(e.iter().all(|v| v.is_nan()));
    }

    #[test]
    fn matches_f64_reference() {
        // N=2, D=7, H=3, W=100 (W*H not a multiple of BLOCK).
        let (n, d, h, w) = (2, 7, 3, 100);
        let mut seed = 11u64;
        let logits: Vec<f32> = (0..n * d * h * w)
            .map(|_| {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
                ((seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 20.0
            })
            .collect();
        let mut out = vec![0.0; n * h * w];
        entropy(&logits, [n, 1, d, h, w], &mut out).unwrap();
        for ni in 0..n {
            for p in 0..h * w {
                let col: Vec<f64> = (0..d).map(|di| logits[(ni * d + di) * h * w + p] as f64).collect();
                let want = reference(&col);
                assert!((out[ni * h * w + p] as f64 - want).abs() < 2e-6, "{} vs {want}", out[ni * h * w + p]);
            }
        }
    }

    #[test]
    // Entropy's only vector path is AVX-512's: elsewhere `entropy` is the scalar path itself.
    #[cfg_attr(not(tes_host_avx512), ignore = "not run: this CPU has no AVX-512")]
    fn vector_and_scalar_paths_agree() {
        // 300 pixels (a full 256 block, then 44: a 16-lane tail of 12), D = 9, with -inf, NaN,
        // +inf and huge logits in a few columns.
        let (d, plane) = (9, 300);
        let mut seed = 5u64;
        let mut logits: Vec<f32> = (0..d * plane)
            .map(|_| {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
                ((seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 60.0
            })
            .collect();
        for (k, v) in [f32::NEG_INFINITY, f32::NAN, f32::INFINITY, f32::MAX, -f32::MAX].into_iter().enumerate() {
            logits[3 * plane + 7 * k + 1] = v;
            logits[260 + k] = v;
        }
        let mut fast = vec![0.0; plane];
        entropy(&logits, [1, 1, d, 1, plane], &mut fast).unwrap();
        let mut slow = vec![0.0; plane];
        for (b, o) in slow.chunks_mut(BLOCK).enumerate() {
            entropy_block_scalar(&logits, d, plane, b * BLOCK, o);
        }
        for (k, (f, s)) in fast.iter().zip(&slow).enumerate() {
            assert!((f - s).abs() <= 1e-6 || (f.is_nan() && s.is_nan()), "pixel {k}: {f} vs {s}");
        }
    }

    #[test]
    fn hand_computed_cases() {
        // Uniform over 4 -> log 4; one-hot-ish (huge gap) -> 0; D = 1 -> 0.
        let mut out = [0.0; 1];
        entropy(&[3.0; 4], [1, 1, 4, 1, 1], &mut out).unwrap();
        assert!((out[0] - 4f32.ln()).abs() < 1e-6);
        entropy(&[1e30, -1e30, 0.0], [1, 1, 3, 1, 1], &mut out).unwrap();
        assert!(out[0].abs() < 1e-6);
        entropy(&[5.0], [1, 1, 1, 1, 1], &mut out).unwrap();
        assert_eq!(out[0], 0.0);
        // Extreme finite range: still finite (the difference overflows to -inf and is clamped).
        entropy(&[f32::MAX, -f32::MAX], [1, 1, 2, 1, 1], &mut out).unwrap();
        assert!(out[0].is_finite() && out[0].abs() < 1e-6);
        // -inf is a zero probability: two equal logits and one -inf -> log 2.
        entropy(&[1.0, f32::NEG_INFINITY, 1.0], [1, 1, 3, 1, 1], &mut out).unwrap();
        assert!((out[0] - 2f32.ln()).abs() < 1e-6);
        entropy(&[1.0, f32::NAN, 1.0], [1, 1, 3, 1, 1], &mut out).unwrap();
        assert!(out[0].is_nan());
        entropy(&[1.0, f32::INFINITY, 1.0], [1, 1, 3, 1, 1], &mut out).unwrap();
        assert!(out[0].is_nan());
    }

    #[test]
    fn shape_errors() {
        let mut out = [0.0; 4];
        assert!(matches!(entropy(&[0.0; 16], [1, 2, 2, 2, 2], &mut out), Err(KernelError::Shape { .. })));
        assert!(matches!(entropy(&[0.0; 15], [1, 1, 4, 2, 2], &mut out), Err(KernelError::BufferLength { .. })));
        assert!(matches!(entropy(&[0.0; 16], [1, 1, 4, 2, 2], &mut out[..3]), Err(KernelError::BufferLength { .. })));
    }
}
