//! Minimum wall time of each kernel at the MVSEC and DSEC state shapes, for quick comparisons
//! while tuning (`cargo run --release -p tes-kernels --example kernel_times`); the benchmark with
//! bandwidth and ONNX Runtime figures is `cargo bench -p tes-ops-ort --bench ops`.
use std::time::Instant;

fn data(len: usize, scale: f32, seed: &mut u64) -> Vec<f32> {
    (0..len)
        .map(|_| {
            *seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((*seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * scale
        })
        .collect()
}

fn min_ms(mut f: impl FnMut()) -> f64 {
    f();
    (0..30)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let only = std::env::args().nth(1);
    for (name, [c, d, h, w]) in [("mvsec", [12, 12, 66, 87]), ("dsec", [32, 48, 120, 162])] {
        let mut seed = 1;
        let feat = data(c * h * w, 2.0, &mut seed);
        let cost = data(c * d * h * w, 2.0, &mut seed);
        let cost2 = data(c * d * h * w, 2.0, &mut seed);
        let flow = data(4 * h * w, 6.0, &mut seed);
        let logits = data(d * h * w, 10.0, &mut seed);
        let wts = data(2 * h * w, 1.0, &mut seed);
        let mut out = vec![0.0; c * d * h * w];
        let run = |op: &str| only.as_deref().is_none_or(|o| o == op);
        if run("spatial_warp") {
            let t = min_ms(|| {
                tes_kernels::spatial_warp(
                    &feat,
                    [1, c, h, w],
                    &flow[..2 * h * w],
                    &mut out[..c * h * w],
                )
                .unwrap()
            });
            println!("{name} spatial_warp {t:.3} ms");
        }
        if run("cost_volume_warp") {
            let t = min_ms(|| {
                tes_kernels::cost_volume_warp(&cost, [1, c, d, h, w], &flow, &mut out).unwrap()
            });
            println!("{name} cost_volume_warp {t:.3} ms");
        }
        if run("entropy") {
            let t = min_ms(|| {
                tes_kernels::entropy(&logits, [1, 1, d, h, w], &mut out[..h * w]).unwrap()
            });
            println!("{name} entropy {t:.3} ms");
        }
        if run("entropy_fusion") {
            let t = min_ms(|| {
                tes_kernels::entropy_fusion(&cost, &cost2, [1, c, d, h, w], &wts, &mut out).unwrap()
            });
            println!("{name} entropy_fusion {t:.3} ms");
        }
    }
}
