//! Benchmark of the five tes kernels at the MVSEC and DSEC state shapes, against the machine's
//! memory bandwidth (a copy loop, measured in the same run) and against the same operator lowered
//! to standard ONNX ops (`--ops standard`, `export/tes_export/ops.py`) run in ONNX Runtime.
//! The warps run twice: on smooth flows like the network's and on random ones (worst case).
//!
//! ```text
//! python -m tes_export.op_vectors --out target/op-bench --bench     # the graphs (once)
//! ORT_DYLIB_PATH=... cargo bench -p tes-ops-ort --bench ops          # TES_BENCH_GRAPHS=DIR overrides
//! ```
//! `TES_BENCH_OPS=spatial_warp,entropy` runs only those operators.
//! Prints one markdown table (the one in docs/custom-ops.md). Times are medians.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use ort::environment::Environment;
use ort::session::Session;
use ort::value::{TensorRef, ValueType};
use rayon::prelude::*;

const CONFIGS: [&str; 2] = ["mvsec", "dsec"];
const OPS: [&str; 5] = ["spatial_warp", "cost_volume_warp", "entropy", "entropy_fusion", "disparity_regression"];

fn median(mut f: impl FnMut(), budget: Duration, min_runs: usize) -> Duration {
    f(); // warm-up: page faults, caches, lazy ORT allocations
    let mut times = Vec::new();
    let start = Instant::now();
    while times.len() < min_runs || (start.elapsed() < budget && times.len() < 200) {
        let t = Instant::now();
        f();
        times.push(t.elapsed());
    }
    times.sort();
    times[times.len() / 2]
}

/// A parallel `copy_from_slice` over 256 MiB, far beyond any cache: the machine's memory
/// bandwidth, measured right before each kernel (the VM's bandwidth drifts within a run).
struct CopyLoop {
    src: Vec<f32>,
    dst: Vec<f32>,
}

impl CopyLoop {
    fn new() -> CopyLoop {
        let n = 64 << 20; // f32 elements: 256 MiB per buffer
        CopyLoop { src: (0..n).map(|i| i as f32).collect(), dst: vec![0.0f32; n] }
    }

    /// Bytes per second, read + write counted.
    fn bandwidth(&mut self) -> f64 {
        let n = self.src.len();
        let chunk = n / (4 * rayon::current_num_threads());
        let t = median(
            || {
                self.dst.par_chunks_mut(chunk).zip(self.src.par_chunks(chunk)).for_each(|(d, s)| d.copy_from_slice(s));
                std::hint::black_box(&self.dst);
            },
            Duration::from_millis(600),
            5,
        );
        (2 * n * 4) as f64 / t.as_secs_f64()
    }
}

struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// How the warps' flows are made up.
#[derive(Clone, Copy, PartialEq)]
enum Flow {
    /// Like the network's stereoscopic flow: smooth, within about ±1.5 px of this grid (the
    /// shipped model's flows on its golden clip are within [-0.5, 0.9] at 1/4 resolution),
    /// crossing integers all over, so that the taps' rows and columns vary inside a group.
    Smooth,
    /// Independent per pixel, uniform in [-3, 3] px: the worst case (every read a gather).
    Random,
}

/// Inputs like the network's: features/costs ~ [-1, 1], logits ~ [-5, 5], weights in [0, 1],
/// flows `[N, k, H, W]` (shape `shape`) as `flow` says.
fn input_data(name: &str, shape: &[usize], flow: Flow, rng: &mut Lcg) -> Vec<f32> {
    let len = shape.iter().product();
    if matches!(name, "flow" | "sf") && flow == Flow::Smooth {
        let (h, w) = (shape[2], shape[3]);
        return (0..len)
            .map(|i| {
                let (k, y, x) = ((i / (h * w)) as f32, ((i / w) % h) as f32, (i % w) as f32);
                0.9 * (0.07 * x + 0.05 * y + k).sin() + 0.5 * (0.11 * y - 0.03 * x + 2.0 * k).cos() + 0.1 * (rng.next() - 0.5)
            })
            .collect();
    }
    let scale = match name {
        "flow" | "sf" => 6.0,
        "logits" => 10.0,
        _ => 2.0,
    };
    let shift = if name == "w" { 0.0 } else { 0.5 };
    (0..len).map(|_| (rng.next() - shift) * scale).collect()
}

fn shape_of(t: &ValueType) -> Vec<usize> {
    match t {
        ValueType::Tensor { shape, .. } => shape.iter().map(|&d| d as usize).collect(),
        other => panic!("not a tensor input: {other}"),
    }
}

fn run_kernel(op: &str, inputs: &[(Vec<usize>, Vec<f32>)], out: &mut [f32]) {
    let s = |i: usize| &inputs[i].1[..];
    let r = match op {
        "spatial_warp" => tes_kernels::spatial_warp(s(0), inputs[0].0[..].try_into().unwrap(), s(1), out),
        "cost_volume_warp" => tes_kernels::cost_volume_warp(s(0), inputs[0].0[..].try_into().unwrap(), s(1), out),
        "entropy" => tes_kernels::entropy(s(0), inputs[0].0[..].try_into().unwrap(), out),
        "entropy_fusion" => tes_kernels::entropy_fusion(s(0), s(1), inputs[0].0[..].try_into().unwrap(), s(2), out),
        "disparity_regression" => tes_kernels::disparity_regression(s(0), inputs[0].0[..].try_into().unwrap(), out),
        _ => unreachable!(),
    };
    r.expect("kernel");
}

fn ort_run(session: &mut Session, names: &[String], inputs: &[(Vec<usize>, Vec<f32>)]) -> Vec<f32> {
    let values: Vec<_> = names
        .iter()
        .zip(inputs)
        .map(|(n, (shape, data))| (n.clone(), TensorRef::from_array_view((shape.clone(), &data[..])).unwrap()))
        .collect();
    let out = session.run(values).expect("ORT run");
    out[0].try_extract_tensor::<f32>().unwrap().1.to_vec()
}

fn main() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let graphs = std::env::var_os("TES_BENCH_GRAPHS").map(PathBuf::from).unwrap_or(root.join("target/op-bench/bench"));
    assert!(
        graphs.join("mvsec_entropy_standard.onnx").exists(),
        "{} has no benchmark graphs: run `python -m tes_export.op_vectors --out target/op-bench --bench` (in export/) or set TES_BENCH_GRAPHS",
        graphs.display()
    );
    let lib = std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from).unwrap_or(
        root.join(".venv/lib/python3.11/site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1"),
    );
    let env: Environment = ort::init_from(&lib).expect("ONNX Runtime library (ORT_DYLIB_PATH)").build().expect("environment");
    let threads = rayon::current_num_threads();
    let mut copy = CopyLoop::new();
    println!("threads: {threads} (rayon and ORT intra-op)");
    println!("copy GB/s: a parallel copy of 256 MiB (read + write), measured right before the kernel\n");
    println!("| config | op | flow | shape | MB moved | kernel ms | kernel GB/s | copy GB/s | % of copy | ORT tes-node ms | ORT standard ms | standard / kernel |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut rng = Lcg(1);
    let only = std::env::var("TES_BENCH_OPS").ok();
    for config in CONFIGS {
        for op in OPS {
            if only.as_ref().is_some_and(|o| !o.split(',').any(|x| x == op)) {
                continue;
            }
            let mut standard = Session::builder(&env)
                .unwrap()
                .with_intra_threads(threads)
                .map_err(ort::Error::<()>::from)
                .unwrap()
                .commit_from_file(graphs.join(format!("{config}_{op}_standard.onnx")))
                .unwrap();
            let tes_builder =
                Session::builder(&env).unwrap().with_intra_threads(threads).map_err(ort::Error::<()>::from).unwrap();
            let mut tes = tes_ops_ort::commit_with_operators(tes_builder, |b| {
                b.commit_from_file(graphs.join(format!("{config}_{op}_tes.onnx")))
            })
            .unwrap();
            let names: Vec<String> = standard.inputs().iter().map(|i| i.name().to_string()).collect();
            let warp = op.ends_with("warp");
            for flow in [Flow::Smooth, Flow::Random] {
            if !warp && flow == Flow::Random {
                continue;
            }
            let inputs: Vec<(Vec<usize>, Vec<f32>)> = standard
                .inputs()
                .iter()
                .map(|i| {
                    let shape = shape_of(i.dtype());
                    let data = input_data(i.name(), &shape, flow, &mut rng);
                    (shape, data)
                })
                .collect();
            let out_len = match op {
                "entropy" => inputs[0].0.iter().product::<usize>() / inputs[0].0[2],
                // [N, 4h, 4w] from [N, 1, d, h, w]
                "disparity_regression" => 16 * inputs[0].0.iter().product::<usize>() / inputs[0].0[2],
                _ => inputs[0].1.len(),
            };
            let mut out = vec![0.0f32; out_len];
            let budget = Duration::from_secs(2);
            let bw = copy.bandwidth();
            let t_kernel = median(|| run_kernel(op, &inputs, &mut out), budget, 5);
            let t_tes = median(|| drop(std::hint::black_box(ort_run(&mut tes, &names, &inputs))), budget, 3);
            let t_std = median(|| drop(std::hint::black_box(ort_run(&mut standard, &names, &inputs))), budget, 3);
            // The two must compute the same thing.
            let std_out = ort_run(&mut standard, &names, &inputs);
            let max_diff = out.iter().zip(&std_out).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(max_diff < 1e-3, "{config} {op}: kernel and standard lowering differ by {max_diff}");
            let bytes = (inputs.iter().map(|(_, d)| d.len()).sum::<usize>() + out_len) * 4;
            let gbs = bytes as f64 / t_kernel.as_secs_f64();
            println!(
                "| {config} | {op} | {} | {:?} | {:.1} | {:.3} | {:.2} | {:.2} | {:.0} % | {:.3} | {:.3} | {:.1}x |",
                match (warp, flow) {
                    (false, _) => "-",
                    (true, Flow::Smooth) => "smooth",
                    (true, Flow::Random) => "random",
                },
                inputs[0].0,
                bytes as f64 / 1e6,
                t_kernel.as_secs_f64() * 1e3,
                gbs / 1e9,
                bw / 1e9,
                100.0 * gbs / bw,
                t_tes.as_secs_f64() * 1e3,
                t_std.as_secs_f64() * 1e3,
                t_std.as_secs_f64() / t_kernel.as_secs_f64()
            );
            }
        }
    }
}
