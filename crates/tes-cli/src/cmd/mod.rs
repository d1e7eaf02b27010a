//! One module per subcommand.
pub mod eval;
pub mod convert;
pub mod inspect;
pub mod run;
pub mod bench;
pub mod conformance;
pub mod demo;
mod common;
pub mod protocol;
pub mod voxelize;
