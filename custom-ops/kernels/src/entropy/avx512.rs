//! The AVX-512 path of the entropy: sixteen pixels a lane, with vector `exp` and `ln`.

use super::*;
use crate::gather::lane_mask;

/// [`entropy_block_scalar`] sixteen pixels at a time: the exponential is most of the work, and
/// the compiler only vectorises the scalar loop for baseline SSE2 (four lanes). Fused
/// multiply-adds shorten the exponential's dependency chain (what bounds this loop), so the bits
/// differ from the scalar path's by rounding (~1e-7 relative).
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn entropy_block_avx512(volume: &[f32], d: usize, plane: usize, start: usize, out: &mut [f32]) {
    use std::arch::x86_64::*;
    let len = out.len();
    let z_min = _mm512_set1_ps(Z_MIN);
    // CHUNKS chunks of 16 pixels side by side: independent chains for the out-of-order core
    // (each chunk's chain - max, then exp, then sums - is long against its work at small D).
    for c in (0..len).step_by(16 * CHUNKS) {
        let mask: [__mmask16; CHUNKS] = std::array::from_fn(|j| lane_mask(len.saturating_sub(c + 16 * j)));
        let at = |di: usize, j: usize| volume.as_ptr().wrapping_add(di * plane + start + c + 16 * j);
        // SAFETY: (the whole block) the masked lanes are pixels `start + c ..` of each plane, in
        // `volume` (the caller's contract); masked-off lanes are not read.
        unsafe {
            let mut m = [_mm512_set1_ps(f32::NEG_INFINITY); CHUNKS];
            for di in 0..d {
                for j in 0..CHUNKS {
                    // max(v, m) keeps m when v is NaN, as f32::max does.
                    m[j] = _mm512_max_ps(_mm512_maskz_loadu_ps(mask[j], at(di, j)), m[j]);
                }
            }
            let (mut sv, mut tv) = ([_mm512_setzero_ps(); CHUNKS], [_mm512_setzero_ps(); CHUNKS]);
            for di in 0..d {
                for j in 0..CHUNKS {
                    // This plane's line four chunks ahead: the max pass then reads from cache.
                    // One line per plane (D pages) is more streams than the hardware prefetcher
                    // follows; one chunk ahead measured too close (0.33 vs 0.28 ms at DSEC size).
                    _mm_prefetch::<_MM_HINT_T0>(at(di, j).wrapping_add(64).cast());
                    let z = _mm512_sub_ps(_mm512_maskz_loadu_ps(mask[j], at(di, j)), m[j]);
                    // max(Z_MIN, z) is z when z is NaN: NaN stays NaN.
                    let z = _mm512_max_ps(z_min, z);
                    let e = exp_le0_avx512(z);
                    sv[j] = _mm512_add_ps(sv[j], e);
                    tv[j] = _mm512_fmadd_ps(z, e, tv[j]);
                }
            }
            for j in 0..CHUNKS {
                let e = _mm512_sub_ps(ln_avx512(sv[j]), _mm512_div_ps(tv[j], sv[j]));
                _mm512_mask_storeu_ps(out.as_mut_ptr().wrapping_add(c + 16 * j), mask[j], e);
            }
        }
    }
}

/// Chunks of 16 pixels computed side by side (2 measured ~10 % faster than 1 and than 4).
const CHUNKS: usize = 2;

/// Natural logarithm of sixteen positive finite lanes (Cephes' `logf`: `s = m 2^e` with `m` in
/// `[√½, √2)`, then `ln(1+x) = x - x²/2 + x³ P(x)`), to about 1 ulp. NaN gives NaN.
#[target_feature(enable = "avx512f")]
pub(super) fn ln_avx512(s: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let c = _mm512_set1_ps;
    // e = floor(log2(s √2)), so that m = s / 2^e is in [√½, √2).
    let e = _mm512_getexp_ps(_mm512_mul_ps(s, c(std::f32::consts::SQRT_2)));
    let x = _mm512_sub_ps(_mm512_scalef_ps(s, _mm512_sub_ps(_mm512_setzero_ps(), e)), c(1.0));
    let mut p = c(LN_POLY[0]);
    for &coef in &LN_POLY[1..] {
        p = _mm512_fmadd_ps(p, x, c(coef));
    }
    let x2 = _mm512_mul_ps(x, x);
    let y = _mm512_fmadd_ps(_mm512_mul_ps(p, x), x2, _mm512_fnmadd_ps(x2, c(0.5), x));
    _mm512_fmadd_ps(e, c(std::f32::consts::LN_2), y)
}

/// Cephes' `logf` polynomial `P`, highest degree first (its published digits).
#[allow(clippy::excessive_precision)]
const LN_POLY: [f32; 9] = [
    7.037_683_6e-2,
    -1.151_461e-1,
    1.167_699_9e-1,
    -1.242_014_1e-1,
    1.424_932_3e-1,
    -1.666_805_8e-1,
    2.000_071_4e-1,
    -2.499_999_4e-1,
    3.333_333_1e-1,
];

/// [`exp_le0`] on sixteen lanes, with fused multiply-adds and `scalef` for the `2^k`.
#[target_feature(enable = "avx512f")]
pub(super) fn exp_le0_avx512(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let c = _mm512_set1_ps;
    let round = c(ROUND);
    let k = _mm512_sub_ps(_mm512_fmadd_ps(x, c(std::f32::consts::LOG2_E), round), round);
    let r = _mm512_fnmadd_ps(k, c(LN2_LO), _mm512_fnmadd_ps(k, c(LN2_HI), x));
    let mut p = c(EXP_POLY[0]);
    for &coef in &EXP_POLY[1..] {
        p = _mm512_fmadd_ps(p, r, c(coef));
    }
    let p = _mm512_add_ps(_mm512_fmadd_ps(_mm512_mul_ps(p, r), r, r), c(1.0));
    _mm512_scalef_ps(p, k)
}
