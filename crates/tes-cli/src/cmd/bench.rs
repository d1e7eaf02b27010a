//! `tes bench`: per-subgraph and per-custom-op latency, per-frame total, FPS and peak resident
//! memory for each backend and mode; and the same model in PyTorch eager and onnxruntime-Python
//! (`python -m tes_export.bench`), with the ratios.

use anyhow::{bail, Context, Result};
use clap::Args;
use ndarray::{ArrayD, IxDyn};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;
use tes_runtime::{Backend, Mode, Model, ModelOptions};

use super::common::{backend_parser, choose_backends, mode_parser};

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Model package directory
    pub package: PathBuf,
    /// Backends, comma separated (default: ort,tract; tract alone when no ONNX Runtime library
    /// is found)
    #[arg(long, value_delimiter = ',', value_parser = backend_parser())]
    pub backend: Vec<Backend>,
    /// Modes, comma separated
    #[arg(long, value_delimiter = ',', value_parser = mode_parser(), default_value = "split,fused")]
    pub mode: Vec<Mode>,
    /// Temporal frames timed per configuration (after one warm-up frame)
    #[arg(long, default_value_t = 10)]
    pub frames: usize,
    /// First (stateless) frames timed per configuration
    #[arg(long, default_value_t = 3)]
    pub first_frames: usize,
    /// Intra-op threads (ONNX Runtime, Rust kernels, torch, onnxruntime-Python)
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Skip PyTorch eager and onnxruntime-Python
    #[arg(long)]
    pub no_python: bool,
    /// Python with tes_export, torch and onnxruntime for the comparison (default: $TES_PYTHON,
    /// the repository's .venv, then python3)
    #[arg(long, value_name = "FILE")]
    pub python: Option<PathBuf>,
    /// Time PyTorch eager only, not onnxruntime-Python (its export of the standard graph at a
    /// large size takes minutes)
    #[arg(long)]
    pub no_onnxruntime_python: bool,
    /// Temporal frames timed in Python (torch eager is slow)
    #[arg(long, default_value_t = 3)]
    pub python_frames: usize,
    /// Print JSON on stdout
    #[arg(long)]
    pub json: bool,
    /// ONNX Runtime shared library (default: $ORT_DYLIB_PATH, then the onnxruntime wheel of
    /// the repository's .venv or of python3, then the system library path)
    #[arg(long, value_name = "FILE")]
    pub ort_lib: Option<PathBuf>,
    /// Also write ONNX Runtime's per-node profile of every session into DIR/ort-split and
    /// DIR/ort-fused (its JSON traces; `scripts/ort_profile.py DIR/ort-split` sums them up per
    /// operator and node). The `tes` kernels appear as the custom nodes they run in.
    #[arg(long, value_name = "DIR")]
    pub ort_profile: Option<PathBuf>,
}

/// (VmHWM, VmRSS) in MiB from /proc/self/status.
fn memory_mib() -> (Option<f64>, Option<f64>) {
    let Ok(s) = std::fs::read_to_string("/proc/self/status") else { return (None, None) };
    let field = |k: &str| {
        s.lines()
            .find(|l| l.starts_with(k))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<f64>().ok())
            .map(|kb| kb / 1024.0)
    };
    (field("VmHWM:"), field("VmRSS:"))
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    s.get(s.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Frames to feed: the package's golden voxel grids if it has them, else a seeded sparse
/// random texture normalised like a voxel grid.
fn inputs(model: &Model, n: usize) -> Vec<(ArrayD<f32>, ArrayD<f32>)> {
    if let Ok(clip) = tes_runtime::golden::GoldenClip::of_package(model.package_dir()) {
        let frames: Vec<_> = clip.frames.iter().map(|f| (f["voxel_left"].clone(), f["voxel_right"].clone())).collect();
        return (0..n).map(|i| frames[i % frames.len()].clone()).collect();
    }
    let s = model.input_size();
    let (b, h, w) = (model.bins(), s.padded_height as usize, s.padded_width as usize);
    let mut seed = 0x9e3779b97f4a7c15u64;
    let mut rnd = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let mut g = || ArrayD::from_shape_fn(IxDyn(&[1, b, h, w]), |_| if rnd() < 0.15 { (rnd() * 2.0 - 1.0) as f32 } else { 0.0 });
            (g(), g())
        })
        .collect()
}

fn bench_one(args: &BenchArgs, backend: Backend, mode: Mode, ort_library: Option<PathBuf>) -> Result<serde_json::Value> {
    let ort_profile = match (&args.ort_profile, backend) {
        (Some(dir), Backend::Ort) => {
            let dir = dir.join(format!("ort-{}", mode.name()));
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            Some(dir)
        }
        _ => None,
    };
    let opts = ModelOptions { mode, intra_threads: args.threads.max(1), ort_library, ort_profile, ..Default::default() };
    let t0 = std::time::Instant::now();
    let model = Model::load(&args.package, backend, &opts).with_context(|| format!("loading {}", args.package.display()))?;
    let load_ms = ms(t0.elapsed());
    let frames = inputs(&model, args.frames + 1);
    let mut stream = model.stream();
    // Warm-up (first session runs allocate and plan).
    stream.step(frames[0].0.view(), frames[0].1.view())?;
    let mut first = Vec::new();
    for i in 0..args.first_frames {
        stream.reset();
        let (_, t) = stream.step_timed(frames[i % frames.len()].0.view(), frames[i % frames.len()].1.view())?;
        first.push(ms(t.total));
    }
    stream.reset();
    stream.step(frames[0].0.view(), frames[0].1.view())?;
    let mut temporal = Vec::new();
    let mut per_step: BTreeMap<(usize, String), Vec<f64>> = BTreeMap::new();
    for (i, (l, r)) in frames.iter().enumerate().skip(1) {
        let (_, t) = stream.step_timed(l.view(), r.view())?;
        temporal.push(ms(t.total));
        let _ = i;
        for (k, (label, d)) in t.steps.iter().enumerate() {
            per_step.entry((k, label.clone())).or_default().push(ms(*d));
        }
    }
    let (hwm, rss) = memory_mib();
    let steps: Vec<serde_json::Value> = per_step
        .iter()
        .map(|((k, label), v)| json!({"index": k, "step": label, "mean_ms": mean(v), "median_ms": median(v)}))
        .collect();
    // Custom ops by operator type (split mode).
    let mut by_op: BTreeMap<String, f64> = BTreeMap::new();
    for ((_, label), v) in &per_step {
        if let Some((op, _)) = label.split_once(':') {
            *by_op.entry(op.to_string()).or_default() += mean(v);
        }
    }
    let t_mean = mean(&temporal);
    Ok(json!({
        "backend": backend.name(),
        "mode": mode.name(),
        "threads": args.threads,
        "load_ms": load_ms,
        "first_frame": {"mean_ms": mean(&first), "median_ms": median(&first), "frames": first.len()},
        "temporal_frame": {"mean_ms": t_mean, "median_ms": median(&temporal), "frames": temporal.len()},
        "fps": 1e3 / t_mean,
        "steps": steps,
        "custom_ops_ms": by_op,
        "vm_hwm_mib": hwm,
        "vm_rss_mib": rss,
    }))
}

/// The Python of the comparison: `--python`, else as `tes demo` finds it (`$TES_PYTHON`, the
/// repository's `.venv`, `python3`).
fn python(args: &BenchArgs) -> PathBuf {
    args.python.clone().unwrap_or_else(|| tes_runtime::locate::python(tes_runtime::locate::repo_root().as_deref()))
}

fn bench_python(args: &BenchArgs) -> Result<serde_json::Value> {
    let py = python(args);
    let out = std::process::Command::new(&py)
        .args(["-m", "tes_export.bench", "--package"])
        .arg(&args.package)
        .args(["--frames", &args.python_frames.to_string(), "--first", "2", "--threads", &args.threads.to_string()])
        .args(if args.no_onnxruntime_python { &["--skip", "onnxruntime"][..] } else { &[][..] })
        .stderr(std::process::Stdio::inherit())
        .output()
        .with_context(|| format!("running {} -m tes_export.bench (--python or TES_PYTHON picks another)", py.display()))?;
    if !out.status.success() {
        bail!("{} -m tes_export.bench failed ({}); is tes_export installed there (pip install -e export)?", py.display(), out.status);
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().unwrap_or("");
    serde_json::from_str(line).with_context(|| format!("parsing the output of tes_export.bench: {line}"))
}

pub fn run(args: BenchArgs) -> Result<()> {
    if args.frames == 0 {
        bail!("--frames 0: at least one timed frame is needed for a latency");
    }
    let (backends, ort_library) = choose_backends(&args.backend, &[Backend::Ort, Backend::Tract], args.ort_lib.as_deref())?;
    let mut results = Vec::new();
    for &b in &backends {
        for &m in &args.mode {
            let r = bench_one(&args, b, m, ort_library.clone()).with_context(|| format!("{} {}", b.name(), m.name()))?;
            if !args.json {
                eprintln!(
                    "{:5} {:5}: temporal {:8.1} ms/frame ({:.2} FPS), first {:8.1} ms, peak RSS {:.0} MiB",
                    b.name(),
                    m.name(),
                    r["temporal_frame"]["mean_ms"].as_f64().unwrap_or(f64::NAN),
                    r["fps"].as_f64().unwrap_or(f64::NAN),
                    r["first_frame"]["mean_ms"].as_f64().unwrap_or(f64::NAN),
                    r["vm_hwm_mib"].as_f64().unwrap_or(f64::NAN)
                );
                for s in r["steps"].as_array().into_iter().flatten() {
                    eprintln!("        {:28} {:8.2} ms", s["step"].as_str().unwrap_or(""), s["mean_ms"].as_f64().unwrap_or(f64::NAN));
                }
            }
            results.push(r);
        }
    }
    // The Rust figures stand without the comparison: a Python that cannot run it is said, not fatal.
    let (python, python_error) = if args.no_python {
        (None, Some("skipped (--no-python)".to_string()))
    } else {
        match bench_python(&args) {
            Ok(p) => (Some(p), None),
            Err(e) => {
                let why = format!("{e:#}");
                eprintln!("note: no PyTorch / onnxruntime-Python comparison: {why}");
                (None, Some(why))
            }
        }
    };
    let get = |b: &str, m: &str, k: &str| {
        results
            .iter()
            .find(|r| r["backend"] == b && r["mode"] == m)
            .and_then(|r| r[k]["mean_ms"].as_f64())
    };
    let mut ratios = serde_json::Map::new();
    if let (Some(s), Some(f)) = (get("ort", "split", "temporal_frame"), get("ort", "fused", "temporal_frame")) {
        ratios.insert("ort_split_over_fused".into(), json!(s / f));
    }
    if let (Some(s), Some(f)) = (get("tract", "split", "temporal_frame"), get("tract", "fused", "temporal_frame")) {
        ratios.insert("tract_split_over_fused".into(), json!(s / f));
    }
    for r in &results {
        if let (Some(t), Some(f)) = (r["temporal_frame"]["mean_ms"].as_f64(), r["first_frame"]["mean_ms"].as_f64()) {
            ratios.insert(format!("{}_{}_temporal_over_first", r["backend"].as_str().unwrap_or(""), r["mode"].as_str().unwrap_or("")), json!(t / f));
        }
    }
    if let Some(p) = &python {
        for (k, key) in [("torch", "torch"), ("onnxruntime_python", "onnxruntime_python")] {
            if let Some(py) = p[key]["temporal"]["mean_ms"].as_f64() {
                for r in &results {
                    if let Some(t) = r["temporal_frame"]["mean_ms"].as_f64() {
                        ratios.insert(
                            format!("{k}_over_{}_{}", r["backend"].as_str().unwrap_or(""), r["mode"].as_str().unwrap_or("")),
                            json!(py / t),
                        );
                    }
                }
            }
        }
    }
    let report = json!({
        "package": args.package,
        "threads": args.threads,
        "runtime": results,
        "python": python,
        "python_error": python_error,
        "ratios": ratios,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        if let Some(p) = &python {
            eprintln!(
                "torch eager: temporal {:.1} ms/frame, first {:.1} ms; onnxruntime-python: temporal {:.1} ms/frame, first {:.1} ms",
                p["torch"]["temporal"]["mean_ms"].as_f64().unwrap_or(f64::NAN),
                p["torch"]["first"]["mean_ms"].as_f64().unwrap_or(f64::NAN),
                p["onnxruntime_python"]["temporal"]["mean_ms"].as_f64().unwrap_or(f64::NAN),
                p["onnxruntime_python"]["first"]["mean_ms"].as_f64().unwrap_or(f64::NAN)
            );
        }
        for (k, v) in &ratios {
            eprintln!("  {k:40} {:.3}", v.as_f64().unwrap_or(f64::NAN));
        }
    }
    Ok(())
}
