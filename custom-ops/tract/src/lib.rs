//! The TES operators for tract: domain `tes`, version 1.
//!
//! ```no_run
//! # fn main() -> tract_onnx::prelude::TractResult<()> {
//! use tract_onnx::prelude::*;
//! let mut onnx = tract_onnx::onnx();
//! tes_ops_tract::register(&mut onnx);
//! let model = onnx.model_for_path("model.onnx")?.into_optimized()?.into_runnable()?;
//! # Ok(()) }
//! ```
//!
//! tract's ONNX register is keyed by op type only, so each builder checks that the node is in
//! domain `tes` (and that the model imports `tes` version 1 or later) and refuses anything else. At load
//! each node becomes an inference-rule expansion (shape and type propagation) that wires a typed
//! op; the typed op checks shapes and float32 type again on every evaluation, against the same
//! rules as ONNX Runtime ([`tes_kernels::shapes`]), and returns a tract error on a mismatch.

use tract_onnx::model::ParsingContext;
use tract_onnx::pb::NodeProto;
use tract_onnx::tract_hir::internal::*;

/// Domain of the custom nodes.
pub const DOMAIN: &str = "tes";
/// Version of the domain in which these ops are defined (models may import a later one).
pub const DOMAIN_VERSION: i64 = 1;

/// Registers `SpatialWarp`, `CostVolumeWarp`, `Entropy`, `EntropyFusion` and
/// `DisparityRegression` (domain `tes`).
pub fn register(onnx: &mut tract_onnx::Onnx) {
    onnx.op_register.insert("SpatialWarp", |ctx, node| build(ctx, node, TesOp::SpatialWarp));
    onnx.op_register.insert("CostVolumeWarp", |ctx, node| build(ctx, node, TesOp::CostVolumeWarp));
    onnx.op_register.insert("Entropy", |ctx, node| build(ctx, node, TesOp::Entropy));
    onnx.op_register.insert("EntropyFusion", |ctx, node| build(ctx, node, TesOp::EntropyFusion));
    onnx.op_register.insert("DisparityRegression", |ctx, node| build(ctx, node, TesOp::DisparityRegression));
}

fn build(
    ctx: &ParsingContext,
    node: &NodeProto,
    op: TesOp,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    if node.domain != DOMAIN {
        bail!(
            "node {:?}: op type {} is registered for domain {DOMAIN:?} only, this node is in domain {:?}",
            node.name,
            node.op_type,
            node.domain
        );
    }
    // ONNX since-version rule (as ONNX Runtime applies it): an op defined in version 1 stays
    // valid in later versions of its domain until redefined.
    let version = ctx.model.opset_import.iter().find(|o| o.domain == DOMAIN).map(|o| o.version);
    if !matches!(version, Some(v) if v >= DOMAIN_VERSION) {
        bail!("node {:?}: the model must import domain {DOMAIN:?} version {DOMAIN_VERSION} or later, it imports {version:?}", node.name);
    }
    if !node.attribute.is_empty() {
        bail!("node {:?}: {} takes no attributes", node.name, node.op_type);
    }
    Ok((expand(TesExpansion(op)), vec![]))
}

/// One of the five operators; the same value is the inference expansion and the typed op.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TesOp {
    /// [`tes_kernels::spatial_warp`] (Eq. 1).
    SpatialWarp,
    /// [`tes_kernels::cost_volume_warp`] (Eq. 2-3).
    CostVolumeWarp,
    /// [`tes_kernels::entropy`] (Eq. 4).
    Entropy,
    /// [`tes_kernels::entropy_fusion`] (Sec. 3.3).
    EntropyFusion,
    /// [`tes_kernels::disparity_regression`] (Sec. 3.1, Table B1 Output2).
    DisparityRegression,
}

impl TesOp {
    fn op_name(self) -> &'static str {
        match self {
            TesOp::SpatialWarp => "SpatialWarp",
            TesOp::CostVolumeWarp => "CostVolumeWarp",
            TesOp::Entropy => "Entropy",
            TesOp::EntropyFusion => "EntropyFusion",
            TesOp::DisparityRegression => "DisparityRegression",
        }
    }

    /// The operator's entry in tes-kernels' table.
    fn signature(self) -> &'static tes_kernels::shapes::OpSignature {
        tes_kernels::shapes::operator(self.op_name()).expect("every TesOp is in tes_kernels::shapes::OPERATORS")
    }

    fn arity(self) -> usize {
        self.signature().arity()
    }

    /// Rank of input `i`.
    fn rank(self, i: usize) -> usize {
        self.signature().inputs[i].1
    }

    /// Name of input `i`.
    fn input_name(self, i: usize) -> &'static str {
        self.signature().inputs[i].0
    }

    /// `(input, axis, input, axis)` pairs that must agree, and `(input, axis, size)` fixed sizes.
    #[allow(clippy::type_complexity)]
    fn constraints(self) -> (&'static [(usize, usize, usize, usize)], &'static [(usize, usize, i64)]) {
        match self {
            TesOp::SpatialWarp => (&[(0, 0, 1, 0), (0, 2, 1, 2), (0, 3, 1, 3)], &[(1, 1, 2)]),
            TesOp::CostVolumeWarp => (&[(0, 0, 1, 0), (0, 3, 1, 2), (0, 4, 1, 3)], &[(1, 1, 4)]),
            TesOp::Entropy | TesOp::DisparityRegression => (&[], &[(0, 1, 1)]),
            TesOp::EntropyFusion => (
                &[(0, 0, 1, 0), (0, 1, 1, 1), (0, 2, 1, 2), (0, 3, 1, 3), (0, 4, 1, 4), (0, 0, 2, 0), (0, 3, 2, 2), (0, 4, 2, 3)],
                &[(2, 1, 2)],
            ),
        }
    }

    fn run(self, inputs: &[&Tensor]) -> TractResult<Tensor> {
        if inputs.len() != self.arity() {
            bail!(tes_kernels::KernelError::Arity { op: self.op_name(), expected: self.arity(), got: inputs.len() });
        }
        let mut slices: TVec<&[f32]> = tvec![];
        for (i, t) in inputs.iter().enumerate() {
            if t.datum_type() != f32::datum_type() {
                bail!(tes_kernels::KernelError::DataType {
                    op: self.op_name(),
                    input: self.input_name(i),
                    got: format!("{:?}", t.datum_type()),
                });
            }
            slices.push(t.try_as_plain_ram()?.as_slice::<f32>()?);
        }
        let shape = |i: usize| tes_kernels::shapes::to_i64(inputs[i].shape());
        match self {
            TesOp::SpatialWarp => {
                let s = tes_kernels::shapes::spatial_warp(&shape(0), &shape(1))?;
                let mut out = Tensor::zero::<f32>(&s)?;
                tes_kernels::spatial_warp(slices[0], s, slices[1], out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?)?;
                Ok(out)
            }
            TesOp::CostVolumeWarp => {
                let s = tes_kernels::shapes::cost_volume_warp(&shape(0), &shape(1))?;
                let mut out = Tensor::zero::<f32>(&s)?;
                tes_kernels::cost_volume_warp(slices[0], s, slices[1], out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?)?;
                Ok(out)
            }
            TesOp::Entropy => {
                let s = tes_kernels::shapes::entropy(&shape(0))?;
                let mut out = Tensor::zero::<f32>(&tes_kernels::shapes::entropy_output(s))?;
                tes_kernels::entropy(slices[0], s, out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?)?;
                Ok(out)
            }
            TesOp::DisparityRegression => {
                let s = tes_kernels::shapes::disparity_regression(&shape(0))?;
                let mut out = Tensor::zero::<f32>(&tes_kernels::shapes::disparity_regression_output(s))?;
                tes_kernels::disparity_regression(slices[0], s, out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?)?;
                Ok(out)
            }
            TesOp::EntropyFusion => {
                let s = tes_kernels::shapes::entropy_fusion(&shape(0), &shape(1), &shape(2))?;
                let mut out = Tensor::zero::<f32>(&s)?;
                tes_kernels::entropy_fusion(
                    slices[0],
                    slices[1],
                    s,
                    slices[2],
                    out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?,
                )?;
                Ok(out)
            }
        }
    }
}

/// Inference-time form of a [`TesOp`]: type and shape rules, then wires the typed op.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
struct TesExpansion(TesOp);

impl Expansion for TesExpansion {
    fn name(&self) -> StaticName {
        self.0.op_name().into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        let op = self.0;
        check_input_arity(inputs, op.arity())?;
        check_output_arity(outputs, 1)?;
        for (i, input) in inputs.iter().enumerate() {
            s.equals(&input.datum_type, f32::datum_type())?;
            s.equals(&input.rank, op.rank(i) as i64)?;
        }
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        let (same, fixed) = op.constraints();
        for &(a, ax, b, bx) in same {
            s.equals(&inputs[a].shape[ax], &inputs[b].shape[bx])?;
        }
        // A fixed size is checked only once the dimension is a number: equating it to a symbol
        // (`flow_K` in an exported graph) fails analysis, and a symbol is checked at evaluation.
        for &(i, ax, size) in fixed {
            s.given(&inputs[i].shape[ax], move |_, d: TDim| {
                match d.to_i64() {
                    Ok(d) if d != size => bail!(
                        "{}: dimension {ax} of `{}` must be {size}, got {d}",
                        op.op_name(),
                        op.input_name(i)
                    ),
                    _ => Ok(()),
                }
            })?;
        }
        if op == TesOp::Entropy {
            s.equals(&outputs[0].rank, 4)?;
            for (o, i) in [(0, 0), (1, 1), (2, 3), (3, 4)] {
                s.equals(&outputs[0].shape[o], &inputs[0].shape[i])?;
            }
        } else if op == TesOp::DisparityRegression {
            s.equals(&outputs[0].rank, 3)?;
            s.equals(&outputs[0].shape[0], &inputs[0].shape[0])?;
            s.given_2(&inputs[0].shape[3], &inputs[0].shape[4], move |s, h, w| {
                s.equals(&outputs[0].shape[1], h * 4)?;
                s.equals(&outputs[0].shape[2], w * 4)
            })?;
        } else {
            s.equals(&outputs[0].shape, &inputs[0].shape)?;
        }
        Ok(())
    }

    fn wire(&self, name: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        model.wire_node(name, self.0, inputs)
    }
}

impl Op for TesOp {
    fn name(&self) -> StaticName {
        format!("tes.{}", self.op_name()).into()
    }

    op_as_typed_op!();
}

impl EvalOp for TesOp {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let tensors: TVec<&Tensor> = inputs.iter().map(|t| &**t).collect();
        Ok(tvec!(self.run(&tensors)?.into_tvalue()))
    }
}

impl TypedOp for TesOp {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let op = *self;
        if inputs.len() != op.arity() {
            bail!(tes_kernels::KernelError::Arity { op: op.op_name(), expected: op.arity(), got: inputs.len() });
        }
        for (i, fact) in inputs.iter().enumerate() {
            if fact.datum_type != f32::datum_type() {
                bail!(tes_kernels::KernelError::DataType {
                    op: op.op_name(),
                    input: op.input_name(i),
                    got: format!("{:?}", fact.datum_type),
                });
            }
            let rank = op.rank(i);
            if fact.rank() != rank {
                bail!("{}: input `{}` must have rank {rank}, got {:?}", op.op_name(), op.input_name(i), fact.shape);
            }
        }
        let (same, fixed) = op.constraints();
        for &(a, ax, b, bx) in same {
            let (da, db) = (&inputs[a].shape[ax], &inputs[b].shape[bx]);
            // Symbolic dimensions are checked again, concretely, at evaluation.
            if let (Ok(da), Ok(db)) = (da.to_i64(), db.to_i64()) {
                if da == db {
                    continue;
                }
                bail!(
                    "{}: dimension {ax} of `{}` ({da}) must equal dimension {bx} of `{}` ({db})",
                    op.op_name(),
                    op.input_name(a),
                    op.input_name(b)
                );
            }
        }
        for &(i, ax, size) in fixed {
            if inputs[i].shape[ax].to_i64().is_ok_and(|d| d != size) {
                bail!("{}: dimension {ax} of `{}` must be {size}, got {:?}", op.op_name(), op.input_name(i), inputs[i].shape);
            }
        }
        let s = &inputs[0].shape;
        let shape: TVec<TDim> = if op == TesOp::Entropy {
            tvec![s[0].clone(), s[1].clone(), s[3].clone(), s[4].clone()]
        } else if op == TesOp::DisparityRegression {
            tvec![s[0].clone(), s[3].clone() * 4, s[4].clone() * 4]
        } else {
            inputs[0].shape.iter().cloned().collect()
        };
        Ok(tvec!(f32::fact(&*shape)))
    }
}
