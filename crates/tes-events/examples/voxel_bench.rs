//! Voxel-grid throughput on one core, driven by tests/bench_voxel.py (which times the numpy
//! implementation on the same events in the same run).
//!
//! `voxel_bench PREFIX T0 T1 BINS H W REPS OUT`: events from `PREFIX_{x.f32,y.f32,t.i64,p.i8}`
//! (raw little-endian), `REPS` timed repetitions; prints one JSON line and writes the last grid
//! to `OUT` (raw f32) for the equality check.

use std::time::Instant;

/// CPU time of this thread in seconds (Linux schedstat), so a loaded machine's waiting time is
/// not counted; `None` elsewhere.
fn thread_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    Some(s.split_whitespace().next()?.parse::<f64>().ok()? * 1e-9)
}

fn read<T>(path: &str, size: usize, f: impl Fn(&[u8]) -> T) -> Result<Vec<T>, String> {
    let b = std::fs::read(path).map_err(|e| format!("{path}: {e}"))?;
    if b.len() % size != 0 {
        return Err(format!("{path}: size {} is not a multiple of {size}", b.len()));
    }
    Ok(b.chunks_exact(size).map(f).collect())
}

fn run() -> Result<(), String> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    if a.len() != 8 {
        return Err("usage: voxel_bench PREFIX T0 T1 BINS H W REPS OUT".into());
    }
    let n = |s: &str| s.parse::<i64>().map_err(|_| format!("not a number: {s}"));
    let (t0, t1) = (n(&a[1])?, n(&a[2])?);
    let (bins, h, w, reps) = (n(&a[3])? as usize, n(&a[4])? as usize, n(&a[5])? as usize, n(&a[6])?.max(1) as usize);
    let p = &a[0];
    let x = read(&format!("{p}_x.f32"), 4, |c| f32::from_le_bytes(c.try_into().unwrap_or([0; 4])))?;
    let y = read(&format!("{p}_y.f32"), 4, |c| f32::from_le_bytes(c.try_into().unwrap_or([0; 4])))?;
    let t = read(&format!("{p}_t.i64"), 8, |c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])))?;
    let pol = read(&format!("{p}_p.i8"), 1, |c| c[0] as i8)?;
    let ev = tes_events::Events::from_arrays(x, y, t, pol).map_err(|e| e.to_string())?;
    let mut g = tes_events::VoxelGridder::new(bins, h, w).map_err(|e| e.to_string())?;
    let mut out = vec![0f32; bins * h * w];
    let mut times = Vec::new();
    let mut cpu = Vec::new();
    for _ in 0..reps {
        let c = thread_cpu_s();
        let s = Instant::now();
        g.grid_into(&ev, t0, t1, &mut out).map_err(|e| e.to_string())?;
        times.push(s.elapsed().as_secs_f64());
        if let (Some(a), Some(b)) = (c, thread_cpu_s()) {
            cpu.push(b - a);
        }
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v.get(v.len() / 2).copied()
    };
    let median = med(&mut times).unwrap_or(f64::NAN);
    let best = times[0];
    let cpu_median = med(&mut cpu);
    let bytes: Vec<u8> = out.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&a[7], bytes).map_err(|e| format!("{}: {e}", a[7]))?;
    println!(
        "{{\"events\": {}, \"reps\": {reps}, \"best_s\": {best:.6}, \"median_s\": {median:.6}, \"events_per_s\": {:.1}, \"cpu_median_s\": {}}}",
        ev.len(),
        ev.len() as f64 / median,
        cpu_median.map_or("null".into(), |c| format!("{c:.6}"))
    );
    Ok(())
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
