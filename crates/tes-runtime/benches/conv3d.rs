//! The 3D convolutions of the two networks, as ONNX Runtime runs ONNX's nodes (`Conv` +
//! `BatchNormalization` + `Relu`, which it fuses into one `FusedConv`) and as `tes convert`
//! lowers them (`tes::Conv3d` / `tes::ConvTranspose3d`, `tes_kernels::conv3d`), run alternately
//! in one process; tract too (both forms) with the `tract` feature.
//!
//! ```text
//! ORT_DYLIB_PATH=... cargo bench -p tes-runtime --bench conv3d        # TES_BENCH_THREADS=2 (default)
//! ```
//! Shapes: every distinct 3D convolution of the MVSEC network at 264 x 348 (its 1/4-resolution
//! cost volume is 12 x 66 x 87) and of the authors' DSEC network on a 1/4 crop of its 48 x 120 x
//! 160 volume (the full one takes seconds a convolution; the cost per cell is the same). Prints
//! a markdown table (docs/runtime.md). Times are medians.

#[path = "../tests/common/onnx_build.rs"]
mod onnx_build;

use std::time::{Duration, Instant};

use ndarray::ArrayD;
use onnx_build::{bn, bn_params, init, ints, lcg, node, value_info};
use ort::session::Session;
use ort::value::Tensor;
use tes_model::pb;

struct Case {
    name: &'static str,
    transposed: bool,
    cin: i64,
    cout: i64,
    k: i64,
    stride: i64,
    pad: i64,
    output_padding: i64,
    /// D, H, W of the input.
    input: [i64; 3],
    bn: bool,
    relu: bool,
}

/// `(k, s, p)`: kernel size, stride, pads; `(bn, relu)`: what follows the convolution.
const fn case(
    name: &'static str,
    transposed: bool,
    c: (i64, i64),
    (k, s, p): (i64, i64, i64),
    input: [i64; 3],
    (bn, relu): (bool, bool),
) -> Case {
    Case {
        name,
        transposed,
        cin: c.0,
        cout: c.1,
        k,
        stride: s,
        pad: p,
        output_padding: if transposed { s - 1 } else { 0 },
        input,
        bn,
        relu,
    }
}

const CASES: &[Case] = &[
    case("MVSEC dres 12->12", false, (12, 12), (3, 1, 1), [12, 66, 87], (true, true)),
    case("MVSEC dres0 24->12", false, (24, 12), (3, 1, 1), [12, 66, 87], (true, true)),
    case("MVSEC classifier 12->1", false, (12, 1), (3, 1, 1), [12, 66, 87], (false, false)),
    case("MVSEC hourglass down 12->24 7^3/3", false, (12, 24), (7, 3, 2), [12, 66, 87], (true, true)),
    case("MVSEC hourglass 24->24", false, (24, 24), (3, 1, 1), [4, 22, 29], (true, true)),
    case("MVSEC hourglass up 24->12 7^3/3 (T)", true, (24, 12), (7, 3, 2), [4, 22, 29], (true, false)),
    case("DSEC dres0 64->32", false, (64, 32), (3, 1, 1), [48, 30, 40], (true, true)),
    case("DSEC dres 32->32", false, (32, 32), (3, 1, 1), [48, 30, 40], (true, true)),
    case("DSEC hourglass down 32->64 /2", false, (32, 64), (3, 2, 1), [48, 30, 40], (true, true)),
    case("DSEC hourglass 64->64", false, (64, 64), (3, 1, 1), [24, 15, 20], (true, true)),
    case("DSEC hourglass up 64->32 /2 (T)", true, (64, 32), (3, 2, 1), [24, 15, 20], (true, false)),
    case("DSEC classifier 32->1", false, (32, 1), (3, 1, 1), [48, 30, 40], (false, false)),
];

impl Case {
    fn output(&self) -> [i64; 3] {
        self.input.map(|n| {
            if self.transposed {
                (n - 1) * self.stride + self.output_padding + self.k - 2 * self.pad
            } else {
                (n + 2 * self.pad - self.k) / self.stride + 1
            }
        })
    }

    fn gflop(&self) -> f64 {
        let cells = |s: [i64; 3]| s.iter().product::<i64>() as f64;
        let per = (self.cin * self.cout * self.k.pow(3)) as f64 * 2.0;
        per * if self.transposed { cells(self.input) } else { cells(self.output()) } / 1e9
    }

    fn model(&self) -> pb::ModelProto {
        let w_dims = if self.transposed {
            [self.cin, self.cout, self.k, self.k, self.k]
        } else {
            [self.cout, self.cin, self.k, self.k, self.k]
        };
        let mut inits = vec![init("w", &w_dims, lcg(1, w_dims.iter().product::<i64>() as usize, 0.2, 0.0))];
        let mut attrs = vec![ints("pads", &[self.pad; 6]), ints("strides", &[self.stride; 3])];
        if self.transposed {
            attrs.push(ints("output_padding", &[self.output_padding; 3]));
        }
        let op = if self.transposed { "ConvTranspose" } else { "Conv" };
        let mut nodes = vec![node(op, &["x", "w"], "c", attrs)];
        let mut last = "c";
        if self.bn {
            inits.extend(bn_params("bn", self.cout as usize, 7));
            nodes.push(bn("bn", "c", "n"));
            last = "n";
        }
        if self.relu {
            nodes.push(node("Relu", &[last], "r", vec![]));
            last = "r";
        }
        nodes.push(node("Identity", &[last], "y", vec![]));
        let x = [1, self.cin, self.input[0], self.input[1], self.input[2]];
        pb::ModelProto {
            ir_version: 8,
            opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: 17 }],
            graph: Some(pb::GraphProto {
                name: self.name.into(),
                node: nodes,
                initializer: inits,
                input: vec![value_info("x", Some(&x))],
                output: vec![value_info("y", None)],
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    fn input_array(&self) -> ArrayD<f32> {
        let x = [1, self.cin, self.input[0], self.input[1], self.input[2]].map(|d| d as usize);
        ArrayD::from_shape_vec(x.to_vec(), lcg(3, x.iter().product(), 2.0, 0.0)).unwrap()
    }
}

/// Medians of `a` and `b`, run alternately (this VM's speed drifts by 2x within a minute: only
/// interleaved runs compare).
fn medians(mut a: impl FnMut(), mut b: impl FnMut(), budget: Duration, min_runs: usize) -> (Duration, Duration) {
    a(); // warm-up: page faults, lazy allocations
    b();
    let (mut ta, mut tb) = (Vec::new(), Vec::new());
    let start = Instant::now();
    while ta.len() < min_runs || (start.elapsed() < budget && ta.len() < 100) {
        let t = Instant::now();
        a();
        ta.push(t.elapsed());
        let t = Instant::now();
        b();
        tb.push(t.elapsed());
    }
    ta.sort();
    tb.sort();
    (ta[ta.len() / 2], tb[tb.len() / 2])
}

/// A session of `model` on ONNX Runtime, the `tes` operators registered.
fn ort_session(env: &ort::environment::Environment, model: &pb::ModelProto, threads: usize) -> Session {
    let bytes = tes_model::graph::encode_model(model);
    let builder =
        Session::builder(env).unwrap().with_intra_threads(threads).unwrap().with_intra_op_spinning(false).unwrap();
    tes_ops_ort::commit_with_operators(builder, |b| b.commit_from_memory(&bytes)).unwrap()
}

fn ort_run(s: &mut Session, x: &ArrayD<f32>) -> Vec<f32> {
    let out = s.run(ort::inputs!["x" => Tensor::from_array(x.clone()).unwrap()]).unwrap();
    out["y"].try_extract_tensor::<f32>().unwrap().1.to_vec()
}

#[cfg(feature = "tract")]
fn tract_times(a: &pb::ModelProto, b: &pb::ModelProto, x: &ArrayD<f32>) -> (Duration, Duration) {
    use tract_onnx::prelude::*;
    let mut onnx = tract_onnx::onnx();
    tes_ops_tract::register(&mut onnx);
    let plan = |m: &pb::ModelProto| {
        let bytes = tes_model::graph::encode_model(m);
        onnx.model_for_read(&mut &bytes[..]).unwrap().into_optimized().unwrap().into_runnable().unwrap()
    };
    let (pa, pb) = (plan(a), plan(b));
    let x = tract_ndarray::ArrayD::from_shape_vec(x.shape().to_vec(), x.iter().copied().collect()).unwrap();
    let t: TValue = Tensor::from(x).into();
    medians(
        || drop(pa.run(tvec!(t.clone())).unwrap()),
        || drop(pb.run(tvec!(t.clone())).unwrap()),
        Duration::from_secs(2),
        3,
    )
}

fn main() {
    let threads: usize = std::env::var("TES_BENCH_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(2);
    rayon::ThreadPoolBuilder::new().num_threads(threads).build_global().unwrap();
    let env = tes_runtime::ort_env::environment(None).expect("ONNX Runtime (set ORT_DYLIB_PATH)");
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    println!("{threads} threads; GFLOP/s of the convolution's multiply-adds (2 per MAC)\n");
    print!("| convolution | GFLOP | ONNX Runtime (ONNX nodes) | ONNX Runtime (tes::Conv3d) | ratio |");
    #[cfg(feature = "tract")]
    print!(" tract (ONNX nodes) | tract (tes::Conv3d) | ratio |");
    println!();
    print!("|---|---|---|---|---|");
    #[cfg(feature = "tract")]
    print!("---|---|---|");
    println!();
    for c in CASES {
        let standard = c.model();
        let mut lowered = standard.clone();
        let done = tes_model::lower::lower_conv3d(&mut lowered);
        assert_eq!(done.convolutions, 1, "{}: not lowered", c.name);
        let x = c.input_array();
        let (mut s_std, mut s_tes) = (ort_session(&env, &standard, threads), ort_session(&env, &lowered, threads));
        let (y_std, y_tes) = (ort_run(&mut s_std, &x), ort_run(&mut s_tes, &x));
        let (t_std, t_tes) =
            medians(|| drop(ort_run(&mut s_std, &x)), || drop(ort_run(&mut s_tes, &x)), Duration::from_secs(2), 5);
        let scale = y_std.iter().fold(1f32, |m, v| m.max(v.abs()));
        let err = y_std.iter().zip(&y_tes).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(err <= 1e-4 * scale, "{}: the lowered convolution differs by {err}", c.name);
        let g = c.gflop();
        print!(
            "| {} | {g:.2} | {:.2} ms ({:.0} GF/s) | {:.2} ms ({:.0} GF/s) | {:.2} |",
            c.name,
            ms(t_std),
            g / t_std.as_secs_f64(),
            ms(t_tes),
            g / t_tes.as_secs_f64(),
            t_std.as_secs_f64() / t_tes.as_secs_f64()
        );
        #[cfg(feature = "tract")]
        {
            let (a, b) = tract_times(&standard, &lowered, &x);
            print!(" {:.2} ms | {:.2} ms | {:.2} |", ms(a), ms(b), a.as_secs_f64() / b.as_secs_f64());
        }
        println!();
    }
}
