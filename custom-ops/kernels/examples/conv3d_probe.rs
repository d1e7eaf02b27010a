//! The `tes` 3D convolution kernel alone at the networks' shapes, best of 30 calls (the
//! quickest time is the least disturbed by this VM's drift); docs/runtime.md quotes it.
//!
//! ```text
//! cargo run --release -p tes-kernels --example conv3d_probe
//! ```

use std::time::Instant;
use tes_kernels::{Conv3dGeometry, conv3d};

fn main() {
    rayon::ThreadPoolBuilder::new().num_threads(std::env::var("PROBE_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(2)).build_global().unwrap();
    for (name, xs, ws, s, p, t) in [
        ("12->12", [1usize, 12, 12, 66, 87], [12usize, 12, 3, 3, 3], 1usize, 1usize, false),
        ("24->12", [1, 24, 12, 66, 87], [12, 24, 3, 3, 3], 1, 1, false),
        ("7^3 s3", [1, 12, 12, 66, 87], [24, 12, 7, 7, 7], 3, 2, false),
        ("T 7^3 s3", [1, 24, 4, 22, 29], [24, 12, 7, 7, 7], 3, 2, true),
        ("32->32", [1, 32, 48, 30, 40], [32, 32, 3, 3, 3], 1, 1, false),
    ] {
        let g = Conv3dGeometry {
            strides: [s; 3],
            pads_begin: [p; 3],
            pads_end: [p; 3],
            output_padding: [0; 3],
            dilations: [1; 3],
            transposed: t,
            relu: true,
        };
        let ys = g.output_shape(xs, ws).unwrap();
        let x = vec![0.5f32; xs.iter().product()];
        let w = vec![0.01f32; ws.iter().product()];
        let b = vec![0.0f32; ys[1]];
        let mut y = vec![0.0f32; ys.iter().product()];
        conv3d(&x, xs, &w, ws, &b, &g, &mut y).unwrap();
        let mut best = f64::MAX;
        for _ in 0..30 {
            let t0 = Instant::now();
            conv3d(&x, xs, &w, ws, &b, &g, &mut y).unwrap();
            best = best.min(t0.elapsed().as_secs_f64());
        }
        // Every input value meets C_out k^3 weights (transposed); every output value C_in k^3.
        let cells = if t { xs.iter().product::<usize>() } else { ys.iter().product::<usize>() };
        let macs = cells * ws[1] * ws[2].pow(3);
        println!("{name}: min {:.2} ms  {:.0} GF/s", best * 1e3, 2.0 * macs as f64 / best / 1e9);
    }
}
