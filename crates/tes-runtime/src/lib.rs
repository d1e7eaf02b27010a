//! The TES streaming runtime: disparity from a stereo event camera, one 50 ms window at a time,
//! on ONNX Runtime (`ort`) or tract.
//!
//! ```no_run
//! use tes_runtime::{Backend, Model, ModelOptions, Mode};
//! let model = Model::load("models/mvsec", Backend::Ort, &ModelOptions { mode: Mode::Split, ..Default::default() })?;
//! let mut stream = model.stream();
//! let (b, h, w) = (model.bins(), model.input_size().height as usize, model.input_size().width as usize);
//! let left = ndarray::ArrayD::<f32>::zeros(vec![b, h, w]);
//! let right = left.clone();
//! let disparity = stream.step_at(50_000, left.view(), right.view())?; // [h, w], pixels
//! # let _ = disparity;
//! # Ok::<(), tes_runtime::RuntimeError>(())
//! ```
//!
//! * [`Model`] is a package compiled for one [`Backend`] and [`Mode`]: `split` runs the
//!   package's standard-op subgraphs and the Rust kernels of the `tes` operators between them;
//!   `fused` runs the whole graph in one session with the custom ops registered.
//! * [`Stream`] holds the carried state (fused features left and right, final cost, final
//!   entropy, valid flag: the manifest's `states`) and steps it.
//! * Threads: `Model` is `Send + Sync` and cheap to clone; create any number of streams from it
//!   on any threads. Each stream owns its state and buffers; results do not depend on how
//!   streams are spread over threads (tested bit for bit).
//! * ONNX Runtime is loaded from [`ModelOptions::ort_library`], else `ORT_DYLIB_PATH`; without
//!   either, [`RuntimeError::OrtLibraryMissing`] says how to provide it. [`locate`] finds one
//!   on the machine (what the `tes` command does).
//!
//! See docs/runtime.md.

mod engine;
pub mod error;
pub mod golden;
pub mod locate;
mod model;
mod plan;
pub mod ort_env;
pub mod shapes;
mod stream;
#[cfg(feature = "tract")]
mod tract_graph;
#[cfg(not(feature = "tract"))]
#[path = "no_tract.rs"]
mod tract_graph;

pub use error::{Result, RuntimeError, ORT_LIBRARY_HINT};
pub use model::{
    family, named_intermediates, Backend, Model, ModelOptions, StreamOptions, MAX_INTRA_THREADS, NAMED_INTERMEDIATES,
    OFFICIAL_NAMED_INTERMEDIATES,
};
pub use plan::Mode;
pub use stream::{StepTimes, Stream, Trace};
