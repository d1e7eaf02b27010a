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
//! Each operator declares float32 inputs and outputs, so ONNX Runtime rejects a graph feeding
//! another type when the session is created. Shapes are checked twice: by shape inference (when
//! the graph's shapes are known) and again on every call, against the same rules
//! ([`tes_kernels::shapes`]); a mismatch is an error status from `Session::run`, never a panic.
//! Kernels write straight into the output tensor ONNX Runtime allocates.

use std::ops::RangeInclusive;
use std::sync::Mutex;

use ort::operator::{
    BoxedKernel, ComputeContext, KernelContext, Operator, OperatorDomain, OperatorInput, OperatorOutput,
    ShapeInferenceContext,
};
use ort::session::Session;
use ort::session::builder::SessionBuilder;
use ort::value::{Shape, SymbolicDimensions, TensorElementType, ValueRef, ValueType};
use tes_kernels::{KernelError, shapes};

/// Domain of the custom nodes.
pub const DOMAIN: &str = "tes";
/// The domain versions these operators are registered for: defined in version 1, and (ONNX
/// since-version rule, as ONNX Runtime applies it to a model's opset import) valid in later ones.
pub const DOMAIN_VERSION: RangeInclusive<u32> = 1..=u32::MAX;

/// The `tes` operator domain with `SpatialWarp`, `CostVolumeWarp`, `Entropy`, `EntropyFusion`
/// and `DisparityRegression`.
///
/// Crate-private: a session gets it through [`commit_with_operators`], which guards ONNX
/// Runtime's registration race; the Python-onnxruntime library (`custom-ops/pylib`, which
/// compiles this file as a module) hands it to Python's session options.
pub(crate) fn operator_domain() -> ort::Result<OperatorDomain> {
    OperatorDomain::new(DOMAIN)?
        .add(SpatialWarp)?
        .add(CostVolumeWarp)?
        .add(Entropy)?
        .add(EntropyFusion)?
        .add(DisparityRegression)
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

fn f32_inputs<const K: usize>() -> [OperatorInput; K] {
    std::array::from_fn(|_| OperatorInput::required(TensorElementType::Float32))
}

fn f32_output() -> [OperatorOutput; 1] {
    [OperatorOutput::required(TensorElementType::Float32)]
}

/// Input `idx` of the node (ONNX Runtime owns it for the whole compute call).
fn input<'a>(ctx: &'a ComputeContext, idx: usize, op: &str) -> ort::Result<ValueRef<'a>> {
    ctx.input(idx)?.ok_or_else(|| ort::Error::new(format!("{op}: input {idx} is missing")))
}

/// Runs `kernel` on the output tensor `out_shape`, allocated by ONNX Runtime.
fn with_output(
    ctx: &ComputeContext,
    out_shape: &[usize],
    op: &str,
    kernel: impl FnOnce(&mut [f32]) -> Result<(), KernelError>,
) -> ort::Result<()> {
    let mut out = ctx
        .output(0, out_shape.to_vec())?
        .ok_or_else(|| ort::Error::new(format!("{op}: output 0 is missing")))?;
    let (_, data) = out.try_extract_tensor_mut::<f32>()?;
    kernel(data).map_err(kernel_error)
}

/// Input type `idx` at shape-inference time (shape with `-1` for unknown dimensions).
fn inferred_input(ctx: &ShapeInferenceContext, idx: usize, op: &str) -> ort::Result<(Shape, SymbolicDimensions)> {
    match ctx.inputs().into_iter().nth(idx) {
        Some(ValueType::Tensor { ty: TensorElementType::Float32, shape, dimension_symbols }) => Ok((shape, dimension_symbols)),
        Some(other) => Err(ort::Error::new(format!("{op}: input {idx} must be a float32 tensor, got {other}"))),
        None => Err(ort::Error::new(format!("{op}: input {idx} is missing"))),
    }
}

/// Checks known dimensions at graph load: `rank` of every input, and equality of the dimension
/// pairs in `same` (`(input, axis, input, axis)`) and fixed sizes in `fixed` (`(input, axis, size)`)
/// where both are known.
fn check_inferred(
    op: &str,
    inputs: &[Shape],
    ranks: &[usize],
    same: &[(usize, usize, usize, usize)],
    fixed: &[(usize, usize, i64)],
) -> ort::Result<()> {
    for (i, (s, &r)) in inputs.iter().zip(ranks).enumerate() {
        if s.len() != r {
            return Err(ort::Error::new(format!("{op}: input {i} must have rank {r}, got shape {s:?}")));
        }
    }
    for &(a, ax, b, bx) in same {
        let (da, db) = (inputs[a][ax], inputs[b][bx]);
        if da >= 0 && db >= 0 && da != db {
            return Err(ort::Error::new(format!(
                "{op}: dimension {ax} of input {a} ({da}) must equal dimension {bx} of input {b} ({db}); shapes {:?} and {:?}",
                inputs[a], inputs[b]
            )));
        }
    }
    for &(i, ax, size) in fixed {
        let d = inputs[i][ax];
        if d >= 0 && d != size {
            return Err(ort::Error::new(format!("{op}: dimension {ax} of input {i} must be {size}, got shape {:?}", inputs[i])));
        }
    }
    Ok(())
}

/// The part of [`Operator`] every tes op has alike: its name, the domain's version, `$inputs`
/// f32 inputs and one f32 output.
macro_rules! tes_signature {
    ($name:literal, $inputs:literal) => {
        type Kernel<'attr> = BoxedKernel<'attr>;

        fn name(&self) -> &str {
            $name
        }

        fn versions(&self) -> RangeInclusive<u32> {
            DOMAIN_VERSION
        }

        fn inputs(&self) -> impl IntoIterator<Item = OperatorInput> {
            f32_inputs::<$inputs>()
        }

        fn outputs(&self) -> impl IntoIterator<Item = OperatorOutput> {
            f32_output()
        }
    };
}

fn set_output(ctx: &mut ShapeInferenceContext, shape: Shape, dimension_symbols: SymbolicDimensions) -> ort::Result<()> {
    ctx.set_output(0, &ValueType::Tensor { ty: TensorElementType::Float32, shape, dimension_symbols })
}

/// `tes::SpatialWarp(x [N,C,H,W], flow [N,2,H,W]) -> [N,C,H,W]` ([`tes_kernels::spatial_warp`], Eq. 1).
pub struct SpatialWarp;

impl Operator for SpatialWarp {
    tes_signature!("SpatialWarp", 2);

    fn create_kernel<'attr>(&self, _: &KernelContext<'attr>) -> ort::Result<Self::Kernel<'attr>> {
        Ok(Box::new(|ctx: &ComputeContext| {
            let x_value = input(ctx, 0, "SpatialWarp")?;
            let (xs, x) = x_value.try_extract_tensor::<f32>()?;
            let flow_value = input(ctx, 1, "SpatialWarp")?;
            let (fs, flow) = flow_value.try_extract_tensor::<f32>()?;
            let shape = shapes::spatial_warp(xs, fs).map_err(kernel_error)?;
            with_output(ctx, &shape, "SpatialWarp", |out| tes_kernels::spatial_warp(x, shape, flow, out))
        }))
    }

    fn infer_shape(&self, ctx: &mut ShapeInferenceContext) -> ort::Result<()> {
        let (x, syms) = inferred_input(ctx, 0, "SpatialWarp")?;
        let (flow, _) = inferred_input(ctx, 1, "SpatialWarp")?;
        check_inferred("SpatialWarp", &[x.clone(), flow], &[4, 4], &[(0, 0, 1, 0), (0, 2, 1, 2), (0, 3, 1, 3)], &[(1, 1, 2)])?;
        set_output(ctx, x, syms)
    }
}

/// `tes::CostVolumeWarp(cost [N,C,D,H,W], sf [N,4,H,W]) -> [N,C,D,H,W]`
/// ([`tes_kernels::cost_volume_warp`], Eq. 2-3).
pub struct CostVolumeWarp;

impl Operator for CostVolumeWarp {
    tes_signature!("CostVolumeWarp", 2);

    fn create_kernel<'attr>(&self, _: &KernelContext<'attr>) -> ort::Result<Self::Kernel<'attr>> {
        Ok(Box::new(|ctx: &ComputeContext| {
            let cost_value = input(ctx, 0, "CostVolumeWarp")?;
            let (cs, cost) = cost_value.try_extract_tensor::<f32>()?;
            let sf_value = input(ctx, 1, "CostVolumeWarp")?;
            let (ss, sf) = sf_value.try_extract_tensor::<f32>()?;
            let shape = shapes::cost_volume_warp(cs, ss).map_err(kernel_error)?;
            with_output(ctx, &shape, "CostVolumeWarp", |out| tes_kernels::cost_volume_warp(cost, shape, sf, out))
        }))
    }

    fn infer_shape(&self, ctx: &mut ShapeInferenceContext) -> ort::Result<()> {
        let (cost, syms) = inferred_input(ctx, 0, "CostVolumeWarp")?;
        let (sf, _) = inferred_input(ctx, 1, "CostVolumeWarp")?;
        check_inferred("CostVolumeWarp", &[cost.clone(), sf], &[5, 4], &[(0, 0, 1, 0), (0, 3, 1, 2), (0, 4, 1, 3)], &[(1, 1, 4)])?;
        set_output(ctx, cost, syms)
    }
}

/// `tes::Entropy(logits [N,1,D,H,W]) -> [N,1,H,W]` ([`tes_kernels::entropy`], Eq. 4).
pub struct Entropy;

impl Operator for Entropy {
    tes_signature!("Entropy", 1);

    fn create_kernel<'attr>(&self, _: &KernelContext<'attr>) -> ort::Result<Self::Kernel<'attr>> {
        Ok(Box::new(|ctx: &ComputeContext| {
            let logits_value = input(ctx, 0, "Entropy")?;
            let (ls, logits) = logits_value.try_extract_tensor::<f32>()?;
            let shape = shapes::entropy(ls).map_err(kernel_error)?;
            with_output(ctx, &shapes::entropy_output(shape), "Entropy", |out| tes_kernels::entropy(logits, shape, out))
        }))
    }

    fn infer_shape(&self, ctx: &mut ShapeInferenceContext) -> ort::Result<()> {
        let (logits, syms) = inferred_input(ctx, 0, "Entropy")?;
        check_inferred("Entropy", std::slice::from_ref(&logits), &[5], &[], &[(0, 1, 1)])?;
        let keep = [0, 1, 3, 4];
        let shape = Shape::new(keep.iter().map(|&i| logits[i]));
        let syms = SymbolicDimensions::new(keep.iter().map(|&i| syms.get(i).cloned().unwrap_or_default()));
        set_output(ctx, shape, syms)
    }
}

/// `tes::EntropyFusion(cost, warped_cost [N,C,D,H,W], w [N,2,H,W]) -> [N,C,D,H,W]`
/// ([`tes_kernels::entropy_fusion`], Sec. 3.3).
pub struct EntropyFusion;

impl Operator for EntropyFusion {
    tes_signature!("EntropyFusion", 3);

    fn create_kernel<'attr>(&self, _: &KernelContext<'attr>) -> ort::Result<Self::Kernel<'attr>> {
        Ok(Box::new(|ctx: &ComputeContext| {
            let cost_value = input(ctx, 0, "EntropyFusion")?;
            let (cs, cost) = cost_value.try_extract_tensor::<f32>()?;
            let warped_value = input(ctx, 1, "EntropyFusion")?;
            let (ws, warped) = warped_value.try_extract_tensor::<f32>()?;
            let w_value = input(ctx, 2, "EntropyFusion")?;
            let (fs, w) = w_value.try_extract_tensor::<f32>()?;
            let shape = shapes::entropy_fusion(cs, ws, fs).map_err(kernel_error)?;
            with_output(ctx, &shape, "EntropyFusion", |out| tes_kernels::entropy_fusion(cost, warped, shape, w, out))
        }))
    }

    fn infer_shape(&self, ctx: &mut ShapeInferenceContext) -> ort::Result<()> {
        let (cost, syms) = inferred_input(ctx, 0, "EntropyFusion")?;
        let (warped, _) = inferred_input(ctx, 1, "EntropyFusion")?;
        let (w, _) = inferred_input(ctx, 2, "EntropyFusion")?;
        let same: Vec<_> = (0..5).map(|a| (0, a, 1, a)).chain([(0, 0, 2, 0), (0, 3, 2, 2), (0, 4, 2, 3)]).collect();
        check_inferred("EntropyFusion", &[cost.clone(), warped, w], &[5, 5, 4], &same, &[(2, 1, 2)])?;
        set_output(ctx, cost, syms)
    }
}

/// `tes::DisparityRegression(logits [N,1,d,h,w]) -> [N,4h,4w]`
/// ([`tes_kernels::disparity_regression`], Sec. 3.1 / Table B1 Output2).
pub struct DisparityRegression;

impl Operator for DisparityRegression {
    tes_signature!("DisparityRegression", 1);

    fn create_kernel<'attr>(&self, _: &KernelContext<'attr>) -> ort::Result<Self::Kernel<'attr>> {
        Ok(Box::new(|ctx: &ComputeContext| {
            let logits_value = input(ctx, 0, "DisparityRegression")?;
            let (ls, logits) = logits_value.try_extract_tensor::<f32>()?;
            let shape = shapes::disparity_regression(ls).map_err(kernel_error)?;
            with_output(ctx, &shapes::disparity_regression_output(shape), "DisparityRegression", |out| {
                tes_kernels::disparity_regression(logits, shape, out)
            })
        }))
    }

    fn infer_shape(&self, ctx: &mut ShapeInferenceContext) -> ort::Result<()> {
        let (logits, syms) = inferred_input(ctx, 0, "DisparityRegression")?;
        check_inferred("DisparityRegression", std::slice::from_ref(&logits), &[5], &[], &[(0, 1, 1)])?;
        // 4h and 4w are known where h and w are; their symbols (if any) do not carry over.
        let times4 = |d: i64| if d >= 0 { d.saturating_mul(4) } else { -1 };
        let shape = Shape::new([logits[0], times4(logits[3]), times4(logits[4])]);
        let syms = SymbolicDimensions::new([syms.first().cloned().unwrap_or_default(), Default::default(), Default::default()]);
        set_output(ctx, shape, syms)
    }
}
