//! The TES operators for ONNX Runtime through `ort`: domain `tes`, version 1.
//!
//! ```no_run
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let env = ort::init_from("libonnxruntime.so.1.31.1")?.build()?;
//! let builder = ort::session::Session::builder(&env)?;
//! let session = tes_ops_ort::commit_with_operators(builder, |b| b.commit_from_file("model.onnx"))?;
//! # Ok(()) }
//! ```
//!
//! Sessions with the operators are made through [`commit_with_operators`] only: ONNX Runtime's
//! first registration of a custom domain in a process is not thread-safe (see there).
//!
//! One [`TesOperator`] per entry of [`tes_kernels::operators::OPERATORS`]: its name, inputs,
//! shape rules and kernel all come from the table. Each declares float32 inputs and outputs,
//! so ONNX Runtime rejects a graph feeding another type when the session is created. Shapes are
//! checked twice: by shape inference (when the graph's shapes are known) and again on every
//! call, against the same rules; a mismatch is an error status from `Session::run`, never a
//! panic. Kernels write straight into the output tensor ONNX Runtime allocates. The domain also
//! holds the convolution operators (`Conv3d`, `ConvTranspose3d`: [`TesConvOperator`], what `tes
//! convert` lowers 5-D convolutions to), whose geometry comes from the node's attributes.

use std::ops::RangeInclusive;
use std::sync::Mutex;

use ort::operator::{
    BoxedKernel, ComputeContext, KernelContext, Operator, OperatorDomain, OperatorInput, OperatorOutput,
    ShapeInferenceContext,
};
use ort::session::Session;
use ort::session::builder::SessionBuilder;
use ort::value::{Shape, SymbolicDimensions, TensorElementType, ValueRef, ValueType};
use tes_kernels::operators::{OPERATORS, OpSignature, OutputDim};
use tes_kernels::{CONV_OPERATORS, CONV_SINCE_VERSION, ConvOperator, KernelError};

/// Domain of the custom nodes.
pub const DOMAIN: &str = "tes";
/// The domain versions these operators are registered for: defined in version 1, and (ONNX
/// since-version rule, as ONNX Runtime applies it to a model's opset import) valid in later ones.
pub const DOMAIN_VERSION: RangeInclusive<u32> = 1..=u32::MAX;

/// The `tes` operator domain with every operator of the table.
///
/// Crate-private: a session gets it through [`commit_with_operators`], which guards ONNX
/// Runtime's registration race; the Python-onnxruntime library (`custom-ops/pylib`, which
/// compiles this file as a module) hands it to Python's session options.
pub(crate) fn operator_domain() -> ort::Result<OperatorDomain> {
    let domain = OPERATORS.iter().try_fold(OperatorDomain::new(DOMAIN)?, |domain, op| domain.add(TesOperator(op)))?;
    CONV_OPERATORS.iter().try_fold(domain, |domain, op| domain.add(TesConvOperator(op)))
}

/// Set once a session with the `tes` domain has been created in this process; its mutex
/// serialises session creation until then.
#[allow(dead_code, reason = "custom-ops/pylib compiles this file but Python creates its sessions")]
static DOMAIN_REGISTERED: Mutex<bool> = Mutex::new(false);

/// Adds the `tes` operators to `builder` and creates the session with `commit` (e.g.
/// `|b| b.commit_from_file(path)` or `|b| b.commit_from_memory(bytes)`).
///
/// Why the lock: creating a session with a custom domain makes ONNX Runtime (`CreateCustomRegistry`)
/// look the domain up in ONNX's process-wide `DomainToVersionRange` map and add it when missing,
/// with no lock. Two sessions created at once in a fresh process can both miss it; the second
/// add then throws "Trying to add a domain to DomainToVersion map, but the domain is already
/// exist" and that session fails. So creations are serialised until one has succeeded (the
/// domain is then in the map for good and later creations only read it, in parallel).
///
/// The ONNX Runtime library must be initialised (e.g. `ort::init_from(path)`) first.
#[allow(dead_code, reason = "custom-ops/pylib compiles this file but Python creates its sessions")]
pub fn commit_with_operators(
    builder: SessionBuilder,
    commit: impl FnOnce(&mut SessionBuilder) -> ort::Result<Session>,
) -> ort::Result<Session> {
    let mut builder = builder.with_operators(operator_domain()?).map_err(ort::Error::<()>::from)?;
    let mut registered = DOMAIN_REGISTERED.lock().unwrap_or_else(|p| p.into_inner());
    if *registered {
        drop(registered);
        return commit(&mut builder);
    }
    let session = commit(&mut builder)?;
    *registered = true;
    Ok(session)
}

fn kernel_error(e: KernelError) -> ort::Error {
    ort::Error::new(e.to_string())
}

/// A `tes` operator of the table, as ONNX Runtime sees it.
pub struct TesOperator(pub &'static OpSignature);

impl Operator for TesOperator {
    type Kernel<'attr> = BoxedKernel<'attr>;

    fn name(&self) -> &str {
        self.0.name
    }

    fn versions(&self) -> RangeInclusive<u32> {
        // ONNX's since-version rule: defined in `since_version`, valid in later versions.
        u32::try_from(self.0.since_version).unwrap_or(1)..=*DOMAIN_VERSION.end()
    }

    fn inputs(&self) -> impl IntoIterator<Item = OperatorInput> {
        self.0.inputs.iter().map(|_| OperatorInput::required(TensorElementType::Float32))
    }

    fn outputs(&self) -> impl IntoIterator<Item = OperatorOutput> {
        [OperatorOutput::required(TensorElementType::Float32)]
    }

    fn create_kernel<'attr>(&self, _: &KernelContext<'attr>) -> ort::Result<Self::Kernel<'attr>> {
        let op = self.0;
        Ok(Box::new(move |ctx: &ComputeContext| {
            let values = (0..op.arity())
                .map(|i| ctx.input(i)?.ok_or_else(|| ort::Error::new(format!("{}: input {i} is missing", op.name))))
                .collect::<ort::Result<Vec<ValueRef<'_>>>>()?;
            let tensors = values.iter().map(|v| v.try_extract_tensor::<f32>()).collect::<ort::Result<Vec<_>>>()?;
            let shapes: Vec<&[i64]> = tensors.iter().map(|(s, _)| &***s).collect();
            let call = op.check(&shapes).map_err(kernel_error)?;
            let data: Vec<&[f32]> = tensors.iter().map(|&(_, d)| d).collect();
            let mut out = ctx
                .output(0, call.output_shape.clone())?
                .ok_or_else(|| ort::Error::new(format!("{}: output 0 is missing", op.name)))?;
            let (_, out) = out.try_extract_tensor_mut::<f32>()?;
            call.run(&data, out).map_err(kernel_error)
        }))
    }

    fn infer_shape(&self, ctx: &mut ShapeInferenceContext) -> ort::Result<()> {
        let op = self.0;
        let mut shapes = Vec::with_capacity(op.arity());
        let mut symbols = Vec::with_capacity(op.arity());
        let inputs = ctx.inputs();
        for i in 0..op.arity() {
            match inputs.get(i) {
                Some(ValueType::Tensor { ty: TensorElementType::Float32, shape, dimension_symbols }) => {
                    shapes.push(shape.clone());
                    symbols.push(dimension_symbols.clone());
                }
                Some(other) => {
                    return Err(ort::Error::new(format!("{}: input {i} must be a float32 tensor, got {other}", op.name)));
                }
                None => return Err(ort::Error::new(format!("{}: input {i} is missing", op.name))),
            }
        }
        let known: Vec<&[i64]> = shapes.iter().map(|s| &**s).collect();
        let shape = Shape::new(op.infer(&known).map_err(kernel_error)?);
        // A copied dimension keeps its symbol; a scaled one has none.
        let symbol = |o: &OutputDim| match *o {
            OutputDim::Of((i, ax)) => symbols[i].get(ax).cloned().unwrap_or_default(),
            OutputDim::Times(..) => String::new(),
        };
        let dimension_symbols = SymbolicDimensions::new(op.output_dims.iter().map(symbol));
        ctx.set_output(0, &ValueType::Tensor { ty: TensorElementType::Float32, shape, dimension_symbols })
    }
}

/// A convolution operator of domain `tes` (`Conv3d`, `ConvTranspose3d`: what `tes convert`
/// lowers ONNX's 5-D convolutions to), as ONNX Runtime sees it. The geometry is read from the
/// node's attributes once, when ONNX Runtime creates the kernel.
pub struct TesConvOperator(pub &'static ConvOperator);

impl Operator for TesConvOperator {
    type Kernel<'attr> = BoxedKernel<'attr>;

    fn name(&self) -> &str {
        self.0.name
    }

    fn versions(&self) -> RangeInclusive<u32> {
        u32::try_from(CONV_SINCE_VERSION).unwrap_or(1)..=*DOMAIN_VERSION.end()
    }

    fn inputs(&self) -> impl IntoIterator<Item = OperatorInput> {
        ConvOperator::INPUTS.map(|_| OperatorInput::required(TensorElementType::Float32))
    }

    fn outputs(&self) -> impl IntoIterator<Item = OperatorOutput> {
        [OperatorOutput::required(TensorElementType::Float32)]
    }

    fn create_kernel<'attr>(&self, ctx: &KernelContext<'attr>) -> ort::Result<Self::Kernel<'attr>> {
        let op = self.0;
        let geometry = op
            .geometry(ctx.get("strides"), ctx.get("pads"), ctx.get("output_padding"), ctx.get("dilations"), ctx.get("relu"))
            .map_err(kernel_error)?;
        Ok(Box::new(move |ctx: &ComputeContext| {
            let values = (0..3)
                .map(|i| ctx.input(i)?.ok_or_else(|| ort::Error::new(format!("{}: input {i} is missing", op.name))))
                .collect::<ort::Result<Vec<ValueRef<'_>>>>()?;
            let t = values.iter().map(|v| v.try_extract_tensor::<f32>()).collect::<ort::Result<Vec<_>>>()?;
            let shapes: Vec<&[i64]> = t.iter().map(|(s, _)| &***s).collect();
            let call = op.check(&geometry, &shapes).map_err(kernel_error)?;
            let mut out = ctx
                .output(0, call.output_shape().iter().map(|&d| d as i64).collect::<Vec<i64>>())?
                .ok_or_else(|| ort::Error::new(format!("{}: output 0 is missing", op.name)))?;
            let (_, out) = out.try_extract_tensor_mut::<f32>()?;
            call.run(t[0].1, t[1].1, t[2].1, out).map_err(kernel_error)
        }))
    }

    fn infer_shape(&self, ctx: &mut ShapeInferenceContext) -> ort::Result<()> {
        let op = self.0;
        let geometry = op
            .geometry(
                ctx.attr("strides").ok(),
                ctx.attr("pads").ok(),
                ctx.attr("output_padding").ok(),
                ctx.attr("dilations").ok(),
                ctx.attr("relu").ok(),
            )
            .map_err(kernel_error)?;
        let mut shapes = Vec::with_capacity(3);
        for (i, input) in ctx.inputs().into_iter().enumerate().take(3) {
            match input {
                ValueType::Tensor { ty: TensorElementType::Float32, shape, .. } => shapes.push(shape),
                other => {
                    return Err(ort::Error::new(format!(
                        "{}: input {i} must be a float32 tensor, got {other}",
                        op.name
                    )));
                }
            }
        }
        let known: Vec<&[i64]> = shapes.iter().map(|s| &**s).collect();
        let dims = op.infer(&geometry, &known).map_err(kernel_error)?;
        if dims.iter().any(|&d| d < 0) {
            // ONNX Runtime would take -1 as a dimension's value, not as unknown, and then
            // refuse the graph where it meets a declared size (an unknown batch after an `If`
            // in the authors' DSEC graph). What is not known stays the graph's to declare.
            return Ok(());
        }
        let dimension_symbols = SymbolicDimensions::new(std::iter::repeat_n(String::new(), dims.len()));
        ctx.set_output(0, &ValueType::Tensor { ty: TensorElementType::Float32, shape: Shape::new(dims), dimension_symbols })
    }
}
