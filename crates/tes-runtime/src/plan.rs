//! The execution plan: a package's steps compiled for one backend and mode (`compile`), and
//! their execution on one frame's tensors (`run`). A model holds one plan; every stream runs it.

use crate::engine::{Graph, OrtConfig, OrtGraph, TractGraph};
use crate::error::{Result, RuntimeError};
use ndarray::{ArrayD, IxDyn};
use std::collections::{HashMap, HashSet};
use std::time::{Duration, Instant};
use tes_kernels::operators::{self, OpSignature};
use tes_model::{Package, Step};
use tes_model::pb;

/// How a step is executed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Mode {
    /// The package's standard-op subgraphs, with the Rust kernels of the `tes` operators run
    /// between them by the runtime.
    Split,
    /// The whole graph (with its `tes` nodes) in one session, the custom ops registered with
    /// the backend.
    Fused,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Split => "split",
            Mode::Fused => "fused",
        }
    }
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "split" => Ok(Mode::Split),
            "fused" => Ok(Mode::Fused),
            _ => Err(format!("unknown mode `{s}` (split, fused)")),
        }
    }
}

/// One step of the compiled plan.
pub(crate) enum Exec {
    Graph { label: String, graph: Graph, inputs: Vec<String>, outputs: Vec<String> },
    /// A `tes` operator of the table, run on the Rust kernels.
    Kernel { label: String, op: &'static OpSignature, inputs: Vec<String>, output: String },
}

impl Exec {
    pub(crate) fn label(&self) -> &str {
        match self {
            Exec::Graph { label, .. } | Exec::Kernel { label, .. } => label,
        }
    }
}

/// The smallest input plane (H x W) whose 2D convolutions the runtime hands from ONNX Runtime
/// to the kernel's Winograd path: the MVSEC encoders' 66 x 87 gain (subgraph_00 46.8 -> 39.7
/// ms), the demo's 18 x 24 lose (6.5 -> 8.7 ms: the kernel's per-call costs, MLAS's small-plane
/// speed).
const WINOGRAD_MIN_PLANE: i64 = 64 * 64;

/// The compiled steps, in order.
pub(crate) struct Plan {
    pub steps: Vec<Exec>,
}

impl Plan {
    /// Compiles the package's plan (`split`) or its fused graph (`fused`): on ONNX Runtime with
    /// `ort` (its `custom_ops` set here, per graph), else on tract. Every tensor of `expose` that a
    /// graph produces becomes one of its outputs (for traces).
    pub fn compile(
        pkg: &Package,
        mode: Mode,
        ort: Option<OrtConfig>,
        expose: &[&str],
    ) -> Result<Plan> {
        let m = &pkg.manifest;
        let make_graph = |file: &str, fused: bool, outputs: &mut Vec<String>| -> Result<Graph> {
            let bytes = pkg.read_verified(file)?;
            let mut proto = tes_model::graph::decode_model(&bytes).map_err(|e| unsupported(format!("{file}: {e}")))?;
            let mut bytes = bytes;
            if fused {
                // The fused graph carries few shapes; the subgraphs' value infos give tract
                // the static shapes it needs to fold shape-dependent `If`s, and the 2D
                // lowering below its planes' sizes.
                add_subgraph_value_infos(pkg, &mut proto)?;
            }
            if !expose.is_empty() {
                let added = expose_outputs(&mut proto, expose, true);
                if !added.is_empty() {
                    outputs.extend(added);
                    bytes = tes_model::graph::encode_model(&proto);
                }
            }
            if ort.is_some() {
                // The 2D convolutions the kernel runs by Winograd (the encoders' 24-84 channel
                // ones) are faster there than ONNX Runtime's own on planes of 64 x 64 or more,
                // slower on small ones (docs/runtime.md). After `expose`: a tensor that is a
                // graph output is never fused away.
                let lowered = tes_model::lower::lower_convolutions_where(&mut proto, &[2], |g, w, x| {
                    g.runs_winograd(w) && x.is_some_and(|x| x.len() == 4 && x[2] * x[3] >= WINOGRAD_MIN_PLANE)
                });
                if lowered.convolutions > 0 {
                    bytes = tes_model::graph::encode_model(&proto);
                }
            }
            // The fused graph's custom nodes, the subgraphs' 5-D convolutions that `tes
            // convert` lowered and the 2D ones lowered here: a graph that imports domain `tes`
            // gets its ops.
            let tes_ops = proto.opset_import.iter().any(|o| o.domain == "tes");
            Ok(match &ort {
                Some(config) => Graph::Ort(OrtGraph::new(
                    OrtConfig { custom_ops: tes_ops, ..config.clone() },
                    bytes,
                    file.to_string(),
                )?),
                None => Graph::Tract(TractGraph::new(&proto, file.to_string())?),
            })
        };
        let mut plan = Vec::new();
        match mode {
            Mode::Fused => {
                let mut outputs: Vec<String> = m.outputs.iter().map(|o| o.name.clone()).collect();
                let graph = make_graph(&m.fused_graph, true, &mut outputs)?;
                let inputs = m.inputs.iter().map(|i| i.name.clone()).collect();
                plan.push(Exec::Graph { label: m.fused_graph.clone(), graph, inputs, outputs });
            }
            Mode::Split => {
                for step in &m.plan {
                    match step {
                        Step::Subgraph { file, inputs, outputs } => {
                            let mut outputs = outputs.clone();
                            let graph = make_graph(file, false, &mut outputs)?;
                            plan.push(Exec::Graph { label: file.clone(), graph, inputs: inputs.clone(), outputs });
                        }
                        Step::Custom { name, domain, op_type, version, inputs, outputs } => {
                            let op = operators::operator(op_type)
                                .filter(|op| domain == "tes" && *version >= op.since_version)
                                .ok_or_else(|| unsupported(format!("custom step `{name}`: unknown operator {domain}::{op_type} v{version}")))?;
                            if inputs.len() != op.arity() || outputs.len() != 1 {
                                return Err(unsupported(format!(
                                    "custom step `{name}` ({op_type}): {} inputs and {} outputs, expected {} and 1",
                                    inputs.len(),
                                    outputs.len(),
                                    op.arity()
                                )));
                            }
                            plan.push(Exec::Kernel {
                                label: format!("{op_type}:{name}"),
                                op,
                                inputs: inputs.clone(),
                                output: outputs[0].clone(),
                            });
                        }
                    }
                }
            }
        }
        // Every tensor a step reads must be a graph input or an earlier step's output.
        let mut known: HashSet<&str> = m.inputs.iter().map(|i| i.name.as_str()).collect();
        for e in &plan {
            let (ins, outs): (&[String], Vec<&str>) = match e {
                Exec::Graph { inputs, outputs, .. } => (inputs, outputs.iter().map(String::as_str).collect()),
                Exec::Kernel { inputs, output, .. } => (inputs, vec![output.as_str()]),
            };
            if let Some(missing) = ins.iter().find(|i| !known.contains(i.as_str())) {
                return Err(RuntimeError::MissingTensor { step: e.label().into(), name: missing.clone() });
            }
            known.extend(outs);
        }
        for s in &m.states {
            if !known.contains(s.output.as_str()) {
                return Err(unsupported(format!("state output `{}` is produced by no step", s.output)));
            }
        }
        Ok(Plan { steps: plan })
    }

    /// Labels of the steps, in order (subgraph file names, `Op:node` for custom ops).
    pub fn labels(&self) -> Vec<String> {
        self.steps.iter().map(|e| e.label().to_string()).collect()
    }

    /// Runs every step on `store` (the frame's inputs by name; each step adds its outputs),
    /// the `tes` kernels on `pool`; `times` gets each step's wall time.
    pub fn run(
        &self,
        pool: &rayon::ThreadPool,
        store: &mut HashMap<String, ArrayD<f32>>,
        times: &mut Option<&mut Vec<(String, Duration)>>,
    ) -> Result<()> {
        for exec in &self.steps {
            let t0 = Instant::now();
            match exec {
                Exec::Graph { label, graph, inputs, outputs } => {
                    let ins: Vec<(&str, &ArrayD<f32>)> =
                        inputs.iter().map(|n| get(store, label, n).map(|t| (n.as_str(), t))).collect::<Result<_>>()?;
                    let outs = graph.run(&ins, outputs)?;
                    for (n, t) in outputs.iter().zip(outs) {
                        store.insert(n.clone(), t);
                    }
                }
                Exec::Kernel { label, op, inputs, output } => {
                    let ins: Vec<&ArrayD<f32>> = inputs.iter().map(|n| get(store, label, n)).collect::<Result<_>>()?;
                    let out = pool.install(|| run_kernel(op, &ins)).map_err(|source| RuntimeError::Kernel {
                        step: label.clone(),
                        op: op.name.into(),
                        source: Box::new(source),
                    })?;
                    store.insert(output.clone(), out);
                }
            }
            if let Some(t) = times.as_deref_mut() {
                t.push((exec.label().to_string(), t0.elapsed()));
            }
        }
        Ok(())
    }
}

pub(crate) fn unsupported(msg: impl Into<String>) -> RuntimeError {
    RuntimeError::Unsupported(msg.into())
}

/// Adds every tensor of `wanted` that a node of `model` produces, and that is not an output
/// yet, as an output: declared float32 (shape left to the runtime), or with no type at all where
/// `declare_float` is false (ONNX Runtime then takes the type it infers); returns the names added.
pub(crate) fn expose_outputs(model: &mut pb::ModelProto, wanted: &[&str], declare_float: bool) -> Vec<String> {
    let Some(g) = model.graph.as_mut() else { return Vec::new() };
    let produced: HashSet<&str> = g.node.iter().flat_map(|n| n.output.iter().map(String::as_str)).collect();
    let present: HashSet<String> = g.output.iter().map(|o| o.name.clone()).collect();
    let mut added = Vec::new();
    for &w in wanted {
        if produced.contains(w) && !present.contains(w) {
            added.push(w.to_string());
        }
    }
    for a in &added {
        g.output.push(if declare_float {
            tes_model::types::TypeInfo { elem_type: 1, shape: None }.to_value_info(a)
        } else {
            pb::ValueInfoProto { name: a.clone(), ..Default::default() }
        });
        // A value_info of the same name would now duplicate the output's declaration.
        g.value_info.retain(|v| &v.name != a);
    }
    added
}

fn add_subgraph_value_infos(pkg: &Package, proto: &mut pb::ModelProto) -> Result<()> {
    let Some(g) = proto.graph.as_mut() else { return Ok(()) };
    let mut known: HashSet<String> = g.input.iter().chain(&g.output).chain(&g.value_info).map(|v| v.name.clone()).collect();
    for step in &pkg.manifest.plan {
        if let Step::Subgraph { .. } = step {
            let sub = pkg.subgraph_model(step)?;
            let Some(sg) = sub.graph.as_ref() else { continue };
            for vi in sg.value_info.iter().chain(&sg.input).chain(&sg.output) {
                if tes_model::graph::static_shape(vi).is_some() && known.insert(vi.name.clone()) {
                    g.value_info.push(vi.clone());
                }
            }
        }
    }
    Ok(())
}

fn get<'s>(store: &'s HashMap<String, ArrayD<f32>>, step: &str, name: &str) -> Result<&'s ArrayD<f32>> {
    store.get(name).ok_or_else(|| RuntimeError::MissingTensor { step: step.into(), name: name.into() })
}

fn slice(a: &ArrayD<f32>) -> &[f32] {
    // Every tensor in the store is built in standard layout (from_shape_vec / zeros / to_owned).
    a.as_slice().expect("standard layout")
}

/// One `tes` operator on the Rust kernels, into a new output tensor.
fn run_kernel(op: &'static OpSignature, ins: &[&ArrayD<f32>]) -> std::result::Result<ArrayD<f32>, tes_kernels::KernelError> {
    let shapes: Vec<Vec<i64>> = ins.iter().map(|a| operators::to_i64(a.shape())).collect();
    let shapes: Vec<&[i64]> = shapes.iter().map(|s| &**s).collect();
    let call = op.check(&shapes)?;
    let mut out = ArrayD::zeros(IxDyn(&call.output_shape));
    let data: Vec<&[f32]> = ins.iter().map(|a| slice(a)).collect();
    call.run(&data, out.as_slice_mut().expect("fresh"))?;
    Ok(out)
}
