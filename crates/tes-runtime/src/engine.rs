//! Executors of standard ONNX graphs (a package subgraph, or the fused graph with the `tes` ops
//! registered) on ONNX Runtime or tract, behind one interface: named f32 tensors in, named f32
//! tensors out. The tract executor is in `tract_graph.rs` (the `tract` feature).

use crate::error::{ort_err, Result, RuntimeError};
pub(crate) use crate::tract_graph::TractGraph;
use ndarray::ArrayD;
use ort::session::{Session, SessionInputValue};
use ort::value::TensorRef;
use std::sync::Mutex;

/// How ONNX Runtime sessions are built.
#[derive(Debug, Clone)]
pub(crate) struct OrtConfig {
    pub env: ort::environment::Environment,
    pub intra_threads: usize,
    /// Register the `tes` custom-op domain (fused graphs).
    pub custom_ops: bool,
    /// Profile each session into this directory ([`crate::ModelOptions::ort_profile`]).
    pub profile: Option<std::path::PathBuf>,
}

/// One graph on ONNX Runtime. `Session::run` needs `&mut`, so sessions live in a pool: a run
/// takes one (building a new one when every session is busy on another thread) and puts it
/// back. With M threads the pool grows to at most M sessions per graph.
pub(crate) struct OrtGraph {
    config: OrtConfig,
    bytes: Vec<u8>,
    pool: Mutex<Vec<Session>>,
    label: String,
}

pub(crate) enum Graph {
    Ort(OrtGraph),
    Tract(TractGraph),
}

pub(crate) fn build_session(config: &OrtConfig, bytes: &[u8], label: &str) -> Result<Session> {
    let ctx = || format!("building the session of {label}");
    let b = Session::builder(&config.env).map_err(ort_err(ctx()))?;
    let b = b.with_intra_threads(config.intra_threads).map_err(|e| ort_err(ctx())(e.into()))?;
    let b = b.with_inter_threads(1).map_err(|e| ort_err(ctx())(e.into()))?;
    // Idle worker threads that spin steal the cores the Rust kernels and other streams run on.
    let b = b.with_intra_op_spinning(false).map_err(|e| ort_err(ctx())(e.into()))?;
    let b = b.with_inter_op_spinning(false).map_err(|e| ort_err(ctx())(e.into()))?;
    // Memory (docs/runtime.md): the environment's one CPU arena (ort_env::register_shared_arena)
    // instead of one per session, and no memory pattern, whose per-session planned block for all
    // of a graph's intermediates stays reserved; tensors are then taken from and given back to
    // the shared arena as they live and die. Peak RSS of an MVSEC stream: 328 -> 192 MiB, same speed.
    let b = b.with_env_allocators().map_err(|e| ort_err(ctx())(e.into()))?;
    let mut b = b.with_memory_pattern(false).map_err(|e| ort_err(ctx())(e.into()))?;
    if let Some(dir) = &config.profile {
        // ONNX Runtime appends the time and `.json` to this prefix.
        b = b.with_profiling(dir.join(label)).map_err(|e| ort_err(ctx())(e.into()))?;
    }
    if config.custom_ops {
        tes_ops_ort::commit_with_operators(b, |b| b.commit_from_memory(bytes)).map_err(ort_err(ctx()))
    } else {
        b.commit_from_memory(bytes).map_err(ort_err(ctx()))
    }
}

impl OrtGraph {
    pub fn new(config: OrtConfig, bytes: Vec<u8>, label: String) -> Result<Self> {
        // One session now: a graph ONNX Runtime refuses fails at load, not at the first frame.
        let first = build_session(&config, &bytes, &label)?;
        Ok(OrtGraph { config, bytes, pool: Mutex::new(vec![first]), label })
    }

    fn run(&self, inputs: &[(&str, &ArrayD<f32>)], outputs: &[String]) -> Result<Vec<ArrayD<f32>>> {
        let taken = self.pool.lock().unwrap_or_else(|p| p.into_inner()).pop();
        let mut session = match taken {
            Some(s) => s,
            None => build_session(&self.config, &self.bytes, &self.label)?,
        };
        let result = run_session(&mut session, inputs, outputs, &self.label);
        self.pool.lock().unwrap_or_else(|p| p.into_inner()).push(session);
        result
    }
}

fn run_session(
    session: &mut Session,
    inputs: &[(&str, &ArrayD<f32>)],
    outputs: &[String],
    label: &str,
) -> Result<Vec<ArrayD<f32>>> {
    let ctx = || format!("running {label}");
    let mut values: Vec<(String, SessionInputValue<'_>)> = Vec::with_capacity(inputs.len());
    for (name, a) in inputs {
        // A view of the caller's buffer: no copy into ONNX Runtime.
        let t = TensorRef::from_array_view(a.view()).map_err(ort_err(format!("input `{name}` of {label}")))?;
        values.push((name.to_string(), t.into()));
    }
    let mut out = session.run(values).map_err(ort_err(ctx()))?;
    let mut result = Vec::with_capacity(outputs.len());
    for name in outputs {
        let v = out
            .remove(name.as_str())
            .ok_or_else(|| RuntimeError::MissingTensor { step: label.into(), name: name.clone() })?;
        let (shape, data) = v.try_extract_tensor::<f32>().map_err(|_| RuntimeError::DataType {
            step: label.into(),
            name: name.clone(),
            dtype: format!("{}", v.dtype()),
        })?;
        let dims: Vec<usize> = shape.iter().map(|&d| d.max(0) as usize).collect();
        let a = ArrayD::from_shape_vec(dims, data.to_vec())
            .map_err(|e| RuntimeError::Ort { context: ctx(), message: e.to_string() })?;
        result.push(a);
    }
    Ok(result)
}

impl Graph {
    /// Runs the graph on `inputs` (name, tensor) and returns `outputs`, in that order.
    pub fn run(&self, inputs: &[(&str, &ArrayD<f32>)], outputs: &[String]) -> Result<Vec<ArrayD<f32>>> {
        match self {
            Graph::Ort(g) => g.run(inputs, outputs),
            Graph::Tract(g) => g.run(inputs, outputs),
        }
    }
}
