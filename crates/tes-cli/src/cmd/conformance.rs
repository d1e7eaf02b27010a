//! `tes conformance`: the package's golden clip (torch) through every backend and mode, every
//! named tensor compared, the first divergence reported by frame and tensor name.

use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;
use std::path::PathBuf;
use tes_runtime::golden::{compare, golden_frames, run_clip, Comparison, Frame, GoldenClip, Tolerance};
use tes_runtime::{Backend, Mode, Model, ModelOptions};

use super::common::{backend_parser, choose_backends, mode_parser};

#[derive(Args, Debug)]
pub struct ConformanceArgs {
    /// Model package directory with a golden clip
    pub package: PathBuf,
    /// Compare against this golden file instead of the package's
    #[arg(long, value_name = "FILE")]
    pub golden: Option<PathBuf>,
    /// Backends to run, comma separated (default: ort,tract; tract alone when no ONNX Runtime
    /// library is found)
    #[arg(long, value_delimiter = ',', value_parser = backend_parser())]
    pub backends: Vec<Backend>,
    /// Modes to run, comma separated
    #[arg(long, value_delimiter = ',', value_parser = mode_parser(), default_value = "split,fused")]
    pub modes: Vec<Mode>,
    /// Disparity tolerance, pixels
    #[arg(long, default_value_t = 1e-4)]
    pub disparity_tol: f64,
    /// Other tensors, absolute part: |a - b| <= abs + rel * max|golden|
    #[arg(long, default_value_t = 1e-4)]
    pub abs_tol: f64,
    /// Other tensors, relative part (of the golden tensor's largest magnitude)
    #[arg(long, default_value_t = 1e-4)]
    pub rel_tol: f64,
    /// Print the report as JSON on stdout
    #[arg(long)]
    pub json: bool,
    /// Intra-op threads (ONNX Runtime and the Rust kernels)
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// ONNX Runtime shared library (default: $ORT_DYLIB_PATH, then the onnxruntime wheel of
    /// the repository's .venv or of python3, then the system library path)
    #[arg(long, value_name = "FILE")]
    pub ort_lib: Option<PathBuf>,
}

fn comparison_json(c: &Comparison) -> serde_json::Value {
    serde_json::to_value(c).unwrap_or(serde_json::Value::Null)
}

fn disparity_err(c: &Comparison) -> Option<f64> {
    c.tensors.iter().find(|t| t.name == "disparity").map(|t| t.max_abs)
}

pub fn run(args: ConformanceArgs) -> Result<()> {
    let pkg = tes_model::Package::load(&args.package).with_context(|| format!("loading {}", args.package.display()))?;
    let clip = match &args.golden {
        Some(p) => GoldenClip::load(p)?,
        None => GoldenClip::of_package(&args.package)?,
    };
    let reference = golden_frames(&clip, &pkg.manifest.states);
    let tol = Tolerance { abs: args.abs_tol, rel: args.rel_tol, disparity: args.disparity_tol };
    let mut runs: Vec<(String, Vec<Frame>)> = Vec::new();
    let mut report_runs = Vec::new();
    let mut failures = Vec::new();
    let (backends, ort_library) = choose_backends(&args.backends, &[Backend::Ort, Backend::Tract], args.ort_lib.as_deref())?;
    for &backend in &backends {
        for &mode in &args.modes {
            let label = format!("{}-{}", backend.name(), mode.name());
            let opts = ModelOptions {
                mode,
                intra_threads: args.threads.max(1),
                ort_library: ort_library.clone(),
                trace: true,
                ..Default::default()
            };
            let model = Model::from_package(&pkg, backend, &opts).with_context(|| format!("loading {label}"))?;
            let frames = run_clip(&model, &clip).with_context(|| format!("running {label}"))?;
            let c = compare(&reference, &frames, tol);
            if !args.json {
                println!(
                    "{label:12} vs torch: disparity max |err| {:.3e} px, {} tensors compared, {}",
                    disparity_err(&c).unwrap_or(f64::NAN),
                    c.compared,
                    match &c.first_divergence {
                        None => "no divergence".to_string(),
                        Some(d) => format!("FIRST DIVERGENCE frame {} tensor `{}` (|err| {:.3e} > {:.3e})", d.frame, d.tensor, d.max_abs, d.tolerance),
                    }
                );
                for t in &c.tensors {
                    println!("    {:20} max |err| {:.3e}  rel {:.3e}  (frame {}){}", t.name, t.max_abs, t.max_rel, t.frame, if t.ok { "" } else { "  FAIL" });
                }
            }
            if let Some(d) = &c.first_divergence {
                failures.push(format!("{label}: frame {} tensor `{}`", d.frame, d.tensor));
            }
            if !c.missing.is_empty() {
                failures.push(format!("{label}: {} golden tensors not produced ({})", c.missing.len(), c.missing.join(", ")));
            }
            report_runs.push(json!({"backend": backend.name(), "mode": mode.name(), "label": label, "vs_golden": comparison_json(&c)}));
            runs.push((label, frames));
        }
    }
    let mut pairwise = Vec::new();
    for i in 0..runs.len() {
        for j in i + 1..runs.len() {
            let c = compare(&runs[i].1, &runs[j].1, tol);
            if !args.json {
                println!(
                    "{} vs {}: disparity max |err| {:.3e} px{}",
                    runs[i].0,
                    runs[j].0,
                    disparity_err(&c).unwrap_or(f64::NAN),
                    c.first_divergence.as_ref().map(|d| format!(", first divergence frame {} `{}`", d.frame, d.tensor)).unwrap_or_default()
                );
            }
            if let Some(d) = &c.first_divergence {
                failures.push(format!("{} vs {}: frame {} tensor `{}`", runs[i].0, runs[j].0, d.frame, d.tensor));
            }
            pairwise.push(json!({
                "a": runs[i].0, "b": runs[j].0,
                "disparity_max_abs": disparity_err(&c),
                "first_divergence": c.first_divergence,
                "tensors": c.tensors,
            }));
        }
    }
    if args.json {
        let report = json!({
            "package": args.package,
            "frames": clip.frames.len(),
            "tolerance": tol,
            "runs": report_runs,
            "pairwise": pairwise,
            "ok": failures.is_empty(),
            "failures": failures,
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    if !failures.is_empty() {
        bail!("conformance failed: {}", failures.join("; "));
    }
    Ok(())
}
