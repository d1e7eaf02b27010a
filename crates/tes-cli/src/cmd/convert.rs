//! `tes convert MODEL.onnx --out PKG [--weights W.safetensors] [--golden G.safetensors]`

use anyhow::Context;
use std::path::PathBuf;
use tes_model::{convert, ConvertOptions, Step};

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
}

pub fn run(a: ConvertArgs) -> anyhow::Result<()> {
    let opts = ConvertOptions { weights: a.weights.clone(), golden: a.golden.clone() };
    let pkg = convert(&a.model, &a.out, &opts).with_context(|| format!("converting {}", a.model.display()))?;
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
