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
//! rules as ONNX Runtime, and returns a tract error on a mismatch. Names, ranks, rules and
//! kernels all come from the operator table, [`tes_kernels::operators::OPERATORS`]; the
//! convolution operators (`Conv3d`, `ConvTranspose3d`, [`tes_kernels::CONV_OPERATORS`]) read
//! their geometry from the node's attributes once, at load.

use tract_onnx::model::ParsingContext;
use tract_onnx::pb::NodeProto;
use tes_kernels::operators::{OPERATORS, OpSignature, OutputDim, to_i64};
use tes_kernels::{CONV_OPERATORS, CONV_SINCE_VERSION, Conv3dGeometry, ConvOperator, KernelError};
use tract_onnx::tract_hir::internal::*;

/// Domain of the custom nodes.
pub const DOMAIN: &str = "tes";

/// Registers every operator of the table (domain `tes`).
pub fn register(onnx: &mut tract_onnx::Onnx) {
    for op in OPERATORS {
        // The register takes plain fn pointers: each entry looks its signature up by op type.
        onnx.op_register.insert(op.name, build);
    }
    for op in &CONV_OPERATORS {
        onnx.op_register.insert(op.name, build_conv);
    }
}

/// The checks every `tes` node passes: domain `tes`, imported at `since_version` or later.
fn check_domain(ctx: &ParsingContext, node: &NodeProto, since_version: i64) -> TractResult<()> {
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
    if !matches!(version, Some(v) if v >= since_version) {
        bail!(
            "node {:?}: the model must import domain {DOMAIN:?} version {since_version} or later, it imports {version:?}",
            node.name,
        );
    }
    Ok(())
}

fn build(ctx: &ParsingContext, node: &NodeProto) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let Some(op) = tes_kernels::operators::operator(&node.op_type) else {
        bail!("node {:?}: {} is not a tes operator", node.name, node.op_type);
    };
    check_domain(ctx, node, op.since_version)?;
    if !node.attribute.is_empty() {
        bail!("node {:?}: {} takes no attributes", node.name, node.op_type);
    }
    Ok((expand(TesExpansion(TesOp(op))), vec![]))
}

/// An operator of the table; the same value is the inference expansion and the typed op.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct TesOp(pub &'static OpSignature);

impl TesOp {
    fn input_name(self, i: usize) -> &'static str {
        self.0.inputs[i].0
    }

    fn run(self, inputs: &[&Tensor]) -> TractResult<Tensor> {
        let op = self.0;
        let names: TVec<&str> = op.inputs.iter().map(|i| i.0).collect();
        let (slices, shapes) = float_inputs(op.name, &names, inputs)?;
        let shapes: TVec<&[i64]> = shapes.iter().map(|s| &**s).collect();
        let call = op.check(&shapes)?;
        let mut out = Tensor::zero::<f32>(&call.output_shape)?;
        call.run(&slices, out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?)?;
        Ok(out)
    }
}

/// An operator's inputs as the kernels take them: values and shapes.
type FloatInputs<'t> = (TVec<&'t [f32]>, TVec<Vec<i64>>);

/// The values and shapes of an operator's inputs, refused unless there is one float32 tensor
/// per name.
fn float_inputs<'t>(op: &'static str, names: &[&'static str], inputs: &[&'t Tensor]) -> TractResult<FloatInputs<'t>> {
    if inputs.len() != names.len() {
        bail!(KernelError::Arity { op, expected: names.len(), got: inputs.len() });
    }
    let mut slices: TVec<&[f32]> = tvec![];
    for (t, &input) in inputs.iter().zip(names) {
        if t.datum_type() != f32::datum_type() {
            bail!(KernelError::DataType { op, input, got: format!("{:?}", t.datum_type()) });
        }
        slices.push(t.try_as_plain_ram()?.as_slice::<f32>()?);
    }
    Ok((slices, inputs.iter().map(|t| to_i64(t.shape())).collect()))
}

/// Inference-time form of a [`TesOp`]: type and shape rules, then wires the typed op.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
struct TesExpansion(TesOp);

impl Expansion for TesExpansion {
    fn name(&self) -> StaticName {
        self.0.0.name.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        let op = self.0.0;
        check_input_arity(inputs, op.arity())?;
        check_output_arity(outputs, 1)?;
        for (input, &(_, rank)) in inputs.iter().zip(op.inputs) {
            s.equals(&input.datum_type, f32::datum_type())?;
            s.equals(&input.rank, rank as i64)?;
        }
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        for &((a, ax), (b, bx)) in op.same {
            s.equals(&inputs[a].shape[ax], &inputs[b].shape[bx])?;
        }
        // A fixed size is checked only once the dimension is a number: equating it to a symbol
        // (`flow_K` in an exported graph) fails analysis, and a symbol is checked at evaluation.
        for &((i, ax), size) in op.fixed {
            let input = op.inputs[i].0;
            s.given(&inputs[i].shape[ax], move |_, d: TDim| match d.to_i64() {
                Ok(d) if d != size as i64 => bail!("{}: dimension {ax} of `{input}` must be {size}, got {d}", op.name),
                _ => Ok(()),
            })?;
        }
        s.equals(&outputs[0].rank, op.output_rank() as i64)?;
        for (o, &dim) in op.output_dims.iter().enumerate() {
            match dim {
                OutputDim::Of((i, ax)) => s.equals(&outputs[0].shape[o], &inputs[i].shape[ax])?,
                OutputDim::Times((i, ax), k) => {
                    s.given(&inputs[i].shape[ax], move |s, d: TDim| s.equals(&outputs[0].shape[o], d * k as i64))?
                }
            }
        }
        Ok(())
    }

    fn wire(&self, name: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        model.wire_node(name, self.0, inputs)
    }
}

impl Op for TesOp {
    fn name(&self) -> StaticName {
        format!("tes.{}", self.0.name).into()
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
        let op = self.0;
        if inputs.len() != op.arity() {
            bail!(KernelError::Arity { op: op.name, expected: op.arity(), got: inputs.len() });
        }
        for (i, fact) in inputs.iter().enumerate() {
            if fact.datum_type != f32::datum_type() {
                bail!(KernelError::DataType { op: op.name, input: self.input_name(i), got: format!("{:?}", fact.datum_type) });
            }
        }
        // The table's rules on the dimensions that are numbers; a symbolic one is -1 here and
        // is checked again, concretely, at evaluation.
        let known: TVec<Vec<i64>> =
            inputs.iter().map(|f| f.shape.iter().map(|d| d.to_i64().unwrap_or(-1)).collect()).collect();
        let known: TVec<&[i64]> = known.iter().map(|s| &**s).collect();
        op.infer(&known)?;
        let shape: TVec<TDim> = op
            .output_dims
            .iter()
            .map(|&d| match d {
                OutputDim::Of((i, ax)) => inputs[i].shape[ax].clone(),
                OutputDim::Times((i, ax), k) => inputs[i].shape[ax].clone() * k as i64,
            })
            .collect();
        Ok(tvec!(f32::fact(&*shape)))
    }
}

fn build_conv(ctx: &ParsingContext, node: &NodeProto) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let Some(op) = tes_kernels::conv_operator(&node.op_type) else {
        bail!("node {:?}: {} is not a tes operator", node.name, node.op_type);
    };
    check_domain(ctx, node, CONV_SINCE_VERSION)?;
    let geometry = op.geometry(
        node.get_attr_opt_vec::<i64>("strides")?,
        node.get_attr_opt_vec::<i64>("pads")?,
        node.get_attr_opt_vec::<i64>("output_padding")?,
        node.get_attr_opt_vec::<i64>("dilations")?,
        node.get_attr_opt::<i64>("relu")?,
    )?;
    Ok((expand(TesConvOp { op, geometry }), vec![]))
}

/// A `tes` convolution (`Conv3d`, `ConvTranspose3d`, `Conv2d`) with its geometry; the same value is the
/// inference expansion and the typed op.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct TesConvOp {
    op: &'static ConvOperator,
    geometry: Conv3dGeometry,
}

impl TesConvOp {
    /// The output shape of known input shapes (`-1` for a symbol).
    fn infer(&self, shapes: &[&[i64]]) -> TractResult<Vec<i64>> {
        Ok(self.op.infer(&self.geometry, shapes)?)
    }
}

impl Expansion for TesConvOp {
    fn name(&self) -> StaticName {
        self.op.name.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        check_input_arity(inputs, 3)?;
        check_output_arity(outputs, 1)?;
        let rank = self.op.rank() as i64;
        for (input, rank) in inputs.iter().zip([rank, rank, 1]) {
            s.equals(&input.datum_type, f32::datum_type())?;
            s.equals(&input.rank, rank)?;
        }
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        s.equals(&outputs[0].rank, rank)?;
        s.equals(&outputs[0].shape[0], &inputs[0].shape[0])?;
        s.given_2(&inputs[0].shape, &inputs[1].shape, move |s, x, w| {
            let dims = |sh: &[TDim]| sh.iter().map(|d| d.to_i64().unwrap_or(-1)).collect::<Vec<i64>>();
            let (x, w) = (dims(&x), dims(&w));
            let b = [-1];
            let out = self.infer(&[&x, &w, &b])?;
            for (a, &d) in out.iter().enumerate().skip(1) {
                if d >= 0 {
                    s.equals(&outputs[0].shape[a], TDim::from(d))?;
                }
            }
            Ok(())
        })?;
        Ok(())
    }

    fn wire(&self, name: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        model.wire_node(name, self.clone(), inputs)
    }
}

impl Op for TesConvOp {
    fn name(&self) -> StaticName {
        format!("tes.{}", self.op.name).into()
    }

    op_as_typed_op!();
}

impl EvalOp for TesConvOp {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let op = self.op;
        let tensors: TVec<&Tensor> = inputs.iter().map(|t| &**t).collect();
        let (slices, shapes) = float_inputs(op.name, &ConvOperator::INPUTS, &tensors)?;
        let shapes: TVec<&[i64]> = shapes.iter().map(|s| &**s).collect();
        let call = op.check(&self.geometry, &shapes)?;
        let mut out = Tensor::zero::<f32>(call.output_shape())?;
        call.run(slices[0], slices[1], slices[2], out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?)?;
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for TesConvOp {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let op = self.op;
        if inputs.len() != 3 {
            bail!(KernelError::Arity { op: op.name, expected: 3, got: inputs.len() });
        }
        for (i, fact) in inputs.iter().enumerate() {
            if fact.datum_type != f32::datum_type() {
                bail!(KernelError::DataType {
                    op: op.name,
                    input: ConvOperator::INPUTS[i],
                    got: format!("{:?}", fact.datum_type)
                });
            }
        }
        let known: TVec<Vec<i64>> =
            inputs.iter().map(|f| f.shape.iter().map(|d| d.to_i64().unwrap_or(-1)).collect()).collect();
        let known: TVec<&[i64]> = known.iter().map(|s| &**s).collect();
        let out = self.infer(&known)?;
        // A symbolic spatial size would need the convolution arithmetic on symbols: the
        // packages tes convert writes have static shapes.
        let mut shape: TVec<TDim> = tvec![inputs[0].shape[0].clone()];
        for (a, &d) in out.iter().enumerate().skip(1) {
            if d < 0 {
                bail!(
                    "{}: output dimension {a} depends on a symbolic input dimension ({:?})",
                    op.name,
                    inputs[0].shape
                );
            }
            shape.push(TDim::from(d));
        }
        Ok(tvec!(f32::fact(&*shape)))
    }
}
