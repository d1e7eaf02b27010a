//! `tes voxelize`: the voxel grids `tes run` would feed a model, written as the voxel sequence
//! `tes run` reads (`.npy` `[T, 2, B, H, W]`, or `.safetensors` with `voxel_left`, `voxel_right`
//! `[T, B, H, W]` and `t_us` `[T]`). Frames are streamed to disk (a DSEC sequence does not fit
//! in memory), into a temporary sibling renamed to `--out` at the end.

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use tes_events::{Representation, SensorSize};

use super::protocol::{representation_of, Protocol};
use super::run::{open_source, GridSpec, Input, Staging};

#[derive(Args, Debug)]
pub struct VoxelizeArgs {
    /// Events, as `tes run --events` takes them: a DSEC sequence folder, an MVSEC `*_data.hdf5`,
    /// an `.npz` event pair, or two AEDAT4 (or per-camera `.npy` / `.npz`) files (`L,R`)
    #[arg(long)]
    pub events: String,
    /// Right camera's file (with `--events` the left one)
    #[arg(long)]
    pub events_right: Option<PathBuf>,
    /// Output: `.npy` ([T, 2, B, H, W] float32) or `.safetensors` (voxel_left, voxel_right, t_us)
    #[arg(long)]
    pub out: PathBuf,
    /// Take bins, representation and frame size from this model package (what `tes run` would feed it)
    #[arg(long, conflicts_with_all = ["bins", "representation", "size"], required_unless_present = "bins")]
    pub package: Option<PathBuf>,
    /// Time bins of the voxel grid (without --package)
    #[arg(long)]
    pub bins: Option<usize>,
    /// Voxel grid: `tes` (the TES grid) or `dsec-official` (the authors' DSEC preprocessing)
    #[arg(long, requires = "bins")]
    pub representation: Option<String>,
    /// Frame size HxW for event files that carry none (per-camera `.npy` / `.npz`; without --package)
    #[arg(long)]
    pub size: Option<String>,
    /// DSEC test csv (`# timestamp_us, file_index`): windows end at its timestamps
    #[arg(long)]
    pub test_csv: Option<PathBuf>,
    /// Window length, microseconds
    #[arg(long, default_value_t = 50_000)]
    pub window_us: i64,
}

fn parse_size(s: &str) -> Result<SensorSize> {
    let (h, w) = s.split_once(['x', 'X']).ok_or_else(|| anyhow!("--size {s}: expected HxW, e.g. 480x640"))?;
    let (height, width) = (h.trim().parse::<usize>(), w.trim().parse::<usize>());
    match (height, width) {
        (Ok(height), Ok(width)) if height > 0 && width > 0 => Ok(SensorSize { height, width }),
        _ => bail!("--size {s}: expected HxW with positive integers, e.g. 480x640"),
    }
}

/// The grid a package's model takes: its sensor size, the bins of `voxel_left`, its representation.
fn package_grid(dir: &Path) -> Result<GridSpec> {
    let loading = || format!("loading {}", dir.display());
    let pkg = tes_model::Package::load(dir).with_context(loading)?;
    let spec = tes_model::check_runnable(&pkg).with_context(loading)?;
    Ok(GridSpec {
        sensor: Some(SensorSize { height: spec.input.height as usize, width: spec.input.width as usize }),
        bins: spec.bins,
        representation: representation_of(&pkg.manifest.config).with_context(|| format!("package {}", dir.display()))?,
        padded: None,
    })
}

/// Room for the `.npy` header, rewritten once the frame count is known.
const NPY_HEADER: usize = 256;
/// Room for the safetensors JSON header (three tensors), space-padded.
const ST_HEADER: usize = 1024;

fn npy_header(shape: &[usize]) -> Result<Vec<u8>> {
    tes_events::npy::header_bytes("<f4", false, shape, Some(NPY_HEADER)).ok_or_else(|| anyhow!("shape {shape:?}: too long for the .npy header"))
}

fn st_header(t: usize, frame: &[usize]) -> Result<Vec<u8>> {
    let per: usize = frame.iter().product::<usize>() * 4 * t;
    let shape = |lead: usize| std::iter::once(lead).chain(frame.iter().copied()).collect::<Vec<_>>();
    let json = serde_json::json!({
        "voxel_left": {"dtype": "F32", "shape": shape(t), "data_offsets": [0, per]},
        "voxel_right": {"dtype": "F32", "shape": shape(t), "data_offsets": [per, 2 * per]},
        "t_us": {"dtype": "I64", "shape": [t], "data_offsets": [2 * per, 2 * per + 8 * t]},
    })
    .to_string();
    if json.len() > ST_HEADER {
        bail!("safetensors header too long");
    }
    let mut b = (ST_HEADER as u64).to_le_bytes().to_vec();
    b.extend_from_slice(json.as_bytes());
    b.resize(8 + ST_HEADER, b' ');
    Ok(b)
}

fn write_f32s(w: &mut impl Write, data: &[f32]) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(data.len() * 4);
    for v in data {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    w.write_all(&buf)
}

pub fn run(args: VoxelizeArgs) -> Result<()> {
    let safetensors = match args.out.extension().map(|e| e.to_string_lossy().to_lowercase()).as_deref() {
        Some("npy") => false,
        Some("safetensors") => true,
        _ => bail!("--out {}: expected a .npy or .safetensors file", args.out.display()),
    };
    if args.out.exists() {
        bail!("{} already exists; choose another --out or remove it", args.out.display());
    }
    let grid = match (&args.package, args.bins) {
        (Some(p), _) => package_grid(p)?,
        (None, Some(bins)) => GridSpec {
            sensor: args.size.as_deref().map(parse_size).transpose()?,
            bins,
            representation: args.representation.as_deref().map_or(Ok(Representation::Tes), str::parse)?,
            padded: None,
        },
        (None, None) => bail!("give --package PKG or --bins B"),
    };
    let first = args.events.split_once(',').map_or(args.events.as_str(), |(l, _)| l);
    if matches!(Path::new(first).extension().map(|e| e.to_string_lossy().to_lowercase()).as_deref(), Some("safetensors"))
        || (args.events_right.is_none() && !args.events.contains(',') && first.to_lowercase().ends_with(".npy"))
    {
        bail!("--events {first}: already a voxel sequence; voxelize takes events");
    }
    let input = Input {
        events: &args.events,
        events_right: args.events_right.as_deref(),
        test_csv: args.test_csv.as_deref(),
        window_us: args.window_us,
        protocol: Protocol::Stream,
        dsec_submission: false,
    };
    let (mut source, _) = open_source(&input, &grid)?;

    // Both files live in a staging folder beside `--out` until the main one is complete: an
    // error or an interrupt leaves nothing (tes-staging).
    let staging = Staging::new(&args.out)?;
    let (main, right_tmp) = (staging.dir().join("grids"), staging.dir().join("right"));
    let mut out = BufWriter::new(File::create(&main).with_context(|| format!("creating {}", main.display()))?);
    let mut right = if safetensors { Some(BufWriter::new(File::create(&right_tmp)?)) } else { None };
    out.write_all(&vec![0u8; if safetensors { 8 + ST_HEADER } else { NPY_HEADER }])?;

    let bar = match source.len() {
        Some(n) => indicatif::ProgressBar::new(n as u64),
        None => indicatif::ProgressBar::new_spinner(),
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} {bar:40} {pos}/{len} windows {per_sec} eta {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let (mut t_us, mut frame_shape) = (Vec::new(), None);
    while let Some(f) = source.next().with_context(|| format!("reading window {}", t_us.len()))? {
        let _hold = staging.hold();
        let l = f.left.as_standard_layout();
        let r = f.right.as_standard_layout();
        frame_shape.get_or_insert_with(|| l.shape().to_vec());
        write_f32s(&mut out, l.as_slice().expect("standard layout"))?;
        match right.as_mut() {
            Some(rw) => write_f32s(rw, r.as_slice().expect("standard layout"))?,
            None => write_f32s(&mut out, r.as_slice().expect("standard layout"))?,
        }
        t_us.push(f.t_us.ok_or_else(|| anyhow!("an event window without an end time"))?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let Some(frame) = frame_shape else {
        bail!("the input has no windows (no time where both cameras have data)");
    };
    let t = t_us.len();
    let hold = staging.hold();
    let file = if let Some(rw) = right {
        drop(rw.into_inner().map_err(|e| e.into_error())?); // flushed and closed
        std::io::copy(&mut File::open(&right_tmp)?, &mut out)?;
        for v in &t_us {
            out.write_all(&v.to_le_bytes())?;
        }
        let mut f = out.into_inner().map_err(|e| e.into_error())?;
        f.seek(SeekFrom::Start(0))?;
        f.write_all(&st_header(t, &frame)?)?;
        f
    } else {
        let mut f = out.into_inner().map_err(|e| e.into_error())?;
        f.seek(SeekFrom::Start(0))?;
        let shape: Vec<usize> = [t, 2].into_iter().chain(frame.iter().copied()).collect();
        f.write_all(&npy_header(&shape)?)?;
        f
    };
    file.sync_all()?;
    drop(file);
    drop(hold);
    staging.commit_file("grids")?;
    eprintln!("wrote {t} window(s) of {frame:?} grids per camera ({}) to {}", grid.representation, args.out.display());
    if let Some(line) = source.drops_summary() {
        eprintln!("{line}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn headers_have_their_reserved_sizes() {
        let h = npy_header(&[123456, 2, 15, 480, 640]).unwrap();
        assert_eq!(h.len(), NPY_HEADER);
        assert_eq!(h.len() % 64, 0);
        assert!(std::str::from_utf8(&h[10..]).unwrap().contains("(123456, 2, 15, 480, 640)"));
        let s = st_header(99999, &[15, 480, 640]).unwrap();
        assert_eq!(s.len(), 8 + ST_HEADER);
        assert_eq!(u64::from_le_bytes(s[..8].try_into().unwrap()), ST_HEADER as u64);
        assert!(parse_size("480x640").is_ok() && parse_size("0x4").is_err() && parse_size("48").is_err());
    }
}
