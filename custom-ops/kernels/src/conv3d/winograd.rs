//! Winograd's minimal filtering F(2x2, 3x3) (Lavin and Gray, CVPR 2016) over (H, W) for the
//! stride-1, 3 x 3 (x kD) convolutions, the taps along D summed directly: the 3D-Conv and
//! hourglass 3 x 3 x 3 convolutions of the cost-volume aggregation (Table B1) and the
//! encoders' 3 x 3 ones as depth-1 convolutions, their dilated last stage included
//! ([`dilated`]).
//!
//! For a 4 x 4 input tile `d` and a 3 x 3 kernel slice `g`, the 2 x 2 outputs are
//!
//! ```text
//! Y = A^T [ (G g G^T) * (B^T d B) ] A          (* element-wise, summed over C_in and D taps)
//! B^T = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1]   G = [1 0 0; .5 .5 .5; .5 -.5 .5; 0 0 1]
//! A^T = [1 1 1 0; 0 1 -1 -1]
//! ```
//!
//! Why: 16 multiplications per (output channel, input channel, D tap) give four outputs where
//! the direct kernel needs 36, and the sum over input channels and D taps becomes, per tile
//! position, one small matrix product of `C_out x (kD C_in)` weights by `(kD C_in) x 16` tiles,
//! which keeps the FMA units busy at 12-64 channels. The transforms add and subtract only
//! (the halves of `G` are exact), so the rounding is that of a few more additions than the
//! direct sum: results agree with it to a few ulps of the accumulated values.
//!
//! A task is one row of 2 x 2 tiles, 16 tiles wide, of one batch item, for every output depth:
//! the transformed input planes it reads are kept in a ring of `kD` slots, so each is computed
//! once per task.

use super::{Conv3dGeometry, Plan};
use crate::DisjointOut;
use crate::parallel::for_each_task;
use std::arch::x86_64::*;
use std::cell::RefCell;
use std::sync::Mutex;

/// Output tiles per task along W: two vectors of eight (2 x 16 output columns).
const TILES: usize = 16;
/// Output channels per register block: 6 x 2 accumulators, two tile vectors and one
/// broadcast weight use 15 of the 16 AVX2 registers.
const OB: usize = 6;

/// Whether [`run`] can compute a convolution of geometry `g` and kernel size `k`: stride 1
/// over (H, W), a 3 x 3 kernel there, no dilation along D (its taps are then consecutive input
/// planes, which the ring of transformed planes relies on), and a dilation over (H, W) only
/// with pads that are multiples of it (each phase of the input is then a convolution of its
/// own with whole pads: [`dilated`]).
pub(super) fn computes(g: &Conv3dGeometry, k: [usize; 3]) -> bool {
    !g.transposed
        && g.strides[1] == 1
        && g.strides[2] == 1
        && g.dilations[0] == 1
        && g.pads_begin[1].is_multiple_of(g.dilations[1])
        && g.pads_begin[2].is_multiple_of(g.dilations[2])
        && k[1] == 3
        && k[2] == 3
}

/// Whether it is the faster path: enough output channels to fill a register block (the
/// single-channel classifiers stay direct) and a sum over at least 16 (input channel, D tap)
/// pairs: with fewer the transforms cost more than the multiplications saved (the encoders'
/// 12-channel 2D convolutions ran 0.9x the direct kernel, their 24-channel ones 1.4x;
/// `conv3d_probe`).
pub(super) fn applies(g: &Conv3dGeometry, k: [usize; 3], cin: usize, cout: usize) -> bool {
    computes(g, k) && cout >= 4 && cin * k[0] >= 16
}

/// `U = G g G^T` of every (output channel, input channel, D tap) as `[k_d][pos][block][c_in][6]`
/// (`pos` = 4 row + column of the 4 x 4 tile; zeros past `C_out` in the last block).
fn transform_weights(p: &Plan<'_>, w: &[f32]) -> Vec<f32> {
    let (kd, cin, blocks) = (p.k[0], p.cin, p.cout.div_ceil(OB));
    let g_rows = |g0: f32, g1: f32, g2: f32| [g0, 0.5 * (g0 + g1 + g2), 0.5 * (g0 - g1 + g2), g2];
    let mut u = vec![0.0f32; kd * 16 * blocks * cin * OB];
    for co in 0..p.cout {
        for ci in 0..cin {
            for a in 0..kd {
                let g = |i: usize, j: usize| p.weight(w, co, ci, (a * 3 + i) * 3 + j);
                // G g (4 x 3), then (G g) G^T (4 x 4).
                let gg: [[f32; 4]; 3] = std::array::from_fn(|j| g_rows(g(0, j), g(1, j), g(2, j)));
                for i in 0..4 {
                    for (j, v) in g_rows(gg[0][i], gg[1][i], gg[2][i]).into_iter().enumerate() {
                        u[(((a * 16 + i * 4 + j) * blocks + co / OB) * cin + ci) * OB + co % OB] = v;
                    }
                }
            }
        }
    }
    u
}

/// The convolution of `p` (one that it [`computes`]) on AVX2 + FMA.
pub(super) fn run(p: &Plan<'_>, x: &[f32], w: &[f32], b: &[f32], out: &mut [f32]) {
    let u = transform_weights(p, w);
    if p.g.dilations == [1, 1, 1] { tiles(p, x, &u, b, out) } else { dilated(p, x, &u, b, out) }
}

/// An undilated convolution from its transformed weights `u`.
fn tiles(p: &Plan<'_>, x: &[f32], u: &[f32], b: &[f32], out: &mut [f32]) {
    let [batch, _, _, yh, yw] = p.y;
    let out = DisjointOut::new(out);
    let (tile_rows, chunks) = (yh.div_ceil(2), yw.div_ceil(2 * TILES));
    for_each_task(batch * tile_rows * chunks, |t| {
        let tile = (t / (tile_rows * chunks), t / chunks % tile_rows, t % chunks);
        SCRATCH.with_borrow_mut(|scratch| task(p, x, u, b, out, tile, scratch));
    });
}

/// Where the phases of one axis lie in a mosaic: with dilation `d` the inputs `a, a + d, a +
/// 2d, ...` (phase `a`) alone make outputs `a, a + d, ...`, by an undilated 3-tap convolution
/// with pad `pads_begin / d`. The mosaic puts the `d` phases one after the other, each
/// followed by the zeros its last outputs read and the next phase's leading pad, so that one
/// undilated convolution over the mosaic computes every phase at once (whole tiles over the
/// width where `d` narrow planes would each end in a mostly empty chunk).
struct MosaicAxis {
    /// Per phase: its first row in the mosaic, its input rows, its output rows.
    phases: Vec<(usize, usize, usize)>,
    pad: usize,
    input: usize,
    output: usize,
}

impl MosaicAxis {
    fn new(input: usize, output: usize, d: usize, pad_begin: usize) -> MosaicAxis {
        let pad = pad_begin / d;
        let mut phases = Vec::with_capacity(d);
        let mut start = 0;
        for a in 0..d {
            let (xi, yo) = (input.saturating_sub(a).div_ceil(d), output.saturating_sub(a).div_ceil(d));
            phases.push((start, xi, yo));
            // The next phase begins past the rows this one's outputs read (up to row yo + 1 -
            // pad), and far enough that its leading pad reads none of this one's inputs. Two
            // phases' outputs may then share a mosaic row: its window holds only zeros, which
            // is right for both.
            start += (yo + 2).saturating_sub(pad).max(xi + pad);
        }
        let input = phases.iter().map(|&(start, xi, _)| start + xi).max().unwrap_or(0);
        let output = phases.iter().map(|&(start, _, yo)| start + yo).max().unwrap_or(0);
        MosaicAxis { phases, pad, input, output }
    }
}

/// A convolution dilated over (H, W): its input phases gathered into a [`MosaicAxis`] mosaic
/// per axis, one undilated convolution over it, and its outputs scattered back.
fn dilated(p: &Plan<'_>, x: &[f32], u: &[f32], b: &[f32], out: &mut [f32]) {
    let [n, cin, xd, xh, xw] = p.x;
    let [_, cout, yd, yh, yw] = p.y;
    let (dh, dw) = (p.g.dilations[1], p.g.dilations[2]);
    let (mh, mw) = (MosaicAxis::new(xh, yh, dh, p.g.pads_begin[1]), MosaicAxis::new(xw, yw, dw, p.g.pads_begin[2]));
    let g = Conv3dGeometry {
        dilations: [1; 3],
        pads_begin: [p.g.pads_begin[0], mh.pad, mw.pad],
        pads_end: [p.g.pads_end[0], 0, 0],
        ..*p.g
    };
    let xs = [n, cin, xd, mh.input, mw.input];
    let ys = [n, cout, yd, mh.output, mw.output];
    let mosaic = Plan::new(&g, xs, [cout, cin, p.k[0], 3, 3], ys);
    // Every mosaic input value outside the phases is a zero the convolution reads; every
    // mosaic output value is written by `tiles`.
    let mut xm = take_buffer(xs.iter().product());
    let (plane_in, mosaic_in) = (xh * xw, mh.input * mw.input);
    let planes = DisjointOut::new(&mut xm);
    let cols = phase_columns(&mw, false);
    for_each_task(n * cin * xd, |k| {
        // SAFETY: task `k` alone writes mosaic plane `k`.
        let dst = unsafe { planes.slice(k * mosaic_in, mosaic_in) };
        let src = &x[k * plane_in..][..plane_in];
        for (row, phase_row) in phase_rows(&mh, dh, false) {
            let (s, d) = (&src[row * xw..][..xw], &mut dst[phase_row * mw.input..][..mw.input]);
            for (c, &(start, len)) in cols.iter().enumerate() {
                let s = s.get(c..).unwrap_or(&[]);
                d[start..start + len].iter_mut().zip(s.iter().step_by(dw)).for_each(|(d, s)| *d = *s);
            }
        }
    });
    let mut ym = take_buffer(ys.iter().product());
    tiles(&mosaic, &xm, u, b, &mut ym);
    let (plane_out, mosaic_out) = (yh * yw, mh.output * mw.output);
    let planes = DisjointOut::new(out);
    let cols = phase_columns(&mw, true);
    for_each_task(n * cout * yd, |k| {
        // SAFETY: task `k` alone writes output plane `k`.
        let dst = unsafe { planes.slice(k * plane_out, plane_out) };
        let src = &ym[k * mosaic_out..][..mosaic_out];
        for (row, phase_row) in phase_rows(&mh, dh, true) {
            let (s, d) = (&src[phase_row * mw.output..][..mw.output], &mut dst[row * yw..][..yw]);
            for (c, &(start, len)) in cols.iter().enumerate() {
                let d = d.get_mut(c..).unwrap_or(&mut []);
                d.iter_mut().step_by(dw).zip(&s[start..start + len]).for_each(|(d, s)| *d = *s);
            }
        }
    });
    give_back(xm);
    give_back(ym);
}

/// Mosaic buffers kept between calls: a fresh megabyte per call, faulted in page by page,
/// took a third of the dilated convolution's time.
static BUFFERS: Mutex<Vec<Vec<f32>>> = Mutex::new(Vec::new());

/// `len` zeros in a kept buffer (or a new one).
fn take_buffer(len: usize) -> Vec<f32> {
    let mut v = BUFFERS.lock().unwrap_or_else(|p| p.into_inner()).pop().unwrap_or_default();
    v.clear();
    v.resize(len, 0.0);
    v
}

/// Keeps `v` for a later call (at most four: two calls at once).
fn give_back(v: Vec<f32>) {
    let mut kept = BUFFERS.lock().unwrap_or_else(|p| p.into_inner());
    if kept.len() < 4 {
        kept.push(v);
    }
}

/// The rows of one plane's phases, inputs (`outputs` false) or outputs: (row of the original
/// plane, row of the mosaic). Row phase `a` holds the original rows `a, a + d_H, ...`.
fn phase_rows(mh: &MosaicAxis, dh: usize, outputs: bool) -> impl Iterator<Item = (usize, usize)> + '_ {
    mh.phases
        .iter()
        .enumerate()
        .flat_map(move |(a, &(start, xi, yo))| (0..if outputs { yo } else { xi }).map(move |i| (a + dh * i, start + i)))
}

/// Per column phase (the original columns `c, c + d_W, ...`), its first mosaic column and its
/// input (`outputs` false) or output length.
fn phase_columns(mw: &MosaicAxis, outputs: bool) -> Vec<(usize, usize)> {
    mw.phases.iter().map(|&(start, xj, yj)| (start, if outputs { yj } else { xj })).collect()
}

/// Each thread's buffers, kept between calls (a few hundred kB at most: the ring of
/// transformed planes and the products); allocated per task they cost a tenth of a call.
#[derive(Default)]
struct Scratch {
    ring: Vec<f32>,
    held: Vec<usize>,
    m: Vec<f32>,
    slots: Vec<(usize, usize)>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::default();
}

/// One task: batch item `n`, row `ty` of tiles, chunk `chunk` of 16 tiles, every output depth.
fn task(
    p: &Plan<'_>,
    x: &[f32],
    u: &[f32],
    b: &[f32],
    out: DisjointOut,
    (n, ty, chunk): (usize, usize, usize),
    scratch: &mut Scratch,
) {
    let blocks = p.cout.div_ceil(OB);
    let plane = 16 * p.cin * TILES;
    let kd = p.k[0];
    let Scratch { ring, held, m, slots } = scratch;
    // Every value of a ring slot and of `m` is written before it is read: no zeroing.
    if ring.len() < kd * plane {
        ring.resize(kd * plane, 0.0);
    }
    if m.len() < 16 * blocks * OB * TILES {
        m.resize(16 * blocks * OB * TILES, 0.0);
    }
    held.clear();
    held.resize(kd, usize::MAX);
    for zd in 0..p.y[2] {
        slots.clear();
        for &(k, id) in &p.taps_d[zd] {
            // The taps of one output depth are consecutive planes: distinct slots.
            let s = id % kd;
            if held[s] != id {
                // SAFETY: AVX2 and FMA are present (the caller's `level`).
                unsafe { transform_input(p, x, (n, id, ty, chunk), &mut ring[s * plane..][..plane]) };
                held[s] = id;
            }
            slots.push((k, s));
        }
        // SAFETY: as above; `ring` holds `kD` planes of `16 C_in TILES` values, `u`
        // `kD 16 blocks C_in OB`, `m` `16 blocks OB TILES`, and every `(k, s)` is below `kD`.
        unsafe { multiply(u, ring, slots, p.cin, blocks, m) };
        // SAFETY: as above; this task alone writes rows `2 ty, 2 ty + 1` of columns
        // `32 chunk ..` of output depth `zd` (every channel).
        unsafe { transform_output(p, m, b, out, (n, zd, ty, chunk)) };
    }
}

/// `V = B^T d B` of the tiles of row `ty`, chunk `chunk`, input plane `(n, id)`, every input
/// channel, into `v` as `[pos][c_in][TILES]`; zeros outside the input.
#[target_feature(enable = "avx2,fma")]
unsafe fn transform_input(p: &Plan<'_>, x: &[f32], (n, id, ty, chunk): (usize, usize, usize, usize), v: &mut [f32]) {
    let [_, cin, xd, xh, xw] = p.x;
    let row0 = (2 * ty) as isize - p.g.pads_begin[1] as isize;
    let col0 = (2 * chunk * TILES) as isize - p.g.pads_begin[2] as isize;
    // The input columns of the chunk's tiles: 2 per tile plus the last tile's two more.
    const RUN: usize = 2 * TILES + 2;
    let (lo, hi) = (col0.max(0) as usize, ((col0 + RUN as isize).max(0) as usize).min(xw));
    let mut run = [0.0f32; RUN];
    for c in 0..cin {
        let plane = ((n * cin + c) * xd + id) * xh;
        // t[i][k][half]: the column transform (d B) of input row i of the tiles.
        let mut t = [[[_mm256_setzero_ps(); 2]; 4]; 4];
        for (i, ti) in t.iter_mut().enumerate() {
            let r = row0 + i as isize;
            if !(0..xh as isize).contains(&r) || lo >= hi {
                continue;
            }
            let start = (plane + r as usize) * xw;
            let q = if hi - lo == RUN {
                // Inside the row: read it in place (`lo = col0`, RUN values from there).
                x[start + lo..start + hi].as_ptr()
            } else {
                run.fill(0.0);
                run[(lo as isize - col0) as usize..][..hi - lo].copy_from_slice(&x[start + lo..start + hi]);
                run.as_ptr()
            };
            for (half, h) in [0usize, 16].into_iter().enumerate() {
                // SAFETY: the four loads end at `16 + 10 + 8 = 34 = RUN` values from `q`.
                let (a, b, a2, b2) = unsafe {
                    (_mm256_loadu_ps(q.add(h)), _mm256_loadu_ps(q.add(h + 8)), _mm256_loadu_ps(q.add(h + 2)), _mm256_loadu_ps(q.add(h + 10)))
                };
                // Even and odd columns apart: tile j's four columns are even[j], odd[j],
                // even[j + 1], odd[j + 1].
                let ((d0, d1), (d2, d3)) = (even_odd(a, b), even_odd(a2, b2));
                ti[0][half] = _mm256_sub_ps(d0, d2);
                ti[1][half] = _mm256_add_ps(d1, d2);
                ti[2][half] = _mm256_sub_ps(d2, d1);
                ti[3][half] = _mm256_sub_ps(d1, d3);
            }
        }
        let [t0, t1, t2, t3] = t;
        for k in 0..4 {
            for half in 0..2 {
                let (t0, t1, t2, t3) = (t0[k][half], t1[k][half], t2[k][half], t3[k][half]);
                let rows = [_mm256_sub_ps(t0, t2), _mm256_add_ps(t1, t2), _mm256_sub_ps(t2, t1), _mm256_sub_ps(t1, t3)];
                for (a, value) in rows.into_iter().enumerate() {
                    let at = (((a * 4 + k) * cin + c) * TILES) + 8 * half;
                    // SAFETY: `at + 8 <= 16 C_in TILES = v.len()`.
                    unsafe { _mm256_storeu_ps(v.as_mut_ptr().add(at), value) };
                }
            }
        }
    }
}

/// The even and the odd lanes of the 16 values `a, b`, in order.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn even_odd(a: __m256, b: __m256) -> (__m256, __m256) {
    let order = |v: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd::<0xD8>(_mm256_castps_pd(v)));
    (order(_mm256_shuffle_ps::<0x88>(a, b)), order(_mm256_shuffle_ps::<0xDD>(a, b)))
}

/// `M[pos] = sum over (D tap, c_in) of U[pos] V[pos]` for the 16 tile positions, into `m` as
/// `[pos][c_out (padded to blocks)][TILES]`. `slots`: (D tap, ring slot of its plane).
#[target_feature(enable = "avx2,fma")]
unsafe fn multiply(u: &[f32], ring: &[f32], slots: &[(usize, usize)], cin: usize, blocks: usize, m: &mut [f32]) {
    let plane = 16 * cin * TILES;
    debug_assert!(m.len() >= 16 * blocks * OB * TILES);
    for pos in 0..16 {
        for ob in 0..blocks {
            let mut acc = [[_mm256_setzero_ps(); 2]; OB];
            for &(k, s) in slots {
                // `s < kD`: the plane's `C_in TILES` values of `pos` are in `ring`; the block's
                // `C_in OB` weights of (k, pos) are in `u`.
                let v = ring[s * plane + pos * cin * TILES..][..cin * TILES].as_ptr();
                let w = u[((k * 16 + pos) * blocks + ob) * cin * OB..][..cin * OB].as_ptr();
                for c in 0..cin {
                    // SAFETY: `c TILES + 16 <= C_in TILES` values from `v`.
                    let (v0, v1) = unsafe { (_mm256_loadu_ps(v.add(c * TILES)), _mm256_loadu_ps(v.add(c * TILES + 8))) };
                    for (r, acc) in acc.iter_mut().enumerate() {
                        // SAFETY: `c OB + r < C_in OB` values from `w`.
                        let wr = unsafe { _mm256_broadcast_ss(&*w.add(c * OB + r)) };
                        acc[0] = _mm256_fmadd_ps(wr, v0, acc[0]);
                        acc[1] = _mm256_fmadd_ps(wr, v1, acc[1]);
                    }
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                let at = (pos * blocks * OB + ob * OB + r) * TILES;
                // SAFETY: `at + 16 <= 16 blocks OB TILES`.
                unsafe {
                    _mm256_storeu_ps(m.as_mut_ptr().add(at), acc[0]);
                    _mm256_storeu_ps(m.as_mut_ptr().add(at + 8), acc[1]);
                }
            }
        }
    }
}

/// `Y = A^T M A` plus the bias (and ReLU) of every output channel, written to output rows
/// `2 ty` and `2 ty + 1` (where inside) of depth `zd`, the chunk's columns (where inside).
#[target_feature(enable = "avx2,fma")]
unsafe fn transform_output(p: &Plan<'_>, m: &[f32], b: &[f32], out: DisjointOut, (n, zd, ty, chunk): (usize, usize, usize, usize)) {
    let [_, cout, yd, yh, yw] = p.y;
    let blocks = cout.div_ceil(OB);
    let zero = _mm256_setzero_ps();
    for (co, &bias) in b.iter().enumerate().take(cout) {
        let bias = _mm256_set1_ps(bias);
        for half in 0..2 {
            let col = 2 * (chunk * TILES + 8 * half);
            if col >= yw {
                break;
            }
            // s[a][j] = (M A)[a][j] per tile row a, then Y = A^T s.
            let mut s = [[zero; 2]; 4];
            for (a, sa) in s.iter_mut().enumerate() {
                // SAFETY: `(pos blocks OB + co) TILES + 8 half + 8 <= m.len()` for pos < 16.
                let mv = |j: usize| unsafe { _mm256_loadu_ps(m.as_ptr().add(((4 * a + j) * blocks * OB + co) * TILES + 8 * half)) };
                let (m0, m1, m2, m3) = (mv(0), mv(1), mv(2), mv(3));
                *sa = [_mm256_add_ps(_mm256_add_ps(m0, m1), m2), _mm256_sub_ps(_mm256_sub_ps(m1, m2), m3)];
            }
            for (rr, oy) in [2 * ty, 2 * ty + 1].into_iter().enumerate() {
                if oy >= yh {
                    break;
                }
                let y = |j: usize| {
                    let v = if rr == 0 {
                        _mm256_add_ps(_mm256_add_ps(s[0][j], s[1][j]), s[2][j])
                    } else {
                        _mm256_sub_ps(_mm256_sub_ps(s[1][j], s[2][j]), s[3][j])
                    };
                    let v = _mm256_add_ps(v, bias);
                    if p.g.relu { _mm256_max_ps(v, zero) } else { v }
                };
                // Columns 2 j and 2 j + 1 of the eight tiles, interleaved.
                let (y0, y1) = (y(0), y(1));
                let (lo, hi) = (_mm256_unpacklo_ps(y0, y1), _mm256_unpackhi_ps(y0, y1));
                let (first, second) = (_mm256_permute2f128_ps::<0x20>(lo, hi), _mm256_permute2f128_ps::<0x31>(lo, hi));
                let count = 16.min(yw - col);
                let at = (((n * cout + co) * yd + zd) * yh + oy) * yw + col;
                // SAFETY: this task alone writes these values (see `run`).
                let dst = unsafe { out.slice(at, count) };
                if count == 16 {
                    // SAFETY: 16 values into a 16-value slice.
                    unsafe {
                        _mm256_storeu_ps(dst.as_mut_ptr(), first);
                        _mm256_storeu_ps(dst.as_mut_ptr().add(8), second);
                    }
                } else {
                    let mut row = [0.0f32; 16];
                    // SAFETY: 16 values into a 16-value array.
                    unsafe {
                        _mm256_storeu_ps(row.as_mut_ptr(), first);
                        _mm256_storeu_ps(row.as_mut_ptr().add(8), second);
                    }
                    dst.copy_from_slice(&row[..count]);
                }
            }
        }
    }
}
