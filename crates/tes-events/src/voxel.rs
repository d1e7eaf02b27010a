//! The event voxel grid E_t (Zhu et al. 2019, as the paper uses it; docs/spec.md section 4).
//!
//! Each event `(x, y, t, p)` of the window `[t0, t1)` adds `p` with trilinear weights over
//! (bin, y, x) at `t* = (B-1)(t - t0)/(t1 - t0)`; neighbours outside the grid receive nothing.
//! Then the non-zero cells are normalised, `(v - mean) / std`, with the unbiased std (n - 1,
//! torch's `Tensor.std`, as the DSEC reference code uses); with one non-zero cell or std 0 only
//! the mean is subtracted. `export/tes_export/data/voxel.py` computes the same grid, to the bit.
//!
//! Events are time-ordered, so only the bin planes b0 and b0 + 1 are hot. They are accumulated
//! in a ring of two planes interleaved per pixel: an event's 2 x 2 pixels in both planes are two
//! 16-byte runs (one per row, one 4-float add each), mostly two cache lines instead of four,
//! which is where the time went (the two planes, 2.4 MB at DSEC size, overflow a 2 MB L2). A
//! plane goes to the output once the events pass it, its normalisation sums taken on the way.
//! Events that go back in time are added where their planes' sums live, so any order of events
//! gives voxel.py's bits. On AVX-512 the per-event arithmetic runs 16 events at a time
//! (`Batch`); the additions stay one event at a time, in order.

use crate::error::{EventsError, Result};
use crate::events::Events;

/// A normalised voxel grid, row-major `[bins, height, width]`.
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelGrid {
    pub bins: usize,
    pub height: usize,
    pub width: usize,
    pub data: Vec<f32>,
}

impl VoxelGrid {
    /// Copy into `out` of shape `[bins, padded_height, padded_width]`, zeros at the bottom and
    /// right (the network's padding, docs/spec.md section 5).
    pub fn write_padded(&self, out: &mut [f32], padded_height: usize, padded_width: usize) -> Result<()> {
        if padded_height < self.height || padded_width < self.width {
            return Err(EventsError::InvalidArgument(format!(
                "padded size {padded_height}x{padded_width} is smaller than {}x{}",
                self.height, self.width
            )));
        }
        if out.len() != self.bins * padded_height * padded_width {
            return Err(EventsError::InvalidArgument(format!(
                "output buffer holds {} values, expected {}",
                out.len(),
                self.bins * padded_height * padded_width
            )));
        }
        out.fill(0.0);
        for b in 0..self.bins {
            for y in 0..self.height {
                let src = &self.data[(b * self.height + y) * self.width..][..self.width];
                out[(b * padded_height + y) * padded_width..][..self.width].copy_from_slice(src);
            }
        }
        Ok(())
    }
}

/// Builds voxel grids of one size, reusing its two-plane accumulation ring between windows.
#[derive(Debug, Clone)]
pub struct VoxelGridder {
    bins: usize,
    height: usize,
    width: usize,
    /// The two active bin planes interleaved per pixel, `[height, width, 2]`: plane `b` lives in
    /// slot `b % 2` while it is active. All zeros between windows.
    ring: Vec<f32>,
    /// Per chunk of `CHUNK` cells of each plane (the last one of a plane may be shorter): does
    /// it hold a non-zero cell. Written for every plane by each window's flushes.
    nonzero_chunks: Vec<bool>,
    /// Use the AVX-512 batches (detected in `new`; tests turn them off to check both paths).
    batches: bool,
}

/// Cells per chunk in the normalisation's zero test.
const CHUNK: usize = 16;

/// What a voxel grid computation left out.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct VoxelDrops {
    /// Events with `t` outside `[t0, t1)`.
    pub outside_window: u64,
    /// Events with no neighbour cell inside the grid (or non-finite coordinates).
    pub outside_grid: u64,
}

impl VoxelGridder {
    pub fn new(bins: usize, height: usize, width: usize) -> Result<Self> {
        if bins < 2 || height == 0 || width == 0 {
            return Err(EventsError::InvalidArgument(format!(
                "voxel grid needs bins >= 2 and a non-empty frame, got {bins} x {height} x {width}"
            )));
        }
        if bins.checked_mul(height).and_then(|v| v.checked_mul(width)).is_none() {
            return Err(EventsError::InvalidArgument("voxel grid too large".into()));
        }
        let (ring, per_plane) = (vec![0.0; 2 * height * width], (height * width).div_ceil(CHUNK));
        #[cfg(target_arch = "x86_64")]
        let batches = std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512dq");
        #[cfg(not(target_arch = "x86_64"))]
        let batches = false;
        Ok(VoxelGridder { bins, height, width, ring, nonzero_chunks: vec![false; bins * per_plane], batches })
    }

    fn len(&self) -> usize {
        self.bins * self.height * self.width
    }

    /// The normalised voxel grid of `events` in the window `[t0, t1)`.
    pub fn grid(&mut self, events: &Events, t0: i64, t1: i64) -> Result<(VoxelGrid, VoxelDrops)> {
        let mut out = VoxelGrid {
            bins: self.bins,
            height: self.height,
            width: self.width,
            data: vec![0.0; self.len()],
        };
        let drops = self.grid_into(events, t0, t1, &mut out.data)?;
        Ok((out, drops))
    }

    /// As [`grid`](Self::grid), writing `[bins, height, width]` into `out` (every value of it).
    pub fn grid_into(&mut self, events: &Events, t0: i64, t1: i64, out: &mut [f32]) -> Result<VoxelDrops> {
        check_grid_call(events, t0, t1, out.len(), self.len())?;
        let (drops, stats) = self.accumulate(events, t0, t1, out);
        self.normalise_in_place(out, stats);
        Ok(drops)
    }

    /// The un-normalised grid into `out` (all of it overwritten). Each cell receives its f32
    /// weights in event order, as voxel.py's: a plane's running sum lives in the ring while the
    /// plane is active (planes `lo`, `lo + 1`) and in `out` once flushed (planes `< lo`); planes
    /// above `lo + 1` are untouched (zeros, written at the flush). Also returns the statistics
    /// of the normalisation, summed at the flushes, unless an event went back to a flushed plane.
    fn accumulate(&mut self, ev: &Events, t0: i64, t1: i64, out: &mut [f32]) -> (VoxelDrops, Option<Stats>) {
        let (nb, h, w) = (self.bins, self.height, self.width);
        let hw = h * w;
        let mut acc = Accumulator {
            fl: Flusher { ring: &mut self.ring, flags: &mut self.nonzero_chunks, hw, stats: Stats::default() },
            out,
            lo: 0,
            stale: false,
            drops: VoxelDrops::default(),
            frame: Frame { bins: nb, h, w, t0, t1, scale: (nb - 1) as f64 / (t1 - t0) as f64 },
        };
        let n = ev.t.len();
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        if self.batches && 2 * hw <= i32::MAX as usize {
            let mut batch = Batch::new();
            while done + LANES <= n {
                let k = done..done + LANES;
                // SAFETY: AVX-512 F and DQ are present; each slice holds LANES events.
                unsafe { batch.prepare(&acc.frame, &ev.t[k.clone()], &ev.x[k.clone()], &ev.y[k.clone()], &ev.p[k]) };
                for e in 0..LANES {
                    let i = done + e;
                    if batch.fast >> e & 1 == 1 {
                        let b0 = batch.b0[e] as usize;
                        acc.reach(b0);
                        if b0 == acc.lo {
                            acc.add_interior(batch.offset[e] as usize, batch.rows(e));
                            continue;
                        }
                    }
                    acc.event(ev.t[i], ev.x[i], ev.y[i], ev.p[i]);
                }
                done += LANES;
            }
        }
        for i in done..n {
            acc.event(ev.t[i], ev.x[i], ev.y[i], ev.p[i]);
        }
        let Accumulator { mut fl, out, lo, stale, drops, .. } = acc;
        fl.advance(out, lo, nb);
        (drops, (!stale).then_some(fl.stats))
    }

    /// Normalise `out` in place over its non-zero cells, with `stats` if the flushes could sum
    /// them, else summing them here. The sums run sequentially in `[bins, h, w]` order and the
    /// std is `sqrt((ss - s*mean)/(n-1))`: voxel.py computes exactly this (np.cumsum is
    /// sequential) to get the same bits.
    fn normalise_in_place(&mut self, out: &mut [f32], stats: Option<Stats>) {
        let hw = self.height * self.width;
        let stats = stats.unwrap_or_else(|| {
            let mut st = Stats::default();
            for (chunk, any) in out.chunks(hw).flat_map(|p| p.chunks(CHUNK)).zip(self.nonzero_chunks.iter_mut()) {
                *any = st.add_chunk(chunk);
            }
            st
        });
        let (mean, inv_std) = stats.mean_inv_std();
        // All-zero chunks are already +0 (sums are never -0): only the others are written.
        let chunks = out.chunks_mut(hw).flat_map(|p| p.chunks_mut(CHUNK)).zip(&self.nonzero_chunks);
        for (o, _) in chunks.filter(|(_, &any)| any) {
            for o in o {
                let v = *o;
                *o = if v != 0.0 { ((v as f64 - mean) * inv_std) as f32 } else { 0.0 };
            }
        }
    }
}

/// The normalisation's sums over the non-zero cells.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Stats {
    n: u64,
    s: f64,
    ss: f64,
}

/// Normalises `grid` in place over its non-zero cells: sequential sums in order, then
/// `(v - mean) / std` (unbiased std); one non-zero cell or std 0: mean only. The grids of
/// [`VoxelGridder`] and `official_voxel` (and voxel.py's `normalise`) share this rule.
pub(crate) fn normalise_nonzero(grid: &mut [f32]) {
    let mut st = Stats::default();
    for chunk in grid.chunks(CHUNK) {
        st.add_chunk(chunk);
    }
    let (mean, inv_std) = st.mean_inv_std();
    for v in grid.iter_mut().filter(|v| **v != 0.0) {
        *v = ((*v as f64 - mean) * inv_std) as f32;
    }
}

impl Stats {
    /// `(mean, 1 / std)` of the summed cells, `1 / std` = 1 where the std is 0 or undefined
    /// (fewer than two cells): then only the mean is subtracted.
    pub(crate) fn mean_inv_std(&self) -> (f64, f64) {
        let Stats { n, s, ss } = *self;
        if n == 0 {
            return (0.0, 1.0);
        }
        let mean = s / n as f64;
        let var = if n > 1 { ((ss - s * mean) / (n - 1) as f64).max(0.0) } else { 0.0 };
        let std = var.sqrt();
        (mean, if std > 0.0 { 1.0 / std } else { 1.0 })
    }

    /// Adds `chunk`'s cells; whether one is non-zero. Most cells are zero, in runs: the caller
    /// skips all-zero chunks, and the others' cells are added without a branch per cell. Adding
    /// a zero leaves a sum's bits unchanged (a sum is never -0 here), so this is voxel.py's
    /// sequential sum.
    #[inline(always)]
    fn add_chunk(&mut self, chunk: &[f32]) -> bool {
        let any = chunk.iter().fold(false, |any, &v| any | (v != 0.0));
        if any {
            for &v in chunk {
                self.n += (v != 0.0) as u64;
                let v = v as f64;
                self.s += v;
                self.ss += v * v;
            }
        }
        any
    }
}

/// `r += m`, four cells (the compiler makes it one 4-lane add).
#[inline(always)]
fn add4(r: &mut [f32], m: [f32; 4]) {
    let r: &mut [f32; 4] = r.try_into().unwrap();
    for (r, m) in r.iter_mut().zip(m) {
        *r += m;
    }
}

/// `[u * ws[0], u * ws[1], v * ws[0], v * ws[1]]`: one row of an interior event's 2 x 2 pixels,
/// ring slots 0 and 1 of each (the weights `ws` of the two active planes by slot).
#[inline(always)]
fn row_products(u: f32, v: f32, ws: [f32; 2]) -> [f32; 4] {
    [u * ws[0], u * ws[1], v * ws[0], v * ws[1]]
}

/// What the accumulation of one window needs to know of the grid and the window.
struct Frame {
    bins: usize,
    h: usize,
    w: usize,
    t0: i64,
    t1: i64,
    /// `(B - 1) / (t1 - t0)`.
    scale: f64,
}

/// The accumulation's state: where each active plane's running sum lives (ring or `out`).
struct Accumulator<'a> {
    fl: Flusher<'a>,
    out: &'a mut [f32],
    /// The active planes are `lo`, `lo + 1`; those below are in `out`.
    lo: usize,
    /// An event went back to a flushed plane: the flushes' statistics are incomplete.
    stale: bool,
    drops: VoxelDrops,
    frame: Frame,
}

impl Accumulator<'_> {
    /// Makes `b0`, `b0 + 1` the active planes if the events have moved past `lo`.
    #[inline(always)]
    fn reach(&mut self, b0: usize) {
        if b0 > self.lo {
            self.fl.advance(self.out, self.lo, b0);
            self.lo = b0;
        }
    }

    /// An interior event in the active planes: per row, 16 contiguous bytes of the ring from
    /// `o` (x0 slot 0, x0 slot 1, x0+1 slot 0, x0+1 slot 1), one 4-float add each.
    #[inline(always)]
    fn add_interior(&mut self, o: usize, (row0, row1): ([f32; 4], [f32; 4])) {
        let w = self.frame.w;
        add4(&mut self.fl.ring[o..o + 4], row0);
        add4(&mut self.fl.ring[o + 2 * w..o + 2 * w + 4], row1);
    }

    /// One event, any: the reference path (and the one for events the batches leave).
    #[inline(always)]
    fn event(&mut self, t: i64, x: f32, y: f32, p: i8) {
        let Frame { bins: nb, h, w, t0, t1, scale } = self.frame;
        let hw = h * w;
        if t < t0 || t >= t1 {
            self.drops.outside_window += 1;
            return;
        }
        // Also rejects NaN: no neighbour of the event would be inside the grid.
        if !(x > -1.0 && x < w as f32 && y > -1.0 && y < h as f32) {
            self.drops.outside_grid += 1;
            return;
        }
        let tn = ((t - t0) as f64 * scale) as f32;
        let p = p as f32;
        // tn is in [0, bins-1); min() guards f32 rounding up to bins-1 on very long windows.
        // Through isize (tn >= 0): f32 <-> usize conversions take several instructions each.
        // SAFETY: t is in [t0, t1), so tn is finite and in [0, bins - 1].
        let b0 = (unsafe { tn.to_int_unchecked::<isize>() }).min(nb as isize - 2) as usize;
        self.reach(b0);
        let lo = self.lo;
        let ft = tn - b0 as isize as f32;
        let (x0, y0) = (floor(x), floor(y));
        let fx = x - x0 as f32;
        let fy = y - y0 as f32;
        let wt = [p * (1.0 - ft), p * ft];
        let wy0 = 1.0 - fy;
        let wx0 = 1.0 - fx;
        if b0 == lo && x0 >= 0 && y0 >= 0 && (x0 as usize) + 1 < w && (y0 as usize) + 1 < h {
            let ws = [wt[b0 % 2], wt[1 - b0 % 2]]; // the weights of slots 0 and 1
            let rows = (row_products(wy0 * wx0, wy0 * fx, ws), row_products(fy * wx0, fy * fx, ws));
            self.add_interior((y0 as usize * w + x0 as usize) * 2, rows);
        } else {
            // Border or backwards in time (b0 < lo): per plane, add where its sum lives now.
            for (yy, wy) in [(y0, wy0), (y0 + 1, fy)] {
                if yy < 0 || yy as usize >= h {
                    continue;
                }
                for (xx, wx) in [(x0, wx0), (x0 + 1, fx)] {
                    if xx < 0 || xx as usize >= w {
                        continue;
                    }
                    let ww = wy * wx;
                    let cell = yy as usize * w + xx as usize;
                    for (k, &wtk) in wt.iter().enumerate() {
                        let b = b0 + k;
                        if b < lo {
                            self.out[b * hw + cell] += ww * wtk;
                            self.stale = true;
                        } else {
                            self.fl.ring[cell * 2 + b % 2] += ww * wtk;
                        }
                    }
                }
            }
        }
    }
}

/// Events per AVX-512 batch.
#[cfg(target_arch = "x86_64")]
const LANES: usize = 16;

/// How far ahead the batches prefetch the event arrays.
#[cfg(target_arch = "x86_64")]
const PREFETCH_EVENTS: usize = 512;

/// [`Accumulator::event`]'s arithmetic for 16 events at once, for those that are in the window
/// and interior (`fast`): the per-event work the single pass was bound by. The same f32 / f64
/// operations in the same order, so the same bits; the additions into the ring stay one
/// event at a time, in order.
#[cfg(target_arch = "x86_64")]
struct Batch {
    /// Lanes in the window whose 2 x 2 pixels are inside the frame.
    fast: u16,
    b0: [i32; LANES],
    /// Ring index of the event's pixel `(y0, x0)`, slot 0.
    offset: [u32; LANES],
    /// [`row_products`] of rows y0 and y0 + 1, transposed: event `e`'s four at `slot(e)`.
    row0: [f32; 4 * LANES],
    row1: [f32; 4 * LANES],
}

#[cfg(target_arch = "x86_64")]
impl Batch {
    fn new() -> Batch {
        Batch { fast: 0, b0: [0; LANES], offset: [0; LANES], row0: [0.0; 4 * LANES], row1: [0.0; 4 * LANES] }
    }

    /// Where event `e`'s four products are (see the 4 x 4 transposes in `prepare`).
    fn rows(&self, e: usize) -> ([f32; 4], [f32; 4]) {
        let at = (e % 4) * LANES + (e / 4) * 4;
        let get = |r: &[f32; 4 * LANES]| [r[at], r[at + 1], r[at + 2], r[at + 3]];
        (get(&self.row0), get(&self.row1))
    }

    #[target_feature(enable = "avx512f,avx512dq")]
    unsafe fn prepare(&mut self, f: &Frame, t: &[i64], x: &[f32], y: &[f32], p: &[i8]) {
        use std::arch::x86_64::*;
        assert!(t.len() == LANES && x.len() == LANES && y.len() == LANES && p.len() == LANES);
        // SAFETY: (the whole block) every slice holds LANES elements (asserted), the stores go to
        // this batch's arrays of LANES (4 LANES) elements.
        unsafe {
            // The events 32 batches ahead: the ring's random misses leave the hardware
            // prefetcher behind on these streams (uniform events: ~50 -> ~70 M ev/s).
            let ahead = [
                t.as_ptr().wrapping_add(PREFETCH_EVENTS).cast::<i8>(),
                t.as_ptr().wrapping_add(PREFETCH_EVENTS + 8).cast(),
                x.as_ptr().wrapping_add(PREFETCH_EVENTS).cast(),
                y.as_ptr().wrapping_add(PREFETCH_EVENTS).cast(),
                p.as_ptr().wrapping_add(PREFETCH_EVENTS).cast(),
            ];
            for a in ahead {
                // A hint: past the end of the events it is harmless.
                _mm_prefetch::<_MM_HINT_T0>(a);
            }
            let (lo_t, hi_t) = (_mm512_loadu_si512(t.as_ptr().cast()), _mm512_loadu_si512(t.as_ptr().add(8).cast()));
            let (t0, t1) = (_mm512_set1_epi64(f.t0), _mm512_set1_epi64(f.t1));
            let in_window = |v| _mm512_cmpge_epi64_mask(v, t0) & _mm512_cmplt_epi64_mask(v, t1);
            let window = in_window(lo_t) as u16 | (in_window(hi_t) as u16) << 8;
            // tn = ((t - t0) as f64 * scale) as f32
            let scale = _mm512_set1_pd(f.scale);
            let tn = |v| _mm512_cvtpd_ps(_mm512_mul_pd(_mm512_cvtepi64_pd(_mm512_sub_epi64(v, t0)), scale));
            let tn = _mm512_insertf32x8::<1>(_mm512_castps256_ps512(tn(lo_t)), tn(hi_t));
            // Outside the window tn may be anything: those lanes are not fast, their b0 unused.
            let b0 = _mm512_min_epi32(_mm512_cvttps_epi32(tn), _mm512_set1_epi32(f.bins as i32 - 2));
            let ft = _mm512_sub_ps(tn, _mm512_cvtepi32_ps(b0));
            let (xv, yv) = (_mm512_loadu_ps(x.as_ptr()), _mm512_loadu_ps(y.as_ptr()));
            const FLOOR: i32 = _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC;
            let (x0f, y0f) = (_mm512_roundscale_ps::<FLOOR>(xv), _mm512_roundscale_ps::<FLOOR>(yv));
            // NaN or huge coordinates convert to i32::MIN and fail the tests below.
            let (x0, y0) = (_mm512_cvttps_epi32(x0f), _mm512_cvttps_epi32(y0f));
            let zero = _mm512_setzero_si512();
            let interior = _mm512_cmpge_epi32_mask(x0, zero)
                & _mm512_cmpge_epi32_mask(y0, zero)
                & _mm512_cmplt_epi32_mask(x0, _mm512_set1_epi32(f.w as i32 - 1))
                & _mm512_cmplt_epi32_mask(y0, _mm512_set1_epi32(f.h as i32 - 1));
            self.fast = window & interior;
            let (fx, fy) = (_mm512_sub_ps(xv, x0f), _mm512_sub_ps(yv, y0f));
            let one = _mm512_set1_ps(1.0);
            let pv = _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(p.as_ptr().cast())));
            let wt = [_mm512_mul_ps(pv, _mm512_sub_ps(one, ft)), _mm512_mul_ps(pv, ft)];
            let (wy0, wx0) = (_mm512_sub_ps(one, fy), _mm512_sub_ps(one, fx));
            // ws = [wt[b0 % 2], wt[1 - b0 % 2]]
            let odd = _mm512_test_epi32_mask(b0, _mm512_set1_epi32(1));
            let ws = [_mm512_mask_blend_ps(odd, wt[0], wt[1]), _mm512_mask_blend_ps(odd, wt[1], wt[0])];
            _mm512_storeu_si512(self.b0.as_mut_ptr().cast(), b0);
            let offset = _mm512_slli_epi32::<1>(_mm512_add_epi32(_mm512_mullo_epi32(y0, _mm512_set1_epi32(f.w as i32)), x0));
            _mm512_storeu_si512(self.offset.as_mut_ptr().cast(), offset);
            // Each row's four products, then 4 x 4 transposes within each 128-bit lane: lane j
            // of vector i holds event 4 j + i's four, in order.
            let products = |u: __m512, v: __m512, dst: &mut [f32; 4 * LANES]| {
                let m = [_mm512_mul_ps(u, ws[0]), _mm512_mul_ps(u, ws[1]), _mm512_mul_ps(v, ws[0]), _mm512_mul_ps(v, ws[1])];
                let a = _mm512_unpacklo_ps(m[0], m[1]);
                let b = _mm512_unpackhi_ps(m[0], m[1]);
                let c = _mm512_unpacklo_ps(m[2], m[3]);
                let d = _mm512_unpackhi_ps(m[2], m[3]);
                let (a, b, c, d) = (_mm512_castps_pd(a), _mm512_castps_pd(b), _mm512_castps_pd(c), _mm512_castps_pd(d));
                let rows = [_mm512_unpacklo_pd(a, c), _mm512_unpackhi_pd(a, c), _mm512_unpacklo_pd(b, d), _mm512_unpackhi_pd(b, d)];
                for (i, r) in rows.into_iter().enumerate() {
                    _mm512_storeu_ps(dst.as_mut_ptr().add(i * LANES), _mm512_castpd_ps(r));
                }
            };
            products(_mm512_mul_ps(wy0, wx0), _mm512_mul_ps(wy0, fx), &mut self.row0);
            products(_mm512_mul_ps(fy, wx0), _mm512_mul_ps(fy, fx), &mut self.row1);
        }
    }
}

/// Moves planes from the ring to the output, summing the normalisation's statistics on the
/// way (planes leave in order `0..bins`, so the sums keep voxel.py's order).
struct Flusher<'a> {
    ring: &'a mut [f32],
    flags: &'a mut [bool],
    hw: usize,
    stats: Stats,
}

impl Flusher<'_> {
    /// The active planes move from `lo, lo + 1` to `new_lo, new_lo + 1` (`new_lo = bins` at the
    /// end): planes `lo..new_lo` reach `out`, the ring's from their slot (which is zeroed: it
    /// becomes plane `+2`), the never-touched ones as zeros.
    #[cold]
    #[inline(never)]
    fn advance(&mut self, out: &mut [f32], lo: usize, new_lo: usize) {
        let (hw, per_plane) = (self.hw, self.hw.div_ceil(CHUNK));
        for b in lo..new_lo {
            let dst = &mut out[b * hw..(b + 1) * hw];
            let flags = &mut self.flags[b * per_plane..(b + 1) * per_plane];
            if b > lo + 1 {
                dst.fill(0.0);
                flags.fill(false);
                continue;
            }
            if b % 2 == 0 {
                flush_slot::<0>(self.ring, dst, flags, &mut self.stats);
            } else {
                flush_slot::<1>(self.ring, dst, flags, &mut self.stats);
            }
        }
    }
}

/// Plane `dst` from slot `S` (a constant: fixed stride pattern) of the ring, which is zeroed;
/// `flags` and `stats` for its chunks. The statistics read a chunk from the local copy `v`:
/// read back from `dst`, the just-stored floats stalled on store forwarding.
#[inline(always)]
fn flush_slot<const S: usize>(ring: &mut [f32], dst: &mut [f32], flags: &mut [bool], stats: &mut Stats) {
    let mut d = dst.chunks_exact_mut(CHUNK);
    let mut r = ring.chunks_exact_mut(2 * CHUNK);
    for ((d, r), any) in (&mut d).zip(&mut r).zip(flags.iter_mut()) {
        let r: &mut [f32; 2 * CHUNK] = r.try_into().unwrap();
        let v: [f32; CHUNK] = std::array::from_fn(|i| r[2 * i + S]);
        for (i, r) in r.iter_mut().enumerate() {
            *r = if i % 2 == S { 0.0 } else { *r };
        }
        d.copy_from_slice(&v);
        *any = stats.add_chunk(&v);
    }
    // The plane's last, shorter chunk.
    let d = d.into_remainder();
    if !d.is_empty() {
        for (d, r) in d.iter_mut().zip(r.into_remainder().chunks_exact_mut(2)) {
            *d = std::mem::take(&mut r[S]);
        }
        flags[flags.len() - 1] = stats.add_chunk(d);
    }
}

/// `floor` of a finite `v > -1`, inline: baseline x86-64 has no rounding instruction, and the
/// libm call cost a third of the time per event. Exact: `v` and its truncation are both exactly
/// representable, and the fraction `v - floor(v)` is computed as before.
#[inline(always)]
fn floor(v: f32) -> isize {
    // The callers pass only finite values in (-1, 2^31) (checked against the frame first):
    // the plain conversion, without the saturating one's NaN and overflow fix-ups (~5 % of
    // the time per event).
    debug_assert!(v > -1.0 && v < 2_147_483_648.0);
    // SAFETY: v is finite and its truncation fits isize (the callers' range check).
    let t: isize = unsafe { v.to_int_unchecked() };
    if (t as f32) > v { t - 1 } else { t }
}

/// One-shot convenience: the normalised voxel grid of `events` in `[t0, t1)`.
pub fn voxel_grid(events: &Events, t0: i64, t1: i64, bins: usize, height: usize, width: usize) -> Result<VoxelGrid> {
    Ok(VoxelGridder::new(bins, height, width)?.grid(events, t0, t1)?.0)
}

/// What every grid's `grid_into` checks first (both representations): a non-empty window, an
/// output of the grid's size, event columns of one length.
pub(crate) fn check_grid_call(events: &Events, t0: i64, t1: i64, out_len: usize, grid_len: usize) -> Result<()> {
    if t1 <= t0 {
        return Err(EventsError::InvalidArgument(format!("empty window [{t0}, {t1})")));
    }
    if out_len != grid_len {
        return Err(EventsError::InvalidArgument(format!("voxel output holds {out_len} values, expected {grid_len}")));
    }
    let n = events.t.len();
    if events.x.len() != n || events.y.len() != n || events.p.len() != n {
        return Err(EventsError::LengthMismatch {
            what: "events x, y, t, p".into(),
            lengths: format!("{}, {}, {}, {}", events.x.len(), events.y.len(), n, events.p.len()),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The raw grid, by the scalar path and (where the CPU has it) the AVX-512 batches, which
    /// must agree bit for bit.
    fn raw(events: &Events, t0: i64, t1: i64, b: usize, h: usize, w: usize) -> Vec<f32> {
        let mut results = Vec::new();
        for batches in [false, true] {
            let mut g = VoxelGridder::new(b, h, w).unwrap();
            if batches && !g.batches {
                continue; // not on this CPU
            }
            g.batches = batches;
            // NaN: accumulate must overwrite every value of its output.
            let mut out = vec![f32::NAN; b * h * w];
            let _ = g.accumulate(events, t0, t1, &mut out);
            assert!(g.ring.iter().all(|&v| v == 0.0), "ring left non-zero");
            results.push(out);
        }
        let bits = |g: &[f32]| g.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert!(results.iter().all(|r| bits(r) == bits(&results[0])), "batches and scalar path differ");
        results.swap_remove(0)
    }

    /// The straightforward accumulation (the kernel before the ring): a plain `[B, H, W]` array,
    /// per event its 8 corners in event order.
    fn reference_accumulate(ev: &Events, t0: i64, t1: i64, nb: usize, h: usize, w: usize) -> Vec<f32> {
        let hw = h * w;
        let scale = (nb - 1) as f64 / (t1 - t0) as f64;
        let mut acc = vec![0f32; nb * hw];
        for (((&t, &x), &y), &p) in ev.t.iter().zip(&ev.x).zip(&ev.y).zip(&ev.p) {
            if t < t0 || t >= t1 || !(x > -1.0 && x < w as f32 && y > -1.0 && y < h as f32) {
                continue;
            }
            let tn = ((t - t0) as f64 * scale) as f32;
            let p = p as f32;
            let b0 = (tn as usize).min(nb - 2);
            let ft = tn - b0 as f32;
            let (x0, y0) = (x.floor() as isize, y.floor() as isize);
            let (fx, fy) = (x - x0 as f32, y - y0 as f32);
            let wt = [p * (1.0 - ft), p * ft];
            for (yy, wy) in [(y0, 1.0 - fy), (y0 + 1, fy)] {
                for (xx, wx) in [(x0, 1.0 - fx), (x0 + 1, fx)] {
                    if yy < 0 || yy as usize >= h || xx < 0 || xx as usize >= w {
                        continue;
                    }
                    let ww = wy * wx;
                    for (k, &wtk) in wt.iter().enumerate() {
                        acc[(b0 + k) * hw + yy as usize * w + xx as usize] += ww * wtk;
                    }
                }
            }
        }
        acc
    }

    /// Asserts the kernel's raw grid has the reference's bits, cell for cell.
    fn assert_matches_reference(ev: &Events, t0: i64, t1: i64, b: usize, h: usize, w: usize) {
        let want = reference_accumulate(ev, t0, t1, b, h, w);
        let got = raw(ev, t0, t1, b, h, w);
        assert!(want.iter().any(|&v| v != 0.0), "test events left the grid empty");
        let bits = |g: &[f32]| g.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert!(bits(&got) == bits(&want), "ring accumulation differs from the reference");
    }

    /// xorshift64*: reproducible pseudo-random numbers without a dependency.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
        }
        /// Uniform in [lo, hi).
        fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
            lo + (hi - lo) * ((self.next() >> 40) as f32 / (1u64 << 24) as f32)
        }
    }

    /// `n` events, coordinates in (-1, w) x (-1, h) (so some on the border), times in [t0, t1)
    /// plus a few outside, sorted by time if `sorted`.
    fn random_events(rng: &mut Rng, n: usize, h: usize, w: usize, t0: i64, t1: i64, sorted: bool) -> Events {
        let mut t: Vec<i64> = (0..n).map(|_| t0 - 3 + (rng.next() % (t1 - t0 + 6) as u64) as i64).collect();
        if sorted {
            t.sort();
        }
        let x = (0..n).map(|_| rng.uniform(-0.9, w as f32 - 0.1)).collect();
        let y = (0..n).map(|_| rng.uniform(-0.9, h as f32 - 0.1)).collect();
        let p = (0..n).map(|_| if rng.next() >> 63 == 0 { 1 } else { -1 }).collect();
        Events::from_arrays(x, y, t, p).unwrap()
    }

    #[test]
    fn ring_matches_reference_on_sorted_random_events() {
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
        for (b, h, w) in [(2, 3, 4), (5, 7, 9), (15, 6, 5)] {
            let ev = random_events(&mut rng, 3000, h, w, 100, 1100, true);
            assert_matches_reference(&ev, 100, 1100, b, h, w);
        }
    }

    #[test]
    fn ring_matches_reference_on_unsorted_events() {
        let mut rng = Rng(12345);
        for (b, h, w) in [(2, 3, 4), (5, 7, 9), (15, 6, 5)] {
            let ev = random_events(&mut rng, 3000, h, w, 0, 1000, false);
            assert_matches_reference(&ev, 0, 1000, b, h, w);
        }
        // Sorted, then one late event and one early event (readers call this bad input).
        let mut ev = random_events(&mut rng, 500, 4, 6, 0, 1000, true);
        for (x, y, t) in [(2.5, 1.5, 999), (3.25, 2.75, 1), (0.5, 0.5, 500)] {
            let i = ev.t.len() / 2;
            ev.x.insert(i, x);
            ev.y.insert(i, y);
            ev.t.insert(i, t);
            ev.p.insert(i, 1);
        }
        assert_matches_reference(&ev, 0, 1000, 6, 4, 6);
    }

    #[test]
    fn ring_matches_reference_on_every_border() {
        let (b, h, w) = (4, 3, 5);
        let (mut x, mut y, mut t) = (vec![], vec![], vec![]);
        let xs = [-0.75, -0.25, 0.0, 0.5, 3.0, 3.5, 4.0, 4.25, 4.75];
        let ys = [-0.75, -0.25, 0.0, 0.5, 1.5, 2.0, 2.25, 2.75];
        for tt in (0..300).step_by(7) {
            for &xx in &xs {
                for &yy in &ys {
                    x.push(xx);
                    y.push(yy);
                    t.push(tt);
                }
            }
        }
        let p = (0..t.len()).map(|i| if i % 3 == 0 { -1 } else { 1 }).collect();
        let ev = Events::from_arrays(x, y, t, p).unwrap();
        assert_matches_reference(&ev, 0, 300, b, h, w);
    }

    #[test]
    fn ring_matches_reference_in_the_last_bin_and_across_gaps() {
        let (h, w) = (4, 5);
        let ev_at = |ts: &[i64]| {
            let n = ts.len();
            let x = (0..n).map(|i| 0.25 + (i % 4) as f32 * 0.9).collect();
            let y = (0..n).map(|i| 0.5 + (i % 3) as f32 * 0.8).collect();
            let p = (0..n).map(|i| if i % 2 == 0 { 1 } else { -1 }).collect();
            Events::from_arrays(x, y, ts.to_vec(), p).unwrap()
        };
        // B = 8, window [0, 700): bin width 100. Only the last bin pair (b0 = 6, t* in [6, 7)).
        assert_matches_reference(&ev_at(&[600, 650, 699, 699, 650]), 0, 700, 8, h, w);
        // Bins with no events (first, middle, last), one-bin-gap jumps (b0 0 -> 2 -> 4 -> 6) and
        // one-bin steps, then backwards: to a flushed pair, to a half-flushed one, to the start.
        assert_matches_reference(&ev_at(&[250, 260, 520, 530, 540]), 0, 700, 8, h, w);
        assert_matches_reference(&ev_at(&[10, 20, 210, 220, 410, 420, 610, 620, 690]), 0, 700, 8, h, w);
        assert_matches_reference(&ev_at(&[10, 110, 120, 210, 310, 410, 510, 610, 699]), 0, 700, 8, h, w);
        assert_matches_reference(&ev_at(&[310, 320, 50, 330, 250, 150, 420, 620, 0, 350, 699, 210]), 0, 700, 8, h, w);
        // Two bins (one pair only) and a single event.
        assert_matches_reference(&ev_at(&[5, 3, 9, 0]), 0, 10, 2, h, w);
        assert_matches_reference(&ev_at(&[690]), 0, 700, 8, h, w);
    }

    /// The straightforward normalisation: sequential f64 sums over the non-zero cells.
    fn reference_normalise(acc: &[f32]) -> Vec<f32> {
        let nz = acc.iter().filter(|&&v| v != 0.0).map(|&v| v as f64);
        let (n, s, ss) = nz.fold((0u64, 0f64, 0f64), |(n, s, ss), v| (n + 1, s + v, ss + v * v));
        let mean = if n > 0 { s / n as f64 } else { 0.0 };
        let var = if n > 1 { ((ss - s * mean) / (n - 1) as f64).max(0.0) } else { 0.0 };
        let inv = if var.sqrt() > 0.0 { 1.0 / var.sqrt() } else { 1.0 };
        acc.iter().map(|&v| if v != 0.0 { ((v as f64 - mean) * inv) as f32 } else { 0.0 }).collect()
    }

    #[test]
    fn normalised_grid_matches_reference_sorted_or_not() {
        // Sorted: statistics summed at the flushes; unsorted: summed again after accumulation.
        // Planes of no multiple of CHUNK cells (7 x 9, 10 x 37) and of one (4 x 8); dense and sparse.
        let mut rng = Rng(2024);
        for (b, h, w, n) in [(5, 7, 9, 2000), (4, 4, 8, 2000), (6, 10, 37, 40)] {
            for sorted in [true, false] {
                let ev = random_events(&mut rng, n, h, w, 0, 500, sorted);
                let want = reference_normalise(&reference_accumulate(&ev, 0, 500, b, h, w));
                for batches in [false, true] {
                    let mut g = VoxelGridder::new(b, h, w).unwrap();
                    g.batches &= batches;
                    let (got, _) = g.grid(&ev, 0, 500).unwrap();
                    let bits = |g: &[f32]| g.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                    assert!(bits(&got.data) == bits(&want), "{b}x{h}x{w} sorted={sorted} batches={batches}");
                }
            }
        }
    }

    #[test]
    fn reused_gridder_matches_a_fresh_one_on_random_windows() {
        let mut rng = Rng(77);
        let mut g = VoxelGridder::new(6, 5, 7).unwrap();
        for sorted in [true, false, true, true, false] {
            let ev = random_events(&mut rng, 400, 5, 7, 0, 600, sorted);
            let (reused, _) = g.grid(&ev, 0, 600).unwrap();
            let (fresh, _) = VoxelGridder::new(6, 5, 7).unwrap().grid(&ev, 0, 600).unwrap();
            assert_eq!(reused, fresh);
            assert!(g.ring.iter().all(|&v| v == 0.0));
        }
        // grid_into overwrites whatever its buffer held.
        let ev = random_events(&mut rng, 400, 5, 7, 0, 600, true);
        let mut out = vec![f32::NAN; 6 * 5 * 7];
        g.grid_into(&ev, 0, 600, &mut out).unwrap();
        assert_eq!(out, VoxelGridder::new(6, 5, 7).unwrap().grid(&ev, 0, 600).unwrap().0.data);
    }

    #[test]
    fn one_event_splits_trilinearly() {
        // B=3, window [0,100): t=25 -> t*=0.5; x=1.25, y=0.5
        let ev = Events::from_arrays(vec![1.25], vec![0.5], vec![25], vec![-1]).unwrap();
        let g = raw(&ev, 0, 100, 3, 2, 3);
        let at = |b: usize, y: usize, x: usize| g[(b * 2 + y) * 3 + x];
        // weights: bin 0.5/0.5, y 0.5/0.5, x 0.75 (x=1) / 0.25 (x=2)
        for b in 0..2 {
            for y in 0..2 {
                assert!((at(b, y, 1) + 0.5 * 0.5 * 0.75).abs() < 1e-7);
                assert!((at(b, y, 2) + 0.5 * 0.5 * 0.25).abs() < 1e-7);
                assert_eq!(at(b, y, 0), 0.0);
            }
        }
        assert!((0..6).all(|i| g[2 * 6 + i] == 0.0));
        let total: f32 = g.iter().sum();
        assert!((total + 1.0).abs() < 1e-6);
    }

    #[test]
    fn border_events_lose_outside_neighbours() {
        // x = -0.5: only column 0 gets weight 0.5; y = 1.5 at h=2: only row 1 gets 0.5.
        let ev = Events::from_arrays(vec![-0.5], vec![1.5], vec![0], vec![1]).unwrap();
        let g = raw(&ev, 0, 10, 2, 2, 2);
        assert!((g[2] - 0.25).abs() < 1e-7); // (bin 0, y 1, x 0) of a 2x2 frame
        assert!((g.iter().sum::<f32>() - 0.25).abs() < 1e-7);
    }

    #[test]
    fn normalisation_uses_unbiased_std_over_nonzero_cells() {
        // Integer coordinates, t at bin centres: cells get exactly 1, 1, 3 (one cell each).
        let ev = Events::from_arrays(
            vec![0., 1., 1., 1., 1.],
            vec![0., 0., 1., 1., 1.],
            vec![0, 0, 0, 0, 0],
            vec![1, 1, 1, 1, 1],
        )
        .unwrap();
        let (g, drops) = VoxelGridder::new(2, 2, 2).unwrap().grid(&ev, 0, 10).unwrap();
        assert_eq!(drops, VoxelDrops::default());
        let mean = 5.0 / 3.0;
        let std = (((1.0 - mean) * (1.0 - mean) * 2.0 + (3.0 - mean) * (3.0 - mean)) / 2.0f64).sqrt();
        assert!((g.data[0] as f64 - (1.0 - mean) / std).abs() < 1e-6);
        assert!((g.data[3] as f64 - (3.0 - mean) / std).abs() < 1e-6);
        assert_eq!(g.data[2], 0.0);
        assert!(g.data[4..].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn empty_window_gives_zeros_and_drops_are_counted() {
        let ev = Events::from_arrays(vec![0.5, 100.0, f32::NAN], vec![0.5, 0.0, 0.0], vec![-5, 3, 4], vec![1, 1, 1]).unwrap();
        let (g, drops) = VoxelGridder::new(3, 4, 4).unwrap().grid(&ev, 0, 10).unwrap();
        assert!(g.data.iter().all(|&v| v == 0.0));
        assert_eq!(drops, VoxelDrops { outside_window: 1, outside_grid: 2 });
        assert!(VoxelGridder::new(3, 4, 4).unwrap().grid(&ev, 10, 10).is_err());
    }

    #[test]
    fn reused_gridder_matches_a_fresh_one() {
        let a = Events::from_arrays(vec![0.5, 2.25, 1.0], vec![0.5, 1.75, 0.0], vec![0, 30, 60], vec![1, -1, 1]).unwrap();
        let b = Events::from_arrays(vec![3.5, 0.0], vec![2.5, 1.0], vec![10, 90], vec![-1, -1]).unwrap();
        let mut g = VoxelGridder::new(3, 4, 5).unwrap();
        g.grid(&a, 0, 100).unwrap();
        let (second, _) = g.grid(&b, 0, 100).unwrap();
        let (fresh, _) = VoxelGridder::new(3, 4, 5).unwrap().grid(&b, 0, 100).unwrap();
        assert_eq!(second, fresh);
        assert!(second.data.iter().any(|&v| v != 0.0));
    }

    #[test]
    fn padding_puts_zeros_bottom_right() {
        let g = VoxelGrid { bins: 1, height: 1, width: 2, data: vec![1.0, 2.0] };
        let mut out = vec![9.0; 6];
        g.write_padded(&mut out, 2, 3).unwrap();
        assert_eq!(out, vec![1.0, 2.0, 0.0, 0.0, 0.0, 0.0]);
        assert!(g.write_padded(&mut out, 1, 1).is_err());
    }
}
