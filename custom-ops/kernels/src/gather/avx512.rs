//! The AVX-512 paths of the gathers: groups of 16 entries that read their values from a few
//! rows with contiguous loads and permutes, or gather (see the parent module).

use super::*;

impl TapRun {
    /// [`Taps::new`] for sixteen consecutive pixels of the band at a time, plus each group's
    /// window: a pair window when the in-range lanes' top taps lie in one run of 32 values or
    /// in two runs of 16 (one per cluster of lanes), else a window of 3 or 4 rows of 32 values
    /// that holds them, in either case with no load lying partly outside the plane. Groups
    /// cross row ends: 16-pixel groups of whole rows left a short group at the end of each
    /// (11 groups per 162-pixel row, not 10.1). A load or window row wholly outside the plane
    /// (above row 0 or below row `h - 1`) reads values from the plane's start: every tap there
    /// is outside and masked, so the top and bottom rows need not gather.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn build_avx512(&mut self, rows: Range<usize>, fx: &[f32], fy: &[f32]) {
        use std::arch::x86_64::*;
        let (h, w) = (self.h, self.w);
        let n = rows.len() * w;
        // Every entry is written below: resizing only, a reused run's buffers are not refilled.
        self.idx.iter_mut().for_each(|v| v.resize(n, 0));
        self.wt.iter_mut().for_each(|v| v.resize(n, 0.0));
        self.inside.resize(n, 0);
        self.local.resize(n, 0);
        let iota = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        let (one, minus_one) = (_mm512_set1_ps(1.0), _mm512_set1_ps(-1.0));
        let (wf, hf) = (_mm512_set1_ps(w as f32), _mm512_set1_ps(h as f32));
        let (wi, hi) = (_mm512_set1_epi32(w as i32), _mm512_set1_epi32(h as i32));
        let (zero_i, one_i) = (_mm512_setzero_si512(), _mm512_set1_epi32(1));
        let first = rows.start * w;
        for k in (0..n).step_by(LANES) {
            let lanes = (n - k).min(LANES);
            let lm = lane_mask(lanes);
            let i = first + k;
            // SAFETY: (the whole block) lanes `lm` of pixels `i ..` are in the flow planes and
            // of entries `k ..` in the run's arrays (sized `n` above); masked-off lanes are
            // neither read nor written.
            unsafe {
                // The group's 16 consecutive pixels may continue on the next row(s).
                let (mut row, mut col) = (_mm512_set1_epi32((i / w) as i32), _mm512_add_epi32(_mm512_set1_epi32((i % w) as i32), iota));
                loop {
                    let wrap = _mm512_mask_cmpge_epi32_mask(lm, col, wi);
                    if wrap == 0 {
                        break;
                    }
                    col = _mm512_mask_sub_epi32(col, wrap, col, wi);
                    row = _mm512_mask_add_epi32(row, wrap, row, one_i);
                }
                let sx = _mm512_add_ps(_mm512_cvtepi32_ps(col), _mm512_maskz_loadu_ps(lm, fx.as_ptr().add(i)));
                let sy = _mm512_add_ps(_mm512_cvtepi32_ps(row), _mm512_maskz_loadu_ps(lm, fy.as_ptr().add(i)));
                // Taps::new's range test (NaN fails it); converting only those lanes.
                let inside = lm
                    & _mm512_cmp_ps_mask::<_CMP_GT_OQ>(sx, minus_one)
                    & _mm512_cmp_ps_mask::<_CMP_LT_OQ>(sx, wf)
                    & _mm512_cmp_ps_mask::<_CMP_GT_OQ>(sy, minus_one)
                    & _mm512_cmp_ps_mask::<_CMP_LT_OQ>(sy, hf);
                const FLOOR: i32 = _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC;
                let (x0f, y0f) = (_mm512_roundscale_ps::<FLOOR>(sx), _mm512_roundscale_ps::<FLOOR>(sy));
                let (tx, ty) = (_mm512_sub_ps(sx, x0f), _mm512_sub_ps(sy, y0f));
                let (x0, y0) = (_mm512_maskz_cvttps_epi32(inside, x0f), _mm512_maskz_cvttps_epi32(inside, y0f));
                let (x1, y1) = (_mm512_add_epi32(x0, one_i), _mm512_add_epi32(y0, one_i));
                // In range, x0 >= -1 and x0 < w, so only these bounds can fail.
                let (in_x0, in_x1) = (_mm512_cmpge_epi32_mask(x0, zero_i), _mm512_cmplt_epi32_mask(x1, wi));
                let (in_y0, in_y1) = (_mm512_cmpge_epi32_mask(y0, zero_i), _mm512_cmplt_epi32_mask(y1, hi));
                let at = [
                    inside & in_y0 & in_x0,
                    inside & in_y0 & in_x1,
                    inside & in_y1 & in_x0,
                    inside & in_y1 & in_x1,
                ];
                let (ux, uy) = (_mm512_sub_ps(one, tx), _mm512_sub_ps(one, ty));
                let wts = [_mm512_mul_ps(uy, ux), _mm512_mul_ps(uy, tx), _mm512_mul_ps(ty, ux), _mm512_mul_ps(ty, tx)];
                let i00 = _mm512_add_epi32(_mm512_mullo_epi32(y0, wi), x0);
                let i10 = _mm512_add_epi32(i00, wi);
                let idx = [i00, _mm512_add_epi32(i00, one_i), i10, _mm512_add_epi32(i10, one_i)];
                let mut bits = _mm512_setzero_si512();
                for j in 0..4 {
                    _mm512_mask_storeu_epi32(self.idx[j].as_mut_ptr().add(k).cast(), lm, _mm512_maskz_mov_epi32(at[j], idx[j]));
                    _mm512_mask_storeu_ps(self.wt[j].as_mut_ptr().add(k), lm, _mm512_maskz_mov_ps(at[j], wts[j]));
                    bits = _mm512_mask_mov_epi32(bits, at[j], _mm512_or_si512(bits, _mm512_set1_epi32(1 << j)));
                }
                _mm512_mask_cvtepi32_storeu_epi8(self.inside.as_mut_ptr().add(k).cast(), lm, bits);
                // The window of lanes `lanes`, if they have one. Lanes whose sample point is out
                // of range (or NaN) have no tap inside: they read anything, masked to 0, and the
                // window is the others'. Lane l's tap row relative to its own pixel row, less
                // the group's least, is its shift s_l: it reads window rows s_l and s_l + 1. Its
                // top-left tap's flat index less s_l rows, U_l, is its place in window row 0,
                // which starts at the least U (flat, so that a group across a row end is one
                // window). Columns x0 = -1 and x0 + 1 = w read the neighbouring row's pixel,
                // rows -1 and h stand-ins: those taps are outside and masked to 0 too.
                // Returns its rows, the lanes shifted one and two rows, where each row starts
                // and the lanes' columns in it.
                let rows_window = |lanes: u16| -> Option<(u8, [u16; 2], [u32; 4], __m512i)> {
                    let m = lanes & inside;
                    if m == 0 {
                        return None;
                    }
                    let rel = _mm512_sub_epi32(y0, row);
                    let (rel_min, rel_max) = (_mm512_mask_reduce_min_epi32(m, rel), _mm512_mask_reduce_max_epi32(m, rel));
                    let shift = _mm512_sub_epi32(rel, _mm512_set1_epi32(rel_min));
                    let u = _mm512_sub_epi32(i00, _mm512_mullo_epi32(shift, wi));
                    let (u_min, u_max) = (_mm512_mask_reduce_min_epi32(m, u), _mm512_mask_reduce_max_epi32(m, u));
                    let window_rows = (rel_max as i64 - rel_min as i64 + 2) as usize;
                    // Columns U - U_min and U - U_min + 1 index the 32 loaded.
                    if u_max as i64 - u_min as i64 >= 31 || window_rows > 4 || h * w < 32 {
                        return None;
                    }
                    let mut rows_at = [0u32; 4];
                    for (r, at) in rows_at.iter_mut().enumerate().take(window_rows) {
                        let start = u_min as i64 + (r * w) as i64;
                        if start >= 0 && start + 32 <= (h * w) as i64 {
                            *at = start as u32; // < h * w <= MAX_PLANE
                        } else if !(start + 32 <= 0 || start >= (h * w) as i64) {
                            return None; // partly in the plane: its in-plane values are needed
                        }
                        // Wholly outside: any in-plane row (row 0) stands in, masked.
                    }
                    let shifted = [
                        _mm512_mask_cmpeq_epi32_mask(m, shift, one_i),
                        _mm512_mask_cmpeq_epi32_mask(m, shift, _mm512_set1_epi32(2)),
                    ];
                    Some((window_rows as u8, shifted, rows_at, _mm512_maskz_sub_epi32(m, u, _mm512_set1_epi32(u_min))))
                };
                // The pair window of lanes `lanes`, if they have one: lane l's taps are T_l and
                // T_l + 1 (top) and those plus w (bottom), T_l its top-left tap's flat index.
                // The top taps come from two loads of 16 values, at P0 and P1, the bottom ones
                // from the same a row further: either one run of 32 (every T within 30 of the
                // least, P1 = P0 + 16), or two runs of 16 that each hold a cluster's taps (the
                // lanes within 14 of the least T, and the others within 14 of theirs). Where
                // the flow's row offset steps inside a group (most groups of a smooth flow
                // that are not on one row), the two clusters are the lanes either side of the
                // step: 4 loads instead of the 6 and 4 blends of three window rows. A load
                // wholly outside the plane stands in with values from its start, masked.
                let pair_window = |lanes: u16| -> Option<(u8, [u16; 2], [u32; 4], __m512i)> {
                    let m = lanes & inside;
                    if m == 0 || h * w < LANES {
                        return None;
                    }
                    // Flat indices lie in [-w - 1, h * w), which fits i32 but not their spans:
                    // the scalar arithmetic is i64.
                    let (t_min, t_max) = (_mm512_mask_reduce_min_epi32(m, i00), _mm512_mask_reduce_max_epi32(m, i00));
                    let near = _mm512_sub_epi32(i00, _mm512_set1_epi32(t_min));
                    let (starts, local) = if t_max as i64 - t_min as i64 <= 30 {
                        ([t_min as i64, t_min as i64 + 16], near)
                    } else {
                        // t_max > t_min + 30, so the sum fits i32; the lane at t_max is far.
                        let far = m & !_mm512_mask_cmple_epi32_mask(m, i00, _mm512_set1_epi32(t_min + 14));
                        let (f_min, f_max) = (_mm512_mask_reduce_min_epi32(far, i00), _mm512_mask_reduce_max_epi32(far, i00));
                        if f_max as i64 - f_min as i64 > 14 {
                            return None;
                        }
                        // f_min > t_min + 14 >= -w + 13: no overflow.
                        ([t_min as i64, f_min as i64], _mm512_mask_sub_epi32(near, far, i00, _mm512_set1_epi32(f_min - 16)))
                    };
                    let mut loads = [0u32; 4];
                    for (at, start) in loads.iter_mut().zip([starts[0], starts[1], starts[0] + w as i64, starts[1] + w as i64]) {
                        if start >= 0 && start + LANES as i64 <= (h * w) as i64 {
                            *at = start as u32; // < h * w <= MAX_PLANE
                        } else if !(start + LANES as i64 <= 0 || start >= (h * w) as i64) {
                            return None; // partly in the plane: its in-plane values are needed
                        }
                    }
                    Some((2, [0; 2], loads, _mm512_maskz_mov_epi32(m, local)))
                };
                // Two window rows are always a pair window (which holds every such window).
                let window = |lanes: u16| pair_window(lanes).or_else(|| rows_window(lanes).filter(|win| win.0 > 2));
                // A group across a row end whose two rows' flows differ has no window; its
                // parts on either row may (else the ends of rows gathered where whole-row
                // groups had windows). Two parts that both gather stay one group.
                let head = lane_mask(w - i % w) & lm;
                let whole = |win| [(lm, win), (0, None)];
                let parts = match window(lm) {
                    Some(win) => whole(Some(win)),
                    None if head != lm => match (window(head), window(lm & !head)) {
                        (None, None) => whole(None),
                        (a, b) => [(head, a), (lm & !head, b)],
                    },
                    None => whole(None),
                };
                for (m, win) in parts.into_iter().filter(|&(m, _)| m != 0) {
                    let inside = at.map(|a| a & m);
                    let mut g = Group { start: k as u32, lanes: m, border: inside.iter().any(|&a| a != m), inside, ..Group::default() };
                    let mut rows_at = [0u32; 4];
                    if let Some((rows, shifted, window_rows_at, local)) = win {
                        (g.rows, g.shifted, rows_at) = (rows, shifted, window_rows_at);
                        _mm512_mask_storeu_epi32(self.local.as_mut_ptr().add(k), m, local);
                    }
                    self.rows_at.push(rows_at);
                    self.groups.push(g);
                }
            }
        }
    }

    /// `count` planes from `planes`, plane `q` into `out + q * stride`: four planes at a time
    /// per group, so that a group's taps are loaded once per four planes while the reads stay
    /// on a few pages (all planes per group measured slower at 32 and 48 planes).
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn sample_avx512(&self, planes: &[f32], count: usize, out: *mut f32, stride: usize) {
        use std::arch::x86_64::*;
        let plane = self.h * self.w;
        for block in (0..count).step_by(PLANE_BLOCK).map(|q| q..(q + PLANE_BLOCK).min(count)) {
            for (g, rows_at) in self.groups.iter().zip(&self.rows_at) {
                let (k, lm) = (g.start as usize, g.lanes);
                // SAFETY: (the whole block) lanes `lm` of entries `k ..` are in the run's arrays and
                // in each output run; gathered indices are in a plane; a window's rows were
                // checked against a plane's length when the group was built.
                unsafe {
                    let wt: [__m512; 4] = std::array::from_fn(|j| _mm512_maskz_loadu_ps(lm, self.wt[j].as_ptr().add(k)));
                    let sum = |v: [__m512; 4]| {
                        let s = _mm512_fmadd_ps(v[1], wt[1], _mm512_mul_ps(v[0], wt[0]));
                        _mm512_fmadd_ps(v[3], wt[3], _mm512_fmadd_ps(v[2], wt[2], s))
                    };
                    if g.rows == 0 {
                        let idx: [__m512i; 4] = std::array::from_fn(|j| _mm512_maskz_loadu_epi32(lm, self.idx[j].as_ptr().add(k).cast()));
                        for q in block.clone() {
                            let p = planes.as_ptr().add(q * plane);
                            let v: [__m512; 4] = std::array::from_fn(|j| _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), g.inside[j], idx[j], p));
                            _mm512_mask_storeu_ps(out.add(q * stride + k), lm, sum(v));
                        }
                        continue;
                    }
                    let p0 = _mm512_maskz_loadu_epi32(lm, self.local.as_ptr().add(k));
                    let p1 = _mm512_add_epi32(p0, _mm512_set1_epi32(1));
                    let border = g.border;
                    if g.rows == 2 {
                        for q in block.clone() {
                            let window = planes.as_ptr().add(q * plane);
                            let load = |j: usize| _mm512_loadu_ps(window.add(rows_at[j] as usize));
                            let ((t0, t1), (b0, b1)) = ((load(0), load(1)), (load(2), load(3)));
                            let mut v = [
                                _mm512_permutex2var_ps(t0, p0, t1),
                                _mm512_permutex2var_ps(t0, p1, t1),
                                _mm512_permutex2var_ps(b0, p0, b1),
                                _mm512_permutex2var_ps(b0, p1, b1),
                            ];
                            if border {
                                v = std::array::from_fn(|j| _mm512_maskz_mov_ps(g.inside[j], v[j]));
                            }
                            _mm512_mask_storeu_ps(out.add(q * stride + k), lm, sum(v));
                        }
                        continue;
                    }
                    for q in block.clone() {
                        let window = planes.as_ptr().add(q * plane);
                        // Row r of the window, its lanes' columns x0 and x0 + 1.
                        let row = |r: usize| {
                            let at = window.add(rows_at[r] as usize);
                            let (lo, hi) = (_mm512_loadu_ps(at), _mm512_loadu_ps(at.add(16)));
                            (_mm512_permutex2var_ps(lo, p0, hi), _mm512_permutex2var_ps(lo, p1, hi))
                        };
                        let (a0, b0) = row(0);
                        let (a1, b1) = row(1);
                        let mut v = [a0, b0, a1, b1];
                        // Lanes one (two) rows down take their taps from the next rows.
                        let mut next = (a1, b1);
                        for (r, &m) in (2..g.rows as usize).zip(&g.shifted) {
                            let (a, b) = row(r);
                            v[0] = _mm512_mask_mov_ps(v[0], m, next.0);
                            v[1] = _mm512_mask_mov_ps(v[1], m, next.1);
                            v[2] = _mm512_mask_mov_ps(v[2], m, a);
                            v[3] = _mm512_mask_mov_ps(v[3], m, b);
                            next = (a, b);
                        }
                        if border {
                            // Taps outside the plane read 0, not the window's neighbouring row.
                            v = std::array::from_fn(|j| _mm512_maskz_mov_ps(g.inside[j], v[j]));
                        }
                        _mm512_mask_storeu_ps(out.add(q * stride + k), lm, sum(v));
                    }
                }
            }
        }
    }
}

impl LerpRun {
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn build_avx512(&mut self, coords: &[f32], planes: usize, first: usize) {
        use std::arch::x86_64::*;
        let band = self.band;
        let n = planes * band;
        // Every entry is written below (the groups tile each plane).
        self.lo.resize(n, 0);
        self.frac.resize(n, 0.0);
        let iota = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        let (zero, c_max) = (_mm512_setzero_ps(), _mm512_set1_ps((planes - 1) as f32));
        let (band_i, nan_plane) = (_mm512_set1_epi32(band as i32), _mm512_set1_epi32(planes as i32));
        // The largest index, lane-wise until the end (a reduction per group was a third of
        // the build).
        let mut max_lo = _mm512_setzero_si512();
        for p in 0..planes {
            let mut k = 0;
            while k < band {
                let lanes = if k == 0 && first > 0 { first.min(band) } else { LANES.min(band - k) };
                let lm = lane_mask(lanes);
                let e = p * band + k;
                // SAFETY: (the whole block) lanes `lm` of entries `e ..` are in `coords` and the
                // run's arrays (sized `n` above); masked-off lanes are not touched.
                unsafe {
                    let c = _mm512_maskz_loadu_ps(lm, coords.as_ptr().add(e));
                    // f32::clamp: max(0, c) and min(c_max, c) keep a NaN c.
                    let c = _mm512_min_ps(c_max, _mm512_max_ps(zero, c));
                    let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(c, c);
                    let c0v = _mm512_mask_mov_epi32(_mm512_cvttps_epi32(c), nan, nan_plane);
                    let f = _mm512_maskz_mov_ps(!nan, _mm512_sub_ps(c, _mm512_cvtepi32_ps(c0v)));
                    let lo = _mm512_add_epi32(_mm512_mullo_epi32(c0v, band_i), _mm512_add_epi32(_mm512_set1_epi32(k as i32), iota));
                    _mm512_mask_storeu_epi32(self.lo.as_mut_ptr().add(e).cast(), lm, lo);
                    _mm512_mask_storeu_ps(self.frac.as_mut_ptr().add(e), lm, f);
                    max_lo = _mm512_mask_max_epi32(max_lo, lm, max_lo, lo);
                    // The lanes' planes from the least: a window of 2-4 planes when all are
                    // within 2 of it (compares, not a second reduction).
                    let dmin = _mm512_mask_reduce_min_epi32(lm, c0v);
                    let dd = _mm512_sub_epi32(c0v, _mm512_set1_epi32(dmin));
                    let mut g = Group { start: e as u32, lanes: lm, ..Group::default() };
                    if _mm512_mask_cmpgt_epi32_mask(lm, dd, _mm512_set1_epi32(2)) == 0 {
                        g.shifted = [
                            _mm512_mask_cmpeq_epi32_mask(lm, dd, _mm512_set1_epi32(1)),
                            _mm512_mask_cmpeq_epi32_mask(lm, dd, _mm512_set1_epi32(2)),
                        ];
                        g.rows = if g.shifted[1] != 0 { 4 } else if g.shifted[0] != 0 { 3 } else { 2 };
                        g.base = (dmin as usize * band + k) as u32;
                    }
                    self.groups.push(g);
                }
                k += lanes;
            }
        }
        self.groups_per_plane = self.groups.len() / planes;
        self.max_lo = _mm512_reduce_max_epi32(max_lo) as usize; // every lo >= 0
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn lerp_avx512(&self, p: usize, values: &[f32], out: &mut [f32], stream: bool) {
        use std::arch::x86_64::*;
        let band = self.band;
        let groups = &self.groups[p * self.groups_per_plane..][..self.groups_per_plane];
        // With streaming stores, the groups that are not whole aligned lines (the first and
        // last of a plane, whose lines the neighbouring bands share) are stored last: a regular
        // store to a line not in cache waits for it, and as stores retire in order, every
        // streaming store behind it waits too (6 % of DSEC CostVolumeWarp). Their lines are
        // fetched for writing first, so they have arrived by then.
        let whole = |at: *mut f32, lm: u16| lm == !0 && at.align_offset(64) == 0;
        let mut last: [(*mut f32, u16, __m512); 2] = [(std::ptr::null_mut(), 0, _mm512_setzero_ps()); 2];
        let mut held = 0;
        if stream {
            for g in [groups.first(), groups.last()].into_iter().flatten() {
                // SAFETY: entry `g.start` is in the run and, less `p * band`, in `out`.
                let at = unsafe { out.as_mut_ptr().add(g.start as usize - p * band) };
                if !whole(at, g.lanes) {
                    // SAFETY: a prefetch reads nothing architecturally (a no-op on CPUs
                    // without PREFETCHW, which predate AVX-512).
                    unsafe { std::arch::asm!("prefetchw [{0}]", in(reg) at, options(nostack, preserves_flags, readonly)) };
                }
            }
        }
        for g in groups {
            let (e, lm) = (g.start as usize, g.lanes);
            // SAFETY: (the whole block) lanes `lm` of entries `e ..` are in the run and, less
            // `p * band`, in `out`; the values read are those of the lanes' planes (window
            // rows between their lowest and highest plane + 1), in `values` (the caller's check).
            unsafe {
                let f = _mm512_maskz_loadu_ps(lm, self.frac.as_ptr().add(e));
                let (a, b) = if g.rows == 0 {
                    let i = _mm512_maskz_loadu_epi32(lm, self.lo.as_ptr().add(e).cast());
                    let z = _mm512_setzero_ps();
                    (
                        _mm512_mask_i32gather_ps::<4>(z, lm, i, values.as_ptr()),
                        _mm512_mask_i32gather_ps::<4>(z, lm, i, values.as_ptr().add(band)),
                    )
                } else {
                    let plane = |q: usize| _mm512_maskz_loadu_ps(lm, values.as_ptr().add(g.base as usize + q * band));
                    let (mut a, mut b) = (plane(0), plane(1));
                    let mut next = b;
                    for (q, &m) in (2..g.rows as usize).zip(&g.shifted) {
                        let v = plane(q);
                        a = _mm512_mask_mov_ps(a, m, next);
                        b = _mm512_mask_mov_ps(b, m, v);
                        next = v;
                    }
                    (a, b)
                };
                let o = _mm512_fmadd_ps(f, _mm512_sub_ps(b, a), a);
                let at = out.as_mut_ptr().add(e - p * band);
                if stream && whole(at, lm) {
                    _mm512_stream_ps(at, o);
                } else if stream && held < last.len() {
                    last[held] = (at, lm, o);
                    held += 1;
                } else {
                    _mm512_mask_storeu_ps(at, lm, o);
                }
            }
        }
        for &(at, lm, o) in &last[..held] {
            // SAFETY: as when it was computed above.
            unsafe { _mm512_mask_storeu_ps(at, lm, o) };
        }
    }
}
