//! Winograd's minimal filtering F(2x2, 3x3) (Lavin and Gray, CVPR 2016) over (H, W) for the
//! stride-1, 3 x 3 (x kD) convolutions, the taps along D summed directly: the 3D-Conv and
//! hourglass 3 x 3 x 3 convolutions of the cost-volume aggregation (Table B1) and the
//! encoders' 3 x 3 ones as depth-1 convolutions.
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

use super::Plan;
use crate::DisjointOut;
use crate::parallel::for_each_task;
use std::arch::x86_64::*;
use std::cell::RefCell;

/// Output tiles per task along W: two vectors of eight (2 x 16 output columns).
const TILES: usize = 16;
/// Output channels per register block: 6 x 2 accumulators, two tile vectors and one
/// broadcast weight use 15 of the 16 AVX2 registers.
const OB: usize = 6;

/// Whether [`run`] can compute this convolution: stride 1 and no dilation over (H, W), a 3 x 3
/// kernel there, and no dilation along D (its taps are then consecutive input planes, which
/// the ring of transformed planes relies on).
pub(super) fn computes(p: &Plan<'_>) -> bool {
    !p.g.transposed
        && p.g.strides[1] == 1
        && p.g.strides[2] == 1
        && p.g.dilations == [1, 1, 1]
        && p.k[1] == 3
        && p.k[2] == 3
}

/// Whether it is the faster path: enough output channels to fill a register block (the
/// single-channel classifiers stay direct) and a sum over at least 16 (input channel, D tap)
/// pairs: with fewer the transforms cost more than the multiplications saved (the encoders'
/// 12-channel 2D convolutions ran 0.9x the direct kernel, their 24-channel ones 1.4x;
/// `conv3d_probe`).
pub(super) fn applies(p: &Plan<'_>) -> bool {
    computes(p) && p.cout >= 4 && p.cin * p.k[0] >= 16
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
    let [batch, _, _, yh, yw] = p.y;
    let u = transform_weights(p, w);
    let out = DisjointOut::new(out);
    let (tile_rows, chunks) = (yh.div_ceil(2), yw.div_ceil(2 * TILES));
    for_each_task(batch * tile_rows * chunks, |t| {
        let tile = (t / (tile_rows * chunks), t / chunks % tile_rows, t % chunks);
        SCRATCH.with_borrow_mut(|scratch| task(p, x, &u, b, out, tile, scratch));
    });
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
