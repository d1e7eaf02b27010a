//! The `tes` 3D convolution kernel alone at the networks' shapes, best of 30 calls (the
//! quickest time is the least disturbed by this VM's drift); docs/runtime.md quotes it. Where
//! the Winograd path applies, the direct kernel runs beside it, the two calls alternated.
//!
//! ```text
//! cargo run --release -p tes-kernels --example conv3d_probe
//! ```

use std::time::Instant;
use tes_kernels::{Conv3dGeometry, KernelError, conv3d, conv3d_direct};

type Conv = fn(&[f32], [usize; 5], &[f32], [usize; 5], &[f32], &Conv3dGeometry, &mut [f32]) -> Result<(), KernelError>;

fn main() {
    rayon::ThreadPoolBuilder::new().num_threads(std::env::var("PROBE_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(2)).build_global().unwrap();
    // (name, input, weights, stride, pad, transposed, dilation over H and W)
    for (name, xs, ws, s, p, t, dil) in [
        ("12->12", [1usize, 12, 12, 66, 87], [12usize, 12, 3, 3, 3], 1usize, 1usize, false, 1usize),
        ("24->12", [1, 24, 12, 66, 87], [12, 24, 3, 3, 3], 1, 1, false, 1),
        ("12->1 classifier", [1, 12, 12, 66, 87], [1, 12, 3, 3, 3], 1, 1, false, 1),
        ("7^3 s3", [1, 12, 12, 66, 87], [24, 12, 7, 7, 7], 3, 2, false, 1),
        ("T 7^3 s3", [1, 24, 4, 22, 29], [24, 12, 7, 7, 7], 3, 2, true, 1),
        ("32->32", [1, 32, 48, 30, 40], [32, 32, 3, 3, 3], 1, 1, false, 1),
        // The authors' DSEC hourglasses (a crop): stride 2 over 3 taps, and transposed.
        ("3^3 s2 32->64", [1, 32, 24, 60, 80], [64, 32, 3, 3, 3], 2, 1, false, 1),
        ("T 3^3 s2 64->32", [1, 64, 12, 30, 40], [64, 32, 3, 3, 3], 2, 1, true, 1),
        ("2D 12->12 132x174", [1, 12, 1, 132, 174], [12, 12, 1, 3, 3], 1, 1, false, 1),
        ("2D 24->24 66x87", [1, 24, 1, 66, 87], [24, 24, 1, 3, 3], 1, 1, false, 1),
        ("2D 36->36 66x87", [1, 36, 1, 66, 87], [36, 36, 1, 3, 3], 1, 1, false, 1),
        ("2D 36->36 66x87 dilation 2", [1, 36, 1, 66, 87], [36, 36, 1, 3, 3], 1, 2, false, 2),
        ("2D 84->36 66x87", [1, 84, 1, 66, 87], [36, 84, 1, 3, 3], 1, 1, false, 1),
    ] {
        // `PROBE_ONLY=NAME`: that convolution alone (for a profiler).
        if std::env::var("PROBE_ONLY").is_ok_and(|only| only != name) {
            continue;
        }
        // A 2D convolution is one of depth 1: no padding along D.
        let pd = if ws[2] == 1 { 0 } else { p };
        let g = Conv3dGeometry {
            strides: [s; 3],
            pads_begin: [pd, p, p],
            pads_end: [pd, p, p],
            output_padding: [0; 3],
            dilations: [1, dil, dil],
            transposed: t,
            relu: true,
        };
        let ys = g.output_shape(xs, ws).unwrap();
        let x = vec![0.5f32; xs.iter().product()];
        let w = vec![0.01f32; ws.iter().product()];
        let b = vec![0.0f32; ys[1]];
        let mut y = vec![0.0f32; ys.iter().product()];
        let kernels: [Conv; 2] = [conv3d, conv3d_direct];
        let mut best = [f64::MAX; 2];
        for f in kernels {
            f(&x, xs, &w, ws, &b, &g, &mut y).unwrap();
        }
        for i in 0..30 {
            // Alternate which goes first: the second of a pair runs on warmer threads.
            for k in [i % 2, 1 - i % 2] {
                let f = kernels[k];
                let t0 = Instant::now();
                f(&x, xs, &w, ws, &b, &g, &mut y).unwrap();
                best[k] = best[k].min(t0.elapsed().as_secs_f64());
            }
        }
        // Every input value meets C_out kD kH kW weights (transposed); every output value C_in kD kH kW.
        let cells = if t { xs.iter().product::<usize>() } else { ys.iter().product::<usize>() };
        let macs = cells * ws[1] * ws[2] * ws[3] * ws[4];
        let rate = |s: f64| 2.0 * macs as f64 / s / 1e9;
        println!(
            "{name}: dispatched {:.2} ms ({:.0} GF/s direct-equivalent)  direct {:.2} ms ({:.0} GF/s)  ratio {:.2}",
            best[0] * 1e3,
            rate(best[0]),
            best[1] * 1e3,
            rate(best[1]),
            best[1] / best[0]
        );
    }
}
