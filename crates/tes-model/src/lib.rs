//! TES model packages: checking an exported ONNX graph, cutting it at its custom (`tes`-domain)
//! nodes into standard-op subgraphs with an ordered execution plan, writing the package
//! directory `tes convert` produces, and loading it back with its checksums verified.
//!
//! ```no_run
//! use tes_model::{Package, Step};
//! let pkg = Package::load("models/mvsec")?;
//! for step in &pkg.manifest.plan {
//!     match step {
//!         Step::Subgraph { .. } => { let _onnx: Vec<u8> = pkg.subgraph_bytes(step)?; }
//!         Step::Custom { op_type, .. } => println!("custom op {op_type}"),
//!     }
//! }
//! # Ok::<(), tes_model::PackageError>(())
//! ```
//!
//! The package layout and manifest are documented in `docs/package.md`.

pub mod cut;
pub mod error;
pub mod graph;
pub mod inspect;
pub mod lower;
pub mod manifest;
pub mod package;
pub mod runnable;
pub mod types;
pub mod weights;

pub use error::{GraphError, PackageError, WeightsError};
pub use manifest::{Dim, InputSize, Manifest, StateInit, StateSpec, Step, TensorSpec, FORMAT_VERSION};
pub use package::{convert, convert_bytes, convert_bytes_typed, ConvertOptions, ConvertedPackage, Package};
pub use runnable::{check_runnable, RunSpec};
pub use tes_onnx as pb;

/// ONNX IR versions accepted (the exporter writes 9; onnxruntime 1.31 reads up to 11).
pub const MIN_IR_VERSION: i64 = 3;
pub const MAX_IR_VERSION: i64 = 11;
