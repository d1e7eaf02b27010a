//! A loaded model: the package's execution plan compiled for one backend and mode, shared
//! (read-only) by every stream.

use crate::error::{Result, RuntimeError};
use crate::plan::{unsupported, Mode, Plan};
use ndarray::ArrayD;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tes_model::{InputSize, Package, StateSpec};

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

    /// Whether this build has the backend: tract is the `tract` feature (on by default; the
    /// demo's lean build leaves it out). Loading a model on a missing one is
    /// [`RuntimeError::BackendNotBuilt`](crate::RuntimeError::BackendNotBuilt).
    pub const fn is_built(self) -> bool {
        match self {
            Backend::Ort => true,
            Backend::Tract => cfg!(feature = "tract"),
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

/// Options of a stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamOptions {
    /// [`Stream::step_at`](crate::Stream::step_at) resets the state when the time since the previous step exceeds this
    /// (microseconds), or when time goes backwards; `None`: never. Default 200 ms: windows come
    /// every 50 ms (MVSEC) or 100 ms (DSEC's 10 Hz), so a larger gap means dropped data, and
    /// warping a state that old by one frame's flow would fuse stale costs.
    pub max_gap_us: Option<i64>,
}

impl Default for StreamOptions {
    fn default() -> Self {
        StreamOptions { max_gap_us: Some(200_000) }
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
    /// [`Stream::step_traced`](crate::Stream::step_traced) (extra graph outputs; a little slower).
    pub trace: bool,
    /// Defaults of the streams this model creates.
    pub stream: StreamOptions,
    /// ONNX Runtime only: write each session's per-node profile (ONNX Runtime's own JSON trace)
    /// into this directory, as `<graph>_<time>.json`, when the session closes (the model is
    /// dropped). For finding where a frame's time goes; `scripts/ort_profile.py` sums it up.
    pub ort_profile: Option<PathBuf>,
}

impl Default for ModelOptions {
    fn default() -> Self {
        ModelOptions {
            mode: Mode::Split,
            intra_threads: 2,
            ort_library: None,
            trace: false,
            stream: StreamOptions::default(),
            ort_profile: None,
        }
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

pub(crate) struct Inner {
    pub backend: Backend,
    pub mode: Mode,
    pub input: InputSize,
    pub bins: usize,
    pub voxel_names: [String; 2],
    pub states: Vec<StateSpec>,
    pub plan: Plan,
    pub pool: rayon::ThreadPool,
    pub stream_options: StreamOptions,
    pub trace: bool,
    pub package_dir: PathBuf,
    pub config: serde_json::Value,
}

/// A model package compiled for one backend and mode.
///
/// `Model` is `Send + Sync` and cheap to clone (an `Arc`): load it once and create one
/// [`Stream`](crate::Stream) per camera pair, on any thread. Each stream owns its state and input buffers;
/// the model's graphs are shared: a tract plan runs concurrently from many threads as it is, an
/// ONNX Runtime graph keeps a pool of sessions and a run checks one out (so M threads use at
/// most M sessions per graph).
#[derive(Clone)]
pub struct Model {
    pub(crate) inner: Arc<Inner>,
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
            Backend::Ort => Some(crate::engine::OrtConfig {
                env: crate::ort_env::environment(options.ort_library.as_deref())?,
                intra_threads: intra,
                custom_ops: false, // set per graph by `Plan::compile`: whether it imports domain `tes`
                profile: options.ort_profile.clone(),
            }),
            Backend::Tract => None,
        };
        let expose = if options.trace { named_intermediates(&m.config) } else { &[] };
        let plan = Plan::compile(pkg, options.mode, ort_config, expose)?;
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
        self.inner.plan.labels()
    }
    pub fn traced(&self) -> bool {
        self.inner.trace
    }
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
