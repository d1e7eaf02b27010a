//! `tes convert MODEL.onnx --out PKG [--weights W.safetensors] [--golden G.safetensors]`

use anyhow::Context;
use std::path::PathBuf;
use tes_model::{ConvertOptions, Step};

use super::common::convert_package;

#[derive(clap::Args)]
pub struct ConvertArgs {
    /// The exported step graph (standard ops plus `tes`-domain custom ops)
    pub model: PathBuf,
    /// Package directory to create (must not exist; written atomically)
    #[arg(long)]
    pub out: PathBuf,
    /// safetensors whose tensors replace the graph's initializers by name
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Golden vectors (safetensors from torch) to ship with the package
    #[arg(long)]
    pub golden: Option<PathBuf>,
    /// ONNX Runtime shared library, used only by a build without tract (the demo's), which
    /// finds the graph's shapes by running it once (default: $ORT_DYLIB_PATH, then the
    /// onnxruntime wheel of the repository's .venv or of python3, then the system library path)
    #[arg(long, value_name = "FILE")]
    pub ort_lib: Option<PathBuf>,
    /// Keep the graph's 5-D convolutions as ONNX `Conv` / `ConvTranspose` nodes. By default
    /// they become `tes::Conv3d` / `tes::ConvTranspose3d` (BatchNormalization and ReLU folded
    /// in), the project's kernels for the cost-volume aggregation; with this flag the subgraphs
    /// need no `tes` operators
    #[arg(long)]
    pub standard_conv3d: bool,
}

pub fn run(a: ConvertArgs) -> anyhow::Result<()> {
    let opts = ConvertOptions {
        weights: a.weights.clone(),
        golden: a.golden.clone(),
        tensor_types: None,
        standard_conv3d: a.standard_conv3d,
    };
    let pkg = convert_package(&a.model, &a.out, opts, a.ort_lib.as_deref())
        .with_context(|| format!("converting {}", a.model.display()))?;
    let subgraphs = pkg.manifest.plan.iter().filter(|s| matches!(s, Step::Subgraph { .. })).count();
    let customs = pkg.manifest.plan.len() - subgraphs;
    println!(
        "wrote {}: {} subgraphs, {} custom steps, {} states",
        a.out.display(),
        subgraphs,
        customs,
        pkg.manifest.states.len()
    );
    Ok(())
}
