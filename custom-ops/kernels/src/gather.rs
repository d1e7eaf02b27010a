//! Bilinear taps and the gathers the two warps share (Eq. 1 and the spatial part of Eq. 3).

/// Bilinear taps of one sample point in an `h x w` plane: four in-plane indices and their
/// weights. Integer coordinates are pixel centres; a neighbour outside the plane gets weight 0
/// (and index 0, any valid index), so a gather needs no branch.
#[derive(Clone, Copy)]
pub(crate) struct Taps {
    idx: [u32; 4],
    wt: [f32; 4],
}

impl Taps {
    /// Taps of the point `(sx, sy)`; `h * w` must fit [`MAX_PLANE`]. A NaN or infinite
    /// coordinate fails the range test and gives all-zero weights, so the integer conversions
    /// only ever see values in `(-1, w)` / `(-1, h)`.
    #[inline(always)]
    pub(crate) fn new(h: usize, w: usize, sx: f32, sy: f32) -> Taps {
        let mut t = Taps {
            idx: [0; 4],
            wt: [0.0; 4],
        };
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
                t.idx[k] = (y as usize * w + x as usize) as u32; // < h * w <= MAX_PLANE
                t.wt[k] = wt;
            }
        }
        t
    }
}

/// Largest plane (`H * W`) the gathers index: their indices are 32-bit, as AVX2's are.
pub(crate) const MAX_PLANE: usize = i32::MAX as usize;

/// The taps of a run of pixels, as structure of arrays, so that eight are gathered at once.
#[derive(Default)]
pub(crate) struct TapRun {
    idx: [Vec<u32>; 4],
    wt: [Vec<f32>; 4],
    /// `h * w` of the plane the taps index.
    plane: usize,
}

impl TapRun {
    /// Empties the run, for taps into an `h x w` plane.
    pub(crate) fn reset(&mut self, h: usize, w: usize) {
        self.idx.iter_mut().for_each(Vec::clear);
        self.wt.iter_mut().for_each(Vec::clear);
        self.plane = h * w;
    }

    pub(crate) fn push(&mut self, t: Taps) {
        for k in 0..4 {
            self.idx[k].push(t.idx[k]);
            self.wt[k].push(t.wt[k]);
        }
    }

    /// `out[k]` = the bilinear sample of `plane` at the run's taps `k` (`out` as long as the run).
    pub(crate) fn sample(&self, plane: &[f32], out: &mut [f32]) {
        assert!(
            plane.len() == self.plane && self.plane <= MAX_PLANE && out.len() == self.idx[0].len()
        );
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present; every index is below `self.plane` (`Taps::new`), which is
            // the plane's length and fits i32 (checked above); `out` is as long as the run.
            return unsafe { self.sample_avx2(plane, out) };
        }
        for (k, o) in out.iter_mut().enumerate() {
            *o = self.sample_one(plane, k);
        }
    }

    /// Same sums in the same order as the AVX2 lanes, so both give the same bits.
    #[inline(always)]
    fn sample_one(&self, plane: &[f32], k: usize) -> f32 {
        let v = |j: usize| plane[self.idx[j][k] as usize] * self.wt[j][k];
        v(0) + v(1) + v(2) + v(3)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn sample_avx2(&self, plane: &[f32], out: &mut [f32]) {
        use std::arch::x86_64::*;
        let n = out.len();
        let mut k = 0;
        while k + 8 <= n {
            // SAFETY (whole block): k + 8 <= n = every array's length; the gathered indices are
            // in the plane (the caller's contract).
            unsafe {
                let tap = |j: usize| {
                    let i = _mm256_loadu_si256(self.idx[j].as_ptr().add(k).cast());
                    _mm256_mul_ps(
                        _mm256_i32gather_ps::<4>(plane.as_ptr(), i),
                        _mm256_loadu_ps(self.wt[j].as_ptr().add(k)),
                    )
                };
                let s = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(tap(0), tap(1)), tap(2)), tap(3));
                _mm256_storeu_ps(out.as_mut_ptr().add(k), s);
            }
            k += 8;
        }
        for (k, o) in out.iter_mut().enumerate().skip(k) {
            *o = self.sample_one(plane, k);
        }
    }
}

/// A run of linear interpolations between gathered values (Eq. 3 along disparity): entry `k` is
/// `a (1 - f) + b f` with `a = values[lo[k]]`, `b = values[lo[k] + upper]`, `f = frac[k]`. The
/// largest index is kept as entries are pushed, so every use checks its bounds in O(1).
#[derive(Default)]
pub(crate) struct LerpRun {
    lo: Vec<u32>,
    frac: Vec<f32>,
    max_lo: usize,
}

impl LerpRun {
    pub(crate) fn reset(&mut self) {
        self.lo.clear();
        self.frac.clear();
        self.max_lo = 0;
    }

    pub(crate) fn push(&mut self, lo: u32, frac: f32) {
        self.lo.push(lo);
        self.frac.push(frac);
        self.max_lo = self.max_lo.max(lo as usize);
    }

    /// Entries `range` of the run, interpolated between `values` and `values[upper..]`, into
    /// `out` (as long as `range`).
    pub(crate) fn lerp(&self, range: std::ops::Range<usize>, values: &[f32], upper: usize, out: &mut [f32]) {
        let (lo, frac) = (&self.lo[range.clone()], &self.frac[range]);
        assert!(out.len() == lo.len() && values.len() <= MAX_PLANE);
        assert!(lo.is_empty() || self.max_lo + upper < values.len(), "LerpRun: index out of range");
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present; every index and index + upper is in `values` (checked
            // above against the run's largest index), whose length fits i32.
            return unsafe { lerp_avx2(values, lo, upper, frac, out) };
        }
        for ((o, &i), &f) in out.iter_mut().zip(lo).zip(frac) {
            *o = lerp(values[i as usize], values[i as usize + upper], f);
        }
    }
}

#[inline(always)]
fn lerp(a: f32, b: f32, f: f32) -> f32 {
    a * (1.0 - f) + b * f
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn lerp_avx2(values: &[f32], lo: &[u32], upper: usize, frac: &[f32], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let n = out.len();
    let one = _mm256_set1_ps(1.0);
    let mut k = 0;
    while k + 8 <= n {
        // SAFETY (whole block): k + 8 <= n; indices in range (the caller's contract).
        unsafe {
            let i = _mm256_loadu_si256(lo.as_ptr().add(k).cast());
            let f = _mm256_loadu_ps(frac.as_ptr().add(k));
            let a = _mm256_i32gather_ps::<4>(values.as_ptr(), i);
            let b = _mm256_i32gather_ps::<4>(values.as_ptr().add(upper), i);
            let o = _mm256_add_ps(_mm256_mul_ps(a, _mm256_sub_ps(one, f)), _mm256_mul_ps(b, f));
            _mm256_storeu_ps(out.as_mut_ptr().add(k), o);
        }
        k += 8;
    }
    for k in k..n {
        let i = lo[k] as usize;
        out[k] = lerp(values[i], values[i + upper], frac[k]);
    }
}

/// `floor` of a finite `v` in `(-1, isize::MAX)`, without a libm call (baseline x86-64 has no
/// rounding instruction): truncate, then step down for negative fractions.
#[inline(always)]
fn floor(v: f32) -> isize {
    let t = v as isize;
    if (t as f32) > v {
        t - 1
    } else {
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(p: &[f32], h: usize, w: usize, sx: f32, sy: f32) -> f32 {
        let mut run = TapRun::default();
        run.reset(h, w);
        run.push(Taps::new(h, w, sx, sy));
        let mut out = [0.0];
        run.sample(p, &mut out);
        out[0]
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
    fn vector_and_scalar_paths_agree_bit_for_bit() {
        // 29 taps: three 8-lane blocks and a scalar tail.
        let (h, w) = (5, 7);
        let plane: Vec<f32> = (0..h * w).map(|v| (v as f32 * 0.37).sin()).collect();
        let mut run = TapRun::default();
        run.reset(h, w);
        for k in 0..29 {
            run.push(Taps::new(
                h,
                w,
                (k as f32 * 0.61) % 8.0 - 1.0,
                (k as f32 * 0.29) % 6.0 - 0.5,
            ));
        }
        let mut out = vec![0.0; 29];
        run.sample(&plane, &mut out);
        for (k, &o) in out.iter().enumerate() {
            assert_eq!(o.to_bits(), run.sample_one(&plane, k).to_bits(), "tap {k}");
        }
        let lo: Vec<u32> = (0..29).map(|k| (k * 3 % 20) as u32).collect();
        let frac: Vec<f32> = (0..29).map(|k| k as f32 / 29.0).collect();
        let mut run = LerpRun::default();
        lo.iter().zip(&frac).for_each(|(&l, &f)| run.push(l, f));
        let mut mixed = vec![0.0; 29];
        run.lerp(0..29, &plane, 7, &mut mixed);
        for k in 0..29 {
            let want = lerp(plane[lo[k] as usize], plane[lo[k] as usize + 7], frac[k]);
            assert_eq!(mixed[k].to_bits(), want.to_bits(), "lerp {k}");
        }
    }

    #[test]
    #[should_panic(expected = "out of range")]
    fn lerp_refuses_indices_past_the_values() {
        let mut run = LerpRun::default();
        run.push(2, 0.5);
        run.lerp(0..1, &[0.0; 4], 2, &mut [0.0]);
    }

    #[test]
    fn floor_matches_std() {
        for v in [
            -0.999f32,
            -0.5,
            -1e-9,
            0.0,
            1e-9,
            0.5,
            1.0,
            1.5,
            86.999,
            1e6 + 0.5,
        ] {
            assert_eq!(floor(v), v.floor() as isize, "{v}");
        }
    }
}
