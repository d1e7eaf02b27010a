//! A loaded model: the package's execution plan compiled for one backend and mode, shared
//! (read-only) by every stream.

use crate::engine::{Graph, OrtConfig, OrtGraph, TractGraph};
use crate::error::{Result, RuntimeError};
use crate::stream::{Stream, StreamOptions};
use ndarray::ArrayD;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tes_model::{InputSize, Package, StateSpec, Step};
use tract_onnx::pb;

/// Which library runs the standard ONNX ops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Backend {
    /// ONNX Runtime through `ort` (the shared library is loaded at run time).
    Ort,
    /// tract, pure Rust.
    Tract,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::Ort => "ort",
            Backend::Tract => "tract",
        }
    }
}

impl std::str::FromStr for Backend {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "ort" | "onnxruntime" => Ok(Backend::Ort),
            "tract" => Ok(Backend::Tract),
            _ => Err(format!("unknown backend `{s}` (ort, tract)")),
        }
    }
}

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

/// The most intra-op threads a model accepts (each ONNX Runtime session and the kernel pool
/// start this many).
pub const MAX_INTRA_THREADS: usize = 256;

/// Options of [`Model::load`].
#[derive(Debug, Clone)]
pub struct ModelOptions {
    pub mode: Mode,
    /// Threads of one step: ONNX Runtime's intra-op pool of each session, and the pool the
    /// Rust kernels run on. tract runs single-threaded.
    pub intra_threads: usize,
    /// The ONNX Runtime shared library; `None`: `ORT_DYLIB_PATH`.
    pub ort_library: Option<PathBuf>,
    /// Also make every named intermediate of docs/contract.md available to
    /// [`Stream::step_traced`] (extra graph outputs; a little slower).
    pub trace: bool,
    /// Defaults of the streams this model creates.
    pub stream: StreamOptions,
}

impl Default for ModelOptions {
    fn default() -> Self {
        ModelOptions { mode: Mode::Split, intra_threads: 2, ort_library: None, trace: false, stream: StreamOptions::default() }
    }
}

/// The tensors docs/contract.md names in every exported step graph (besides inputs and outputs).
pub const NAMED_INTERMEDIATES: &[&str] = &[
    "feat_left",
    "feat_right",
    "flow",
    "warped_feat_left",
    "warped_feat_right",
    "next_feat_left",
    "next_feat_right",
    "cost_init",
    "logits1",
    "entropy",
    "warped_entropy",
    "warped_cost",
    "fusion_weights",
    "fused_cost",
    "next_cost",
    "logits_final",
    "next_entropy",
    "disparity",
];

/// The named intermediates of the `dsec-official` family (the authors' released DSEC network,
/// docs/official-model.md), in data-flow order.
pub const OFFICIAL_NAMED_INTERMEDIATES: &[&str] = &[
    "feat_left",
    "feat_right",
    "flow",
    "warped_feat_left",
    "warped_feat_right",
    "next_feat_left",
    "next_feat_right",
    "cost_init",
    "logits_init",
    "warped_cost",
    "refined_cost",
    "logits_final",
    "next_cost",
    "disparity",
];

/// The network family of a package's `config` (`tes.config`): its `family` key, `"tes"` when
/// absent (this project's own network).
pub fn family(config: &serde_json::Value) -> &str {
    config.get("family").and_then(|f| f.as_str()).unwrap_or("tes")
}

/// The named intermediates a graph of `config`'s family carries (docs/contract.md).
pub fn named_intermediates(config: &serde_json::Value) -> &'static [&'static str] {
    match family(config) {
        "dsec-official" => OFFICIAL_NAMED_INTERMEDIATES,
        _ => NAMED_INTERMEDIATES,
    }
}

/// The custom operators the split mode runs itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum CustomOp {
    SpatialWarp,
    CostVolumeWarp,
    Entropy,
    EntropyFusion,
    DisparityRegression,
}

impl CustomOp {
    fn parse(op_type: &str) -> Option<Self> {
        Some(match op_type {
            "SpatialWarp" => CustomOp::SpatialWarp,
            "CostVolumeWarp" => CustomOp::CostVolumeWarp,
            "Entropy" => CustomOp::Entropy,
            "EntropyFusion" => CustomOp::EntropyFusion,
            "DisparityRegression" => CustomOp::DisparityRegression,
            _ => return None,
        })
    }
    pub fn name(self) -> &'static str {
        match self {
            CustomOp::SpatialWarp => "SpatialWarp",
            CustomOp::CostVolumeWarp => "CostVolumeWarp",
            CustomOp::Entropy => "Entropy",
            CustomOp::EntropyFusion => "EntropyFusion",
            CustomOp::DisparityRegression => "DisparityRegression",
        }
    }
    fn arity(self) -> usize {
        tes_kernels::shapes::operator(self.name()).map_or(0, |op| op.arity())
    }
}

/// One step of the compiled plan.
pub(crate) enum Exec {
    Graph { label: String, graph: Graph, inputs: Vec<String>, outputs: Vec<String> },
    Kernel { label: String, op: CustomOp, inputs: Vec<String>, output: String },
}

impl Exec {
    pub fn label(&self) -> &str {
        match self {
            Exec::Graph { label, .. } | Exec::Kernel { label, .. } => label,
        }
    }
}

pub(crate) struct Inner {
    pub backend: Backend,
    pub mode: Mode,
    pub input: InputSize,
    pub bins: usize,
    pub voxel_names: [String; 2],
    pub states: Vec<StateSpec>,
    pub plan: Vec<Exec>,
    pub pool: rayon::ThreadPool,
    pub stream_options: StreamOptions,
    pub trace: bool,
    pub package_dir: PathBuf,
    pub config: serde_json::Value,
}

/// A model package compiled for one backend and mode.
///
/// `Model` is `Send + Sync` and cheap to clone (an `Arc`): load it once and create one
/// [`Stream`] per camera pair, on any thread. Each stream owns its state and input buffers;
/// the model's graphs are shared: a tract plan runs concurrently from many threads as it is, an
/// ONNX Runtime graph keeps a pool of sessions and a run checks one out (so M threads use at
/// most M sessions per graph).
#[derive(Clone)]
pub struct Model {
    pub(crate) inner: Arc<Inner>,
}

fn unsupported(msg: impl Into<String>) -> RuntimeError {
    RuntimeError::Unsupported(msg.into())
}

/// Adds every tensor of `wanted` that a node of `model` produces, and that is not an output
/// yet, as a float output (shape left to the runtime); returns the names added.
fn expose_outputs(model: &mut pb::ModelProto, wanted: &[String]) -> Vec<String> {
    let Some(g) = model.graph.as_mut() else { return Vec::new() };
    let produced: HashSet<&str> = g.node.iter().flat_map(|n| n.output.iter().map(String::as_str)).collect();
    let present: HashSet<String> = g.output.iter().map(|o| o.name.clone()).collect();
    let mut added = Vec::new();
    for w in wanted {
        if produced.contains(w.as_str()) && !present.contains(w) {
            added.push(w.clone());
        }
    }
    for a in &added {
        g.output.push(tes_model::types::TypeInfo { elem_type: 1, shape: None }.to_value_info(a));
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

impl Model {
    /// Loads the package directory `package` (checksums verified) for `backend`.
    pub fn load(package: impl AsRef<Path>, backend: Backend, options: &ModelOptions) -> Result<Model> {
        let pkg = Package::load(package.as_ref())?;
        Model::from_package(&pkg, backend, options)
    }

    /// Compiles an already loaded package.
    pub fn from_package(pkg: &Package, backend: Backend, options: &ModelOptions) -> Result<Model> {
        let m = &pkg.manifest;
        // Every declared size checked against the graphs before anything is allocated.
        let tes_model::RunSpec { input, bins } = tes_model::check_runnable(pkg)?;
        if options.intra_threads > MAX_INTRA_THREADS {
            return Err(RuntimeError::InvalidOption(format!(
                "{} intra-op threads requested, the limit is {MAX_INTRA_THREADS}",
                options.intra_threads
            )));
        }
        let intra = options.intra_threads.max(1);
        let ort_config = match backend {
            Backend::Ort => Some(crate::ort_env::environment(options.ort_library.as_deref())?),
            Backend::Tract => None,
        }
        .map(|env| (env, intra));
        let wanted: Vec<String> = named_intermediates(&m.config).iter().map(|s| s.to_string()).collect();
        let make_graph = |file: &str, custom_ops: bool, outputs: &mut Vec<String>| -> Result<Graph> {
            let bytes = pkg.read_verified(file)?;
            let mut proto = tes_model::graph::decode_model(&bytes).map_err(|e| unsupported(format!("{file}: {e}")))?;
            let mut bytes = bytes;
            if custom_ops && ort_config.is_none() {
                // The fused graph carries few shapes; the subgraphs' value infos give tract
                // the static shapes it needs to fold shape-dependent `If`s.
                add_subgraph_value_infos(pkg, &mut proto)?;
            }
            if options.trace {
                let added = expose_outputs(&mut proto, &wanted);
                if !added.is_empty() {
                    outputs.extend(added);
                    bytes = tes_model::graph::encode_model(&proto);
                }
            }
            Ok(match &ort_config {
                Some((env, threads)) => Graph::Ort(OrtGraph::new(
                    OrtConfig { env: env.clone(), intra_threads: *threads, custom_ops },
                    bytes,
                    file.to_string(),
                )?),
                None => Graph::Tract(TractGraph::new(&proto, custom_ops, file.to_string())?),
            })
        };
        let mut plan = Vec::new();
        match options.mode {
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
                            let op = CustomOp::parse(op_type)
                                .filter(|_| domain == "tes" && *version == 1)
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
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(intra)
            .thread_name(|i| format!("tes-kernel-{i}"))
            .build()
            .map_err(|e| unsupported(format!("cannot start the kernel thread pool: {e}")))?;
        Ok(Model {
            inner: Arc::new(Inner {
                backend,
                mode: options.mode,
                input,
                bins,
                voxel_names: ["voxel_left".into(), "voxel_right".into()],
                states: m.states.clone(),
                plan,
                pool,
                stream_options: options.stream.clone(),
                trace: options.trace,
                package_dir: pkg.dir.clone(),
                config: m.config.clone(),
            }),
        })
    }

    /// A new stream with zero state and the model's default stream options.
    pub fn stream(&self) -> Stream {
        Stream::new(self.clone(), self.inner.stream_options.clone())
    }

    /// [`Model::stream`], with its state and input buffers reserved fallibly: memory that is not
    /// there is an error, not an abort.
    pub fn try_stream(&self) -> Result<Stream> {
        let inner = &self.inner;
        let (b, h, w) = (inner.bins, inner.input.padded_height as usize, inner.input.padded_width as usize);
        let state = inner.states.iter().map(|s| try_zeros(&s.shape, &s.input)).collect::<Result<Vec<_>>>()?;
        let dims = [1, b as i64, h as i64, w as i64];
        let voxels = [try_zeros(&dims, "voxel_left")?, try_zeros(&dims, "voxel_right")?];
        Ok(Stream::with_buffers(self.clone(), inner.stream_options.clone(), state, voxels))
    }

    /// A new stream with its own options.
    pub fn stream_with(&self, options: StreamOptions) -> Stream {
        Stream::new(self.clone(), options)
    }

    pub fn backend(&self) -> Backend {
        self.inner.backend
    }
    pub fn mode(&self) -> Mode {
        self.inner.mode
    }
    /// Sensor and padded size.
    pub fn input_size(&self) -> InputSize {
        self.inner.input
    }
    /// Time bins of the voxel grid the model takes.
    pub fn bins(&self) -> usize {
        self.inner.bins
    }
    /// The state tensors a stream carries (manifest order).
    pub fn states(&self) -> &[StateSpec] {
        &self.inner.states
    }
    /// The network configuration (`tes.config`).
    pub fn config(&self) -> &serde_json::Value {
        &self.inner.config
    }
    pub fn package_dir(&self) -> &Path {
        &self.inner.package_dir
    }
    /// Labels of the plan's steps, in order (subgraph file names, `Op:node` for custom ops).
    pub fn step_labels(&self) -> Vec<String> {
        self.inner.plan.iter().map(|e| e.label().to_string()).collect()
    }
    pub fn traced(&self) -> bool {
        self.inner.trace
    }
}

/// Compile-time proof of the thread-safety the docs promise.
#[allow(dead_code)]
fn assert_send_sync() {
    fn is<T: Send + Sync>() {}
    is::<Model>();
    fn send<T: Send>() {}
    send::<Stream>();
}

/// Zeros of `shape` (checked by `check_runnable`: non-negative, bounded), reserved fallibly.
pub(crate) fn try_zeros(shape: &[i64], what: &str) -> Result<ArrayD<f32>> {
    let dims: Vec<usize> = shape.iter().map(|&d| d.max(0) as usize).collect();
    let n = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    let bytes = n.map_or(u64::MAX, |n| n as u64 * 4);
    let fail = || RuntimeError::Allocation { what: format!("`{what}` {shape:?}"), bytes };
    let n = n.ok_or_else(fail)?;
    let mut v: Vec<f32> = Vec::new();
    v.try_reserve_exact(n).map_err(|_| fail())?;
    v.resize(n, 0.0);
    ArrayD::from_shape_vec(dims, v).map_err(|_| fail())
}

pub(crate) fn zeros(shape: &[i64]) -> ArrayD<f32> {
    ArrayD::zeros(shape.iter().map(|&d| d as usize).collect::<Vec<_>>())
}
