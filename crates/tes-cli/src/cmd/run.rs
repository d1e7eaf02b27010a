//! `tes run`: a model package over a voxel-grid sequence or an event recording; disparity as
//! 16-bit PNG (value x 256, as DSEC), optionally colour PNG and .npy, written atomically.

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use ndarray::{ArrayD, ArrayViewD, IxDyn};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use tes_events::{Representation, SensorSize, WindowSource};
use tes_runtime::{Backend, Mode, Model, ModelOptions, Stream};

use super::common::{backend_parser, choose_backend, mode_parser};
use super::protocol::{clip_ends, clip_windows, representation_of, Protocol};

#[derive(Args, Debug)]
pub struct RunArgs {
    /// Model package directory (`tes convert` output)
    pub package: PathBuf,
    /// Input: a voxel-grid sequence (`.npy` [T,2,B,H,W], or `.safetensors` with `voxel_left`,
    /// `voxel_right` [T,B,H,W] and optionally `t_us` [T]), a DSEC sequence folder (or a folder of
    /// them, the test set: every sequence, outputs under `OUT/<sequence>/`), an MVSEC
    /// `*_data.hdf5` (its `*_gt.hdf5` beside it, else the same file), an `.npz` event pair, or
    /// two files, left and right (`L,R` or `--events L --events-right R`): AEDAT4, Prophesee
    /// RAW (EVT 2.0 / 3.0), or per-camera `.npy` [N, 4] / `.npz` events
    #[arg(long, value_name = "SOURCE")]
    pub events: String,
    /// Right camera's file (with `--events` the left one): `.aedat4`, `.raw`, `.npy` or `.npz`
    #[arg(long, value_name = "FILE")]
    pub events_right: Option<PathBuf>,
    /// Output directory (must not exist; written to a temporary sibling, then renamed)
    #[arg(long)]
    pub out: PathBuf,
    /// Runtime of the standard ONNX ops (default: ort when an ONNX Runtime library is found,
    /// else tract)
    #[arg(long, value_parser = backend_parser())]
    pub backend: Option<Backend>,
    /// split: the package's subgraphs with the Rust kernels between them; fused: the whole graph
    /// in one session, custom ops registered
    #[arg(long, value_parser = mode_parser(), default_value = "split")]
    pub mode: Mode,
    /// Also write colour-mapped disparity PNGs (color/)
    #[arg(long)]
    pub color: bool,
    /// Also write float32 disparity as .npy (npy/)
    #[arg(long)]
    pub npy: bool,
    /// Write the DSEC benchmark layout for a DSEC test sequence here, then check it
    #[arg(long)]
    pub dsec_submission: Option<PathBuf>,
    /// DSEC test csv (`# timestamp_us, file_index`): a file, or the folder of `<sequence>.csv`
    /// files the benchmark ships; default `SEQ/test_timestamps.csv` when it exists
    #[arg(long)]
    pub test_csv: Option<PathBuf>,
    /// Intra-op threads (ONNX Runtime and the Rust kernels)
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// ONNX Runtime shared library (default: $ORT_DYLIB_PATH, then the onnxruntime wheel of
    /// the repository's .venv or of python3, then the system library path)
    #[arg(long, value_name = "FILE")]
    pub ort_lib: Option<PathBuf>,
    /// Window length of event inputs, microseconds
    #[arg(long, default_value_t = 50_000)]
    pub window_us: i64,
    /// Which windows each output sees: `stream` (one stream, the state carried, reset on gaps)
    /// or `clip:N` (the N windows ending at each output, from a zero state; the authors' DSEC
    /// evaluation is clip:4)
    #[arg(long, default_value = "stream")]
    pub protocol: Protocol,
}

impl RunArgs {
    fn input(&self) -> Input<'_> {
        Input {
            events: &self.events,
            events_right: self.events_right.as_deref(),
            test_csv: self.test_csv.as_deref(),
            window_us: self.window_us,
            protocol: self.protocol,
            dsec_submission: self.dsec_submission.is_some(),
        }
    }
}

/// What `tes run` and `tes voxelize` read: `--events` (and `--events-right`, `--test-csv`) as
/// `tes run` takes them, windowed by `--window-us` under `--protocol`.
pub struct Input<'a> {
    pub events: &'a str,
    pub events_right: Option<&'a Path>,
    pub test_csv: Option<&'a Path>,
    pub window_us: i64,
    pub protocol: Protocol,
    pub dsec_submission: bool,
}

/// The voxel grids to make of events: the frame (`None`: the source's own), bins, representation.
pub struct GridSpec {
    pub sensor: Option<SensorSize>,
    pub bins: usize,
    pub representation: Representation,
    /// The padded network input, also accepted for voxel-grid sequences (`tes run`).
    pub padded: Option<SensorSize>,
}

/// One input frame: both voxel grids `[B,H,W]` and the window's end time.
pub struct Frame {
    pub left: ArrayD<f32>,
    pub right: ArrayD<f32>,
    pub t_us: Option<i64>,
    pub file_index: Option<u32>,
    /// The dataset's name of the frame (DSEC: its ground-truth PNG's stem), for the file names.
    pub name: Option<String>,
    /// Zero the state before this frame (the first window of a clip).
    pub reset: bool,
    /// The frame gives an output (not one of a clip's earlier windows).
    pub output: bool,
}

/// Where frames come from.
pub enum Source {
    Voxels(tes_events::sequence::VoxelSequence),
    Events {
        src: Box<dyn WindowSource>,
        gridder: tes_events::Gridder,
        sensor: SensorSize,
        outside_grid: u64,
        /// `clip:N`: each reader window is cut into N windows of `window_us` (protocol.rs).
        clip: Option<(usize, i64)>,
        /// A DSEC folder's `images/timestamps.txt`, where the clips' windows end (protocol.rs).
        image_ts: Option<Vec<i64>>,
        pending: VecDeque<Frame>,
    },
}

impl Source {
    /// Outputs the source will give, where known.
    pub fn len(&self) -> Option<usize> {
        match self {
            Source::Voxels(seq) => Some(seq.len()),
            Source::Events { src, .. } => src.len_hint(),
        }
    }

    pub fn next(&mut self) -> Result<Option<Frame>> {
        match self {
            Source::Voxels(seq) => {
                let (b, h, w) = seq.grid_shape();
                let Some(f) = seq.next_frame()? else { return Ok(None) };
                Ok(Some(Frame {
                    left: ArrayD::from_shape_vec(IxDyn(&[b, h, w]), f.left)?,
                    right: ArrayD::from_shape_vec(IxDyn(&[b, h, w]), f.right)?,
                    t_us: f.t_us,
                    file_index: None,
                    name: None,
                    reset: false,
                    output: true,
                }))
            }
            Source::Events { src, gridder, sensor, outside_grid, clip, image_ts, pending } => {
                if let Some(f) = pending.pop_front() {
                    return Ok(Some(f));
                }
                let Some(w) = src.next_window()? else { return Ok(None) };
                let shape = [0usize, sensor.height, sensor.width];
                let mut grid = |ev: &tes_events::Events, t0: i64, t1: i64| -> Result<ArrayD<f32>> {
                    let (v, drops) = gridder.grid(ev, t0, t1)?;
                    *outside_grid += drops.outside_grid;
                    Ok(ArrayD::from_shape_vec(IxDyn(&[v.bins, shape[1], shape[2]]), v.data)?)
                };
                let Some((frames, window_us)) = *clip else {
                    let left = grid(&w.left, w.t_start_us, w.t_end_us)?;
                    let right = grid(&w.right, w.t_start_us, w.t_end_us)?;
                    let (t_us, file_index, name) = (Some(w.t_end_us), w.file_index, w.name);
                    return Ok(Some(Frame { left, right, t_us, file_index, name, reset: false, output: true }));
                };
                let ends = clip_ends(&w, frames, window_us, image_ts.as_deref());
                for (k, c) in clip_windows(&w, &ends, window_us)?.into_iter().enumerate() {
                    let last = k + 1 == frames;
                    pending.push_back(Frame {
                        left: grid(&c.left, c.t_start_us, c.t_end_us)?,
                        right: grid(&c.right, c.t_start_us, c.t_end_us)?,
                        t_us: Some(c.t_end_us),
                        file_index: if last { w.file_index } else { None },
                        name: if last { w.name.clone() } else { None },
                        reset: k == 0,
                        output: last,
                    });
                }
                Ok(pending.pop_front())
            }
        }
    }

    /// What the event readers and the voxel grid dropped, for the summary line.
    pub fn drops_summary(&self) -> Option<String> {
        let Source::Events { src, outside_grid, .. } = self else { return None };
        let d = src.drops();
        let skipped = if d.skipped_words > 0 { format!("; skipped {} undecodable word(s)", d.skipped_words) } else { String::new() };
        Some(format!(
            "dropped {} event(s) outside the sensor and {} outside the voxel grid; {} empty left, {} empty right window(s){skipped}",
            d.outside_sensor, outside_grid, d.empty_left_windows, d.empty_right_windows
        ))
    }
}

fn extension(p: &Path) -> String {
    p.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default()
}

/// The DSEC test rows for `--dsec-submission`, by sequence name (the folder's name).
type Tests = Option<(String, tes_events::submission::TestSet)>;

/// Opens `input` for grids of `grid` (run.rs and voxelize.rs).
pub fn open_source(input: &Input, grid: &GridSpec) -> Result<(Source, Tests)> {
    let args = input;
    let paths: Vec<PathBuf> = match (&args.events_right, args.events.split_once(',')) {
        (Some(r), _) => vec![PathBuf::from(args.events), r.to_path_buf()],
        (None, Some((l, r))) => vec![PathBuf::from(l), PathBuf::from(r)],
        (None, None) => vec![PathBuf::from(args.events)],
    };
    let first = &paths[0];
    let is_dsec = paths.len() == 1 && first.is_dir();
    if !is_dsec && args.dsec_submission {
        bail!("--dsec-submission needs a DSEC sequence folder as --events");
    }
    if !is_dsec && args.test_csv.is_some() {
        bail!("--test-csv needs a DSEC sequence folder as --events");
    }
    if paths.len() == 1 && matches!(extension(first).as_str(), "npy" | "safetensors") {
        if args.protocol != Protocol::Stream {
            bail!("--protocol {} cuts event windows; a voxel-grid sequence is run as a stream", args.protocol);
        }
        return Ok((voxel_source(first, grid)?, None));
    }
    tes_events::events::check_window_us(args.window_us).context("--window-us")?;
    let max = tes_events::events::MAX_WINDOW_US;
    let reader_window_us = match args.protocol.reader_window_us(args.window_us) {
        Some(w) if w <= max => w,
        _ => bail!("--protocol {} reads {} windows of {} us at once, more than {max} us", args.protocol, args.protocol.windows(), args.window_us),
    };
    let clip = match args.protocol {
        Protocol::Stream => None,
        Protocol::Clip(n) => Some((n, args.window_us)),
    };
    let mut tests = None;
    let mut image_ts = None;
    let mut opts = tes_events::open::OpenOptions { window_us: reader_window_us, sensor: grid.sensor, ..Default::default() };
    if is_dsec {
        let name = first
            .canonicalize()
            .with_context(|| format!("reading {}", first.display()))?
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .ok_or_else(|| anyhow!("cannot name the sequence folder {}", first.display()))?;
        // The rectified frame is the left rectify map's (480 x 640 for DSEC itself): the model's
        // size before the sequence is opened.
        let s = tes_events::dsec::sequence_sensor_size(first)?;
        if let Some(want) = grid.sensor.filter(|&w| w != s) {
            bail!("the events are {}x{}, the model takes {}x{} (sensor size of the package)", s.height, s.width, want.height, want.width);
        }
        let dsec_size = tes_events::dsec::DSEC_SIZE;
        if args.dsec_submission && s != dsec_size {
            bail!("--dsec-submission: the benchmark takes {}x{} disparity, this sequence is {}x{}", dsec_size.height, dsec_size.width, s.height, s.width);
        }
        opts.test_csv = match &args.test_csv {
            Some(p) if p.is_dir() => Some(p.join(format!("{name}.csv"))),
            Some(p) => Some(p.to_path_buf()),
            None => None,
        };
        // Clips end at the image timestamps where the folder has them (their jitter needs one
        // window more of events read).
        let images = first.join("images").join("timestamps.txt");
        if clip.is_some() && images.is_file() {
            image_ts = Some(tes_events::dsec::read_timestamps(&images)?);
            opts.window_us += args.window_us;
        }
        if args.dsec_submission {
            let csv = opts.test_csv.clone().unwrap_or_else(|| first.join("test_timestamps.csv"));
            let rows = tes_events::dsec::read_test_csv(&csv)
                .with_context(|| format!("--dsec-submission needs the sequence's test csv (--test-csv, or {})", first.join("test_timestamps.csv").display()))?;
            let mut set = tes_events::submission::TestSet::new();
            set.insert(name.clone(), rows);
            tests = Some((name, set));
        }
    }
    let src = tes_events::open::open(&paths, &opts).map_err(|e| match tes_events::open::input_kind(&paths) {
        // Not an event input: say the voxel-grid forms too.
        None => anyhow!("--events {}: expected a .npy / .safetensors voxel sequence, or {}", args.events, tes_events::open::ACCEPTED),
        Some(_) => e.into(),
    })?;
    let s = src.sensor_size();
    if let Some(want) = grid.sensor.filter(|&w| w != s) {
        bail!("the events are {}x{}, the model takes {}x{} (sensor size of the package)", s.height, s.width, want.height, want.width);
    }
    if s.height == 0 || s.width == 0 {
        bail!("{}: these event files carry no frame size; give one (the package's, or --size)", first.display());
    }
    let gridder = tes_events::Gridder::new(grid.representation, grid.bins, s.height, s.width)?;
    Ok((Source::Events { src, gridder, sensor: s, outside_grid: 0, clip, image_ts, pending: VecDeque::new() }, tests))
}

/// A voxel-grid sequence: `.npy` [T, 2, B, H, W] or `.safetensors` (`voxel_left`, `voxel_right`),
/// read frame by frame; its grids must be the model's (sensor or padded size).
fn voxel_source(path: &Path, grid: &GridSpec) -> Result<Source> {
    let seq = tes_events::sequence::VoxelSequence::open(path)?;
    let (b, h, w) = seq.grid_shape();
    let bins = grid.bins;
    if b != bins {
        bail!("{}: the voxel grids have {b} time bins, the model takes {bins}", path.display());
    }
    let sizes: Vec<SensorSize> = grid.sensor.into_iter().chain(grid.padded).collect();
    if !sizes.is_empty() && !sizes.iter().any(|s| (s.height, s.width) == (h, w)) {
        let expected: Vec<String> = sizes.iter().map(|s| format!("[{bins}, {}, {}]", s.height, s.width)).collect();
        bail!("{}: voxel grids of {h}x{w}, expected shape {} (sensor, padded)", path.display(), expected.join(" or "));
    }
    Ok(Source::Voxels(seq))
}

/// A `.npy` (format 1.0) of a little-endian f32 array.
pub fn write_npy(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    let bytes = tes_events::npy::npy_bytes("<f4", false, shape, &tes_events::npy::f32_le_bytes(data));
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Turbo-like colour ramp (polynomial fit of Google's Turbo), `x` in [0, 1].
pub(crate) fn turbo(x: f32) -> [u8; 3] {
    let x = x.clamp(0.0, 1.0) as f64;
    let r = 0.13572138 + x * (4.61539260 + x * (-42.66032258 + x * (132.13108234 + x * (-152.94239396 + x * 59.28637943))));
    let g = 0.09140261 + x * (2.19418839 + x * (4.84296658 + x * (-14.18503333 + x * (4.27729857 + x * 2.82956604))));
    let b = 0.10667330 + x * (12.64194608 + x * (-60.58204836 + x * (110.36276771 + x * (-89.90310912 + x * 27.34824973))));
    let c = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    [c(r), c(g), c(b)]
}

fn write_color_png(path: &Path, disp: &ndarray::Array2<f32>, max_disp: f32) -> Result<()> {
    let (h, w) = disp.dim();
    let mut rgb = Vec::with_capacity(h * w * 3);
    for &d in disp.iter() {
        rgb.extend_from_slice(&if d.is_finite() { turbo(d / max_disp) } else { [0, 0, 0] });
    }
    Ok(tes_events::png_io::write_rgb_png(path, h, w, &rgb)?)
}

pub use tes_staging::Staging;

pub fn model_options(mode: Mode, threads: usize, ort_lib: &Option<PathBuf>) -> ModelOptions {
    ModelOptions { mode, intra_threads: threads.max(1), ort_library: ort_lib.clone(), ..Default::default() }
}

fn step(stream: &mut Stream, f: &Frame) -> Result<ndarray::Array2<f32>> {
    let (l, r): (ArrayViewD<f32>, ArrayViewD<f32>) = (f.left.view(), f.right.view());
    Ok(match f.t_us {
        Some(t) => stream.step_at(t, l, r)?,
        None => stream.step(l, r)?,
    })
}

/// The sequences of a DSEC test-set folder (a folder of sequence folders, each with
/// `events/left/rectify_map.h5`), sorted by name; `None` for anything else (a sequence folder
/// itself included).
pub fn dsec_test_set(p: &Path) -> Option<Vec<PathBuf>> {
    if !p.is_dir() || p.join("events").exists() {
        return None;
    }
    let mut seqs: Vec<PathBuf> = std::fs::read_dir(p)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|d| d.join("events").join("left").join("rectify_map.h5").is_file())
        .collect();
    seqs.sort();
    (!seqs.is_empty()).then_some(seqs)
}

/// One source through one stream: PNGs (and colour, npy) and `frames.txt` into `dir`, the test
/// rows into `submission`. Returns the number of outputs.
#[allow(clippy::too_many_arguments)] // one call site; a struct would only rename the arguments
fn run_source(
    args: &RunArgs,
    model: &Model,
    source: &mut Source,
    staging: &Staging,
    dir: &Path,
    mut submission: Option<(&mut tes_events::submission::SubmissionWriter, &str)>,
    bar: &indicatif::ProgressBar,
    resets: &mut u64,
) -> Result<usize> {
    for sub in ["disparity"].into_iter().chain(args.color.then_some("color")).chain(args.npy.then_some("npy")) {
        let _hold = staging.hold();
        std::fs::create_dir_all(dir.join(sub))?;
    }
    let max_disp = model.config().get("max_disp").and_then(|v| v.as_f64()).unwrap_or(192.0) as f32;
    let mut stream = model.try_stream()?;
    let mut timestamps = String::new();
    let mut names = std::collections::HashSet::new();
    let mut i = 0usize;
    while let Some(frame) = source.next().with_context(|| format!("reading frame {i}"))? {
        if frame.reset {
            stream.reset();
        }
        let disp = step(&mut stream, &frame).with_context(|| format!("frame {i}"))?;
        if !frame.output {
            continue;
        }
        // No write lands in the staging folder once an interrupt has removed it.
        let _hold = staging.hold();
        let (h, w) = disp.dim();
        let values = disp.as_slice().ok_or_else(|| anyhow!("frame {i}: disparity not in standard layout"))?;
        // DSEC frames keep the dataset's name (their ground truth's), others their index.
        let file = frame.name.clone().unwrap_or_else(|| format!("{i:06}"));
        tes_events::png_io::write_u16_png(
            &dir.join("disparity").join(format!("{file}.png")),
            h,
            w,
            &tes_events::png_io::disparity_to_u16(values),
        )?;
        if args.color {
            write_color_png(&dir.join("color").join(format!("{file}.png")), &disp, max_disp)?;
        }
        if args.npy {
            write_npy(&dir.join("npy").join(format!("{file}.npy")), &[h, w], values)?;
        }
        if let (Some((sub, name)), Some(fi)) = (submission.as_mut(), frame.file_index) {
            sub.write(name, fi, values, h, w)?;
        }
        // After the submission's own check (which names the sequence): a name twice (a test csv
        // with a file_index twice) would overwrite a frame.
        if !names.insert(file.clone()) {
            bail!("frame {i}: a second frame named {file} (a file index twice in the test csv?)");
        }
        // `index [t_end_us [name]]`: the name only where it is not the index (`tes eval` reads it).
        timestamps.push_str(&match (frame.t_us, &frame.name) {
            (Some(t), Some(n)) => format!("{i} {t} {n}\n"),
            (Some(t), None) => format!("{i} {t}\n"),
            (None, _) => format!("{i}\n"),
        });
        i += 1;
        bar.inc(1);
    }
    if i == 0 {
        bail!("the input has no frames (for events: no window where both cameras have data)");
    }
    {
        let _hold = staging.hold();
        std::fs::write(dir.join("frames.txt"), timestamps)?;
    }
    *resets += stream.resets();
    Ok(i)
}

pub fn run(args: RunArgs) -> Result<()> {
    if let Some(sub) = &args.dsec_submission {
        // Both are staged as `.{name}.partial-{pid}` beside themselves: one path for both would clash.
        if sub == &args.out {
            bail!("--dsec-submission and --out must be different folders");
        }
        if sub.exists() {
            bail!("{} already exists; choose another --dsec-submission or remove it", sub.display());
        }
    }
    let (backend, ort_lib) = choose_backend(args.backend, args.ort_lib.as_deref())?;
    // The package and the input are checked before the (slow) compile.
    let loading = || format!("loading {}", args.package.display());
    let pkg = tes_model::Package::load(&args.package).with_context(loading)?;
    let spec = tes_model::check_runnable(&pkg).with_context(loading)?;
    let size = spec.input;
    let grid = GridSpec {
        sensor: Some(SensorSize { height: size.height as usize, width: size.width as usize }),
        bins: spec.bins,
        representation: representation_of(&pkg.manifest.config).with_context(|| format!("package {}", args.package.display()))?,
        padded: Some(SensorSize { height: size.padded_height as usize, width: size.padded_width as usize }),
    };
    // A DSEC test-set folder: every sequence in turn, each from a zero state, outputs under
    // `DIR/<sequence>/`, one submission of all of them.
    let test_set = if args.events_right.is_none() { dsec_test_set(Path::new(&args.events)) } else { None };
    if test_set.is_some() && args.test_csv.as_ref().is_some_and(|p| !p.is_dir()) {
        bail!("--events is a folder of DSEC sequences: --test-csv must be the folder of <sequence>.csv files");
    }
    let paths: Vec<(String, Option<String>)> = match &test_set {
        None => vec![(args.events.clone(), None)],
        Some(seqs) => seqs
            .iter()
            .map(|p| {
                let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                (p.to_string_lossy().into_owned(), Some(name))
            })
            .collect(),
    };
    let mut sources = Vec::new();
    let mut all_tests = tes_events::submission::TestSet::new();
    for (events, name) in &paths {
        let input = Input { events, ..args.input() };
        let opened = open_source(&input, &grid);
        let (source, tests) = match name {
            Some(n) => opened.with_context(|| format!("sequence {n}"))?,
            None => opened?,
        };
        let seq = tests.as_ref().map(|(n, _)| n.clone());
        if let Some((_, set)) = tests {
            all_tests.extend(set);
        }
        sources.push((source, name.clone(), seq));
    }
    let staging = Staging::new(&args.out)?;
    let model = Model::from_package(&pkg, backend, &model_options(args.mode, args.threads, &ort_lib)).with_context(loading)?;
    let mut submission = match (&args.dsec_submission, all_tests.is_empty()) {
        (Some(p), false) => Some(tes_events::submission::SubmissionWriter::create(p)?),
        _ => None,
    };
    let total: Option<usize> = sources.iter().map(|(s, _, _)| s.len()).sum();
    let bar = match total {
        Some(n) => indicatif::ProgressBar::new(n as u64),
        None => indicatif::ProgressBar::new_spinner(),
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} {bar:40} {pos}/{len} frames {per_sec} eta {eta} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let (mut frames, mut resets) = (0usize, 0u64);
    let mut drops = Vec::new();
    for (source, name, seq) in &mut sources {
        let dir = match name {
            Some(n) => staging.dir().join(n),
            None => staging.dir().to_path_buf(),
        };
        let sub = match (submission.as_mut(), seq.as_deref()) {
            (Some(w), Some(s)) => Some((w, s)),
            _ => None,
        };
        let ran = run_source(&args, &model, source, &staging, &dir, sub, &bar, &mut resets);
        frames += match name {
            Some(n) => ran.with_context(|| format!("sequence {n}"))?,
            None => ran?,
        };
        if let Some(line) = source.drops_summary() {
            drops.push(match name {
                Some(n) => format!("{n}: {line}"),
                None => line,
            });
        }
    }
    bar.finish_and_clear();
    // The submission is checked before `out` appears, so a failed check leaves neither.
    let report = match submission {
        Some(sub) => Some(sub.finish(&all_tests)?),
        None => None,
    };
    if let Err(e) = staging.commit() {
        if let (Some(_), Some(p)) = (&report, &args.dsec_submission) {
            let _ = std::fs::remove_dir_all(p);
        }
        return Err(e.into());
    }
    let of = if test_set.is_some() { format!(" of {} sequence(s)", sources.len()) } else { String::new() };
    eprintln!(
        "wrote {frames} frames{of} to {} ({} {}, {} reset(s))",
        args.out.display(),
        model.backend().name(),
        model.mode().name(),
        resets
    );
    for line in drops {
        eprintln!("{line}");
    }
    if let Some(report) = report {
        eprintln!(
            "DSEC submission {}: {} sequence(s), {} files, checker passed",
            args.dsec_submission.as_ref().expect("given").display(),
            report.sequences,
            report.files
        );
    }
    Ok(())
}
