//! Typed errors of graph checking, cutting, weights and packages.

use std::path::PathBuf;

/// A problem with an ONNX graph: it cannot be decoded, or it breaks a rule `tes convert` checks.
#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    #[error("cannot decode the ONNX protobuf (truncated or not an ONNX model?): {0}")]
    Decode(#[from] prost::DecodeError),
    #[error("the model has no graph")]
    NoGraph,
    #[error("unsupported IR version {0} (supported: {min}..={max})", min = crate::MIN_IR_VERSION, max = crate::MAX_IR_VERSION)]
    IrVersion(i64),
    #[error("unsupported opset: {0}")]
    Opset(String),
    #[error("node `{node}` uses domain `{domain}`, which is neither the standard ONNX domain nor `tes`")]
    UnknownDomain { node: String, domain: String },
    #[error("node `{node}`: unknown tes operator `{op_type}` (known: {known})", known = tes_kernels::operators::operator_names())]
    UnknownTesOp { node: String, op_type: String },
    #[error("node `{node}` ({op_type}): expected {expected_inputs} input(s) and 1 output, found {inputs} input(s) and {outputs} output(s)")]
    TesArity { node: String, op_type: String, expected_inputs: usize, inputs: usize, outputs: usize },
    #[error("node `{node}` ({op_type}): tes operators take no attributes, found {attributes:?}")]
    TesAttributes { node: String, op_type: String, attributes: Vec<String> },
    #[error("duplicate names: {}", .0.join("; "))]
    Duplicate(Vec<String>),
    #[error("dangling tensor names (used but never produced): {}", .0.join("; "))]
    Dangling(Vec<String>),
    #[error("the graph has a cycle through nodes {}", .0.join(", "))]
    Cycle(Vec<String>),
    #[error("metadata `{key}`: {message}")]
    Metadata { key: String, message: String },
    #[error("state contract: {}", .0.join("; "))]
    State(Vec<String>),
    #[error("the graph has no outputs")]
    NoOutputs,
}

/// A problem replacing initializers from a safetensors file.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("cannot read weights {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cannot parse safetensors: {0}")]
    Parse(String),
    #[error("weights do not match the graph's initializers:\n  {}", .0.join("\n  "))]
    Mismatch(Vec<String>),
    #[error("initializer `{name}`: {message}")]
    Initializer { name: String, message: String },
}

/// A problem writing or loading a model package.
#[derive(Debug, thiserror::Error)]
pub enum PackageError {
    #[error(transparent)]
    Graph(#[from] GraphError),
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: invalid manifest JSON: {source}")]
    Manifest { path: PathBuf, source: serde_json::Error },
    #[error("unsupported package format version {found} (this build reads version {expected})")]
    FormatVersion { found: u32, expected: u32 },
    #[error("checksum mismatch for {file}: manifest says {expected}, file has {actual} (the package was modified)")]
    Checksum { file: String, expected: String, actual: String },
    #[error("the manifest references `{0}`, which has no checksum in `files`")]
    Unlisted(String),
    #[error("invalid file name `{0}` in the manifest (must be a plain name inside the package)")]
    BadFileName(String),
    #[error("invalid manifest: {0}")]
    Invalid(String),
    #[error("{0} already exists; choose another --out or remove it")]
    Exists(PathBuf),
    #[error("golden file {path}: {message}")]
    Golden { path: PathBuf, message: String },
    #[error(transparent)]
    Staging(#[from] tes_staging::StagingError),
    #[error("{0} is not a regular file (a folder, FIFO or device)")]
    NotRegular(PathBuf),
    #[error("{path} is a symlink to {target}, outside the package")]
    NotInside { path: PathBuf, target: PathBuf },
    #[error("converting a model needs tract's shape analysis, which this build of tes leaves out \
(the demo's lean build); build with the default features: `cargo build --release -p tes-cli`")]
    NoShapeAnalysis,
}

pub(crate) fn io_err(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> PackageError {
    let path = path.into();
    move |source| PackageError::Io { path, source }
}
