//! The AVX2 (with FMA) exponential the disparity regression's vector path uses.

use super::*;

/// [`exp_le0`] on eight lanes (AVX2 and FMA, for `DisparityRegression`): the same reduction and
/// polynomial, `2^k` built in the exponent bits. `x` in `[-88, 0]` or NaN (NaN gives NaN).
#[target_feature(enable = "avx2,fma")]
pub(crate) fn exp_le0_avx2(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let c = _mm256_set1_ps;
    let round = c(ROUND);
    let kr = _mm256_fmadd_ps(x, c(std::f32::consts::LOG2_E), round);
    let k = _mm256_sub_ps(kr, round);
    // k is in the low mantissa bits of kr (as in the scalar path).
    let ki = _mm256_sub_epi32(_mm256_castps_si256(kr), _mm256_set1_epi32(ROUND.to_bits() as i32));
    let r = _mm256_fnmadd_ps(k, c(LN2_LO), _mm256_fnmadd_ps(k, c(LN2_HI), x));
    let mut p = c(EXP_POLY[0]);
    for &coef in &EXP_POLY[1..] {
        p = _mm256_fmadd_ps(p, r, c(coef));
    }
    let p = _mm256_add_ps(_mm256_fmadd_ps(_mm256_mul_ps(p, r), r, r), c(1.0));
    // k >= -127 for x >= -88: the biased exponent is in [0, 127] (0: a scale of 0).
    let biased = _mm256_max_epi32(_mm256_add_epi32(ki, _mm256_set1_epi32(127)), _mm256_setzero_si256());
    _mm256_mul_ps(p, _mm256_castsi256_ps(_mm256_slli_epi32::<23>(biased)))
}
