//! Typed errors of the runtime: nothing a caller hands in (a package, a voxel grid, a missing
//! ONNX Runtime library) makes it panic.

use std::path::PathBuf;

/// Where the ONNX Runtime shared library comes from, for error messages.
pub const ORT_LIBRARY_HINT: &str = "provide the ONNX Runtime 1.31 shared library: set ORT_DYLIB_PATH \
(or pass it as an option, `--ort-lib` on the CLI) to the pip wheel's file, \
`pip install onnxruntime==1.31.1` then \
`python -c \"import onnxruntime, os; print(os.path.join(os.path.dirname(onnxruntime.__file__), 'capi', 'libonnxruntime.so.1.31.1'))\"`";

#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error(transparent)]
    Package(#[from] tes_model::PackageError),

    #[error("no ONNX Runtime library given: {hint}", hint = ORT_LIBRARY_HINT)]
    OrtLibraryMissing,

    #[error("cannot load the ONNX Runtime library {path}: {message}; {hint}", hint = ORT_LIBRARY_HINT)]
    OrtLibraryLoad { path: PathBuf, message: String },

    #[error("ONNX Runtime ({context}): {message}")]
    Ort { context: String, message: String },

    #[error("tract ({context}): {message}")]
    Tract { context: String, message: String },

    #[error("this build of tes has no {backend} backend (the demo's lean build leaves tract out); \
use ONNX Runtime, or build with the default features: `cargo build --release -p tes-cli`")]
    BackendNotBuilt { backend: &'static str },

    #[error("custom op `{op}` (step `{step}`): {source}")]
    // Boxed: the kernel error is the largest variant by far, and every `Result` would carry it.
    Kernel { step: String, op: String, source: Box<tes_kernels::KernelError> },

    #[error("the package cannot be run: {0}")]
    Unsupported(String),

    #[error("invalid option: {0}")]
    InvalidOption(String),

    #[error("cannot allocate {what}: {bytes} bytes")]
    Allocation { what: String, bytes: u64 },

    #[error("input `{name}`: expected shape {expected}, got {got:?}")]
    InputShape { name: String, expected: String, got: Vec<usize> },

    #[error("input `{name}`: the model takes {expected} time bins, the voxel grid has {got}")]
    Bins { name: String, expected: usize, got: usize },

    #[error("input `{name}`: element {index} is {value} (voxel grids must be finite)")]
    NonFinite { name: String, index: usize, value: f32 },

    #[error("step `{step}`: tensor `{name}` is neither a graph input nor produced by an earlier step")]
    MissingTensor { step: String, name: String },

    #[error("step `{step}`: tensor `{name}` has element type {dtype}; the runtime carries float32 only")]
    DataType { step: String, name: String, dtype: String },

    #[error("step `{step}`: output `{name}` has shape {got:?}, the manifest says {expected:?}")]
    OutputShape { step: String, name: String, expected: Vec<i64>, got: Vec<usize> },

    #[error("golden file {path}: {message}")]
    Golden { path: PathBuf, message: String },
}

pub type Result<T> = std::result::Result<T, RuntimeError>;

pub(crate) fn ort_err(context: impl Into<String>) -> impl FnOnce(ort::Error) -> RuntimeError {
    let context = context.into();
    move |e| RuntimeError::Ort { context, message: e.to_string() }
}

#[cfg(feature = "tract")]
pub(crate) fn tract_err(context: impl Into<String>) -> impl FnOnce(tract_onnx::prelude::TractError) -> RuntimeError {
    let context = context.into();
    move |e| RuntimeError::Tract { context, message: format!("{e:#}") }
}
