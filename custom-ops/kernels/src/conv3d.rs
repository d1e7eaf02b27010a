use crate::cpu::{Level, level};
use crate::parallel::for_each_task;
use crate::{DisjointOut, KernelError, check_len, element_count};

#[cfg(target_arch = "x86_64")]
mod winograd;

/// The geometry of a 3D convolution: what ONNX `Conv` / `ConvTranspose` say in their
/// attributes (one group), plus the activation fused after the bias.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Conv3dGeometry {
    /// Strides along D, H, W.
    pub strides: [usize; 3],
    /// Zero padding before D, H, W (ONNX `pads[0..3]`).
    pub pads_begin: [usize; 3],
    /// Zero padding after D, H, W (ONNX `pads[3..6]`).
    pub pads_end: [usize; 3],
    /// Transposed convolutions only: extra output cells after D, H, W (ONNX `output_padding`).
    pub output_padding: [usize; 3],
    /// The spacing of the kernel's taps along D, H, W (ONNX `dilations`; 1: adjacent).
    pub dilations: [usize; 3],
    /// A transposed convolution (weights `[C_in, C_out, kD, kH, kW]`) instead of a convolution
    /// (weights `[C_out, C_in, kD, kH, kW]`).
    pub transposed: bool,
    /// `max(0, .)` after the bias.
    pub relu: bool,
}

fn geometry_error(message: String) -> KernelError {
    KernelError::Geometry { op: "Conv3d", message }
}

impl Conv3dGeometry {
    /// The weights' `(C_in, C_out)` for this kind of convolution.
    fn channels(&self, w_shape: [usize; 5]) -> (usize, usize) {
        if self.transposed { (w_shape[0], w_shape[1]) } else { (w_shape[1], w_shape[0]) }
    }

    /// The output shape `[N, C_out, D', H', W']` of input `x_shape` and weights `w_shape`, or
    /// why they do not fit together.
    pub fn output_shape(&self, x_shape: [usize; 5], w_shape: [usize; 5]) -> Result<[usize; 5], KernelError> {
        let (cin, cout) = self.channels(w_shape);
        if x_shape[1] != cin {
            return Err(geometry_error(format!(
                "input has {} channels, the weights {:?} take {cin}",
                x_shape[1], w_shape
            )));
        }
        let mut out = [x_shape[0], cout, 0, 0, 0];
        for a in 0..3 {
            out[2 + a] = self.axis_output(a, x_shape[2 + a], w_shape[2 + a])?;
        }
        Ok(out)
    }

    /// Whether [`conv3d`] runs a convolution of this geometry with weights `w_shape` through
    /// Winograd's F(2x2, 3x3) on this CPU (an AVX2 machine): where the runtime hands ONNX
    /// Runtime's 2D convolutions to the kernel, which is faster there (docs/runtime.md).
    pub fn runs_winograd(&self, w_shape: [usize; 5]) -> bool {
        let (cin, cout) = self.channels(w_shape);
        #[cfg(target_arch = "x86_64")]
        {
            let k = [w_shape[2], w_shape[3], w_shape[4]];
            level() >= Level::Avx2 && winograd::applies(self, k, cin, cout)
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (cin, cout);
            false
        }
    }

    /// The output size along spatial axis `a` (0: D) of an input size `n` and kernel size `k`.
    fn axis_output(&self, a: usize, n: usize, k: usize) -> Result<usize, KernelError> {
        let (s, d) = (self.strides[a], self.dilations[a]);
        let (pb, pe, op) = (self.pads_begin[a], self.pads_end[a], self.output_padding[a]);
        if s == 0 || k == 0 || d == 0 {
            return Err(geometry_error(format!(
                "axis {a}: stride {s}, dilation {d} and kernel size {k} must be positive"
            )));
        }
        // The input cells one output cell spans.
        let k = (k - 1) * d + 1;
        let size = if self.transposed {
            if op >= s {
                return Err(geometry_error(format!("axis {a}: output padding {op} must be below the stride {s}")));
            }
            (n.saturating_sub(1) * s + op + k).checked_sub(pb + pe).filter(|_| n > 0)
        } else {
            if op != 0 {
                return Err(geometry_error("output padding applies to transposed convolutions only".into()));
            }
            (n + pb + pe).checked_sub(k).map(|v| v / s + 1)
        };
        size.filter(|&v| v > 0).ok_or_else(|| {
            geometry_error(format!("axis {a}: size {n} with kernel {k}, stride {s}, pads {pb}+{pe} gives no output"))
        })
    }

    /// The `(kernel index, input index)` pairs that output index `o` of axis `a` reads (taps
    /// falling in the zero padding left out).
    fn taps(&self, a: usize, o: usize, k: usize, n: usize) -> Vec<(usize, usize)> {
        let (s, p, d) = (self.strides[a] as isize, self.pads_begin[a] as isize, self.dilations[a] as isize);
        (0..k)
            .filter_map(|kk| {
                let i = if self.transposed {
                    // y[o] gathers x[i] w[kk] for o = i s - p + kk d.
                    let t = o as isize + p - kk as isize * d;
                    if t.rem_euclid(s) != 0 {
                        return None;
                    }
                    t.div_euclid(s)
                } else {
                    o as isize * s - p + kk as isize * d
                };
                (0..n as isize).contains(&i).then_some((kk, i as usize))
            })
            .collect()
    }
}

/// The 3D convolutions of the cost-volume aggregation (paper Sec. 3.1, Table B1: the 3D
/// convolutions of the aggregation blocks and the classifiers, the hourglasses' strided
/// convolutions and their transposed convolutions), with the bias and optionally ReLU:
///
/// `out[n,o,z] = act(b[o] + sum_{c,k} W[o,c,k] x[n,c,z s - p + k d])` for a convolution,
/// `out[n,o,z] = act(b[o] + sum_{c,k : z = i s - p + k d} W[c,o,k] x[n,c,i])` for a transposed
/// one,
///
/// with `z`, `i`, `k`, `s`, `p`, `d` (dilation) triples over D, H, W and zeros outside the
/// input: ONNX `Conv` and `ConvTranspose` with one group. The network's BatchNormalization is
/// folded into `W` and `b` by `tes convert` (an affine map per output channel).
///
/// Why a kernel of its own: these convolutions have 1 to 36 channels, where ONNX Runtime's
/// and tract's im2col + GEMM spend more time moving the unrolled input than multiplying it
/// (about 50 GFLOP/s on a 2-core AVX2 machine, 25 for the transposed ones). Here each output
/// row is accumulated in registers straight from the input rows: 8 output columns per vector
/// with the weights broadcast for stride-1 convolutions, 8 output channels per vector with the
/// input broadcast for the strided and transposed ones. On AVX2 machines the stride-1 3 x 3
/// (x kD) convolutions run through Winograd's F(2x2, 3x3) instead (`winograd.rs`; dilated
/// ones over a mosaic of their input's phases): 16 multiplications per 2 x 2 outputs where the
/// direct sum needs 36.
///
/// * `x`: `[N, C_in, D, H, W]`; `w`: `[C_out, C_in, kD, kH, kW]` (transposed: `[C_in, C_out,
///   ...]`); `b`: `[C_out]`; `out`: [`Conv3dGeometry::output_shape`], overwritten.
///
/// Plain IEEE arithmetic (summation order differs from ONNX Runtime's: results agree to
/// rounding); NaN or infinity in an input makes the outputs that read it non-finite, and only
/// those (on the Winograd path an infinity may come out as NaN: its transforms subtract inputs).
pub fn conv3d(
    x: &[f32],
    x_shape: [usize; 5],
    w: &[f32],
    w_shape: [usize; 5],
    b: &[f32],
    geometry: &Conv3dGeometry,
    out: &mut [f32],
) -> Result<(), KernelError> {
    checked_call(x, x_shape, w, w_shape, b, geometry, out, true)
}

/// [`conv3d`] on the direct kernel only (no Winograd path), for benchmarks that compare the two.
#[doc(hidden)]
pub fn conv3d_direct(
    x: &[f32],
    x_shape: [usize; 5],
    w: &[f32],
    w_shape: [usize; 5],
    b: &[f32],
    geometry: &Conv3dGeometry,
    out: &mut [f32],
) -> Result<(), KernelError> {
    checked_call(x, x_shape, w, w_shape, b, geometry, out, false)
}

#[allow(clippy::too_many_arguments)]
fn checked_call(
    x: &[f32],
    x_shape: [usize; 5],
    w: &[f32],
    w_shape: [usize; 5],
    b: &[f32],
    geometry: &Conv3dGeometry,
    out: &mut [f32],
    winograd: bool,
) -> Result<(), KernelError> {
    let out_shape = geometry.output_shape(x_shape, w_shape)?;
    check_len("Conv3d x", element_count(&x_shape)?, x.len())?;
    check_len("Conv3d w", element_count(&w_shape)?, w.len())?;
    check_len("Conv3d b", out_shape[1], b.len())?;
    check_len("Conv3d output", element_count(&out_shape)?, out.len())?;
    if out.is_empty() {
        return Ok(());
    }
    let plan = Plan::new(geometry, x_shape, w_shape, out_shape);
    match level() {
        #[cfg(target_arch = "x86_64")]
        Level::Avx2 | Level::Avx512 if winograd => avx2::run(&plan, x, w, b, out),
        #[cfg(target_arch = "x86_64")]
        Level::Avx2 | Level::Avx512 => avx2::direct(&plan, x, w, b, out),
        _ => portable(&plan, x, w, b, out),
    }
    Ok(())
}

/// What every path needs: shapes and the taps of each output index along D and H.
struct Plan<'g> {
    g: &'g Conv3dGeometry,
    x: [usize; 5],
    k: [usize; 3],
    y: [usize; 5],
    cin: usize,
    cout: usize,
    taps_d: Vec<Vec<(usize, usize)>>,
    taps_h: Vec<Vec<(usize, usize)>>,
}

impl<'g> Plan<'g> {
    fn new(g: &'g Conv3dGeometry, x: [usize; 5], w: [usize; 5], y: [usize; 5]) -> Plan<'g> {
        let k = [w[2], w[3], w[4]];
        let (cin, cout) = g.channels(w);
        let taps_d = (0..y[2]).map(|o| g.taps(0, o, k[0], x[2])).collect();
        let taps_h = (0..y[3]).map(|o| g.taps(1, o, k[1], x[3])).collect();
        Plan { g, x, k, y, cin, cout, taps_d, taps_h }
    }

    fn taps_per_channel(&self) -> usize {
        self.k[0] * self.k[1] * self.k[2]
    }

    /// The weight of `(c_out, c_in, tap)`, whichever the layout.
    fn weight(&self, w: &[f32], co: usize, ci: usize, t: usize) -> f32 {
        let kk = self.taps_per_channel();
        if self.g.transposed { w[(ci * self.cout + co) * kk + t] } else { w[(co * self.cin + ci) * kk + t] }
    }

    /// Output rows `(n, z_d, z_h)`, the unit of parallel work.
    fn rows(&self) -> usize {
        self.y[0] * self.y[2] * self.y[3]
    }

    fn activate(&self, v: f32) -> f32 {
        if self.g.relu { v.max(0.0) } else { v }
    }

    /// Runs `row(n, z_d, z_h, outputs)` for every output row in parallel.
    fn for_each_row(&self, out: &mut [f32], row: impl Fn(usize, usize, usize, &mut OutputRow) + Sync) {
        let [_, cout, yd, yh, yw] = self.y;
        let out = DisjointOut::new(out);
        for_each_task(self.rows(), |r| {
            let (n, zd, zh) = (r / (yd * yh), r / yh % yd, r % yh);
            let mut dst =
                OutputRow { out, first: ((n * cout * yd + zd) * yh + zh) * yw, channel_stride: yd * yh * yw, len: yw };
            row(n, zd, zh, &mut dst);
        });
    }
}

/// Output row `(n, z_d, z_h)` of every channel: one task's part of the output.
struct OutputRow {
    out: DisjointOut,
    first: usize,
    channel_stride: usize,
    len: usize,
}

impl OutputRow {
    /// The row's `W'` values of channel `c_out`.
    fn channel(&mut self, co: usize) -> &mut [f32] {
        // SAFETY: this row of every channel belongs to one task (`for_each_row`), and `&mut
        // self` lends one channel's values at a time.
        unsafe { self.out.slice(self.first + co * self.channel_stride, self.len) }
    }
}

/// The portable path: one output value at a time over the same taps (any CPU; the reference
/// the vector paths are tested against besides an f64 one).
fn portable(p: &Plan<'_>, x: &[f32], w: &[f32], b: &[f32], out: &mut [f32]) {
    let [_, _, xd, xh, xw] = p.x;
    let (kh, kw) = (p.k[1], p.k[2]);
    let taps_w: Vec<_> = (0..p.y[4]).map(|o| p.g.taps(2, o, kw, xw)).collect();
    p.for_each_row(out, |n, zd, zh, dst| {
        for (co, &bias) in b.iter().enumerate() {
            let row = dst.channel(co);
            for (zw, v) in row.iter_mut().enumerate() {
                let mut acc = bias;
                for ci in 0..p.cin {
                    for &(a, id) in &p.taps_d[zd] {
                        for &(bb, ih) in &p.taps_h[zh] {
                            let xrow = &x[(((n * p.cin + ci) * xd + id) * xh + ih) * xw..][..xw];
                            for &(c, iw) in &taps_w[zw] {
                                acc += p.weight(w, co, ci, (a * kh + bb) * kw + c) * xrow[iw];
                            }
                        }
                    }
                }
                *v = p.activate(acc);
            }
        }
    });
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    //! AVX2 + FMA paths (also taken on AVX-512 machines: at these channel counts eight lanes
    //! already fill the registers with accumulators).
    //!
    //! Both paths walk an output row's blocks of columns; a block reads, for every input
    //! channel and every (D, H) tap, one run of input columns. Where the run lies inside the
    //! input row the block reads the input itself; at the left and right edges the runs are
    //! first copied, zero-padded, into a small per-task buffer. The microkernels then read rows
    //! at offsets checked once per block.

    use super::{OutputRow, Plan};
    use std::arch::x86_64::*;

    pub(super) fn run(p: &Plan<'_>, x: &[f32], w: &[f32], b: &[f32], out: &mut [f32]) {
        if super::winograd::applies(p.g, p.k, p.cin, p.cout) {
            super::winograd::run(p, x, w, b, out)
        } else {
            direct(p, x, w, b, out)
        }
    }

    /// The direct kernel: every convolution (the Winograd path's reference on this CPU).
    pub(super) fn direct(p: &Plan<'_>, x: &[f32], w: &[f32], b: &[f32], out: &mut [f32]) {
        if p.g.transposed || p.g.strides[2] == 1 {
            // At most 15 of the 16 vector registers: accumulators, inputs, one broadcast (with
            // all 16 LLVM spills one accumulator every tap).
            if p.cout <= 2 { columns::<2, 4>(p, x, w, b, out) } else { columns::<6, 2>(p, x, w, b, out) }
        } else {
            // The fewest padded lanes; ties to the longer channel vector.
            let lanes = |v: usize| p.cout.div_ceil(8 * v) * 8 * v;
            match (1..=3).rev().min_by_key(|&v| lanes(v)).unwrap_or(1) {
                3 => channels::<3, 3>(p, x, w, b, out),
                2 => channels::<2, 6>(p, x, w, b, out),
                _ => channels::<1, 8>(p, x, w, b, out),
            }
        }
    }

    /// Weights as `[channel block][c_in][tap][lanes]`, zeros past `C_out`, and the bias padded
    /// to whole blocks.
    fn pack(p: &Plan<'_>, w: &[f32], b: &[f32], lanes: usize) -> (Vec<f32>, Vec<f32>) {
        let kk = p.taps_per_channel();
        let blocks = p.cout.div_ceil(lanes);
        let mut packed = vec![0.0f32; blocks * p.cin * kk * lanes];
        for co in 0..p.cout {
            for ci in 0..p.cin {
                for t in 0..kk {
                    packed[(((co / lanes) * p.cin + ci) * kk + t) * lanes + co % lanes] = p.weight(w, co, ci, t);
                }
            }
        }
        let mut bias = vec![0.0f32; blocks * lanes];
        bias[..p.cout].copy_from_slice(b);
        (packed, bias)
    }

    /// Where one block of an output row reads: a run of `len` input columns from column
    /// `first` (may be negative or run past the row: zeros there) for every input channel and
    /// (D, H) tap of the row, as offsets into either the input or `scratch`.
    #[derive(Default)]
    struct BlockRows {
        /// `[c_in][tap_d][tap_h]` offsets of the runs.
        offsets: Vec<usize>,
        scratch: Vec<f32>,
    }

    impl BlockRows {
        /// The runs of output row `(n, zd, zh)`: the slice they are in and their offsets, each
        /// checked to have `len` values there.
        fn prepare<'a>(
            &'a mut self,
            p: &Plan<'_>,
            x: &'a [f32],
            row: (usize, usize, usize),
            first: isize,
            len: usize,
        ) -> (&'a [f32], &'a [usize]) {
            let src = if self.fill(p, x, row, first, len) { x } else { &self.scratch[..] };
            assert!(self.offsets.iter().all(|&o| o + len <= src.len()), "conv3d: a run outside its source");
            (src, &self.offsets)
        }

        /// Fills the offsets (and, at an edge, the scratch runs); true where they index `x`.
        fn fill(
            &mut self,
            p: &Plan<'_>,
            x: &[f32],
            (n, zd, zh): (usize, usize, usize),
            first: isize,
            len: usize,
        ) -> bool {
            let [_, _, xd, xh, xw] = p.x;
            let (td, th) = (&p.taps_d[zd], &p.taps_h[zh]);
            self.offsets.clear();
            let row_of = |ci: usize, id: usize, ih: usize| (((n * p.cin + ci) * xd + id) * xh + ih) * xw;
            if first >= 0 && first as usize + len <= xw {
                for ci in 0..p.cin {
                    for &(_, id) in td {
                        for &(_, ih) in th {
                            self.offsets.push(row_of(ci, id, ih) + first as usize);
                        }
                    }
                }
                return true;
            }
            let runs = p.cin * td.len() * th.len();
            self.scratch.clear();
            self.scratch.resize(runs * len, 0.0);
            // The columns of the run that are inside the row.
            let lo = first.max(0) as usize;
            let hi = ((first + len as isize).max(0) as usize).min(xw);
            let mut k = 0;
            for ci in 0..p.cin {
                for &(_, id) in td {
                    for &(_, ih) in th {
                        let dst = k * len;
                        if lo < hi {
                            let at = dst + (lo as isize - first) as usize;
                            self.scratch[at..at + hi - lo].copy_from_slice(&x[row_of(ci, id, ih) + lo..][..hi - lo]);
                        }
                        self.offsets.push(dst);
                        k += 1;
                    }
                }
            }
            false
        }
    }

    /// Where the input rows of output row `(n, zd, zh)` start in `x`, in [`BlockRows`]' order
    /// (`[c_in][tap_d][tap_h]`), into `starts`.
    fn row_starts(p: &Plan<'_>, (n, zd, zh): (usize, usize, usize), starts: &mut Vec<usize>) {
        let [_, _, xd, xh, xw] = p.x;
        starts.clear();
        for ci in 0..p.cin {
            for &(_, id) in &p.taps_d[zd] {
                for &(_, ih) in &p.taps_h[zh] {
                    starts.push((((n * p.cin + ci) * xd + id) * xh + ih) * xw);
                }
            }
        }
    }

    /// For a block whose run leaves the input row (an edge block), per tap and per vector of
    /// 8 columns, the lanes that read a column inside the row (-1) and those that read the
    /// zero padding (0); empty for a block inside the row, whose loads need no mask.
    fn edge_masks(p: &Plan<'_>, block: &ColumnBlock, vectors: usize) -> Vec<[i32; 8]> {
        let xw = p.x[4] as isize;
        if block.first >= 0 && block.first + block.run as isize <= xw {
            return Vec::new();
        }
        let mut masks = Vec::with_capacity(block.taps.len() * vectors);
        for &(_, col) in &block.taps {
            for v in 0..vectors {
                masks.push(std::array::from_fn(|l| {
                    let c = block.first + (col + 8 * v + l) as isize;
                    if (0..xw).contains(&c) { -1 } else { 0 }
                }));
            }
        }
        masks
    }

    /// A block of output columns of one row: its first column, the first input column it
    /// reads, how many it reads, and its `(k_w, column within the run)` taps.
    struct ColumnBlock {
        z0: usize,
        first: isize,
        run: usize,
        taps: Vec<(usize, usize)>,
    }

    /// An output row cut into blocks of `per_block` columns that share their taps, and the steps
    /// between a block's columns in the output and in the input: consecutive columns reading
    /// every `s`-th input column for a convolution, every `s`-th column (one phase `z mod s`)
    /// reading consecutive input columns for a transposed one.
    fn column_blocks(p: &Plan<'_>, per_block: usize) -> (Vec<ColumnBlock>, usize, usize) {
        let (s, pad, dil) = (p.g.strides[2], p.g.pads_begin[2] as isize, p.g.dilations[2] as isize);
        let (in_step, out_step) = if p.g.transposed { (1, s) } else { (s, 1) };
        let mut blocks = Vec::new();
        for phase in 0..out_step {
            let mut z = phase;
            while z < p.y[4] {
                // (k_w, input column read by the block's first output column).
                let taps: Vec<(usize, isize)> = (0..p.k[2])
                    .filter_map(|kw| {
                        if p.g.transposed {
                            let t = z as isize + pad - kw as isize * dil;
                            (t.rem_euclid(s as isize) == 0).then(|| (kw, t.div_euclid(s as isize)))
                        } else {
                            Some((kw, (z * s) as isize - pad + kw as isize * dil))
                        }
                    })
                    .collect();
                let first = taps.iter().map(|&(_, i)| i).min().unwrap_or(0);
                let last = taps.iter().map(|&(_, i)| i).max().unwrap_or(0) + ((per_block - 1) * in_step) as isize;
                let taps = taps.into_iter().map(|(kw, i)| (kw, (i - first) as usize)).collect();
                blocks.push(ColumnBlock { z0: z, first, run: (last - first + 1) as usize, taps });
                z += per_block * out_step;
            }
        }
        (blocks, in_step, out_step)
    }

    /// Where each run's weights start in a packed channel block, in the order of
    /// [`BlockRows`]' runs (`[c_in][tap_d][tap_h]`), into `weights`.
    fn run_weights(p: &Plan<'_>, zd: usize, zh: usize, lanes: usize, weights: &mut Vec<usize>) {
        let (kk, kh, kw) = (p.taps_per_channel(), p.k[1], p.k[2]);
        weights.clear();
        for ci in 0..p.cin {
            for &(a, _) in &p.taps_d[zd] {
                for &(b, _) in &p.taps_h[zh] {
                    weights.push((ci * kk + (a * kh + b) * kw) * lanes);
                }
            }
        }
    }

    /// Each thread's per-row buffers, kept between rows and calls: allocated per output row
    /// they were a third of a single-channel classifier's time (malloc's lock between threads).
    #[derive(Default)]
    struct RowScratch {
        rows: BlockRows,
        weights: Vec<usize>,
        starts: Vec<usize>,
    }

    thread_local! {
        static ROW_SCRATCH: std::cell::RefCell<RowScratch> = std::cell::RefCell::default();
    }

    /// What a tile of [`drive`] reads and where it writes: the block's runs and their weights
    /// (one packed block of `lanes` output channels from `first_channel`), the block's taps and
    /// its first output column, and the steps between its columns in the input and the output.
    struct Tile<'a> {
        src: &'a [f32],
        offsets: &'a [usize],
        /// Added to every offset: the block's first input column where the runs are the
        /// input's own rows (`masked` driving), else 0.
        shift: isize,
        /// Edge blocks of `masked` driving: per tap and vector of the block, which lanes read
        /// a column inside the input row (the rest read as zeros); empty elsewhere.
        masks: &'a [[i32; 8]],
        /// Bit `tap PV + vector` set where that mask is not all lanes.
        partial: u64,
        packed: &'a [f32],
        weights: &'a [usize],
        taps: &'a [(usize, usize)],
        bias: &'a [f32],
        first_channel: usize,
        z0: usize,
        in_step: usize,
        out_step: usize,
    }

    /// The loop both tilings share: weights packed in blocks of `lanes` output channels, every
    /// output row (in parallel) cut into [`column_blocks`] of `per_block` columns, each block's
    /// runs found once and handed, with each channel block's weights, to `tile`, which
    /// computes and stores them. `masked` (tiles that load whole vectors of columns): every
    /// block reads the input's rows in place, an edge block through lane masks
    /// ([`edge_masks`]); else an edge block's runs are copied, zero-padded ([`BlockRows`]).
    #[allow(clippy::too_many_arguments)]
    fn drive(
        p: &Plan<'_>,
        x: &[f32],
        w: &[f32],
        b: &[f32],
        out: &mut [f32],
        lanes: usize,
        per_block: usize,
        masked: bool,
        tile: impl Fn(&Tile<'_>, &mut OutputRow) + Sync,
    ) {
        let kk = p.taps_per_channel();
        let (blocks, in_step, out_step) = column_blocks(p, per_block);
        let masks: Vec<Vec<[i32; 8]>> =
            blocks.iter().map(|b| if masked { edge_masks(p, b, per_block.div_ceil(8)) } else { Vec::new() }).collect();
        let partial: Vec<u64> = masks
            .iter()
            .map(|m| m.iter().enumerate().filter(|(_, m)| **m != [-1; 8]).fold(0, |bits, (i, _)| bits | 1 << i))
            .collect();
        assert!(masks.iter().all(|m| m.len() <= 64), "conv3d: more than 64 vector taps in a block");
        let (packed, bias) = pack(p, w, b, lanes);
        let block_len = p.cin * kk * lanes;
        p.for_each_row(out, |n, zd, zh, dst| {
            ROW_SCRATCH.with_borrow_mut(|scratch| {
                let RowScratch { rows, weights, starts } = scratch;
                run_weights(p, zd, zh, lanes, weights);
                if masked {
                    row_starts(p, (n, zd, zh), starts);
                }
                for ((ColumnBlock { z0, first, run, taps }, masks), &partial) in blocks.iter().zip(&masks).zip(&partial) {
                    let (src, offsets, shift) = if masked {
                        (x, &starts[..], *first)
                    } else {
                        let (src, offsets) = rows.prepare(p, x, (n, zd, zh), *first, *run);
                        (src, offsets, 0)
                    };
                    for bc in 0..p.cout.div_ceil(lanes) {
                        let t = Tile {
                            src,
                            offsets,
                            shift,
                            masks,
                            partial,
                            packed: &packed[bc * block_len..][..block_len],
                            weights: &weights[..],
                            taps,
                            bias: &bias[bc * lanes..][..lanes],
                            first_channel: bc * lanes,
                            z0: *z0,
                            in_step,
                            out_step,
                        };
                        tile(&t, dst);
                    }
                }
            });
        });
    }

    /// Stride 1 along W, or a transposed convolution: `C` output channels times `PV` vectors
    /// of 8 output columns in registers; each tap loads `PV` input vectors and broadcasts `C`
    /// weights. The columns of a block are consecutive (a convolution) or every `s`-th one (a
    /// transposed convolution: the columns of one phase `z mod s` share their taps and read
    /// consecutive input columns).
    fn columns<const C: usize, const PV: usize>(p: &Plan<'_>, x: &[f32], w: &[f32], b: &[f32], out: &mut [f32]) {
        let yw = p.y[4];
        let px = PV * 8;
        // An edge block's zero-padded copy is shared by its channel blocks: with one or two
        // (MVSEC's 12 output channels) the copy costs more than masked loads from the input
        // rows (the transposed convolutions 20-30 % faster), with more (DSEC's 32-64) it is
        // cheaper: its compact runs stay in L1 across the channel blocks, the input rows do
        // not (10-15 % faster than masked; `conv3d_probe`).
        let masked = p.cout.div_ceil(C) <= 2;
        drive(p, x, w, b, out, C, px, masked, |t, dst| {
            let mut tile = [[0.0f32; 32]; C];
            // SAFETY: AVX2 and FMA are present (`level`). Masked driving: the runs are rows of
            // `x` (offsets from `row_starts`), an interior block's run `shift .. shift + run`
            // lies inside its row (`edge_masks` gave no masks) and an edge block loads only
            // the lanes inside the row. Else the runs were checked inside `src` by `prepare`.
            // A tap reads `8 PV` values of its run from its column; every weight is inside
            // `packed` (a whole block).
            unsafe {
                if t.masks.is_empty() {
                    columns_tile::<C, PV, false>(p.g.relu, t, &mut tile)
                } else {
                    columns_tile::<C, PV, true>(p.g.relu, t, &mut tile)
                }
            };
            let count = px.min((yw - t.z0).div_ceil(t.out_step));
            for (c, v) in tile.iter().enumerate().take(p.cout.saturating_sub(t.first_channel).min(C)) {
                let row = dst.channel(t.first_channel + c);
                if t.out_step == 1 {
                    row[t.z0..t.z0 + count].copy_from_slice(&v[..count]);
                } else {
                    for (j, &v) in v[..count].iter().enumerate() {
                        row[t.z0 + j * t.out_step] = v;
                    }
                }
            }
        });
    }

    /// `MASKED`: an edge block, whose loads keep only the lanes of `t.masks` (the others,
    /// outside the input row, are never read and count as zeros).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn columns_tile<const C: usize, const PV: usize, const MASKED: bool>(
        relu: bool,
        t: &Tile<'_>,
        tile: &mut [[f32; 32]; C],
    ) {
        let (packed, bias) = (t.packed, t.bias);
        let mut acc = [[_mm256_setzero_ps(); PV]; C];
        for (&xo, &wo) in t.offsets.iter().zip(t.weights) {
            // An edge block's run may start before its row (or `x`): only masked lanes are
            // read there, so the pointer is only computed, never dereferenced, outside.
            let row = t.src.as_ptr().wrapping_offset(xo as isize + t.shift);
            // SAFETY: each run's `kW C` weights from `wo` are inside the packed block.
            let wrow = unsafe { packed.as_ptr().add(wo) };
            for (k, &(c, col)) in t.taps.iter().enumerate() {
                let mut xv = [_mm256_setzero_ps(); PV];
                for (v, xv) in xv.iter_mut().enumerate() {
                    let at = row.wrapping_add(col + 8 * v);
                    // Only the vectors that cross the row's edge take the (slower) masked load.
                    *xv = if MASKED && t.partial >> (k * PV + v) & 1 == 1 {
                        // SAFETY: the lanes the mask keeps are columns inside the input row.
                        unsafe {
                            let mask = _mm256_loadu_si256(t.masks[k * PV + v].as_ptr().cast());
                            _mm256_maskload_ps(at, mask)
                        }
                    } else {
                        // SAFETY: an interior block's run lies inside the row and col + 8 v + 7
                        // is within the run (its length covers each tap's column plus 8 PV).
                        unsafe { _mm256_loadu_ps(at) }
                    };
                }
                for (cc, acc) in acc.iter_mut().enumerate() {
                    // SAFETY: c C + cc < kW C, inside the run's weights.
                    let wb = unsafe { _mm256_broadcast_ss(&*wrow.add(c * C + cc)) };
                    for v in 0..PV {
                        acc[v] = _mm256_fmadd_ps(wb, xv[v], acc[v]);
                    }
                }
            }
        }
        for (cc, acc) in acc.iter().enumerate() {
            let bv = _mm256_set1_ps(bias[cc]);
            for (v, &a) in acc.iter().enumerate() {
                let mut r = _mm256_add_ps(a, bv);
                if relu {
                    r = _mm256_max_ps(r, _mm256_setzero_ps());
                }
                // SAFETY: 8 v + 7 < 8 PV <= 32.
                unsafe { _mm256_storeu_ps(tile[cc].as_mut_ptr().add(8 * v), r) };
            }
        }
    }

    /// Strided convolutions: `V` vectors of 8 output channels times `P` output columns in
    /// registers; each tap loads `V` weight vectors and broadcasts `P` inputs, read at the
    /// stride (any [`column_blocks`], transposed ones too, but `run` sends those to `columns`).
    fn channels<const V: usize, const P: usize>(p: &Plan<'_>, x: &[f32], w: &[f32], b: &[f32], out: &mut [f32]) {
        let yw = p.y[4];
        let lanes = 8 * V;
        drive(p, x, w, b, out, lanes, P, false, |t, dst| {
            let mut tile = [[0.0f32; 24]; P];
            // SAFETY: AVX2 and FMA are present (`level`); every run read is inside `src`
            // (checked by `prepare`; a tap's last read is within its run), every weight inside
            // `packed` (a whole block).
            unsafe {
                channels_tile::<V, P>(
                    p.g.relu, t.src, t.offsets, t.packed, t.weights, t.taps, t.in_step, t.bias, &mut tile,
                )
            };
            let used = p.cout.saturating_sub(t.first_channel).min(lanes);
            for (j, v) in tile.iter().enumerate() {
                let z = t.z0 + j * t.out_step;
                if z >= yw {
                    break;
                }
                for (c, &v) in v.iter().enumerate().take(used) {
                    dst.channel(t.first_channel + c)[z] = v;
                }
            }
        });
    }

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn channels_tile<const V: usize, const P: usize>(
        relu: bool,
        src: &[f32],
        offsets: &[usize],
        packed: &[f32],
        weights: &[usize],
        taps_w: &[(usize, usize)],
        in_step: usize,
        bias: &[f32],
        tile: &mut [[f32; 24]; P],
    ) {
        let mut acc = [[_mm256_setzero_ps(); V]; P];
        for (&xo, &wo) in offsets.iter().zip(weights) {
            // SAFETY: the caller checked each run from `xo` inside `src` (`BlockRows::prepare`).
            let row = unsafe { src.as_ptr().add(xo) };
            // SAFETY: each run's `kW 8 V` weights from `wo` are inside the packed block.
            let wrow = unsafe { packed.as_ptr().add(wo) };
            for &(c, col) in taps_w {
                let mut wv = [_mm256_setzero_ps(); V];
                for (v, wv) in wv.iter_mut().enumerate() {
                    // SAFETY: (c V + v) 8 + 7 < kW 8 V, inside the run's weights.
                    *wv = unsafe { _mm256_loadu_ps(wrow.add((c * V + v) * 8)) };
                }
                // SAFETY: a tap reads its run at `col + j in_step`, at most the run's last value.
                let xs = unsafe { row.add(col) };
                for (j, acc) in acc.iter_mut().enumerate() {
                    // SAFETY: as for `xs`.
                    let xb = unsafe { _mm256_broadcast_ss(&*xs.add(j * in_step)) };
                    for v in 0..V {
                        acc[v] = _mm256_fmadd_ps(xb, wv[v], acc[v]);
                    }
                }
            }
        }
        for (j, acc) in acc.iter().enumerate() {
            for (v, &a) in acc.iter().enumerate() {
                // SAFETY: 8 v + 7 < 8 V = bias.len() <= 24 = tile[j].len().
                unsafe {
                    let mut r = _mm256_add_ps(a, _mm256_loadu_ps(bias.as_ptr().add(8 * v)));
                    if relu {
                        r = _mm256_max_ps(r, _mm256_setzero_ps());
                    }
                    _mm256_storeu_ps(tile[j].as_mut_ptr().add(8 * v), r);
                }
            }
        }
    }
}

/// The convolution operators of domain `tes`: ONNX's 5-D `Conv` and `ConvTranspose` and its
/// 4-D `Conv` (one group), with a following BatchNormalization folded into the
/// weights and a following ReLU fused, as `tes_model::lower` lowers them. Not paper operators
/// and not cut points: they run inside the subgraphs, on [`conv3d`] (a 2D convolution is one
/// with a depth of 1).
///
/// Inputs `x [N, C_in, D, H, W]`, `w` (`[C_out, C_in, kD, kH, kW]`, transposed `[C_in, C_out,
/// ...]`), `b [C_out]` (`Conv2d`: no `D` axes); attributes `strides` (one int per spatial axis),
/// `pads` (begin of each axis, then end of each, as ONNX), `output_padding` (`ConvTranspose3d`
/// only, default zeros), `dilations` (one per axis, default ones), `relu` (int, 0 or 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ConvOperator {
    /// The ONNX op type.
    pub name: &'static str,
    /// What ONNX op it lowers.
    pub lowers: &'static str,
    pub transposed: bool,
    /// Spatial axes: 3 (5-D tensors) or 2 (4-D tensors).
    pub spatial: usize,
}

/// The version of domain `tes` that defines them.
pub const CONV_SINCE_VERSION: i64 = 1;

/// `Conv3d`, `ConvTranspose3d` and `Conv2d`.
pub const CONV_OPERATORS: [ConvOperator; 3] = [
    ConvOperator { name: "Conv3d", lowers: "Conv", transposed: false, spatial: 3 },
    ConvOperator { name: "ConvTranspose3d", lowers: "ConvTranspose", transposed: true, spatial: 3 },
    ConvOperator { name: "Conv2d", lowers: "Conv", transposed: false, spatial: 2 },
];

/// The entry of the convolution operator `name`, if it is one.
pub fn conv_operator(name: &str) -> Option<&'static ConvOperator> {
    CONV_OPERATORS.iter().find(|op| op.name == name)
}

impl ConvOperator {
    /// Input names, in order.
    pub const INPUTS: [&'static str; 3] = ["x", "w", "b"];

    /// The rank of `x`, `w` and the output.
    pub fn rank(&self) -> usize {
        self.spatial + 2
    }

    /// A shape of this operator's rank as the kernel's 5-D one (`Conv2d`: a depth of 1).
    pub fn lift<T: Copy>(&self, shape: &[T], one: T) -> [T; 5] {
        if self.spatial == 2 {
            [shape[0], shape[1], one, shape[2], shape[3]]
        } else {
            [0, 1, 2, 3, 4].map(|i| shape[i])
        }
    }

    /// The geometry from the node's attributes as read by an adapter (`None`: absent).
    pub fn geometry(
        &self,
        strides: Option<Vec<i64>>,
        pads: Option<Vec<i64>>,
        output_padding: Option<Vec<i64>>,
        dilations: Option<Vec<i64>>,
        relu: Option<i64>,
    ) -> Result<Conv3dGeometry, KernelError> {
        let name = self.name;
        let ints = |attr: &'static str, v: Option<Vec<i64>>, len: usize, default: Option<i64>| {
            let v = match (v, default) {
                (Some(v), _) => v,
                (None, Some(d)) => vec![d; len],
                (None, None) => {
                    return Err(KernelError::Attribute { op: name, name: attr, message: "missing".into() });
                }
            };
            if v.len() != len || v.iter().any(|&x| x < 0) {
                return Err(KernelError::Attribute {
                    op: name,
                    name: attr,
                    message: format!("must be {len} non-negative ints, got {v:?}"),
                });
            }
            Ok(v.into_iter().map(|x| x as usize).collect::<Vec<usize>>())
        };
        let n = self.spatial;
        let strides = ints("strides", strides, n, None)?;
        let pads = ints("pads", pads, 2 * n, None)?;
        let dilations = ints("dilations", dilations, n, Some(1))?;
        if dilations.contains(&0) {
            return Err(KernelError::Attribute { op: name, name: "dilations", message: "must be positive".into() });
        }
        let output_padding = if self.transposed {
            ints("output_padding", output_padding, n, Some(0))?
        } else if output_padding.is_some() {
            return Err(KernelError::Attribute {
                op: name,
                name: "output_padding",
                message: format!("{name} has none"),
            });
        } else {
            vec![0; n]
        };
        let relu = match relu.unwrap_or(0) {
            0 => false,
            1 => true,
            v => {
                return Err(KernelError::Attribute {
                    op: name,
                    name: "relu",
                    message: format!("must be 0 or 1, got {v}"),
                });
            }
        };
        // A 2D convolution's depth axis: size 1, kernel 1, stride 1, no padding.
        let three = |v: &[usize], depth: usize| if n == 2 { [depth, v[0], v[1]] } else { [v[0], v[1], v[2]] };
        Ok(Conv3dGeometry {
            strides: three(&strides, 1),
            pads_begin: three(&pads[..n], 0),
            pads_end: three(&pads[n..], 0),
            output_padding: three(&output_padding, 0),
            dilations: three(&dilations, 1),
            transposed: self.transposed,
            relu,
        })
    }

    /// Checks input shapes (`-1`: not known yet) and gives the output shape, `-1` where it
    /// depends on an unknown dimension.
    pub fn infer(&self, g: &Conv3dGeometry, shapes: &[&[i64]]) -> Result<Vec<i64>, KernelError> {
        if shapes.len() != 3 {
            return Err(KernelError::Arity { op: self.name, expected: 3, got: shapes.len() });
        }
        for (i, (&s, rank)) in shapes.iter().zip([self.rank(), self.rank(), 1]).enumerate() {
            if s.len() != rank {
                return Err(KernelError::Rank {
                    op: self.name,
                    input: Self::INPUTS[i],
                    expected: rank,
                    got: s.to_vec(),
                });
            }
        }
        let (x, w, b) = (self.lift(shapes[0], 1), self.lift(shapes[1], 1), shapes[2]);
        if w.iter().any(|&d| d < 0) {
            return Err(KernelError::UnknownDim { op: self.name, input: "w", got: shapes[1].to_vec() });
        }
        let ws = w.map(|d| d as usize);
        let (cin, cout) = g.channels(ws);
        if x[1] >= 0 && x[1] as usize != cin {
            return Err(geometry_error(format!("input has {} channels, the weights {ws:?} take {cin}", x[1])));
        }
        if b[0] >= 0 && b[0] as usize != cout {
            return Err(KernelError::Shape {
                op: self.name,
                input: "b",
                expected: format!("[{cout}]"),
                got: b.to_vec(),
            });
        }
        let mut out = vec![x[0], cout as i64];
        for a in 3 - self.spatial..3 {
            let n = x[2 + a];
            out.push(if n < 0 { -1 } else { g.axis_output(a, n as usize, ws[2 + a])? as i64 });
        }
        Ok(out)
    }

    /// Checks concrete input shapes (every dimension known) and gives the call to make.
    pub fn check(&self, g: &Conv3dGeometry, shapes: &[&[i64]]) -> Result<ConvCall, KernelError> {
        let out = self.infer(g, shapes)?;
        for (i, s) in shapes.iter().enumerate() {
            if s.iter().any(|&d| d < 0) {
                return Err(KernelError::UnknownDim { op: self.name, input: Self::INPUTS[i], got: s.to_vec() });
            }
        }
        let five = |s: &[i64]| self.lift(s, 1).map(|d| d as usize);
        let mut shape = [0; 5];
        for (d, &o) in shape.iter_mut().zip(&out) {
            *d = o as usize;
        }
        element_count(&shape[..out.len()])?;
        Ok(ConvCall { geometry: *g, x_shape: five(shapes[0]), w_shape: five(shapes[1]), shape, rank: out.len() })
    }
}

/// A convolution whose input shapes passed [`ConvOperator::check`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvCall {
    geometry: Conv3dGeometry,
    x_shape: [usize; 5],
    w_shape: [usize; 5],
    /// The output's shape in its first `rank` entries.
    shape: [usize; 5],
    rank: usize,
}

impl ConvCall {
    /// The output's shape (the operator's rank).
    pub fn output_shape(&self) -> &[usize] {
        &self.shape[..self.rank]
    }

    /// Runs [`conv3d`] into `out` (of [`output_shape`](Self::output_shape)).
    pub fn run(&self, x: &[f32], w: &[f32], b: &[f32], out: &mut [f32]) -> Result<(), KernelError> {
        conv3d(x, self.x_shape, w, self.w_shape, b, &self.geometry, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: u32, len: usize) -> Vec<f32> {
        let mut s = seed;
        (0..len)
            .map(|_| {
                s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5
            })
            .collect()
    }

    /// The definition, in f64, written from ONNX's: scatter each input value through the
    /// kernel (transposed) or gather it (convolution), zeros outside.
    fn reference(x: &[f32], xs: [usize; 5], w: &[f32], ws: [usize; 5], b: &[f32], g: &Conv3dGeometry) -> Vec<f32> {
        let ys = g.output_shape(xs, ws).unwrap();
        let (cin, cout) = g.channels(ws);
        let mut y = vec![0f64; ys.iter().product()];
        let idx = |s: [usize; 5], i: [usize; 5]| (((i[0] * s[1] + i[1]) * s[2] + i[2]) * s[3] + i[3]) * s[4] + i[4];
        for n in 0..xs[0] {
            for co in 0..cout {
                for ci in 0..cin {
                    for kd in 0..ws[2] {
                        for kh in 0..ws[3] {
                            for kw in 0..ws[4] {
                                let wv = if g.transposed {
                                    w[idx(ws, [ci, co, kd, kh, kw])]
                                } else {
                                    w[idx(ws, [co, ci, kd, kh, kw])]
                                };
                                let kern = [kd, kh, kw];
                                if g.transposed {
                                    // Scatter: input i lands on output i s - p + k.
                                    for i in 0..xs[2] * xs[3] * xs[4] {
                                        let ii = [i / (xs[3] * xs[4]), i / xs[4] % xs[3], i % xs[4]];
                                        let o: Vec<isize> = (0..3)
                                            .map(|a| {
                                                (ii[a] * g.strides[a] + kern[a] * g.dilations[a]) as isize
                                                    - g.pads_begin[a] as isize
                                            })
                                            .collect();
                                        if (0..3).all(|a| (0..ys[2 + a] as isize).contains(&o[a])) {
                                            let xv = x[idx(xs, [n, ci, ii[0], ii[1], ii[2]])];
                                            y[idx(ys, [n, co, o[0] as usize, o[1] as usize, o[2] as usize])] +=
                                                wv as f64 * xv as f64;
                                        }
                                    }
                                } else {
                                    for o in 0..ys[2] * ys[3] * ys[4] {
                                        let oo = [o / (ys[3] * ys[4]), o / ys[4] % ys[3], o % ys[4]];
                                        let i: Vec<isize> = (0..3)
                                            .map(|a| {
                                                (oo[a] * g.strides[a] + kern[a] * g.dilations[a]) as isize
                                                    - g.pads_begin[a] as isize
                                            })
                                            .collect();
                                        if (0..3).all(|a| (0..xs[2 + a] as isize).contains(&i[a])) {
                                            let xv = x[idx(xs, [n, ci, i[0] as usize, i[1] as usize, i[2] as usize])];
                                            y[idx(ys, [n, co, oo[0], oo[1], oo[2]])] += wv as f64 * xv as f64;
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        let plane = ys[2] * ys[3] * ys[4];
        y.iter()
            .enumerate()
            .map(|(i, &v)| {
                let v = v + b[i / plane % cout] as f64;
                (if g.relu { v.max(0.0) } else { v }) as f32
            })
            .collect()
    }

    fn geometry(s: usize, p: usize, transposed: bool, relu: bool) -> Conv3dGeometry {
        Conv3dGeometry {
            strides: [s; 3],
            pads_begin: [p; 3],
            pads_end: [p; 3],
            output_padding: [0; 3],
            dilations: [1; 3],
            transposed,
            relu,
        }
    }

    /// Every path this CPU runs against the f64 definition.
    fn check(xs: [usize; 5], ws: [usize; 5], g: Conv3dGeometry) {
        let (x, w) = (lcg(1, xs.iter().product()), lcg(2, ws.iter().product()));
        let ys = g.output_shape(xs, ws).unwrap();
        let b = lcg(3, ys[1]);
        let want = reference(&x, xs, &w, ws, &b, &g);
        let p = Plan::new(&g, xs, ws, ys);
        let tol = 1e-5 * (ws[1] * ws[2] * ws[3] * ws[4]) as f32;
        for (path, y) in paths(&p, &x, &w, &b) {
            for (i, (a, e)) in y.iter().zip(&want).enumerate() {
                assert!((a - e).abs() <= tol, "{path} {xs:?} {ws:?} {g:?}: out[{i}] = {a}, want {e}");
            }
        }
    }

    /// The outputs of every path this CPU runs for `p`: portable, then the direct vector
    /// kernel and, where it applies, the Winograd one.
    fn paths(p: &Plan<'_>, x: &[f32], w: &[f32], b: &[f32]) -> Vec<(&'static str, Vec<f32>)> {
        let len = p.y.iter().product();
        let run = |f: &dyn Fn(&mut [f32])| {
            let mut y = vec![f32::NAN; len];
            f(&mut y);
            y
        };
        let mut out = vec![("portable", run(&|y| portable(p, x, w, b, y)))];
        #[cfg(target_arch = "x86_64")]
        if level() >= Level::Avx2 {
            out.push(("avx2 direct", run(&|y| avx2::direct(p, x, w, b, y))));
            if winograd::computes(p.g, p.k) {
                out.push(("avx2 winograd", run(&|y| winograd::run(p, x, w, b, y))));
            }
        }
        out
    }

    /// A convolution the Winograd path computes: every path against the definition, and
    /// Winograd against the direct kernel to a few ulps of the accumulated values.
    #[cfg(target_arch = "x86_64")]
    fn check_winograd(xs: [usize; 5], ws: [usize; 5], g: Conv3dGeometry) {
        let ys = g.output_shape(xs, ws).unwrap();
        let p = Plan::new(&g, xs, ws, ys);
        assert!(winograd::computes(p.g, p.k), "{xs:?} {ws:?} {g:?}");
        check(xs, ws, g);
        let (x, w) = (lcg(1, xs.iter().product()), lcg(2, ws.iter().product()));
        let b = lcg(3, ys[1]);
        let out = paths(&p, &x, &w, &b);
        let (direct, wino) = (&out[1].1, &out[2].1);
        let err = direct.iter().zip(wino).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(err <= 2e-6 * (ws[1] * ws[2]) as f32, "{xs:?} {ws:?}: Winograd vs direct {err}");
    }

    /// Winograd F(2x2, 3x3) against the definition and the direct kernel, on the geometries
    /// where its tiles meet an edge: odd heights and widths (half tiles), several and partial
    /// chunks of 16 tiles, pads 0 to 2 and unequal ones, a D stride, depth 1, batches, and
    /// output channel counts around its register block of 6.
    #[test]
    #[cfg(target_arch = "x86_64")]
    #[cfg_attr(not(tes_host_avx2), ignore = "not run: this CPU has no AVX2")]
    fn winograd_convolutions_match_the_definition_and_the_direct_kernel() {
        let mut cases = Vec::new();
        for (xs, ws, pad) in [
            ([1, 3, 4, 5, 7], [4, 3, 3, 3, 3], 1),
            ([1, 12, 5, 9, 75], [12, 12, 3, 3, 3], 1),
            ([2, 5, 3, 6, 33], [7, 5, 3, 3, 3], 1),
            ([1, 8, 1, 13, 37], [13, 8, 1, 3, 3], 1),
            ([1, 4, 5, 8, 20], [6, 4, 3, 3, 3], 0),
            ([1, 3, 3, 5, 6], [5, 3, 3, 3, 3], 2),
            ([1, 1, 2, 2, 2], [4, 1, 3, 3, 3], 1),
        ] {
            cases.push((xs, ws, geometry(1, pad, false, pad == 1)));
        }
        let mut g = geometry(1, 1, false, true);
        g.strides[0] = 2;
        cases.push(([1, 6, 7, 10, 40], [8, 6, 3, 3, 3], g));
        let mut g = geometry(1, 1, false, false);
        (g.pads_begin, g.pads_end) = ([1, 0, 1], [0, 2, 0]);
        cases.push(([1, 4, 4, 9, 35], [9, 4, 3, 3, 3], g));
        for (xs, ws, g) in cases {
            check_winograd(xs, ws, g);
        }
    }

    /// An infinity in the input makes exactly the outputs whose window holds it non-finite, on
    /// every path: Winograd's transforms mix a tile's inputs but keep them from the outputs that
    /// do not read them.
    #[test]
    fn an_infinite_input_reaches_only_the_outputs_that_read_it() {
        let (xs, ws, g) = ([1, 12, 3, 7, 21], [6, 12, 3, 3, 3], geometry(1, 1, false, false));
        let ys = g.output_shape(xs, ws).unwrap();
        let (mut x, w) = (lcg(1, xs.iter().product()), lcg(2, ws.iter().product()));
        let b = lcg(3, ys[1]);
        // Channel 5, depth 1, row 4, column 9.
        let at = [1usize, 4, 9];
        x[(((5 * xs[2] + at[0]) * xs[3]) + at[1]) * xs[4] + at[2]] = f32::INFINITY;
        let p = Plan::new(&g, xs, ws, ys);
        for (path, y) in paths(&p, &x, &w, &b) {
            for (i, v) in y.iter().enumerate() {
                let o = [i / (ys[3] * ys[4]) % ys[2], i / ys[4] % ys[3], i % ys[4]];
                let reads = (0..3).all(|a| o[a].abs_diff(at[a]) <= 1);
                assert_eq!(!v.is_finite(), reads, "{path}: output {o:?} = {v}");
            }
        }
    }

    /// What takes the Winograd path and what stays direct.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn winograd_takes_the_stride_one_three_by_three_convolutions() {
        let plan = |ws: [usize; 5], g: &Conv3dGeometry| {
            let xs = [1, ws[1], 6, 8, 10];
            let ys = g.output_shape(xs, ws).unwrap();
            let p = Plan::new(g, xs, ws, ys);
            winograd::applies(p.g, p.k, p.cin, p.cout)
        };
        assert!(plan([12, 12, 3, 3, 3], &geometry(1, 1, false, true)));
        assert!(plan([12, 24, 1, 3, 3], &geometry(1, 1, false, true)));
        assert!(plan([4, 6, 3, 3, 3], &geometry(1, 0, false, false)));
        assert!(!plan([1, 12, 3, 3, 3], &geometry(1, 1, false, true)), "one output channel");
        assert!(!plan([12, 12, 1, 3, 3], &geometry(1, 1, false, true)), "12 (input channel, D tap) pairs");
        assert!(!plan([12, 5, 3, 3, 3], &geometry(1, 1, false, true)), "15 pairs");
        assert!(!plan([12, 12, 3, 3, 3], &geometry(2, 1, false, true)), "stride 2 over 3 taps: phases of 2 and 1");
        assert!(plan([12, 12, 3, 3, 3], &geometry(2, 1, true, true)), "transposed, phases of 2 and 1");
        assert!(!plan([12, 12, 2, 2, 2], &geometry(2, 0, true, true)), "stride 2 over 2 taps: phases of 1 tap only");
        let hourglass = |transposed| Conv3dGeometry { strides: [3; 3], ..geometry(1, 2, transposed, true) };
        let taken = |xs: [usize; 5], ws: [usize; 5], g: &Conv3dGeometry| {
            let p = Plan::new(g, xs, ws, g.output_shape(xs, ws).unwrap());
            winograd::applies(p.g, p.k, p.cin, p.cout)
        };
        assert!(taken([1, 12, 12, 66, 87], [24, 12, 7, 7, 7], &hourglass(false)), "the hourglasses' 7^3 / 3");
        assert!(taken([1, 24, 4, 22, 29], [24, 12, 7, 7, 7], &hourglass(true)), "and its transposed one");
        let mut wide_pad = hourglass(true);
        wide_pad.pads_begin = [2, 5, 2];
        assert!(!taken([1, 24, 4, 22, 29], [24, 12, 7, 7, 7], &wide_pad), "a transposed pad past the phases' taps");
        let mut dilated_strided = hourglass(false);
        dilated_strided.dilations = [1, 2, 2];
        assert!(!taken([1, 12, 12, 66, 87], [24, 12, 7, 7, 7], &dilated_strided), "strided and dilated");
        assert!(!plan([12, 12, 1, 1, 1], &geometry(1, 0, false, true)), "1 x 1");
        let mut dilated = geometry(1, 2, false, true);
        dilated.dilations = [1, 2, 2];
        assert!(plan([36, 36, 1, 3, 3], &dilated), "dilated over (H, W), pads 2");
        dilated.pads_begin = [2, 1, 2];
        assert!(!plan([36, 36, 1, 3, 3], &dilated), "a pad that is not a multiple of the dilation");
        let mut along_d = geometry(1, 2, false, true);
        along_d.dilations = [2, 1, 1];
        assert!(!plan([12, 12, 3, 3, 3], &along_d), "dilated along D");
    }

    /// Dilated Winograd (one undilated convolution over a mosaic of the input's phases)
    /// against the definition and the direct kernel: the encoders' dilation 2 with pads 2,
    /// dilation 3, a different one per axis, no pads (fewer outputs than inputs), unequal pads,
    /// odd sizes (phases of different lengths), planes narrower than the dilation, depth taps,
    /// batches.
    #[test]
    #[cfg(target_arch = "x86_64")]
    #[cfg_attr(not(tes_host_avx2), ignore = "not run: this CPU has no AVX2")]
    fn dilated_winograd_matches_the_definition_and_the_direct_kernel() {
        let dilated = |d: [usize; 3], begin: [usize; 3], end: [usize; 3]| Conv3dGeometry {
            dilations: d,
            pads_begin: begin,
            pads_end: end,
            ..geometry(1, 0, false, true)
        };
        for (xs, ws, g) in [
            ([1, 16, 1, 21, 45], [8, 16, 1, 3, 3], dilated([1, 2, 2], [0, 2, 2], [0, 2, 2])),
            ([1, 16, 1, 20, 44], [6, 16, 1, 3, 3], dilated([1, 2, 2], [0, 2, 2], [0, 2, 2])),
            ([2, 9, 1, 17, 40], [7, 9, 1, 3, 3], dilated([1, 3, 3], [0, 3, 3], [0, 3, 3])),
            ([1, 8, 1, 13, 37], [5, 8, 1, 3, 3], dilated([1, 2, 3], [0, 2, 3], [0, 2, 3])),
            ([1, 8, 2, 9, 30], [5, 8, 2, 3, 3], dilated([1, 1, 2], [0, 1, 2], [1, 1, 2])),
            ([1, 8, 1, 15, 38], [4, 8, 1, 3, 3], dilated([1, 2, 2], [0, 0, 0], [0, 0, 0])),
            ([1, 8, 1, 11, 35], [9, 8, 1, 3, 3], dilated([1, 2, 2], [0, 4, 2], [0, 0, 3])),
            ([1, 16, 1, 3, 2], [4, 16, 1, 3, 3], dilated([1, 4, 4], [0, 4, 4], [0, 4, 4])),
            ([1, 6, 4, 9, 19], [6, 6, 3, 3, 3], dilated([1, 2, 2], [1, 2, 2], [1, 2, 2])),
            // Pads after the input wider than the kernel's reach: outputs past the last input
            // row (their reads reach past the phase), and pads over 2 (outputs of pads alone).
            ([1, 8, 1, 10, 21], [5, 8, 1, 3, 3], dilated([1, 2, 2], [0, 2, 2], [0, 6, 5])),
            ([1, 8, 1, 7, 9], [4, 8, 1, 3, 3], dilated([1, 2, 2], [0, 6, 6], [0, 8, 8])),
        ] {
            check_winograd(xs, ws, g);
        }
    }

    /// The Winograd paths keep transformed weights between calls: weights changed in place
    /// (same buffer, same length) and the same weights under other pads are computed afresh,
    /// never served from the kept transforms.
    #[test]
    #[cfg(target_arch = "x86_64")]
    #[cfg_attr(not(tes_host_avx2), ignore = "not run: this CPU has no AVX2")]
    fn kept_weight_transforms_follow_the_weights() {
        let hourglass = Conv3dGeometry { strides: [3; 3], ..geometry(1, 2, false, false) };
        for (xs, ws, g) in [
            ([1, 6, 4, 9, 21], [5, 6, 3, 3, 3], geometry(1, 1, false, false)),
            ([1, 5, 8, 13, 40], [6, 5, 7, 7, 7], hourglass),
            ([1, 6, 3, 5, 14], [6, 5, 7, 7, 7], Conv3dGeometry { transposed: true, ..hourglass }),
        ] {
            let (x, mut w) = (lcg(1, xs.iter().product()), lcg(2, ws.iter().product()));
            let ys = g.output_shape(xs, ws).unwrap();
            let b = lcg(3, ys[1]);
            let tol = 1e-5 * (ws[1] * ws[2] * ws[3] * ws[4]) as f32;
            let close = |y: &[f32], want: &[f32], what: &str| {
                let err = y.iter().zip(want).map(|(a, e)| (a - e).abs()).fold(0.0, f32::max);
                assert!(err <= tol, "{what} {g:?}: {err}");
            };
            let mut y = vec![0.0; ys.iter().product()];
            for round in 0..3 {
                conv3d(&x, xs, &w, ws, &b, &g, &mut y).unwrap();
                close(&y, &reference(&x, xs, &w, ws, &b, &g), &format!("round {round}"));
                // The next round: the same buffer with one weight and then all of them changed.
                match round {
                    0 => w[ws[1] * ws[2] * ws[3] * ws[4] + 4] += 0.75,
                    1 => w.iter_mut().for_each(|v| *v *= -0.5),
                    _ => {}
                }
            }
            // The same weights with other pads (for the polyphase ones, other taps per phase).
            let other = Conv3dGeometry { pads_begin: [1; 3], pads_end: [1; 3], ..g };
            let ys = other.output_shape(xs, ws).unwrap();
            let mut y = vec![0.0; ys.iter().product()];
            conv3d(&x, xs, &w, ws, &b, &other, &mut y).unwrap();
            close(&y, &reference(&x, xs, &w, ws, &b, &other), "other pads");
        }
    }

    /// Polyphase Winograd (a strided or transposed convolution as stride-1 F(2, 2) / F(2, 3)
    /// convolutions of its phases) against the definition and the direct kernel: the
    /// hourglasses' 7^3 / 3 pair with pads 2, a stride per axis with kernels of 5 (phases of 3
    /// and 2 taps), unequal pads, pads wider than the stride, transposed output padding, a
    /// transposed stride 1 (one phase), outputs narrower than a chunk and wider than one, a D
    /// stride of 1 under an (H, W) stride, batches, phases of one tap (F(2, 1)).
    #[test]
    #[cfg(target_arch = "x86_64")]
    #[cfg_attr(not(tes_host_avx2), ignore = "not run: this CPU has no AVX2")]
    fn polyphase_winograd_matches_the_definition_and_the_direct_kernel() {
        let with = |s: [usize; 3], begin: [usize; 3], end: [usize; 3], op: [usize; 3], transposed: bool| Conv3dGeometry {
            strides: s,
            pads_begin: begin,
            pads_end: end,
            output_padding: op,
            ..geometry(1, 0, transposed, true)
        };
        for (xs, ws, g) in [
            // The hourglasses' down and up convolutions, small.
            ([1, 5, 8, 13, 40], [6, 5, 7, 7, 7], with([3; 3], [2; 3], [2; 3], [0; 3], false)),
            ([1, 6, 3, 5, 14], [6, 5, 7, 7, 7], with([3; 3], [2; 3], [2; 3], [0; 3], true)),
            ([2, 4, 6, 11, 75], [7, 4, 3, 5, 5], with([1, 2, 2], [1, 2, 2], [1, 2, 1], [0; 3], false)),
            ([1, 4, 5, 17, 23], [5, 4, 3, 7, 5], with([1, 3, 2], [1, 0, 3], [1, 4, 0], [0; 3], false)),
            ([1, 6, 3, 6, 20], [6, 3, 3, 5, 4], with([2, 2, 2], [1, 2, 1], [1, 2, 1], [1, 1, 0], true)),
            ([2, 6, 2, 5, 37], [6, 4, 3, 7, 8], with([1, 3, 3], [1, 2, 3], [1, 2, 1], [0, 2, 1], true)),
            ([1, 4, 4, 6, 9], [4, 5, 3, 3, 3], with([1; 3], [1; 3], [1; 3], [0; 3], true)),
            // The authors' DSEC hourglasses' transposed convolution, output padding 1 (phases of
            // 2 and 1 tap: F(2, 1) for the latter), and one of 1 to 3 taps per phase.
            ([1, 8, 3, 6, 21], [8, 6, 3, 3, 3], with([2; 3], [1; 3], [1; 3], [1; 3], true)),
            ([1, 8, 3, 5, 12], [8, 5, 3, 7, 5], with([1, 3, 2], [1, 2, 1], [1, 0, 2], [0, 1, 1], true)),
            ([1, 5, 4, 9, 17], [6, 5, 3, 5, 3], with([1, 2, 1], [1, 0, 1], [1, 1, 0], [0; 3], false)),
        ] {
            check_winograd(xs, ws, g);
        }
    }

    #[test]
    fn stride_one_convolutions_match_the_definition() {
        // Channel counts below, at and above a register block; widths around 8 and 16 lanes;
        // up to 12 output channels the edge blocks load masked, above they are copied (13, 24).
        for (cin, cout, w) in [(3, 1, 7), (5, 2, 16), (4, 5, 17), (12, 12, 29), (2, 9, 3), (3, 13, 29), (2, 24, 7)] {
            check([1, cin, 4, 5, w], [cout, cin, 3, 3, 3], geometry(1, 1, false, false));
        }
        check([2, 3, 3, 4, 9], [4, 3, 1, 3, 2], geometry(1, 0, false, true));
        // Wide rows: blocks that read the input itself between the padded edges, for each
        // register shape and both edge treatments (2, 3, 5, 12 and 18 output channels).
        for cout in [2, 3, 5, 12, 18] {
            check([1, 3, 3, 3, 75], [cout, 3, 3, 3, 3], geometry(1, 1, false, true));
        }
    }

    #[test]
    fn strided_convolutions_match_the_definition() {
        // The MVSEC hourglass (7^3, stride 3, pads 2) and DSEC-style 3^3 stride 2.
        check([1, 4, 9, 10, 23], [24, 4, 7, 7, 7], geometry(3, 2, false, true));
        check([1, 6, 6, 7, 13], [10, 6, 3, 3, 3], geometry(2, 1, false, false));
        check([1, 3, 7, 7, 90], [17, 3, 7, 7, 7], geometry(3, 2, false, false));
    }

    #[test]
    fn transposed_convolutions_match_the_definition() {
        check([1, 8, 3, 4, 7], [8, 12, 7, 7, 7], geometry(3, 2, true, false));
        check([1, 5, 3, 3, 5], [5, 3, 3, 3, 3], geometry(2, 1, true, true));
        check([1, 3, 2, 3, 40], [3, 12, 7, 7, 7], geometry(3, 2, true, false));
        let mut g = geometry(2, 1, true, false);
        g.output_padding = [1, 0, 1];
        check([1, 3, 3, 4, 6], [3, 17, 3, 3, 3], g);
        let mut g = geometry(2, 2, true, false);
        g.dilations = [2, 1, 3];
        check([1, 3, 3, 4, 9], [3, 5, 3, 3, 3], g);
    }

    /// Dilated convolutions (the MVSEC encoders' last stage: 3 x 3, dilation 2, pads 2) on
    /// both tilings, both edge treatments, and a different dilation per axis.
    #[test]
    fn dilated_convolutions_match_the_definition() {
        for (cout, w, s) in [(5, 29, 1), (18, 29, 1), (12, 40, 2)] {
            let mut g = geometry(s, 2, false, true);
            g.dilations = [1, 2, 2];
            check([1, 4, 1, 9, w], [cout, 4, 1, 3, 3], g);
        }
        let mut g = geometry(1, 3, false, false);
        g.dilations = [3, 1, 2];
        check([1, 2, 7, 6, 20], [4, 2, 3, 3, 3], g);
    }

    #[test]
    fn a_hand_computed_case() {
        // 1 channel, 1 x 1 x 3 input [1, 2, 3], kernel 1 x 1 x 3 [1, 10, 100], pads 1: each
        // output is its neighbours weighted, zeros outside; bias 0.5; ReLU keeps all positive.
        let g = Conv3dGeometry {
            strides: [1; 3],
            pads_begin: [0, 0, 1],
            pads_end: [0, 0, 1],
            ..geometry(1, 0, false, true)
        };
        let mut y = [0.0; 3];
        conv3d(&[1.0, 2.0, 3.0], [1, 1, 1, 1, 3], &[1.0, 10.0, 100.0], [1, 1, 1, 1, 3], &[0.5], &g, &mut y).unwrap();
        assert_eq!(y, [210.5, 321.5, 32.5]);
        // Transposed, stride 2: [1, 2] scattered through [1, 10, 100] at 0 and 2, no pads.
        let g = Conv3dGeometry { transposed: true, strides: [1, 1, 2], ..geometry(1, 0, true, false) };
        let mut y = [0.0; 5];
        conv3d(&[1.0, 2.0], [1, 1, 1, 1, 2], &[1.0, 10.0, 100.0], [1, 1, 1, 1, 3], &[0.0], &g, &mut y).unwrap();
        assert_eq!(y, [1.0, 10.0, 102.0, 20.0, 200.0]);
    }

    #[test]
    fn attributes_give_the_geometry_and_the_output_shape() {
        let [conv, transposed, _] = CONV_OPERATORS;
        let g = conv.geometry(Some(vec![3, 3, 3]), Some(vec![2; 6]), None, None, Some(1)).unwrap();
        assert_eq!(g, Conv3dGeometry { relu: true, ..geometry(3, 2, false, true) });
        // The MVSEC hourglass: 12 x 66 x 87 -> 4 x 22 x 29 and back.
        assert_eq!(conv.infer(&g, &[&[1, 12, 12, 66, 87], &[24, 12, 7, 7, 7], &[24]]).unwrap(), [1, 24, 4, 22, 29]);
        assert_eq!(conv.infer(&g, &[&[-1, 12, 12, -1, 87], &[24, 12, 7, 7, 7], &[-1]]).unwrap(), [-1, 24, 4, -1, 29]);
        let t = transposed.geometry(Some(vec![3, 3, 3]), Some(vec![2; 6]), Some(vec![0, 1, 0]), None, None).unwrap();
        assert_eq!(
            transposed.infer(&t, &[&[1, 24, 4, 22, 29], &[24, 12, 7, 7, 7], &[12]]).unwrap(),
            [1, 12, 12, 67, 87]
        );
        for bad in [
            conv.geometry(Some(vec![1, 1]), Some(vec![0; 6]), None, None, None),
            conv.geometry(Some(vec![1; 3]), None, None, None, None),
            conv.geometry(Some(vec![1; 3]), Some(vec![0; 6]), Some(vec![0; 3]), None, None),
            conv.geometry(Some(vec![1; 3]), Some(vec![0; 6]), None, None, Some(2)),
            conv.geometry(Some(vec![1; 3]), Some(vec![-1; 6]), None, None, None),
            conv.geometry(Some(vec![1; 3]), Some(vec![0; 6]), None, Some(vec![0, 1, 1]), None),
            conv.geometry(Some(vec![1; 3]), Some(vec![0; 6]), None, Some(vec![2, 2]), None),
        ] {
            assert!(matches!(bad, Err(KernelError::Attribute { .. })), "{bad:?}");
        }
        assert!(matches!(
            conv.infer(&g, &[&[1, 12, 12, 66, 87], &[24, 12, 7, 7, 7], &[23]]),
            Err(KernelError::Shape { .. })
        ));
        assert!(matches!(
            conv.infer(&g, &[&[1, 12, 12, 66], &[24, 12, 7, 7, 7], &[24]]),
            Err(KernelError::Rank { .. })
        ));
        assert!(matches!(
            conv.infer(&g, &[&[1, 11, 12, 66, 87], &[24, 12, 7, 7, 7], &[24]]),
            Err(KernelError::Geometry { .. })
        ));
        assert_eq!(conv_operator("ConvTranspose3d"), Some(&transposed));
    }

    /// `Conv2d` through the operator (attributes, shapes, call) against the 5-D definition with
    /// a depth of 1: the encoders' geometries (3x3 stride 1 and 2, 1x1) on every path.
    #[test]
    fn conv2d_is_a_conv3d_of_depth_one() {
        let op = conv_operator("Conv2d").unwrap();
        for (cin, cout, k, s, p, relu) in [
            (12usize, 12usize, 3usize, 1usize, 1usize, true),
            (3, 12, 3, 2, 1, false),
            (36, 12, 1, 1, 0, true),
            (20, 7, 3, 2, 1, true),
        ] {
            let (h, w) = (13, 37);
            let g =
                op.geometry(Some(vec![s as i64; 2]), Some(vec![p as i64; 4]), None, None, Some(relu as i64)).unwrap();
            let xs = [1, cin, h, w];
            let ws = [cout, cin, k, k];
            let call = op.check(&g, &[&xs.map(|d| d as i64), &ws.map(|d| d as i64), &[cout as i64]]).unwrap();
            let (oh, ow) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
            assert_eq!(call.output_shape(), [1, cout, oh, ow]);
            let x = lcg(1, xs.iter().product());
            let wt = lcg(2, ws.iter().product());
            let b = lcg(3, cout);
            let mut g5 = geometry(s, p, false, relu);
            (g5.strides[0], g5.pads_begin[0], g5.pads_end[0]) = (1, 0, 0);
            assert_eq!(g, g5);
            let want = reference(&x, [1, cin, 1, h, w], &wt, [cout, cin, 1, k, k], &b, &g5);
            // The dispatched call (this CPU's path), then the portable path of the same plan.
            let mut y = vec![f32::NAN; want.len()];
            call.run(&x, &wt, &b, &mut y).unwrap();
            let mut y_portable = vec![f32::NAN; want.len()];
            let plan = Plan::new(&g5, [1, cin, 1, h, w], [cout, cin, 1, k, k], [1, cout, 1, oh, ow]);
            portable(&plan, &x, &wt, &b, &mut y_portable);
            for y in [y, y_portable] {
                let err = y.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
                assert!(err < 1e-5, "{cin}->{cout} k{k} s{s}: max error {err}");
            }
        }
        assert!(matches!(
            op.geometry(Some(vec![1; 3]), Some(vec![0; 4]), None, None, None),
            Err(KernelError::Attribute { .. })
        ));
        assert!(matches!(
            op.geometry(Some(vec![1; 2]), Some(vec![0; 6]), None, None, None),
            Err(KernelError::Attribute { .. })
        ));
        let d = op.geometry(Some(vec![1; 2]), Some(vec![2; 4]), None, Some(vec![2, 3]), None).unwrap();
        assert_eq!((d.dilations, d.pads_begin), ([1, 2, 3], [0, 2, 2]));
        let g = op.geometry(Some(vec![1; 2]), Some(vec![0; 4]), None, None, None).unwrap();
        assert!(matches!(op.infer(&g, &[&[1, 2, 3, 4, 5], &[1, 2, 1, 1], &[1]]), Err(KernelError::Rank { .. })));
    }

    #[test]
    fn shapes_that_do_not_fit_are_refused() {
        let g = geometry(1, 1, false, false);
        let mut y = vec![0.0; 8];
        let e = conv3d(&[0.0; 8], [1, 1, 2, 2, 2], &[0.0; 27], [1, 2, 3, 3, 3], &[0.0], &g, &mut y).unwrap_err();
        assert!(matches!(e, KernelError::Geometry { .. }), "{e}");
        let e = conv3d(&[0.0; 8], [1, 1, 2, 2, 2], &[0.0; 27], [1, 1, 3, 3, 3], &[0.0], &g, &mut y[..7]).unwrap_err();
        assert!(matches!(e, KernelError::BufferLength { .. }), "{e}");
        let small = geometry(1, 0, false, false);
        assert!(small.output_shape([1, 1, 2, 2, 2], [1, 1, 3, 3, 3]).is_err());
        let zero_stride = geometry(0, 0, false, false);
        assert!(zero_stride.output_shape([1, 1, 2, 2, 2], [1, 1, 1, 1, 1]).is_err());
    }
}
