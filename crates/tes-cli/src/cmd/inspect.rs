//! `tes inspect PKG|MODEL.onnx [--json]`

use anyhow::Context;
use std::path::PathBuf;
use tes_model::inspect::{inspect_converted, inspect_package, render};
use tes_model::{convert_bytes_typed, Package};

use super::common::tensor_types_for;

#[derive(clap::Args)]
pub struct InspectArgs {
    /// A package directory (verified on load) or an ONNX graph (checked and cut in memory)
    pub path: PathBuf,
    /// Print the report as JSON
    #[arg(long)]
    pub json: bool,
    /// ONNX Runtime shared library, used only by a build without tract (the demo's) to find an
    /// ONNX graph's shapes by running it once (default: $ORT_DYLIB_PATH, then the onnxruntime
    /// wheel of the repository's .venv or of python3, then the system library path)
    #[arg(long, value_name = "FILE")]
    pub ort_lib: Option<PathBuf>,
}

pub fn run(a: InspectArgs) -> anyhow::Result<()> {
    let report = if a.path.is_dir() {
        let pkg = Package::load(&a.path).with_context(|| format!("loading package {}", a.path.display()))?;
        let report = inspect_package(&pkg)?;
        // A TES step graph (it takes voxel grids) must be one `tes run` can load.
        if let Some(why) = report.runnable.as_deref().and_then(|r| r.strip_prefix("no: ")) {
            if pkg.manifest.inputs.iter().any(|t| t.name == "voxel_left") {
                anyhow::bail!("{}: `tes run` would refuse this package: {why}", a.path.display());
            }
        }
        report
    } else {
        if !a.path.is_file() {
            anyhow::bail!("{}: not a package folder or a regular file", a.path.display());
        }
        let bytes = std::fs::read(&a.path).with_context(|| format!("reading {}", a.path.display()))?;
        let types = tensor_types_for(&bytes, &a.path, a.ort_lib.as_deref())?;
        let pkg = convert_bytes_typed(&bytes, None, None, types.as_ref(), true)
            .with_context(|| format!("checking {}", a.path.display()))?;
        inspect_converted(&pkg)
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", render(&report));
    }
    Ok(())
}
