//! `manifest.json`: what a package holds and how to run it (documented in docs/package.md).

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The package format this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// One dimension of a tensor shape: a size, or a symbolic / unknown one (`"?"`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Dim {
    Fixed(i64),
    Symbolic(String),
}

impl Dim {
    pub fn fixed(&self) -> Option<i64> {
        match self {
            Dim::Fixed(v) => Some(*v),
            Dim::Symbolic(_) => None,
        }
    }
}

impl std::fmt::Display for Dim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Dim::Fixed(v) => write!(f, "{v}"),
            Dim::Symbolic(s) => write!(f, "{s}"),
        }
    }
}

/// Formats a shape as `[1, 5, 72, 96]`, or `?` when even the rank is unknown.
pub fn shape_string(shape: &Option<Vec<Dim>>) -> String {
    match shape {
        None => "?".into(),
        Some(dims) => format!("[{}]", dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    }
}

/// A named tensor with its element type (ONNX name in lower case: `float32`, `int64`, ...)
/// and shape (`None`: rank unknown).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TensorSpec {
    pub name: String,
    pub dtype: String,
    pub shape: Option<Vec<Dim>>,
}

/// The sensor size the stream delivers and the padded size the graph takes (`tes.input`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputSize {
    pub height: u32,
    pub width: u32,
    pub padded_height: u32,
    pub padded_width: u32,
}

/// How a state tensor starts a stream (and what a reset writes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StateInit {
    Zeros,
}

/// A recurrent state: the graph input `input` takes at step t+1 what the graph output `output`
/// gave at step t.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateSpec {
    pub input: String,
    pub output: String,
    pub dtype: String,
    pub shape: Vec<i64>,
    pub init: StateInit,
}

/// One step of the execution plan. Steps run in order; each reads tensors by name from the
/// graph inputs and from the outputs of earlier steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Step {
    /// A standard-op ONNX graph in the package, run by any ONNX runtime.
    Subgraph { file: String, inputs: Vec<String>, outputs: Vec<String> },
    /// One custom node (domain `tes`), run by the runtime's own kernel.
    Custom {
        name: String,
        domain: String,
        op_type: String,
        version: i64,
        inputs: Vec<String>,
        outputs: Vec<String>,
    },
}

impl Step {
    pub fn inputs(&self) -> &[String] {
        match self {
            Step::Subgraph { inputs, .. } | Step::Custom { inputs, .. } => inputs,
        }
    }
    pub fn outputs(&self) -> &[String] {
        match self {
            Step::Subgraph { outputs, .. } | Step::Custom { outputs, .. } => outputs,
        }
    }
}

/// The content of `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    /// `tes-model <version>` of the writer.
    pub producer: String,
    /// The network configuration (`tes.config` of the graph), `null` if the graph has none.
    pub config: serde_json::Value,
    /// Sensor and padded input size (`tes.input`), `null` if the graph has none.
    pub input: Option<InputSize>,
    /// Every graph input (stream inputs and state inputs), in graph order.
    pub inputs: Vec<TensorSpec>,
    /// Every graph output, in graph order.
    pub outputs: Vec<TensorSpec>,
    pub states: Vec<StateSpec>,
    pub plan: Vec<Step>,
    /// The graph as given, with its custom nodes (what a runtime with all ops registered runs).
    pub fused_graph: String,
    /// Every initializer of the graph, by name.
    pub weights: String,
    /// Golden vectors from torch (`f{i:03d}/{name}`), if the package was made with them.
    pub golden: Option<String>,
    /// sha256 (lower-case hex) of every file of the package except `manifest.json`.
    pub files: BTreeMap<String, String>,
}

impl Manifest {
    /// Every file the manifest refers to.
    pub fn referenced_files(&self) -> Vec<&str> {
        let mut v: Vec<&str> = vec![self.fused_graph.as_str(), self.weights.as_str()];
        v.extend(self.golden.as_deref());
        for s in &self.plan {
            if let Step::Subgraph { file, .. } = s {
                v.push(file);
            }
        }
        v
    }
}
