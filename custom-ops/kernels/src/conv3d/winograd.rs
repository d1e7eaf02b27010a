//! Winograd's minimal filtering F(2x2, 3x3) (Lavin and Gray, CVPR 2016) over (H, W) for the
//! stride-1, 3 x 3 (x kD) convolutions, the taps along D summed directly: the 3D-Conv and
//! hourglass 3 x 3 x 3 convolutions of the cost-volume aggregation (Table B1) and the
//! encoders' 3 x 3 ones as depth-1 convolutions, their dilated last stage included
//! ([`dilated`]); and for the hourglasses' strided and transposed 7^3 convolutions, split into
//! stride-1 phases of 2 or 3 taps on F(2 x 2, th x tw) tiles ([`polyphase`]).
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
use std::sync::{Arc, Mutex};

/// Output tiles per task along W: two vectors of eight (2 x 16 output columns).
const TILES: usize = 16;
/// Output channels per register block: 6 x 2 accumulators, two tile vectors and one
/// broadcast weight use 15 of the 16 AVX2 registers.
const OB: usize = 6;

/// Whether [`run`] can compute a convolution of geometry `g` and kernel size `k`: no dilation
/// along D (its taps are then consecutive input planes, which the ring of transformed planes
/// relies on), and over (H, W) either stride 1 with a 3 x 3 kernel, dilated or not (with pads
/// that are multiples of the dilation: each phase of the input is then a convolution of its own
/// with whole pads, [`dilated`]), or a stride or a transposition whose phases all have 2 or 3
/// taps per axis ([`polyphase`]).
pub(super) fn computes(g: &Conv3dGeometry, k: [usize; 3]) -> bool {
    let stride_one = !g.transposed
        && g.strides[1] == 1
        && g.strides[2] == 1
        && g.pads_begin[1].is_multiple_of(g.dilations[1])
        && g.pads_begin[2].is_multiple_of(g.dilations[2])
        && k[1] == 3
        && k[2] == 3;
    g.dilations[0] == 1 && (stride_one || polyphase_axes(g, k).is_some())
}

/// Whether it is the faster path: enough output channels to fill a register block (the
/// single-channel classifiers stay direct) and a sum over at least 16 (input channel, D tap)
/// pairs: with fewer the transforms cost more than the multiplications saved (the encoders'
/// 12-channel 2D convolutions ran 0.9x the direct kernel, their 24-channel ones 1.4x;
/// `conv3d_probe`). The hourglasses' 7^3 stride-3 convolutions and their transposed ones
/// (12-24 channels, 7 D taps) are well past both.
pub(super) fn applies(g: &Conv3dGeometry, k: [usize; 3], cin: usize, cout: usize) -> bool {
    computes(g, k) && cout >= 4 && cin * k[0] >= 16
}

/// `G g`, one axis of the weight transform: F(2, 3) (`G` above) maps 3 taps to 4 values,
/// F(2, 2) (`G = [1 0; 1 1; 0 1]`) 2 taps to 3, F(2, 1) (`G = [1; 1]`, the direct product of
/// a polyphase phase with one tap) 1 to 2.
fn weight_axis(taps: usize, g: [f32; 3]) -> [f32; 4] {
    match taps {
        3 => [g[0], 0.5 * (g[0] + g[1] + g[2]), 0.5 * (g[0] - g[1] + g[2]), g[2]],
        2 => [g[0], g[0] + g[1], g[1], 0.0],
        _ => [g[0], g[0], 0.0, 0.0],
    }
}

/// `U = G_H g G_W^T` of every (output channel, input channel, D tap) as
/// `[k_d][pos][block][c_in][OB]` (`pos` = (tw + 1) row + column of the transformed tile; zeros
/// past `C_out` in the last block); `tap(co, ci, a, i, j)` is the weight of D tap `a`, tap
/// `(i, j)` of the (th x tw) kernel slice.
fn transform_weights(kd: usize, cin: usize, cout: usize, (th, tw): (usize, usize), tap: impl Fn(usize, usize, usize, usize, usize) -> f32) -> Vec<f32> {
    let (blocks, positions) = (cout.div_ceil(OB), (th + 1) * (tw + 1));
    let mut u = vec![0.0f32; kd * positions * blocks * cin * OB];
    for co in 0..cout {
        for ci in 0..cin {
            for a in 0..kd {
                let g = |i: usize, j: usize| if i < th && j < tw { tap(co, ci, a, i, j) } else { 0.0 };
                // G_H g ((th + 1) x tw), then (G_H g) G_W^T.
                let gg: [[f32; 4]; 3] = std::array::from_fn(|j| weight_axis(th, [g(0, j), g(1, j), g(2, j)]));
                for (i, ((&g0, &g1), &g2)) in gg[0].iter().zip(&gg[1]).zip(&gg[2]).enumerate().take(th + 1) {
                    for (j, v) in weight_axis(tw, [g0, g1, g2]).into_iter().take(tw + 1).enumerate() {
                        let pos = i * (tw + 1) + j;
                        u[(((a * positions + pos) * blocks + co / OB) * cin + ci) * OB + co % OB] = v;
                    }
                }
            }
        }
    }
    u
}

/// The convolution of `p` (one that it [`computes`]) on AVX2 + FMA.
pub(super) fn run(p: &Plan<'_>, x: &[f32], w: &[f32], b: &[f32], out: &mut [f32]) {
    if let Some(axes) = polyphase_axes(p.g, p.k) {
        return polyphase(p, &axes, x, w, b, out);
    }
    let u = kept_transform(p, w, || vec![transform_weights(p.k[0], p.cin, p.cout, (3, 3), |co, ci, a, i, j| p.weight(w, co, ci, (a * 3 + i) * 3 + j))]);
    if p.g.dilations == [1, 1, 1] { tiles(p, x, &u[0], b, out) } else { dilated(p, x, &u[0], b, out) }
}

/// A convolution's transformed weights, kept between calls: a network's weights are the same
/// every frame, and transforming them again took ~4 % of an MVSEC frame (perf).
struct KeptTransform {
    /// The call's weights (pointer and length, to find the entry), geometry and shapes.
    key: (usize, usize, Conv3dGeometry, [usize; 3], usize, usize),
    /// The weights' bits, compared whole: a hit is exact, whatever reuses the memory.
    weights: Vec<u32>,
    transformed: Arc<Vec<Vec<f32>>>,
}

static KEPT: Mutex<Vec<KeptTransform>> = Mutex::new(Vec::new());
/// At most this many values kept (weights and transforms), 32 MB: the MVSEC network's are ~4
/// MB. Past it nothing more is kept and nothing is dropped.
const KEPT_VALUES: usize = 8 << 20;
/// Transforms are kept where they are at least this share of the call's multiply-adds (where
/// transforming again is a few per cent of the call): the MVSEC hourglasses' (1.4e-3; keeping
/// them bought 4-5 ms a frame), encoders' (3.1e-4) and inner 3D ones' (7e-4). Not the authors'
/// DSEC network's (2e-6 to 1.4e-4): keeping those left its frame where it was and raised its
/// peak memory at 480 x 640 by 120-145 MB (1,842 -> 1,960-1,988 MiB, even with only 4 MB kept:
/// the heap fragments around kept entries of that size).
const KEPT_SHARE: f64 = 2e-4;

/// The transformed weights of `p` and `w`: kept ones where the same weights were transformed
/// before, else `make()`'s, then kept if they are worth it ([`KEPT_SHARE`]) and there is room
/// ([`KEPT_VALUES`]; an entry of the same call whose weights changed is replaced).
fn kept_transform(p: &Plan<'_>, w: &[f32], make: impl FnOnce() -> Vec<Vec<f32>>) -> Arc<Vec<Vec<f32>>> {
    let key = (w.as_ptr() as usize, w.len(), *p.g, p.k, p.cin, p.cout);
    let same = |k: &KeptTransform| k.key == key && k.weights.iter().zip(w).all(|(a, b)| *a == b.to_bits());
    if let Some(k) = KEPT.lock().unwrap_or_else(|e| e.into_inner()).iter().find(|k| same(k)) {
        return Arc::clone(&k.transformed);
    }
    let transformed = Arc::new(make());
    let values: usize = transformed.iter().map(Vec::len).sum();
    let multiply_adds = p.y.iter().product::<usize>() as f64 * (p.cin * p.taps_per_channel()) as f64;
    if (values as f64) < KEPT_SHARE * multiply_adds {
        return transformed;
    }
    let entry = KeptTransform { key, weights: w.iter().map(|v| v.to_bits()).collect(), transformed: Arc::clone(&transformed) };
    let size = |k: &KeptTransform| k.weights.len() + k.transformed.iter().map(Vec::len).sum::<usize>();
    let mut kept = KEPT.lock().unwrap_or_else(|e| e.into_inner());
    kept.retain(|k| k.key != key);
    if kept.iter().map(size).sum::<usize>() + size(&entry) <= KEPT_VALUES {
        kept.push(entry);
    }
    transformed
}

/// An undilated 3 x 3 convolution from its transformed weights `u`.
fn tiles(p: &Plan<'_>, x: &[f32], u: &[f32], b: &[f32], out: &mut [f32]) {
    let job = Job { p, x, u, b, kind: (3, 3), place: Placement::dense(p) };
    let n = job.tasks();
    let out = DisjointOut::new(out);
    for_each_task(n, |t| SCRATCH.with_borrow_mut(|scratch| job.task(t, out, scratch)));
}

/// Where a convolution's outputs go: output `(oy, ox)` of a plane to row `oy step[0] +
/// offset[0]`, column `ox step[1] + offset[1]` of planes of `plane` = (rows, columns).
#[derive(Clone, Copy)]
struct Placement {
    plane: [usize; 2],
    step: [usize; 2],
    offset: [usize; 2],
}

impl Placement {
    fn dense(p: &Plan<'_>) -> Placement {
        Placement { plane: [p.y[3], p.y[4]], step: [1, 1], offset: [0, 0] }
    }
}

/// One stride-1 convolution by F(2 x 2, th x tw) tiles: plan `p` (its D taps, sizes and
/// (H, W) pads), input `x`, transformed weights `u` of kind `(th, tw)`, bias `b`.
struct Job<'a> {
    p: &'a Plan<'a>,
    x: &'a [f32],
    u: &'a [f32],
    b: &'a [f32],
    kind: (usize, usize),
    place: Placement,
}

impl Job<'_> {
    /// Its tasks: rows of 2 x 2 tiles, 16 tiles wide, per batch item.
    fn tasks(&self) -> usize {
        self.p.y[0] * self.p.y[3].div_ceil(2) * self.p.y[4].div_ceil(2 * TILES)
    }

    fn task(&self, t: usize, out: DisjointOut, scratch: &mut Scratch) {
        let (tile_rows, chunks) = (self.p.y[3].div_ceil(2), self.p.y[4].div_ceil(2 * TILES));
        let tile = (t / (tile_rows * chunks), t / chunks % tile_rows, t % chunks);
        match self.kind {
            (3, 3) => task::<3, 3>(self, out, tile, scratch),
            (3, 2) => task::<3, 2>(self, out, tile, scratch),
            (3, 1) => task::<3, 1>(self, out, tile, scratch),
            (2, 3) => task::<2, 3>(self, out, tile, scratch),
            (2, 2) => task::<2, 2>(self, out, tile, scratch),
            (2, 1) => task::<2, 1>(self, out, tile, scratch),
            (1, 3) => task::<1, 3>(self, out, tile, scratch),
            (1, 2) => task::<1, 2>(self, out, tile, scratch),
            _ => task::<1, 1>(self, out, tile, scratch),
        }
    }
}

/// One axis of a strided or transposed convolution split into its phases (the polyphase
/// decomposition), each a stride-1 convolution of 1 to 3 taps that F(2, 1) to F(2, 3) runs.
///
/// Stride `s`, kernel `k`, pad `p`. A convolution's output `z` reads `x[s z - p + kk]`; the taps
/// `kk = r + s b` of residue `r` read `X_r[z + b]` with `X_r[j] = x[s j + r - p]`: phase `r` is
/// the stride-1 convolution of the gathered `X_r` with those taps, and the output is the sum of
/// the phases. A transposed convolution's output `o = s q + r` gathers `x[i] w[kk]` for
/// `s i - p + kk = o`: the taps `kk = k0 + s a` with `k0 = (r + p) mod s`, from `x[q + c - a]`
/// with `c = (r + p) div s`; phase `r` is the stride-1 convolution of `x` itself with those
/// taps reversed and pad `t - 1 - c`, and writes the outputs `r, r + s, ...`.
#[derive(Debug, Clone, Copy)]
struct AxisPhase {
    /// Its taps, 1 to 3.
    taps: usize,
    /// The kernel index of its tap `b` is `first + b step`.
    first: usize,
    step: isize,
    /// The zero padding before its (stride-1) input.
    pad: usize,
    /// Convolution: the first gathered input is `x[offset]`; transposed: its first output is
    /// `offset`.
    offset: isize,
    /// Its outputs along the axis.
    outputs: usize,
}

/// The phases of (H, W) where [`polyphase`] computes the convolution: a stride over 1 or a
/// transposition, no dilation, and 2 or 3 taps in every phase (1 to 3 for a transposed one,
/// some with 2 or more).
fn polyphase_axes(g: &Conv3dGeometry, k: [usize; 3]) -> Option<[Vec<AxisPhase>; 2]> {
    if g.dilations != [1, 1, 1] || !(g.transposed || g.strides[1] > 1 || g.strides[2] > 1) {
        return None;
    }
    let axis = |a: usize| -> Option<Vec<AxisPhase>> {
        let (s, k, p) = (g.strides[a], k[a], g.pads_begin[a]);
        let taps = |first: usize| k.checked_sub(first).map(|n| n.div_ceil(s)).filter(|t| (1..=3).contains(t));
        let phases: Option<Vec<AxisPhase>> = (0..s)
            .map(|r| {
                if g.transposed {
                    let k0 = (r + p) % s;
                    let taps = taps(k0)?;
                    let pad = (taps - 1).checked_sub((r + p) / s)?;
                    Some(AxisPhase { taps, first: k0 + s * (taps - 1), step: -(s as isize), pad, offset: r as isize, outputs: 0 })
                } else {
                    Some(AxisPhase { taps: taps(r)?, first: r, step: s as isize, pad: 0, offset: r as isize - p as isize, outputs: 0 })
                }
            })
            .collect();
        // A phase of one tap is a direct product (F(2, 1)). A transposed convolution's phases
        // write their own outputs, and those of the authors' DSEC hourglasses (3 taps, stride
        // 2: phases of 2 and 1) ran 1.3-1.4x the direct kernel; a convolution's phases each
        // add a partial sum of the whole output, and there they ran 0.8-0.9x (`conv3d_probe`).
        let least = if g.transposed { 1 } else { 2 };
        phases.filter(|p| p.iter().all(|ph| ph.taps >= least) && p.iter().any(|ph| ph.taps >= 2))
    };
    Some([axis(1)?, axis(2)?])
}

/// A strided or transposed convolution (the hourglasses' 7^3 stride-3 pair, Table B1) as
/// stride-1 Winograd convolutions of its (H, W) phases ([`AxisPhase`]), the D taps summed
/// directly as for every convolution here: 175 multiplications per output and channel pair
/// where the direct sum has 343.
///
/// A convolution's phases read gathered copies of the input and add up: those of one kind
/// (taps along H and W) share their tiles, so they run as one convolution whose input
/// channels are theirs side by side (4 convolutions for the 9 phases of 7 x 7 / 3), and the
/// kinds' outputs add up in kept buffers. A transposed convolution's phases read the input
/// itself and each write their own outputs.
fn polyphase(p: &Plan<'_>, axes: &[Vec<AxisPhase>; 2], x: &[f32], w: &[f32], b: &[f32], out: &mut [f32]) {
    let [n, cin, xd, xh, xw] = p.x;
    let [_, cout, yd, yh, yw] = p.y;
    let transposed = p.g.transposed;
    // The phases' outputs along each axis.
    let axes: [Vec<AxisPhase>; 2] = std::array::from_fn(|a| {
        let (s, y) = (p.g.strides[1 + a], [yh, yw][a]);
        let outputs = |ph: &AxisPhase| if transposed { y.saturating_sub(ph.offset as usize).div_ceil(s) } else { y };
        axes[a].iter().map(|ph| AxisPhase { outputs: outputs(ph), ..*ph }).collect()
    });
    let phases = axes[0].iter().flat_map(|&h| axes[1].iter().map(move |&v| (h, v))).filter(|(h, v)| h.outputs > 0 && v.outputs > 0);
    // The convolutions to run: one per phase (transposed), one per kind of phases (else).
    let mut groups: Vec<Vec<(AxisPhase, AxisPhase)>> = Vec::new();
    for ph in phases {
        match groups.iter_mut().find(|g| !transposed && (g[0].0.taps, g[0].1.taps) == (ph.0.taps, ph.1.taps)) {
            Some(g) => g.push(ph),
            None => groups.push(vec![ph]),
        }
    }
    // D as in the convolution, (H, W) stride 1 with each phase's pads.
    let geometries: Vec<Conv3dGeometry> = groups
        .iter()
        .map(|g| Conv3dGeometry {
            strides: [p.g.strides[0], 1, 1],
            pads_begin: [p.g.pads_begin[0], g[0].0.pad, g[0].1.pad],
            pads_end: [p.g.pads_end[0], 0, 0],
            output_padding: [p.g.output_padding[0], 0, 0],
            relu: p.g.relu && transposed,
            ..*p.g
        })
        .collect();
    // A convolution's gathered inputs `[N, phases C_in, D, rows, columns]` per kind, and where
    // each begins in `gathered`.
    let gathered_plane = |g: &[(AxisPhase, AxisPhase)]| [g[0].0.outputs + g[0].0.taps - 1, g[0].1.outputs + g[0].1.taps - 1];
    let mut starts = Vec::with_capacity(groups.len());
    let mut total = 0;
    for g in &groups {
        starts.push(total);
        if !transposed {
            let [rows, cols] = gathered_plane(g);
            total += n * g.len() * cin * xd * rows * cols;
        }
    }
    // Written whole below, zeros included: no zeroing pass first.
    let mut gathered = take_buffer_to_overwrite(total);
    if !transposed {
        let planes: Vec<usize> = groups.iter().map(|g| n * g.len() * cin * xd).collect();
        let dst = DisjointOut::new(&mut gathered);
        let (sh, sw) = (p.g.strides[1] as isize, p.g.strides[2] as isize);
        for_each_task(planes.iter().sum(), |mut t| {
            let mut k = 0;
            while t >= planes[k] {
                t -= planes[k];
                k += 1;
            }
            let (g, [rows, cols]) = (&groups[k], gathered_plane(&groups[k]));
            // Plane `t` = ((batch, phase C_in + channel), depth) of kind `k`.
            let (nn, ch, d) = (t / (g.len() * cin * xd), t / xd % (g.len() * cin), t % xd);
            let (h, v) = g[ch / cin];
            // SAFETY: task `t` alone writes plane `t` of kind `k`.
            let dst = unsafe { dst.slice(starts[k] + t * rows * cols, rows * cols) };
            let src = &x[((nn * cin + ch % cin) * xd + d) * xh * xw..][..xh * xw];
            for (j, row) in dst.chunks_exact_mut(cols).enumerate() {
                row.fill(0.0);
                let i = sh * j as isize + h.offset;
                if !(0..xh as isize).contains(&i) {
                    continue;
                }
                // Columns `sw jj + offset` from the first `jj` inside the row.
                let skip = if v.offset < 0 { (-v.offset + sw - 1) / sw } else { 0 };
                let first = (sw * skip + v.offset) as usize;
                let src = src[i as usize * xw..][..xw].get(first..).unwrap_or(&[]);
                row.iter_mut().skip(skip as usize).zip(src.iter().step_by(sw as usize)).for_each(|(d, s)| *d = *s);
            }
        });
    }
    let plans: Vec<Plan<'_>> = groups
        .iter()
        .zip(&geometries)
        .map(|(g, geometry)| {
            let (h, v) = g[0];
            let c = g.len() * cin;
            let xs = if transposed { p.x } else { [n, c, xd, gathered_plane(g)[0], gathered_plane(g)[1]] };
            let ws = if transposed { [c, cout, p.k[0], h.taps, v.taps] } else { [cout, c, p.k[0], h.taps, v.taps] };
            Plan::new(geometry, xs, ws, [n, cout, yd, h.outputs, v.outputs])
        })
        .collect();
    // The weights, transformed on every thread (one alone took a tenth of the call), once.
    let (kh, kw) = (p.k[1], p.k[2]);
    let us = kept_transform(p, w, || {
        let transformed = Mutex::new(vec![Vec::new(); groups.len()]);
        for_each_task(groups.len(), |k| {
            let g = &groups[k];
            let u = transform_weights(p.k[0], g.len() * cin, cout, (g[0].0.taps, g[0].1.taps), |co, ch, a, i, j| {
                let (h, v) = g[ch / cin];
                let (ti, tj) = ((h.first as isize + i as isize * h.step) as usize, (v.first as isize + j as isize * v.step) as usize);
                p.weight(w, co, ch % cin, (a * kh + ti) * kw + tj)
            });
            transformed.lock().unwrap_or_else(|p| p.into_inner())[k] = u;
        });
        transformed.into_inner().unwrap_or_else(|p| p.into_inner())
    });
    // A convolution's kinds add up: each into its own kept buffer (every value written by its
    // tasks), the bias and ReLU at the sum.
    let plane_out = n * cout * yd * yh * yw;
    let mut partial = take_buffer_to_overwrite(if transposed { 0 } else { groups.len() * plane_out });
    let zeros = vec![0.0f32; cout];
    let jobs: Vec<Job<'_>> = groups
        .iter()
        .enumerate()
        .map(|(k, g)| Job {
            p: &plans[k],
            x: if transposed { x } else { &gathered[starts[k]..] },
            u: &us[k],
            b: if transposed { b } else { &zeros },
            kind: (g[0].0.taps, g[0].1.taps),
            place: if transposed {
                let (h, v) = g[0];
                Placement { plane: [yh, yw], step: [p.g.strides[1], p.g.strides[2]], offset: [h.offset as usize, v.offset as usize] }
            } else {
                Placement::dense(&plans[k])
            },
        })
        .collect();
    let counts: Vec<usize> = jobs.iter().map(Job::tasks).collect();
    let targets: Vec<DisjointOut> =
        if transposed { vec![DisjointOut::new(out); jobs.len()] } else { partial.chunks_exact_mut(plane_out).map(DisjointOut::new).collect() };
    for_each_task(counts.iter().sum(), |mut t| {
        let mut k = 0;
        while t >= counts[k] {
            t -= counts[k];
            k += 1;
        }
        SCRATCH.with_borrow_mut(|scratch| jobs[k].task(t, targets[k], scratch));
    });
    if !transposed {
        let dst = DisjointOut::new(out);
        let plane = yd * yh * yw;
        for_each_task(n * cout, |t| {
            // SAFETY: task `t` alone writes output plane `t` (batch item, channel).
            let dst = unsafe { dst.slice(t * plane, plane) };
            dst.fill(b[t % cout]);
            for part in partial.chunks_exact(plane_out) {
                dst.iter_mut().zip(&part[t * plane..][..plane]).for_each(|(d, v)| *d += v);
            }
            if p.g.relu {
                dst.iter_mut().for_each(|d| *d = d.max(0.0));
            }
        });
    }
    give_back(gathered);
    give_back(partial);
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
    // Every mosaic input value outside the phases is a zero the convolution reads (zeroed
    // here); every mosaic output value is written by `tiles` (not).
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
    let mut ym = take_buffer_to_overwrite(ys.iter().product());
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

/// `len` values in a kept buffer (or a new one), whatever an earlier call left there: for
/// buffers the caller writes whole. The longest kept one: a call's buffers differ in size (the
/// hourglasses' 4 MB of gathered phases, 1 MB of partial sums), and taking them in the wrong
/// order zero-filled 3 MB a call to lengthen the shorter one.
fn take_buffer_to_overwrite(len: usize) -> Vec<f32> {
    if len == 0 {
        return Vec::new();
    }
    let mut kept = BUFFERS.lock().unwrap_or_else(|p| p.into_inner());
    let longest = (0..kept.len()).max_by_key(|&i| kept[i].len());
    let mut v = longest.map(|i| kept.swap_remove(i)).unwrap_or_default();
    drop(kept);
    v.resize(len, 0.0);
    v
}

/// Keeps `v` for a later call (at most four: two calls at once; not an empty one).
fn give_back(v: Vec<f32>) {
    let mut kept = BUFFERS.lock().unwrap_or_else(|p| p.into_inner());
    if kept.len() < 4 && v.capacity() > 0 {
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

/// One task of `job`: batch item `n`, row `ty` of tiles, chunk `chunk` of 16 tiles, every
/// output depth; F(2 x 2, TH x TW).
fn task<const TH: usize, const TW: usize>(job: &Job<'_>, out: DisjointOut, (n, ty, chunk): (usize, usize, usize), scratch: &mut Scratch) {
    let p = job.p;
    let blocks = p.cout.div_ceil(OB);
    let positions = (TH + 1) * (TW + 1);
    let plane = positions * p.cin * TILES;
    let kd = p.k[0];
    let Scratch { ring, held, m, slots } = scratch;
    // Every value of a ring slot and of `m` is written before it is read: no zeroing.
    if ring.len() < kd * plane {
        ring.resize(kd * plane, 0.0);
    }
    if m.len() < positions * blocks * OB * TILES {
        m.resize(positions * blocks * OB * TILES, 0.0);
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
                unsafe { transform_input::<TH, TW>(p, job.x, (n, id, ty, chunk), &mut ring[s * plane..][..plane]) };
                held[s] = id;
            }
            slots.push((k, s));
        }
        // SAFETY: as above; `ring` holds `kD` planes of `positions C_in TILES` values, `u`
        // `kD positions blocks C_in OB`, `m` `positions blocks OB TILES`, and every `(k, s)`
        // is below `kD`.
        unsafe { multiply(job.u, ring, slots, p.cin, blocks, positions, m) };
        // SAFETY: as above; this task alone writes rows `2 ty, 2 ty + 1` of columns `32 chunk
        // ..` of output depth `zd` (every channel), wherever `job.place` puts them.
        unsafe { transform_output::<TH, TW>(job, m, out, (n, zd, ty, chunk)) };
    }
}

/// `B^T d` along one axis: F(2, 3) reads 4 values (`B^T` above), F(2, 2) 3 (`B^T = [1 -1 0;
/// 0 1 0; 0 -1 1]`), F(2, 1) 2 (`B = I`).
#[inline]
#[target_feature(enable = "avx2,fma")]
fn input_axis<const T: usize>(d: [__m256; 4]) -> [__m256; 4] {
    match T {
        3 => [_mm256_sub_ps(d[0], d[2]), _mm256_add_ps(d[1], d[2]), _mm256_sub_ps(d[2], d[1]), _mm256_sub_ps(d[1], d[3])],
        2 => [_mm256_sub_ps(d[0], d[1]), d[1], _mm256_sub_ps(d[2], d[1]), d[3]],
        _ => d,
    }
}

/// `A^T m` along one axis: F(2, 3) (`A^T` above), F(2, 2) (`A^T = [1 1 0; 0 1 1]`), F(2, 1)
/// (`A = I`).
#[inline]
#[target_feature(enable = "avx2,fma")]
fn output_axis<const T: usize>(m: [__m256; 4]) -> [__m256; 2] {
    match T {
        3 => [_mm256_add_ps(_mm256_add_ps(m[0], m[1]), m[2]), _mm256_sub_ps(_mm256_sub_ps(m[1], m[2]), m[3])],
        2 => [_mm256_add_ps(m[0], m[1]), _mm256_add_ps(m[1], m[2])],
        _ => [m[0], m[1]],
    }
}

/// `V = B_H^T d B_W` of the tiles of row `ty`, chunk `chunk`, input plane `(n, id)`, every
/// input channel, into `v` as `[pos][c_in][TILES]`; zeros outside the input.
#[target_feature(enable = "avx2,fma")]
unsafe fn transform_input<const TH: usize, const TW: usize>(
    p: &Plan<'_>,
    x: &[f32],
    (n, id, ty, chunk): (usize, usize, usize, usize),
    v: &mut [f32],
) {
    let [_, cin, xd, xh, xw] = p.x;
    let row0 = (2 * ty) as isize - p.g.pads_begin[1] as isize;
    let col0 = (2 * chunk * TILES) as isize - p.g.pads_begin[2] as isize;
    // The input columns of the chunk's tiles: 2 per tile plus the last tile's two more (one
    // more for F(2, 2), read and unused).
    const RUN: usize = 2 * TILES + 2;
    let (lo, hi) = (col0.max(0) as usize, ((col0 + RUN as isize).max(0) as usize).min(xw));
    // Where the run crosses an edge of its row (the edge chunks, and every chunk of a plane
    // narrower than the run), the vectors are loaded masked to the row's columns: zeros
    // outside, as the pads are. Copying such runs, zero-filled, into a buffer first spent a
    // third of the hourglasses' polyphase convolutions in memset and memmove.
    let inside = hi - lo == RUN;
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let (first, end) = (_mm256_set1_epi32((lo as isize - col0) as i32 - 1), _mm256_set1_epi32((hi as isize - col0) as i32));
    let mask = |at: usize| {
        let column = _mm256_add_epi32(lane, _mm256_set1_epi32(at as i32));
        _mm256_and_si256(_mm256_cmpgt_epi32(column, first), _mm256_cmpgt_epi32(end, column))
    };
    let masks = [mask(0), mask(8), mask(2), mask(10), mask(16), mask(24), mask(18), mask(26)];
    for c in 0..cin {
        let plane = ((n * cin + c) * xd + id) * xh;
        // t[i][k][half]: the column transform (d B_W) of input row i of the tiles.
        let mut t = [[[_mm256_setzero_ps(); 2]; 4]; 4];
        for (i, ti) in t.iter_mut().enumerate().take(TH + 1) {
            let r = row0 + i as isize;
            if !(0..xh as isize).contains(&r) || lo >= hi {
                continue;
            }
            // Column `col0` of the row; outside the row (and `x`) where the run crosses an
            // edge: only the masked lanes inside are read there.
            let q = x.as_ptr().wrapping_offset(((plane + r as usize) * xw) as isize + col0);
            for (half, h) in [0usize, 16].into_iter().enumerate() {
                let load = |k: usize, at: usize| {
                    if inside {
                        // SAFETY: the run's RUN values from `q` are inside the row, and the
                        // four loads end at `16 + 10 + 8 = 34 = RUN`.
                        unsafe { _mm256_loadu_ps(q.wrapping_add(at)) }
                    } else {
                        // SAFETY: the mask keeps the lanes of columns inside the row.
                        unsafe { _mm256_maskload_ps(q.wrapping_add(at), masks[4 * half + k]) }
                    }
                };
                let (a, b, a2, b2) = (load(0, h), load(1, h + 8), load(2, h + 2), load(3, h + 10));
                // Even and odd columns apart: tile j's columns are even[j], odd[j], even[j +
                // 1] (and odd[j + 1]).
                let ((d0, d1), (d2, d3)) = (even_odd(a, b), even_odd(a2, b2));
                for (k, value) in input_axis::<TW>([d0, d1, d2, d3]).into_iter().enumerate() {
                    ti[k][half] = value;
                }
            }
        }
        // The row transform reads `t` across its first index: by index.
        #[allow(clippy::needless_range_loop)]
        for k in 0..=TW {
            for half in 0..2 {
                let rows = input_axis::<TH>([t[0][k][half], t[1][k][half], t[2][k][half], t[3][k][half]]);
                for (a, value) in rows.into_iter().enumerate().take(TH + 1) {
                    let at = (((a * (TW + 1) + k) * cin + c) * TILES) + 8 * half;
                    // SAFETY: `at + 8 <= positions C_in TILES = v.len()`.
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

/// `M[pos] = sum over (D tap, c_in) of U[pos] V[pos]` for the `positions` tile positions, into
/// `m` as `[pos][c_out (padded to blocks)][TILES]`. `slots`: (D tap, ring slot of its plane).
#[target_feature(enable = "avx2,fma")]
unsafe fn multiply(u: &[f32], ring: &[f32], slots: &[(usize, usize)], cin: usize, blocks: usize, positions: usize, m: &mut [f32]) {
    let plane = positions * cin * TILES;
    debug_assert!(m.len() >= positions * blocks * OB * TILES);
    for pos in 0..positions {
        for ob in 0..blocks {
            let mut acc = [[_mm256_setzero_ps(); 2]; OB];
            for &(k, s) in slots {
                // `s < kD`: the plane's `C_in TILES` values of `pos` are in `ring`; the block's
                // `C_in OB` weights of (k, pos) are in `u`.
                let v = ring[s * plane + pos * cin * TILES..][..cin * TILES].as_ptr();
                let w = u[((k * positions + pos) * blocks + ob) * cin * OB..][..cin * OB].as_ptr();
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
                // SAFETY: `at + 16 <= positions blocks OB TILES`.
                unsafe {
                    _mm256_storeu_ps(m.as_mut_ptr().add(at), acc[0]);
                    _mm256_storeu_ps(m.as_mut_ptr().add(at + 8), acc[1]);
                }
            }
        }
    }
}

/// `Y = A_H^T M A_W` plus the bias (and ReLU) of every output channel: outputs rows `2 ty` and
/// `2 ty + 1` (where inside) of depth `zd`, the chunk's columns (where inside), written where
/// `job.place` puts them.
#[target_feature(enable = "avx2,fma")]
unsafe fn transform_output<const TH: usize, const TW: usize>(
    job: &Job<'_>,
    m: &[f32],
    out: DisjointOut,
    (n, zd, ty, chunk): (usize, usize, usize, usize),
) {
    let p = job.p;
    let [_, cout, yd, yh, yw] = p.y;
    let Placement { plane: [ph, pw], step: [sy, sx], offset: [oy0, ox0] } = job.place;
    let blocks = cout.div_ceil(OB);
    let zero = _mm256_setzero_ps();
    for (co, &bias) in job.b.iter().enumerate().take(cout) {
        let bias = _mm256_set1_ps(bias);
        for half in 0..2 {
            let col = 2 * (chunk * TILES + 8 * half);
            if col >= yw {
                break;
            }
            // s[a][j] = (M A_W)[a][j] per tile row a, then Y = A_H^T s.
            let mut s = [[zero; 2]; 4];
            for (a, sa) in s.iter_mut().enumerate().take(TH + 1) {
                let mv = |j: usize| {
                    if j > TW {
                        return zero;
                    }
                    // SAFETY: `(pos blocks OB + co) TILES + 8 half + 8 <= m.len()` for every pos.
                    unsafe { _mm256_loadu_ps(m.as_ptr().add(((a * (TW + 1) + j) * blocks * OB + co) * TILES + 8 * half)) }
                };
                *sa = output_axis::<TW>([mv(0), mv(1), mv(2), mv(3)]);
            }
            for (rr, oy) in [2 * ty, 2 * ty + 1].into_iter().enumerate() {
                if oy >= yh {
                    break;
                }
                let y = |j: usize| {
                    let v = output_axis::<TH>([s[0][j], s[1][j], s[2][j], s[3][j]])[rr];
                    let v = _mm256_add_ps(v, bias);
                    if p.g.relu { _mm256_max_ps(v, zero) } else { v }
                };
                // Columns 2 j and 2 j + 1 of the eight tiles, interleaved.
                let (y0, y1) = (y(0), y(1));
                let (lo, hi) = (_mm256_unpacklo_ps(y0, y1), _mm256_unpackhi_ps(y0, y1));
                let (first, second) = (_mm256_permute2f128_ps::<0x20>(lo, hi), _mm256_permute2f128_ps::<0x31>(lo, hi));
                let count = 16.min(yw - col);
                let at = (((n * cout + co) * yd + zd) * ph + oy * sy + oy0) * pw + col * sx + ox0;
                if sx == 1 {
                    // SAFETY: this task alone writes these values (see `task`).
                    let dst = unsafe { out.slice(at, count) };
                    if count == 16 {
                        // SAFETY: 16 values into a 16-value slice.
                        unsafe {
                            _mm256_storeu_ps(dst.as_mut_ptr(), first);
                            _mm256_storeu_ps(dst.as_mut_ptr().add(8), second);
                        }
                        continue;
                    }
                    // The chunk's last columns: masked stores (a copy of `count` values
                    // through memmove was a tenth of the polyphase convolutions' time).
                    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
                    let keep = |from: usize| _mm256_cmpgt_epi32(_mm256_set1_epi32(count as i32 - from as i32), lanes);
                    // SAFETY: the masks keep lanes below `count`, inside `dst`.
                    unsafe {
                        _mm256_maskstore_ps(dst.as_mut_ptr(), keep(0), first);
                        _mm256_maskstore_ps(dst.as_mut_ptr().wrapping_add(8), keep(8), second);
                    }
                } else {
                    // A phase of a transposed convolution: every `sx`-th column, the others
                    // the other phases' (each value is one task's).
                    let mut row = [0.0f32; 16];
                    // SAFETY: 16 values into a 16-value array.
                    unsafe {
                        _mm256_storeu_ps(row.as_mut_ptr(), first);
                        _mm256_storeu_ps(row.as_mut_ptr().add(8), second);
                    }
                    let dst = out.strided_ptr(at, sx, count, 1);
                    for (i, &v) in row[..count].iter().enumerate() {
                        // SAFETY: in the buffer (`strided_ptr` checked), and this task's alone.
                        unsafe { *dst.add(i * sx) = v };
                    }
                }
            }
        }
    }
}
