//! `tes demo`: the shipped model on the built-in synthetic stereo event sequence.
//!
//! The sequence (`models/demo-sequence`, 0.7 MB) is the project's generator's output (`python -m
//! tes_export synth`, fixed seed) in the DSEC layout, shipped so that the demo needs neither
//! Python nor torch; it is read through the DSEC reader and voxelised in Rust, exactly as a
//! user's recording would be. Writes, per window, a colour PNG of the prediction beside the
//! ground truth, and prints the metrics and the frame rate.

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use ndarray::{Array2, ArrayD, IxDyn};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tes_events::{dsec, SensorSize, VoxelGridder, WindowSource};
use tes_metrics::{DsecEvaluator, MvsecEvaluator};
use tes_runtime::{Backend, Mode, Model, ModelOptions};

use super::common::{backend_parser, choose_backend, convert_package, mode_parser};
use super::run::{turbo, Staging};

/// The shipped model the demo runs, relative to the repository root: the exported graph and its
/// golden clip. Its package (`tes convert`; the graph's weights travel three times in a package,
/// so it is built, not committed) goes to `target/models/`.
const SHIPPED_MODEL: &str = "models/mvsec-synthetic";
const SHIPPED_PACKAGE: &str = "target/models/mvsec-synthetic";
/// The built-in sequence (models/demo-sequence/README.md says how it was made).
const DEMO_SEQUENCE: &str = "models/demo-sequence";

#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Output directory (must not exist)
    #[arg(long, default_value = "out/demo", value_name = "DIR")]
    pub out: PathBuf,
    /// Model package (default: the shipped models/mvsec-synthetic)
    #[arg(long, value_name = "DIR")]
    pub package: Option<PathBuf>,
    /// A DSEC-layout sequence folder to use instead of the built-in models/demo-sequence
    #[arg(long, value_name = "DIR")]
    pub sequence: Option<PathBuf>,
    /// Runtime of the standard ONNX ops (default: ort when an ONNX Runtime library is found,
    /// else tract)
    #[arg(long, value_parser = backend_parser())]
    pub backend: Option<Backend>,
    /// split: the package's subgraphs with the Rust kernels between them; fused: the whole graph
    /// in one session, custom ops registered
    #[arg(long, value_parser = mode_parser(), default_value = "split")]
    pub mode: Mode,
    /// Intra-op threads (ONNX Runtime and the Rust kernels)
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// ONNX Runtime shared library (default: $ORT_DYLIB_PATH, then the onnxruntime wheel of
    /// the repository's .venv or of python3, then the system library path)
    #[arg(long, value_name = "FILE")]
    pub ort_lib: Option<PathBuf>,
}

/// The repository root: $TES_ROOT, else the first ancestor of the working directory or of this
/// executable that holds the shipped model and sequence.
fn repo_root() -> Result<PathBuf> {
    if let Some(r) = std::env::var_os("TES_ROOT").filter(|r| !r.is_empty()) {
        return Ok(PathBuf::from(r));
    }
    let mut starts = vec![std::env::current_dir()?];
    if let Ok(exe) = std::env::current_exe().and_then(|e| e.canonicalize()) {
        starts.push(exe);
    }
    for start in starts {
        for dir in start.ancestors() {
            if dir.join(SHIPPED_MODEL).join("model.onnx").exists() && dir.join(DEMO_SEQUENCE).is_dir() {
                return Ok(dir.to_path_buf());
            }
        }
    }
    bail!("cannot find {SHIPPED_MODEL} and {DEMO_SEQUENCE}: run from the repository, set TES_ROOT, or pass --package and --sequence")
}

/// Prediction beside ground truth, one colour ramp for both (invalid ground truth black).
fn write_pair_png(path: &Path, pred: &Array2<f32>, gt: Option<&[f32]>, max_disp: f32) -> Result<()> {
    let (h, w) = pred.dim();
    let gap = 4;
    let width = 2 * w + gap;
    let mut rgb = vec![255u8; h * width * 3];
    for y in 0..h {
        for x in 0..w {
            let p = pred[[y, x]];
            let c = if p.is_finite() { turbo(p / max_disp) } else { [0, 0, 0] };
            rgb[(y * width + x) * 3..][..3].copy_from_slice(&c);
            let g = gt.map(|g| g[y * w + x]).unwrap_or(f32::NAN);
            let c = if g.is_finite() && g > 0.0 { turbo(g / max_disp) } else { [0, 0, 0] };
            rgb[(y * width + w + gap + x) * 3..][..3].copy_from_slice(&c);
        }
    }
    Ok(tes_events::png_io::write_rgb_png(path, h, width, &rgb)?)
}

/// The shipped model's package, converted from `models/` when missing or older than the graph.
fn shipped_package(root: &Path, ort_lib: Option<&Path>) -> Result<PathBuf> {
    let src = root.join(SHIPPED_MODEL);
    let pkg = root.join(SHIPPED_PACKAGE);
    let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    let fresh = match (modified(&pkg.join("manifest.json")), modified(&src.join("model.onnx"))) {
        (Some(built), Some(source)) => built >= source,
        _ => false,
    };
    if !fresh {
        if pkg.exists() {
            std::fs::remove_dir_all(&pkg).with_context(|| format!("removing stale {}", pkg.display()))?;
        }
        eprintln!("converting {} into {}", src.display(), pkg.display());
        if let Some(parent) = pkg.parent() {
            std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
        }
        let opts = tes_model::ConvertOptions { golden: Some(src.join("golden.safetensors")), ..Default::default() };
        convert_package(&src.join("model.onnx"), &pkg, opts, ort_lib)?;
    }
    Ok(pkg)
}

pub fn run(args: DemoArgs) -> Result<()> {
    let root = match (&args.package, &args.sequence) {
        (Some(_), Some(_)) => repo_root().unwrap_or_else(|_| PathBuf::from(".")),
        _ => repo_root()?,
    };
    let package = match &args.package {
        Some(p) => p.clone(),
        None => shipped_package(&root, args.ort_lib.as_deref())?,
    };
    let (backend, ort_library) = choose_backend(args.backend, args.ort_lib.as_deref())?;
    let options = ModelOptions { mode: args.mode, intra_threads: args.threads.max(1), ort_library, ..Default::default() };
    let model = Model::load(&package, backend, &options)
        .with_context(|| format!("loading {}", package.display()))?;
    let size = model.input_size();
    let max_disp = model.config().get("max_disp").and_then(|v| v.as_f64()).unwrap_or(48.0) as f32;
    let (h, w) = (size.height as usize, size.width as usize);

    let staging = Staging::new(&args.out)?;
    let seq = match &args.sequence {
        Some(s) => s.clone(),
        None => {
            let seq = root.join(DEMO_SEQUENCE);
            eprintln!("built-in sequence: {} (synthetic, 2 s at 72x96, shipped)", seq.display());
            seq
        }
    };
    let sensor = dsec::sequence_sensor_size(&seq).with_context(|| format!("opening {}", seq.display()))?;
    if sensor != (SensorSize { height: h, width: w }) {
        bail!(
            "the sequence {} is {}x{}, the model takes {h}x{w}{}",
            seq.display(),
            sensor.height,
            sensor.width,
            if args.sequence.is_none() { " (give a sequence of its size with --sequence)" } else { "" }
        );
    }
    let opts = dsec::DsecOptions { sensor, ..Default::default() };
    let mut src = dsec::DsecSequence::open(&seq, &opts).with_context(|| format!("opening {}", seq.display()))?;
    let mut gridder = VoxelGridder::new(model.bins(), h, w)?;
    let mut stream = model.stream();
    let mut mvsec = MvsecEvaluator::default();
    let mut dsec_eval = DsecEvaluator::default();
    let (mut model_time, mut total_time, mut frames) = (Duration::ZERO, Duration::ZERO, 0usize);
    let bar = indicatif::ProgressBar::new(src.len_hint().unwrap_or(0) as u64);
    while let Some(win) = src.next_window()? {
        let t0 = Instant::now();
        let voxel = |ev: &tes_events::Events, g: &mut VoxelGridder| -> Result<ArrayD<f32>> {
            let (v, _) = g.grid(ev, win.t_start_us, win.t_end_us)?;
            Ok(ArrayD::from_shape_vec(IxDyn(&[v.bins, h, w]), v.data)?)
        };
        let left = voxel(&win.left, &mut gridder)?;
        let right = voxel(&win.right, &mut gridder)?;
        let t1 = Instant::now();
        let disp = stream.step_at(win.t_end_us, left.view(), right.view())?;
        model_time += t1.elapsed();
        total_time += t0.elapsed();
        let gt = win.gt.as_ref().map(|g| g.values.as_slice());
        if let Some(g) = gt {
            let pred = disp.as_slice().ok_or_else(|| anyhow!("non-contiguous disparity"))?;
            mvsec.add(pred, g)?;
            dsec_eval.add(pred, g)?;
        }
        let _hold = staging.hold();
        write_pair_png(&staging.dir().join(format!("{:06}.png", win.index)), &disp, gt, max_disp)?;
        frames += 1;
        bar.inc(1);
    }
    bar.finish_and_clear();
    if frames == 0 {
        bail!("the sequence has no windows");
    }
    staging.commit()?;

    let fps = |d: Duration| frames as f64 / d.as_secs_f64();
    println!("TES demo: {} ({} {}), {frames} windows of 50 ms, {h}x{w}", package.display(), backend.name(), args.mode.name());
    println!("  wrote {}/NNNNNN.png (left: prediction, right: ground truth)", args.out.display());
    if let Some(m) = mvsec.summary().mean_over_frames {
        println!(
            "  MVSEC metrics: mean disparity error {:.3} px, 1PA {:.1} %, mean depth error {:.1} cm",
            m.mean_disparity_error_px, m.one_pa, m.mean_depth_error_cm
        );
    }
    if let Some(m) = dsec_eval.summary().mean_over_frames {
        println!("  DSEC metrics: 1PE {:.2} %, 2PE {:.2} %, MAE {:.3} px, RMSE {:.3} px", m.one_pe, m.two_pe, m.mae, m.rmse);
    }
    println!("  speed: {:.1} FPS model only, {:.1} FPS with voxelisation ({} threads)", fps(model_time), fps(total_time), args.threads);
    Ok(())
}
