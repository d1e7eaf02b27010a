//! Bilinear taps and the gathers the two warps share (Eq. 1 and the spatial part of Eq. 3).
//!
//! A warp computes, for one band of rows, each pixel's bilinear taps ([`TapRun`]) or each
//! output's interpolation along disparity ([`LerpRun`]) once, then applies them to many planes
//! (every channel, and every disparity plane of a cost volume). Three paths, chosen from
//! [`crate::cpu::level`], give the same bits:
//! * scalar (here);
//! * AVX2 (with FMA), `avx2.rs`: eight-lane gathers;
//! * AVX-512, `avx512.rs`: groups of up to 16 consecutive entries of the band (a group of taps may end one
//!   image row and start the next). Where the flow is smooth (a network's is), a group's values
//!   lie in a few rows of the plane (or a few disparity planes), so the group reads those with
//!   contiguous loads and picks each lane's value with a permute (or a masked blend) instead of
//!   gathering it: a gather costs a load per element, and gathers were 70 % of a warp's time.
//!   Taps mostly take a *pair window*: their top taps from two loads of 16 values (one run of
//!   32, or one run per cluster of lanes where the flow's row offset steps inside the group),
//!   their bottom taps from the same a row further; 4 loads and 4 permutes per plane.
//!   Other groups (flows that spread a group over more rows or columns, every sample point
//!   outside or NaN, the rare window that lies partly outside the plane) gather.
//!
//! A neighbour outside the plane contributes exactly 0 on every path (masked, not read), so
//! non-finite values in a plane reach only the samples that read them inside the plane.

use std::ops::Range;

use crate::cpu::Level;
use crate::DisjointOut;

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;

/// Entries per AVX-512 group.
const LANES: usize = 16;

/// Largest plane (`H * W`) the gathers index: their indices are 32-bit, as AVX2's are.
pub(crate) const MAX_PLANE: usize = i32::MAX as usize;

/// How one AVX-512 group of up to [`LANES`] consecutive entries reads its values: from a window
/// of `rows` rows (disparity planes of a [`LerpRun`], from `base`; for a [`TapRun`], with
/// `rows == 2` a pair window, its `rows_at` the starts of four loads of 16 plane values (top
/// taps' two, bottom taps' two), with 3 or 4 rows of 32 plane values starting at its
/// `rows_at`), or, with `rows == 0`, by gathering.
#[derive(Clone, Copy, Debug, Default)]
struct Group {
    /// Index of the group's first entry in the run.
    start: u32,
    /// Its lanes, the first `n` of 16 ([`lane_mask`]).
    lanes: u16,
    rows: u8,
    /// TapRun: some tap of the group is outside the plane (masked to 0).
    border: bool,
    base: u32,
    /// Lanes whose first window row is row 1, row 2 (the others': row 0).
    shifted: [u16; 2],
    /// TapRun: per tap, the lanes whose neighbour is inside the plane (the others read 0).
    inside: [u16; 4],
}

/// The mask of the first `lanes` of 16 (all 16 from 16 on).
#[cfg(target_arch = "x86_64")]
pub(crate) fn lane_mask(lanes: usize) -> u16 {
    if lanes >= LANES { !0 } else { (1u16 << lanes) - 1 }
}

/// Bilinear taps of one sample point in an `h x w` plane: four in-plane indices and their
/// weights. Integer coordinates are pixel centres; a neighbour outside the plane contributes
/// exactly 0 (its bit in `inside` is clear; index and weight 0), whatever the plane holds.
#[derive(Clone, Copy)]
struct Taps {
    idx: [u32; 4],
    wt: [f32; 4],
    /// Bit `j`: neighbour `j` is inside the plane.
    inside: u8,
}

impl Taps {
    /// Taps of the point `(sx, sy)`; `h * w` must fit [`MAX_PLANE`]. A NaN or infinite
    /// coordinate fails the range test and gives all-zero weights, so the integer conversions
    /// only ever see values in `(-1, w)` / `(-1, h)`.
    #[inline(always)]
    fn new(h: usize, w: usize, sx: f32, sy: f32) -> Taps {
        let mut t = Taps {
            idx: [0; 4],
            wt: [0.0; 4],
            inside: 0,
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
                t.inside |= 1 << k;
            }
        }
        t
    }
}

/// The bilinear taps of a band of rows, as structure of arrays.
#[derive(Default)]
pub(crate) struct TapRun {
    idx: [Vec<u32>; 4],
    wt: [Vec<f32>; 4],
    /// Per entry, [`Taps::inside`].
    inside: Vec<u8>,
    /// Plane size `h x w` the taps index.
    h: usize,
    w: usize,
    path: Level,
    /// AVX-512 only: the groups, and per entry its lane's column in its group's window.
    groups: Vec<Group>,
    /// Per group, where in a plane each of its loads (pair windows) or window rows starts.
    rows_at: Vec<[u32; 4]>,
    local: Vec<i32>,
}

impl TapRun {
    /// The taps of every pixel `(row, col)` of `rows` in an `h x w` plane, sampling at
    /// `(col + fx, row + fy)`; `fx`, `fy` are whole `h x w` flow planes.
    pub(crate) fn build(&mut self, h: usize, w: usize, rows: Range<usize>, fx: &[f32], fy: &[f32]) {
        self.build_with(crate::cpu::level(), h, w, rows, fx, fy);
    }

    fn build_with(&mut self, path: Level, h: usize, w: usize, rows: Range<usize>, fx: &[f32], fy: &[f32]) {
        assert!(fx.len() == h * w && fy.len() == h * w && rows.end <= h && h * w <= MAX_PLANE);
        self.groups.clear();
        self.rows_at.clear();
        (self.h, self.w, self.path) = (h, w, path);
        #[cfg(target_arch = "x86_64")]
        if path == Level::Avx512 {
            // SAFETY: AVX-512F is present (`path` comes from `cpu::level`); the flow planes
            // are `h x w` and `rows` within `h` (asserted).
            return unsafe { self.build_avx512(rows, fx, fy) };
        }
        self.idx.iter_mut().for_each(Vec::clear);
        self.wt.iter_mut().for_each(Vec::clear);
        self.inside.clear();
        for row in rows {
            for col in 0..w {
                let i = row * w + col;
                self.push(Taps::new(h, w, col as f32 + fx[i], row as f32 + fy[i]));
            }
        }
    }

    fn push(&mut self, t: Taps) {
        for k in 0..4 {
            self.idx[k].push(t.idx[k]);
            self.wt[k].push(t.wt[k]);
        }
        self.inside.push(t.inside);
    }

    fn len(&self) -> usize {
        self.idx[0].len()
    }

    /// `out[k]` = the bilinear sample of `plane` at the run's taps `k` (`out` as long as the run).
    #[cfg(test)]
    fn sample(&self, plane: &[f32], out: &mut [f32]) {
        let len = out.len();
        // SAFETY: `out` is borrowed exclusively for the call.
        unsafe { self.sample_planes(plane, DisjointOut::new(out), 0, len) };
    }

    /// Samples each of the consecutive `h x w` planes of `planes` at the run's taps: plane `q`
    /// into the run's length of values from `out` index `first + q * stride`. The AVX-512 path
    /// loads a group's taps once per [`PLANE_BLOCK`] planes.
    ///
    /// # Safety
    /// No other task reads or writes those values of `out` meanwhile (their bounds are checked).
    pub(crate) unsafe fn sample_planes(&self, planes: &[f32], out: DisjointOut, first: usize, stride: usize) {
        let plane = self.h * self.w;
        assert!(plane > 0 && planes.len().is_multiple_of(plane));
        let (count, len) = (planes.len() / plane, self.len());
        let out = out.strided_ptr(first, stride, count, len);
        match self.path {
            // SAFETY: the path was detected on this machine; every index is below `h * w`,
            // a plane's length, which fits i32; window groups were checked against it when
            // built; the output runs are in bounds (strided_ptr) and this task's (the caller's
            // contract).
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => unsafe { self.sample_avx512(planes, count, out, stride) },
            _ => {
                for (q, p) in planes.chunks_exact(plane).enumerate() {
                    // SAFETY: as above.
                    let o = unsafe { std::slice::from_raw_parts_mut(out.add(q * stride), len) };
                    match self.path {
                        // SAFETY: AVX2 and FMA were detected on this machine; indices as above.
                        #[cfg(target_arch = "x86_64")]
                        Level::Avx2 => unsafe { self.sample_avx2(p, o) },
                        _ => self.sample_scalar(p, o),
                    }
                }
            }
        }
    }

    fn sample_scalar(&self, plane: &[f32], out: &mut [f32]) {
        for (k, o) in out.iter_mut().enumerate() {
            *o = self.sample_one(plane, k);
        }
    }

    /// The same fused multiply-adds in the same order as the vector lanes, so all paths give
    /// the same bits.
    #[inline(always)]
    fn sample_one(&self, plane: &[f32], k: usize) -> f32 {
        let inside = self.inside[k];
        let v = |j: usize| if inside & (1 << j) != 0 { plane[self.idx[j][k] as usize] } else { 0.0 };
        let wt = |j: usize| self.wt[j][k];
        let s = v(1).mul_add(wt(1), v(0) * wt(0));
        v(3).mul_add(wt(3), v(2).mul_add(wt(2), s))
    }
}

/// Planes a group of taps is applied to before the next group (AVX-512 path).
const PLANE_BLOCK: usize = 4;

/// Orders the non-temporal stores of [`LerpRun::lerp`] before later stores (their data visible
/// to the thread that reads it next); a no-op off x86-64.
pub(crate) fn store_fence() {
    // SAFETY: SSE is baseline on x86-64.
    #[cfg(target_arch = "x86_64")]
    unsafe {
        std::arch::x86_64::_mm_sfence()
    };
}

/// Linear interpolations along an axis of `planes` planes of `band` values each (Eq. 3 along
/// disparity): entry `(p, k)` has a coordinate `c`, clamped to `[0, planes - 1]` (border), and
/// is `v(c0) + f (v(c0 + 1) - v(c0))` (one fused multiply-add) with `c0 = floor(c)`,
/// `f = c - c0`, `v(q) = values[q * band + k]`. A NaN coordinate reads plane `planes` with weight 0: the
/// caller's values hold two zero planes after the last (plane `planes` is also the upper
/// neighbour of the last plane).
#[derive(Default)]
pub(crate) struct LerpRun {
    lo: Vec<u32>,
    frac: Vec<f32>,
    max_lo: usize,
    band: usize,
    path: Level,
    /// AVX-512 only: `groups_per_plane` groups per plane.
    groups: Vec<Group>,
    groups_per_plane: usize,
}

impl LerpRun {
    /// The interpolations of `coords` (`[planes, band]`). `phase` is where, modulo 16 floats,
    /// the outputs of [`lerp`](Self::lerp) will start in memory: the AVX-512 groups are cut so
    /// that full groups are 64-byte aligned there, for streaming stores.
    pub(crate) fn build(&mut self, coords: &[f32], planes: usize, band: usize, phase: usize) {
        self.build_with(crate::cpu::level(), coords, planes, band, phase);
    }

    fn build_with(&mut self, path: Level, coords: &[f32], planes: usize, band: usize, phase: usize) {
        assert!(coords.len() == planes * band && band > 0 && planes > 0);
        assert!((planes + 2).saturating_mul(band) <= MAX_PLANE);
        self.groups.clear();
        (self.band, self.path, self.max_lo) = (band, path, 0);
        #[cfg(target_arch = "x86_64")]
        if path == Level::Avx512 {
            // A plane's groups: a first short one up to the alignment, then 16s.
            let first = (LANES - phase % LANES) % LANES;
            // SAFETY: AVX-512F is present (`path` comes from `cpu::level`); coords holds
            // `planes * band` values (asserted).
            return unsafe { self.build_avx512(coords, planes, first) };
        }
        self.lo.clear();
        self.frac.clear();
        let c_max = (planes - 1) as f32;
        for (e, &c) in coords.iter().enumerate() {
            let c = c.clamp(0.0, c_max);
            // c >= 0: truncation is floor.
            let (c0, f) = if c.is_nan() { (planes, 0.0) } else { (c as usize, c - (c as usize) as f32) };
            let lo = c0 * band + e % band;
            self.lo.push(lo as u32); // < (planes + 1) * band <= MAX_PLANE
            self.frac.push(f);
            self.max_lo = self.max_lo.max(lo);
        }
    }

    /// Plane `p` of the run (`band` entries) interpolated in `values`, into `out`. With
    /// `stream`, the AVX-512 path writes full 64-byte-aligned groups with non-temporal stores
    /// (for outputs far larger than the caches: a write then does not first read its line);
    /// the caller then issues [`store_fence`] before the data is read elsewhere.
    pub(crate) fn lerp(&self, p: usize, values: &[f32], out: &mut [f32], stream: bool) {
        let band = self.band;
        assert!(out.len() == band && (p + 1) * band <= self.lo.len() && values.len() <= MAX_PLANE);
        assert!(self.max_lo + band < values.len(), "LerpRun: index out of range");
        let range = p * band..(p + 1) * band;
        match self.path {
            // SAFETY: the path was detected on this machine; every entry's two values are in
            // `values` (checked above against the run's largest index), whose length fits i32.
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => unsafe { self.lerp_avx512(p, values, out, stream) },
            // SAFETY: as above, for AVX2 and FMA.
            #[cfg(target_arch = "x86_64")]
            Level::Avx2 => unsafe { avx2::lerp_avx2(values, &self.lo[range.clone()], band, &self.frac[range], out) },
            _ => {
                for ((o, &i), &f) in out.iter_mut().zip(&self.lo[range.clone()]).zip(&self.frac[range]) {
                    *o = lerp(values[i as usize], values[i as usize + band], f);
                }
            }
        }
    }
}

/// `a + f (b - a)` with one fused multiply-add, as the vector paths compute it.
#[inline(always)]
fn lerp(a: f32, b: f32, f: f32) -> f32 {
    f.mul_add(b - a, a)
}

/// `floor` of a finite `v` in `(-1, isize::MAX)`, without a libm call (baseline x86-64 has no
/// rounding instruction): truncate, then step down for negative fractions.
#[inline(always)]
fn floor(v: f32) -> isize {
    let t = v as isize;
    if (t as f32) > v { t - 1 } else { t }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(p: &[f32], h: usize, w: usize, sx: f32, sy: f32) -> f32 {
        // A 1-row plane of flows whose only pixel (0, 0) samples at (sx, sy).
        let mut run = TapRun::default();
        let (fx, fy) = (vec![sx; h * w], vec![sy; h * w]);
        run.build(h, w, 0..1, &fx, &fy);
        let mut out = vec![0.0; w];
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

    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f32 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (self.0 >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        }
    }

    /// Flow planes of one kind: smooth (mostly windows), smooth with rows spread 1 or 2 apart
    /// within a group (3- and 4-row windows), random (mostly gathers), and non-finite spots.
    fn flows(kind: usize, h: usize, w: usize, rng: &mut Lcg) -> (Vec<f32>, Vec<f32>) {
        let n = h * w;
        let mut fx: Vec<f32> = (0..n).map(|i| 0.8 * ((i % w) as f32 * 0.11).sin() + 0.2 * rng.next()).collect();
        let mut fy: Vec<f32> = (0..n).map(|i| 0.7 * ((i / w) as f32 * 0.3 + (i % w) as f32 * 0.05).cos()).collect();
        match kind {
            1 => fy.iter_mut().enumerate().for_each(|(i, v)| *v += ((i % w) % 3) as f32 * 0.9),
            2 => {
                fx.iter_mut().for_each(|v| *v = 8.0 * rng.next());
                fy.iter_mut().for_each(|v| *v = 8.0 * rng.next());
            }
            3 => {
                for (i, v) in [f32::NAN, f32::INFINITY, -1e30, 1e30, f32::NEG_INFINITY].into_iter().enumerate() {
                    fx[(i * 37) % n] = v;
                    fy[(i * 53 + 5) % n] = v;
                }
            }
            _ => {}
        }
        (fx, fy)
    }

    #[test]
    fn every_path_gives_the_scalar_bits() {
        let mut rng = Lcg(3);
        let (mut windows, mut straddling, mut split_tails, mut outside) = ([0usize; 5], 0, 0, [0usize; 4]);
        let mut two_runs = 0;
        for (h, w) in [(1, 1), (3, 5), (9, 16), (10, 17), (12, 33), (11, 87)] {
            let plane: Vec<f32> = (0..h * w).map(|_| rng.next()).collect();
            for kind in 0..4 {
                let (fx, fy) = flows(kind, h, w, &mut rng);
                for rows in [0..h, h / 3..h.min(h / 3 + 4)] {
                    let mut want = vec![0.0; rows.len() * w];
                    let mut scalar = TapRun::default();
                    scalar.build_with(Level::Scalar, h, w, rows.clone(), &fx, &fy);
                    scalar.sample(&plane, &mut want);
                    for path in crate::cpu::levels() {
                        let mut run = TapRun::default();
                        run.build_with(path, h, w, rows.clone(), &fx, &fy);
                        assert!(run.idx == scalar.idx && run.wt.iter().zip(&scalar.wt).all(|(a, b)| a.iter().zip(b).all(|(a, b)| a.to_bits() == b.to_bits())), "{path:?} taps {h}x{w} kind {kind}");
                        let mut got = vec![f32::NAN; want.len()];
                        run.sample(&plane, &mut got);
                        for (k, (g, s)) in got.iter().zip(&want).enumerate() {
                            assert_eq!(g.to_bits(), s.to_bits(), "{path:?} {h}x{w} kind {kind} entry {k}");
                        }
                        // Three planes at once (the plane, its negation, zeros), into runs 5
                        // values further apart than their length.
                        let planes: Vec<f32> = plane.iter().chain(&plane.iter().map(|v| -v).collect::<Vec<_>>()).chain(&vec![0.0; h * w]).copied().collect();
                        let stride = want.len() + 5;
                        let mut many = vec![f32::NAN; 3 * stride];
                        // SAFETY: `many` is borrowed exclusively for the call.
                        unsafe { run.sample_planes(&planes, DisjointOut::new(&mut many), 0, stride) };
                        for (k, s) in want.iter().enumerate() {
                            assert_eq!(many[k].to_bits(), s.to_bits());
                            assert_eq!(many[stride + k], -s);
                            assert_eq!(many[2 * stride + k], 0.0);
                        }
                        assert!(many[want.len()..stride].iter().all(|v| v.is_nan()), "wrote between the runs");
                        run.groups.iter().for_each(|g| windows[g.rows as usize] += 1);
                        straddling += run.groups.iter().filter(|g| g.rows > 0 && g.start as usize % w + g.lanes.count_ones() as usize > w).count();
                        // The second part of a group split at a row end (not the first lanes).
                        split_tails += run.groups.iter().filter(|g| g.rows > 0 && g.lanes & 1 == 0).count();
                        // Pair windows whose two runs of 16 are apart (two clusters of lanes).
                        let pairs = || run.groups.iter().zip(&run.rows_at).filter(|(g, _)| g.rows == 2);
                        two_runs += pairs().filter(|(_, at)| at[1] != at[0] + 16).count();
                        // Values from offset 0 stand in for loads wholly outside the plane: the
                        // top taps' above row 0 (the bottom ones then not a row further) and
                        // the bottom taps' below row h - 1 (the top ones then not at offset 0).
                        for (_, at) in pairs() {
                            outside[0] += usize::from(at[0] == 0 && at[2] as usize != w);
                            outside[1] += usize::from(at[2] == 0 && at[0] != 0);
                        }
                        // Likewise for window rows -1 (the next row then starts within row 0)
                        // and h (any later window row at offset 0).
                        for (g, at) in run.groups.iter().zip(&run.rows_at).filter(|(g, _)| g.rows > 2) {
                            outside[2] += usize::from(at[0] == 0 && (at[1] as usize) < w);
                            outside[3] += usize::from(at[1..g.rows as usize].contains(&0));
                        }
                    }
                }
            }
        }
        // The AVX-512 runs above used pair windows of one and two runs, windows of 3 and 4
        // rows, windows across a row end and groups split there, windows with loads or rows
        // outside the plane, and gathers.
        if crate::cpu::level() == Level::Avx512 {
            assert!(windows.iter().enumerate().all(|(r, &n)| r == 1 || n > 0), "{windows:?}");
            assert!(two_runs > 0 && two_runs < windows[2], "pair windows of two runs: {two_runs} of {}", windows[2]);
            assert!(straddling > 0 && split_tails > 0, "windows across a row end {straddling}, split there {split_tails}");
            assert!(outside.iter().all(|&n| n > 0), "windows with loads or rows outside the plane: {outside:?}");
        }
    }

    #[test]
    fn outside_neighbours_read_zero_whatever_the_plane_holds() {
        // Non-finite values on the border: a sample half a pixel outside reads its inside
        // neighbours only, so its output is finite iff they are; every path agrees.
        let (h, w) = (6, 37);
        let mut plane: Vec<f32> = (0..h * w).map(|v| (v % 7) as f32).collect();
        plane[0] = f32::NAN; // (0, 0)
        plane[w - 1] = f32::INFINITY; // (0, w - 1)
        plane[(h - 1) * w] = f32::NEG_INFINITY; // (h - 1, 0)
        // Left half of each row samples half a pixel left, the right half half a pixel right.
        let fx: Vec<f32> = (0..h * w).map(|i| if i % w < w / 2 { -0.5 } else { 0.5 }).collect();
        let fy = vec![0.25; h * w];
        let mut scalar = TapRun::default();
        scalar.build_with(Level::Scalar, h, w, 0..h, &fx, &fy);
        let mut want = vec![0.0; h * w];
        scalar.sample(&plane, &mut want);
        for (i, &v) in want.iter().enumerate() {
            let (row, col) = (i / w, i % w);
            let reads = |r: usize, c: usize| row.abs_diff(r) <= 1 && r >= row && (col == c || (col.abs_diff(c) == 1 && (c < col) == (col < w / 2)));
            let poisoned = reads(0, 0) || reads(0, w - 1) || reads(h - 1, 0);
            assert_eq!(v.is_finite(), !poisoned, "pixel ({row}, {col}) = {v}");
        }
        let mut border_windows = 0;
        for path in crate::cpu::levels() {
            let mut run = TapRun::default();
            run.build_with(path, h, w, 0..h, &fx, &fy);
            let mut got = vec![0.0; h * w];
            run.sample(&plane, &mut got);
            for (k, (g, s)) in got.iter().zip(&want).enumerate() {
                assert!(g.to_bits() == s.to_bits() || (g.is_nan() && s.is_nan()), "{path:?} entry {k}: {g} vs {s}");
            }
            border_windows += run.groups.iter().filter(|g| g.rows > 0 && g.border).count();
        }
        if crate::cpu::level() == Level::Avx512 {
            assert!(border_windows > 0, "no border group was read through a window");
        }
    }

    #[test]
    fn every_path_interpolates_alike() {
        let mut rng = Lcg(9);
        let mut windows = [0usize; 5];
        for (planes, rows, w) in [(1, 1, 1), (3, 2, 5), (12, 3, 17), (7, 2, 40)] {
            let band = rows * w;
            let values: Vec<f32> = (0..(planes + 2) * band).map(|v| if v < planes * band { rng.next() } else { 0.0 }).collect();
            for kind in 0..3 {
                let coords: Vec<f32> = (0..planes * band)
                    .map(|e| {
                        let (p, k) = (e / band, e % band);
                        match kind {
                            0 => p as f32 + 0.6 * (k as f32 * 0.2).sin(),
                            1 => p as f32 + (k % 3) as f32 * 0.9 - 0.1,
                            _ => [f32::NAN, 1e30, -1e30, f32::INFINITY, 20.0 * rng.next()][k % 5],
                        }
                    })
                    .collect();
                let mut scalar = LerpRun::default();
                scalar.build_with(Level::Scalar, &coords, planes, band, 0);
                // Outputs at every alignment (`phase` as built, `at` as used), streamed or not.
                let mut buf = vec![f32::NAN; band + 32];
                let aligned = buf.as_ptr().align_offset(64);
                for (path, phase, at, stream) in crate::cpu::levels().into_iter().flat_map(|path| {
                    [(0, 0, false), (0, 0, true), (5, 5, true), (13, 13, true), (3, 7, true), (w % 16, 0, false)]
                        .map(|(phase, at, stream)| (path, phase, at, stream))
                }) {
                    let mut run = LerpRun::default();
                    run.build_with(path, &coords, planes, band, phase);
                    for p in 0..planes {
                        let mut want = vec![0.0; band];
                        scalar.lerp(p, &values, &mut want, false);
                        let start = aligned + (16 - at) % 16;
                        let got = &mut buf[start..start + band];
                        got.fill(f32::NAN);
                        run.lerp(p, &values, got, stream);
                        store_fence();
                        for k in 0..band {
                            assert_eq!(got[k].to_bits(), want[k].to_bits(), "{path:?} plane {p} entry {k} kind {kind}");
                            // And the definition, by hand.
                            let c = coords[p * band + k].clamp(0.0, (planes - 1) as f32);
                            let def = if c.is_nan() {
                                0.0
                            } else {
                                let (c0, f) = (c.floor() as usize, c - c.floor());
                                lerp(values[c0 * band + k], values[(c0 + 1) * band + k], f)
                            };
                            assert_eq!(want[k].to_bits(), def.to_bits(), "definition, plane {p} entry {k}");
                        }
                    }
                    run.groups.iter().for_each(|g| windows[g.rows as usize] += 1);
                }
            }
        }
        if crate::cpu::level() == Level::Avx512 {
            assert!(windows.iter().enumerate().all(|(r, &n)| r == 1 || n > 0), "{windows:?}");
        }
    }

    #[test]
    #[should_panic(expected = "out of range")]
    fn lerp_refuses_values_too_short() {
        let mut run = LerpRun::default();
        run.build(&[1.5, 0.0], 2, 1, 0);
        run.lerp(0, &[0.0; 2], &mut [0.0], false);
    }

    #[test]
    fn floor_matches_std() {
        for v in [-0.999f32, -0.5, -1e-9, 0.0, 1e-9, 0.5, 1.0, 1.5, 86.999, 1e6 + 0.5] {
            assert_eq!(floor(v), v.floor() as isize, "{v}");
        }
    }
}
