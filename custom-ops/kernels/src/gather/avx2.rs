//! The AVX2 (with FMA) paths of the gathers: eight-lane masked gathers (see the parent module).

use super::*;

impl TapRun {
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn sample_avx2(&self, plane: &[f32], out: &mut [f32]) {
        use std::arch::x86_64::*;
        let n = out.len();
        let mut k = 0;
        while k + 8 <= n {
            // SAFETY: (the whole block) k + 8 <= n = every array's length; the gathered indices are
            // in the plane (the caller's contract).
            unsafe {
                let inside = _mm256_cvtepu8_epi32(_mm_loadl_epi64(self.inside.as_ptr().add(k).cast()));
                let tap = |j: usize| {
                    let i = _mm256_loadu_si256(self.idx[j].as_ptr().add(k).cast());
                    let bit = _mm256_set1_epi32(1 << j);
                    let m = _mm256_castsi256_ps(_mm256_cmpeq_epi32(_mm256_and_si256(inside, bit), bit));
                    let v = _mm256_mask_i32gather_ps::<4>(_mm256_setzero_ps(), plane.as_ptr(), i, m);
                    (v, _mm256_loadu_ps(self.wt[j].as_ptr().add(k)))
                };
                let ((v0, w0), (v1, w1), (v2, w2), (v3, w3)) = (tap(0), tap(1), tap(2), tap(3));
                let s = _mm256_fmadd_ps(v1, w1, _mm256_mul_ps(v0, w0));
                let s = _mm256_fmadd_ps(v3, w3, _mm256_fmadd_ps(v2, w2, s));
                _mm256_storeu_ps(out.as_mut_ptr().add(k), s);
            }
            k += 8;
        }
        for (k, o) in out.iter_mut().enumerate().skip(k) {
            *o = self.sample_one(plane, k);
        }
    }
}

#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn lerp_avx2(values: &[f32], lo: &[u32], upper: usize, frac: &[f32], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let n = out.len();
    let mut k = 0;
    while k + 8 <= n {
        // SAFETY: (the whole block) k + 8 <= n; indices in range (the caller's contract).
        unsafe {
            let i = _mm256_loadu_si256(lo.as_ptr().add(k).cast());
            let f = _mm256_loadu_ps(frac.as_ptr().add(k));
            let a = _mm256_i32gather_ps::<4>(values.as_ptr(), i);
            let b = _mm256_i32gather_ps::<4>(values.as_ptr().add(upper), i);
            let o = _mm256_fmadd_ps(f, _mm256_sub_ps(b, a), a);
            _mm256_storeu_ps(out.as_mut_ptr().add(k), o);
        }
        k += 8;
    }
    for k in k..n {
        let i = lo[k] as usize;
        out[k] = lerp(values[i], values[i + upper], frac[k]);
    }
}
