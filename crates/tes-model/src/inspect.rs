//! What `tes inspect` reports: the plan, each step's tensors with shapes, op counts, parameters
//! and a FLOPs estimate per subgraph.
//!
//! FLOPs count a multiply-add as 2 and only the ops that dominate a CNN: `Conv` (2 · |output| ·
//! C_in/group · |kernel|), `ConvTranspose` (2 · |input| · C_out/group · |kernel|), `MatMul`
//! (2 · |output| · K) and `Gemm` (2 · M · N · K). Bias, normalisation, activations and the
//! custom ops are not counted. An op whose shapes are unknown is listed as uncounted.

use crate::graph::value_info_dims;
use crate::manifest::{InputSize, StateSpec, Step, TensorSpec};
use crate::package::ConvertedPackage;
use crate::types::{dtype_name, TypeInfo};
use crate::Package;
use crate::PackageError;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use tes_onnx as pb;

#[derive(Debug, Clone, Serialize)]
pub struct StepReport {
    pub index: usize,
    pub kind: &'static str,
    /// File of a subgraph, node name of a custom step.
    pub name: String,
    /// `domain::op_type` of a custom step.
    pub op: Option<String>,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
    pub nodes: usize,
    pub op_counts: BTreeMap<String, usize>,
    /// Elements of the initializers the step holds.
    pub parameters: u64,
    pub flops: u64,
    /// Nodes of a counted op type whose FLOPs could not be told (shapes unknown).
    pub flops_uncounted: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub format_version: Option<u32>,
    pub config: serde_json::Value,
    pub input: Option<InputSize>,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
    pub states: Vec<StateSpec>,
    pub plan: Vec<StepReport>,
    pub total_nodes: usize,
    pub total_parameters: u64,
    pub total_flops: u64,
    pub files: BTreeMap<String, String>,
    /// Whether `tes run` can stream the package: `yes: ...` or `no: <reason>` (packages on
    /// disk only).
    pub runnable: Option<String>,
}

fn types_of(m: &pb::ModelProto) -> HashMap<String, TypeInfo> {
    let mut t = HashMap::new();
    if let Some(g) = &m.graph {
        for vi in g.input.iter().chain(&g.output).chain(&g.value_info) {
            if let Some((elem_type, shape)) = value_info_dims(vi) {
                t.insert(vi.name.clone(), TypeInfo { elem_type, shape });
            }
        }
        for init in &g.initializer {
            t.insert(init.name.clone(), crate::types::tensor_type(init));
        }
    }
    t
}

fn attr_i(n: &pb::NodeProto, name: &str, default: i64) -> i64 {
    n.attribute.iter().find(|a| a.name == name).map_or(default, |a| a.i)
}

fn product(dims: &[i64]) -> Option<u64> {
    dims.iter().try_fold(1u64, |acc, &d| u64::try_from(d).ok().and_then(|d| acc.checked_mul(d)))
}

/// FLOPs of one node, `None` if it is a counted op whose shapes are unknown, `Some(0)` if the
/// op is not counted.
pub fn node_flops(n: &pb::NodeProto, types: &HashMap<String, TypeInfo>) -> Option<u64> {
    let dims = |k: usize| n.input.get(k).and_then(|s| types.get(s)).and_then(|t| t.static_dims());
    let out = || n.output.first().and_then(|s| types.get(s)).and_then(|t| t.static_dims());
    match n.op_type.as_str() {
        // `Conv3d` / `ConvTranspose3d`: the `tes` kernels `tes convert` lowers 5-D ones to.
        "Conv" | "Conv3d" => {
            let w = dims(1)?;
            let y = out()?;
            2u64.checked_mul(product(&y)?)?.checked_mul(product(&w[1..])?)
        }
        "ConvTranspose" | "ConvTranspose3d" => {
            let x = dims(0)?;
            let w = dims(1)?;
            2u64.checked_mul(product(&x)?)?.checked_mul(product(&w[1..])?)
        }
        "MatMul" => {
            let a = dims(0)?;
            let y = out()?;
            2u64.checked_mul(product(&y)?)?.checked_mul(u64::try_from(*a.last()?).ok()?)
        }
        "Gemm" => {
            let a = dims(0)?;
            let y = out()?;
            if a.len() != 2 {
                return None;
            }
            let k = if attr_i(n, "transA", 0) != 0 { a[0] } else { a[1] };
            2u64.checked_mul(product(&y)?)?.checked_mul(u64::try_from(k).ok()?)
        }
        _ => Some(0),
    }
}

/// Op counts, parameters and FLOPs of a standard-op model.
fn model_stats(m: &pb::ModelProto) -> (usize, BTreeMap<String, usize>, u64, u64, Vec<String>) {
    let types = types_of(m);
    let mut ops = BTreeMap::new();
    let (mut flops, mut params, mut uncounted) = (0u64, 0u64, Vec::new());
    let Some(g) = &m.graph else { return (0, ops, 0, 0, uncounted) };
    for (i, n) in g.node.iter().enumerate() {
        *ops.entry(n.op_type.clone()).or_insert(0) += 1;
        match node_flops(n, &types) {
            Some(f) => flops = flops.saturating_add(f),
            None => uncounted.push(crate::graph::node_label(n, i)),
        }
    }
    for t in &g.initializer {
        params = params.saturating_add(product(&t.dims).unwrap_or(0));
    }
    (g.node.len(), ops, params, flops, uncounted)
}

fn build(
    format_version: Option<u32>,
    manifest: &crate::Manifest,
    subgraphs: &BTreeMap<String, pb::ModelProto>,
    files: BTreeMap<String, String>,
) -> Report {
    // Every tensor's type, from the subgraphs' inputs and outputs and the graph's.
    let mut known: HashMap<String, TensorSpec> = HashMap::new();
    for m in subgraphs.values() {
        if let Some(g) = &m.graph {
            for vi in g.input.iter().chain(&g.output) {
                if let Some((e, shape)) = value_info_dims(vi) {
                    known.insert(vi.name.clone(), TensorSpec { name: vi.name.clone(), dtype: dtype_name(e).into(), shape });
                }
            }
        }
    }
    for s in manifest.inputs.iter().chain(&manifest.outputs) {
        known.insert(s.name.clone(), s.clone());
    }
    let spec = |n: &String| {
        known.get(n).cloned().unwrap_or(TensorSpec { name: n.clone(), dtype: "unknown".into(), shape: None })
    };
    let mut plan = Vec::new();
    for (index, step) in manifest.plan.iter().enumerate() {
        let inputs = step.inputs().iter().map(spec).collect();
        let outputs = step.outputs().iter().map(spec).collect();
        plan.push(match step {
            Step::Subgraph { file, .. } => {
                let (nodes, op_counts, parameters, flops, flops_uncounted) =
                    subgraphs.get(file).map(model_stats).unwrap_or_default();
                StepReport {
                    index,
                    kind: "subgraph",
                    name: file.clone(),
                    op: None,
                    inputs,
                    outputs,
                    nodes,
                    op_counts,
                    parameters,
                    flops,
                    flops_uncounted,
                }
            }
            Step::Custom { name, domain, op_type, .. } => StepReport {
                index,
                kind: "custom",
                name: name.clone(),
                op: Some(format!("{domain}::{op_type}")),
                inputs,
                outputs,
                nodes: 1,
                op_counts: BTreeMap::from([(op_type.clone(), 1)]),
                parameters: 0,
                flops: 0,
                flops_uncounted: Vec::new(),
            },
        });
    }
    Report {
        format_version,
        config: manifest.config.clone(),
        input: manifest.input,
        inputs: manifest.inputs.clone(),
        outputs: manifest.outputs.clone(),
        states: manifest.states.clone(),
        total_nodes: plan.iter().map(|s| s.nodes).sum(),
        total_parameters: plan.iter().map(|s| s.parameters).sum(),
        total_flops: plan.iter().map(|s| s.flops).sum(),
        plan,
        files,
        runnable: None,
    }
}

/// Report of a package on disk (loaded and verified).
pub fn inspect_package(pkg: &Package) -> Result<Report, PackageError> {
    // A package that does not hold together is refused, as `tes run` would refuse it.
    crate::runnable::check_package(pkg)?;
    let mut subgraphs = BTreeMap::new();
    for step in &pkg.manifest.plan {
        if let Step::Subgraph { file, .. } = step {
            subgraphs.insert(file.clone(), pkg.subgraph_model(step)?);
        }
    }
    let mut r = build(Some(pkg.manifest.format_version), &pkg.manifest, &subgraphs, pkg.manifest.files.clone());
    r.runnable = Some(match crate::runnable::check_runnable(pkg) {
        Ok(spec) => format!(
            "yes: {} time bins, {}x{} sensor padded to {}x{}",
            spec.bins, spec.input.height, spec.input.width, spec.input.padded_height, spec.input.padded_width
        ),
        Err(e) => format!("no: {e}"),
    });
    Ok(r)
}

/// Report of a model converted in memory (nothing written).
pub fn inspect_converted(pkg: &ConvertedPackage) -> Report {
    build(None, &pkg.manifest, &pkg.subgraphs, BTreeMap::new())
}

/// The report as text.
pub fn render(r: &Report) -> String {
    use crate::manifest::shape_string;
    use std::fmt::Write;
    let mut s = String::new();
    if let Some(v) = r.format_version {
        let _ = writeln!(s, "package format {v}");
    }
    if !r.config.is_null() {
        // The config's `input_height` / `input_width` are the network's nominal size (260 x 346
        // for MVSEC), not what this graph takes: that is `input` below, so they are left out here.
        let mut config = r.config.clone();
        if let (Some(c), Some(_)) = (config.as_object_mut(), r.input) {
            c.remove("input_height");
            c.remove("input_width");
        }
        let _ = writeln!(s, "config: {config}");
    }
    if let Some(i) = r.input {
        let _ = writeln!(s, "input: {}x{} padded to {}x{} (the sensor size this package takes)", i.height, i.width, i.padded_height, i.padded_width);
    }
    if let Some(r) = &r.runnable {
        let _ = writeln!(s, "runnable by `tes run`: {r}");
    }
    let _ = writeln!(s, "graph inputs:");
    for t in &r.inputs {
        let _ = writeln!(s, "  {:<24} {:<8} {}", t.name, t.dtype, shape_string(&t.shape));
    }
    let _ = writeln!(s, "graph outputs:");
    for t in &r.outputs {
        let _ = writeln!(s, "  {:<24} {:<8} {}", t.name, t.dtype, shape_string(&t.shape));
    }
    if !r.states.is_empty() {
        let _ = writeln!(s, "states (init zeros):");
        for st in &r.states {
            let _ = writeln!(s, "  {} -> {}  {} {:?}", st.output, st.input, st.dtype, st.shape);
        }
    }
    let _ = writeln!(s, "plan ({} steps):", r.plan.len());
    for st in &r.plan {
        match st.kind {
            "subgraph" => {
                let _ = writeln!(
                    s,
                    "  [{}] subgraph {}: {} nodes, {} parameters, {:.3} MFLOPs{}",
                    st.index,
                    st.name,
                    st.nodes,
                    st.parameters,
                    st.flops as f64 / 1e6,
                    if st.flops_uncounted.is_empty() {
                        String::new()
                    } else {
                        format!(" (+{} ops with unknown shapes uncounted)", st.flops_uncounted.len())
                    }
                );
                let ops: Vec<String> = st.op_counts.iter().map(|(k, v)| format!("{k} {v}")).collect();
                let _ = writeln!(s, "      ops: {}", ops.join(", "));
            }
            _ => {
                let _ = writeln!(s, "  [{}] custom {} ({})", st.index, st.op.as_deref().unwrap_or(""), st.name);
            }
        }
        for t in &st.inputs {
            let _ = writeln!(s, "      in  {:<28} {:<8} {}", t.name, t.dtype, shape_string(&t.shape));
        }
        for t in &st.outputs {
            let _ = writeln!(s, "      out {:<28} {:<8} {}", t.name, t.dtype, shape_string(&t.shape));
        }
    }
    let _ = writeln!(
        s,
        "total: {} nodes, {} parameters, {:.3} GFLOPs (Conv, ConvTranspose, MatMul, Gemm; multiply-add = 2)",
        r.total_nodes,
        r.total_parameters,
        r.total_flops as f64 / 1e9
    );
    s
}
