//! Dump the windows a reader yields, for the Python conformance tests (tests/test_events_*.py).
//!
//! ```text
//! dump_windows SOURCE... [--bins B] [--out DIR]
//!   SOURCE: --dsec DIR [--test-csv FILE] [--no-rectify] [--dense PERIOD_US WARMUP] [--size H W]
//!         | --mvsec DATA.h5 GT.h5 [--frames START END]
//!         | --aedat4 LEFT RIGHT | --npz PAIR.npz [--size H W] | --cameras LEFT RIGHT --size H W
//! ```
//! One JSON line per window on stdout, then `{"drops": ...}`. With `--out`, each window's
//! events, voxel grids and ground truth are written as raw little-endian arrays:
//! `wNNNN_{left,right}_{x.f32,y.f32,t.i64,p.i8,voxel.f32}`, `wNNNN_gt.f32`.

use std::io::Write;
use std::path::{Path, PathBuf};

use tes_events::{dsec, memory, mvsec, Events, Schedule, SensorSize, VoxelGridder, WindowSource};

fn write_raw<T: Copy>(path: &Path, v: &[T], to_le: impl Fn(T) -> Vec<u8>) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(std::mem::size_of_val(v));
    for &x in v {
        buf.extend(to_le(x));
    }
    std::fs::write(path, buf)
}

fn dump_events(out: &Path, stem: &str, e: &Events) -> std::io::Result<()> {
    write_raw(&out.join(format!("{stem}_x.f32")), &e.x, |v: f32| v.to_le_bytes().to_vec())?;
    write_raw(&out.join(format!("{stem}_y.f32")), &e.y, |v: f32| v.to_le_bytes().to_vec())?;
    write_raw(&out.join(format!("{stem}_t.i64")), &e.t, |v: i64| v.to_le_bytes().to_vec())?;
    write_raw(&out.join(format!("{stem}_p.i8")), &e.p, |v: i8| v.to_le_bytes().to_vec())
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut i = 0;
    let mut bins = 5usize;
    let mut out: Option<PathBuf> = None;
    let mut source: Option<(String, Vec<String>)> = None;
    let mut test_csv = None;
    let mut rectify = true;
    let mut schedule = Schedule::Targets;
    let mut frames = None;
    let mut size: Option<SensorSize> = None;
    let num = |s: &str| s.parse::<i64>().map_err(|_| format!("not a number: {s}"));
    let arg = |i: usize| args.get(i).cloned().ok_or_else(|| "missing argument".to_string());
    while i < args.len() {
        match args[i].as_str() {
            "--dsec" | "--npz" => {
                source = Some((args[i].clone(), vec![arg(i + 1)?]));
                i += 2;
            }
            "--mvsec" | "--aedat4" | "--cameras" => {
                source = Some((args[i].clone(), vec![arg(i + 1)?, arg(i + 2)?]));
                i += 3;
            }
            "--bins" => {
                bins = num(&arg(i + 1)?)? as usize;
                i += 2;
            }
            "--out" => {
                out = Some(arg(i + 1)?.into());
                i += 2;
            }
            "--test-csv" => {
                test_csv = Some(PathBuf::from(arg(i + 1)?));
                i += 2;
            }
            "--no-rectify" => {
                rectify = false;
                i += 1;
            }
            "--dense" => {
                schedule = Schedule::Dense { period_us: num(&arg(i + 1)?)?, warmup: num(&arg(i + 2)?)? as usize };
                i += 3;
            }
            "--frames" => {
                frames = Some((num(&arg(i + 1)?)? as usize, num(&arg(i + 2)?)? as usize));
                i += 3;
            }
            "--size" => {
                size = Some(SensorSize { height: num(&arg(i + 1)?)? as usize, width: num(&arg(i + 2)?)? as usize });
                i += 3;
            }
            other => return Err(format!("unknown argument {other}")),
        }
    }
    let e = |e: tes_events::EventsError| e.to_string();
    let (kind, paths) = source.ok_or("no source given")?;
    let mut src: Box<dyn WindowSource> = match kind.as_str() {
        "--dsec" => Box::new(
            dsec::DsecSequence::open(
                Path::new(&paths[0]),
                &dsec::DsecOptions { test_csv, rectify, schedule, sensor: size.unwrap_or(dsec::DSEC_SIZE), ..Default::default() },
            )
            .map_err(e)?,
        ),
        "--mvsec" => Box::new(
            mvsec::MvsecSequence::open(
                Path::new(&paths[0]),
                Path::new(&paths[1]),
                &mvsec::MvsecOptions { frames, schedule, ..Default::default() },
            )
            .map_err(e)?,
        ),
        "--aedat4" => Box::new(tes_events::aedat4::Aedat4Pair::open(Path::new(&paths[0]), Path::new(&paths[1]), 50_000).map_err(e)?),
        "--npz" => Box::new(memory::open_pair_npz(Path::new(&paths[0]), size, 50_000).map_err(e)?),
        _ => Box::new(
            memory::open_camera_files(Path::new(&paths[0]), Path::new(&paths[1]), size.ok_or("--cameras needs --size")?, 50_000)
                .map_err(e)?,
        ),
    };
    let s = src.sensor_size();
    let mut gridder = VoxelGridder::new(bins, s.height, s.width).map_err(e)?;
    let stdout = std::io::stdout();
    let mut so = stdout.lock();
    while let Some(w) = src.next_window().map_err(e)? {
        let gt_valid = w.gt.as_ref().map(|g| g.valid_count());
        writeln!(
            so,
            "{{\"index\": {}, \"t0\": {}, \"t1\": {}, \"left\": {}, \"right\": {}, \"gt_valid\": {}, \"file_index\": {}, \"height\": {}, \"width\": {}}}",
            w.index,
            w.t_start_us,
            w.t_end_us,
            w.left.len(),
            w.right.len(),
            gt_valid.map_or("null".into(), |v| v.to_string()),
            w.file_index.map_or("null".into(), |v| v.to_string()),
            s.height,
            s.width
        )
        .map_err(|e| e.to_string())?;
        if let Some(out) = &out {
            std::fs::create_dir_all(out).map_err(|e| e.to_string())?;
            for (side, ev) in [("left", &w.left), ("right", &w.right)] {
                let stem = format!("w{:04}_{side}", w.index);
                dump_events(out, &stem, ev).map_err(|e| e.to_string())?;
                let (g, _) = gridder.grid(ev, w.t_start_us, w.t_end_us).map_err(e)?;
                write_raw(&out.join(format!("{stem}_voxel.f32")), &g.data, |v: f32| v.to_le_bytes().to_vec())
                    .map_err(|e| e.to_string())?;
            }
            if let Some(gt) = &w.gt {
                write_raw(&out.join(format!("w{:04}_gt.f32", w.index)), &gt.values, |v: f32| v.to_le_bytes().to_vec())
                    .map_err(|e| e.to_string())?;
            }
        }
    }
    let d = src.drops();
    writeln!(
        so,
        "{{\"drops\": {{\"outside_sensor\": {}, \"empty_left_windows\": {}, \"empty_right_windows\": {}}}}}",
        d.outside_sensor, d.empty_left_windows, d.empty_right_windows
    )
    .map_err(|e| e.to_string())
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
