//! The lowering of convolutions to the `tes` operators (`tes_model::lower`: `tes convert`'s of
//! 5-D convolutions, the tract loader's of 4-D ones) against ONNX Runtime's own Conv,
//! ConvTranspose, BatchNormalization and Relu: graphs with every case the lowering takes or
//! leaves (BatchNormalization and ReLU fused, a ReLU after a graph output left alone, stride 2,
//! a transposed convolution with output padding, no bias, a grouped or dilated convolution that
//! stays standard, a rank not asked for) give the same outputs before and after, on ONNX
//! Runtime and on tract.

#[path = "common/onnx_build.rs"]
mod onnx_build;

use ndarray::ArrayD;
use onnx_build::{bn, bn_params, init, int, ints, lcg, node, value_info};
use ort::session::Session;
use ort::value::Tensor;
use tes_model::lower::{Lowered, lower_conv3d, lower_convolutions};
use tes_model::pb;

const X: [i64; 5] = [1, 4, 5, 6, 13];

fn model() -> pb::ModelProto {
    let mut inits = vec![
        init("w1", &[6, 4, 3, 3, 3], lcg(1, 6 * 4 * 27, 0.4, 0.0)),
        init("b1", &[6], lcg(2, 6, 1.0, 0.0)),
        init("w2", &[5, 6, 3, 3, 3], lcg(3, 5 * 6 * 27, 0.4, 0.0)),
        init("w3", &[5, 4, 3, 3, 3], lcg(4, 5 * 4 * 27, 0.4, 0.0)),
        init("b3", &[4], lcg(5, 4, 1.0, 0.0)),
        init("wg", &[4, 3, 3, 3, 3], lcg(6, 4 * 3 * 27, 0.4, 0.0)),
    ];
    inits.extend(bn_params("bn1", 6, 10));
    // As torch writes a shared parameter: bn1's scale read through an Identity.
    inits.iter_mut().find(|t| t.name == "bn1.scale").unwrap().name = "bn1.scale.shared".into();
    inits.extend(bn_params("bn3", 4, 20));
    let pads = [1i64; 6];
    let nodes = vec![
        node("Identity", &["bn1.scale.shared"], "bn1.scale", vec![]),
        node("Conv", &["x", "w1", "b1"], "y1", vec![ints("pads", &pads), ints("kernel_shape", &[3, 3, 3])]),
        bn("bn1", "y1", "y2"),
        node("Relu", &["y2"], "y3", vec![]),
        // z1 is a graph output: its ReLU stays a node.
        node("Conv", &["y3", "w2"], "z1", vec![ints("pads", &pads), ints("strides", &[2, 2, 2])]),
        node("Relu", &["z1"], "z2", vec![]),
        node(
            "ConvTranspose",
            &["z2", "w3", "b3"],
            "t1",
            vec![ints("pads", &pads), ints("strides", &[2, 2, 2]), ints("output_padding", &[0, 1, 0])],
        ),
        bn("bn3", "t1", "t2"),
        // Two groups: not the kernel's, stays ONNX's.
        node("Conv", &["y3", "wg"], "g1", vec![ints("pads", &pads), int("group", 2)]),
    ];
    graph_model("conv3d_cases", nodes, inits, &X, &OUTPUTS)
}

/// An opset-17 model of `nodes` with input `x` of `x_shape` and the named outputs.
fn graph_model(
    name: &str,
    nodes: Vec<pb::NodeProto>,
    inits: Vec<pb::TensorProto>,
    x_shape: &[i64],
    outputs: &[&str],
) -> pb::ModelProto {
    pb::ModelProto {
        ir_version: 8,
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: 17 }],
        graph: Some(pb::GraphProto {
            name: name.into(),
            node: nodes,
            initializer: inits,
            input: vec![value_info("x", Some(x_shape))],
            output: outputs.iter().map(|o| value_info(o, None)).collect(),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn input(shape: &[i64]) -> Vec<f32> {
    lcg(99, shape.iter().product::<i64>() as usize, 2.0, 0.0)
}

const OUTPUTS: [&str; 3] = ["z1", "t2", "g1"];

type Outputs = Vec<(Vec<usize>, Vec<f32>)>;

fn run_ort(model: &pb::ModelProto) -> Outputs {
    run_ort_with(model, &X, &OUTPUTS)
}

fn run_ort_with(model: &pb::ModelProto, x_shape: &[i64], names: &[&str]) -> Outputs {
    let env = tes_runtime::ort_env::environment(None).expect("ONNX Runtime (set ORT_DYLIB_PATH)");
    let bytes = tes_model::graph::encode_model(model);
    let builder = Session::builder(&env).unwrap();
    let mut session = tes_ops_ort::commit_with_operators(builder, |b| b.commit_from_memory(&bytes)).unwrap();
    let x = ArrayD::from_shape_vec(x_shape.iter().map(|&d| d as usize).collect::<Vec<_>>(), input(x_shape)).unwrap();
    let outputs = session.run(ort::inputs!["x" => Tensor::from_array(x).unwrap()]).unwrap();
    names
        .iter()
        .map(|o| {
            let (shape, data) = outputs[*o].try_extract_tensor::<f32>().unwrap();
            (shape.iter().map(|&d| d as usize).collect(), data.to_vec())
        })
        .collect()
}

#[cfg(feature = "tract")]
fn run_tract(model: &pb::ModelProto) -> Outputs {
    run_tract_with(model, &X)
}

#[cfg(feature = "tract")]
fn run_tract_with(model: &pb::ModelProto, x_shape: &[i64]) -> Outputs {
    use tract_onnx::prelude::*;
    let mut onnx = tract_onnx::onnx();
    tes_ops_tract::register(&mut onnx);
    let bytes = tes_model::graph::encode_model(model);
    let plan = onnx.model_for_read(&mut &bytes[..]).unwrap().into_optimized().unwrap().into_runnable().unwrap();
    let x = tract_ndarray::ArrayD::from_shape_vec(x_shape.iter().map(|&d| d as usize).collect::<Vec<_>>(), input(x_shape))
        .unwrap();
    let out = plan.run(tvec!(Tensor::from(x).into())).unwrap();
    out.iter()
        .map(|t| (t.shape().to_vec(), t.to_plain_array_view::<f32>().unwrap().iter().copied().collect()))
        .collect()
}

fn assert_same(got: &[(Vec<usize>, Vec<f32>)], want: &[(Vec<usize>, Vec<f32>)], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: outputs");
    for ((o, (gs, g)), (ws, w)) in (0..).zip(got).zip(want) {
        assert_eq!(gs, ws, "{what}: {o} shape");
        let scale = w.iter().fold(1f32, |m, v| m.max(v.abs()));
        let err = g.iter().zip(w).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(err <= 2e-6 * scale * 100.0, "{what}: {o} differs by {err} (values up to {scale})");
        assert!(g.iter().any(|&v| v != 0.0), "{what}: {o} is all zeros");
    }
}

#[test]
fn lowering_keeps_the_function_and_fuses_what_it_may() {
    let original = model();
    let mut lowered = original.clone();
    let done = lower_conv3d(&mut lowered);
    assert_eq!(done, Lowered { convolutions: 3, batch_norms: 2, relus: 1 });
    let ops: Vec<(String, String)> =
        lowered.graph.as_ref().unwrap().node.iter().map(|n| (n.domain.clone(), n.op_type.clone())).collect();
    let want: Vec<(String, String)> =
        [("tes", "Conv3d"), ("tes", "Conv3d"), ("", "Relu"), ("tes", "ConvTranspose3d"), ("", "Conv")]
            .iter()
            .map(|(d, o)| (d.to_string(), o.to_string()))
            .collect();
    assert_eq!(ops, want);
    let g = lowered.graph.as_ref().unwrap();
    // The first node carries the fused ReLU and writes what the ReLU wrote; the BN parameters,
    // the Identity that forwarded one and the unfolded weights are gone (the grouped
    // convolution's stay).
    assert_eq!(g.node[0].output, ["y3"]);
    assert!(g.node[0].attribute.iter().any(|a| a.name == "relu" && a.i == 1));
    assert!(g.node[1].attribute.iter().any(|a| a.name == "relu" && a.i == 0));
    let names: Vec<&str> = g.initializer.iter().map(|t| t.name.as_str()).collect();
    assert!(!names.iter().any(|n| n.starts_with("bn") || *n == "w1" || *n == "w3"), "{names:?}");
    assert!(!g.node.iter().any(|n| n.op_type == "Identity"));
    assert!(names.contains(&"wg"));
    assert!(lowered.opset_import.iter().any(|o| o.domain == "tes"));

    let reference = run_ort(&original);
    assert_same(&run_ort(&lowered), &reference, "ONNX Runtime, lowered");
    #[cfg(feature = "tract")]
    assert_same(&run_tract(&lowered), &reference, "tract, lowered");
}

/// A convolution whose weight has a zero dimension (a degenerate graph from a user) is left as it
/// is, its BatchNormalization too: folding one into it divided by the zero and panicked.
#[test]
fn empty_weights_are_left_alone() {
    let mut inits = vec![init("w0", &[0, 4, 3, 3, 3], vec![])];
    inits.extend(bn_params("bn0", 0, 30));
    let nodes = vec![node("Conv", &["x", "w0"], "y1", vec![ints("pads", &[1; 6])]), bn("bn0", "y1", "y2")];
    let mut m = graph_model("empty_weight", nodes, inits, &X, &["y2"]);
    let before = m.clone();
    assert_eq!(lower_conv3d(&mut m), Lowered::default());
    assert_eq!(m, before);
}

#[test]
fn lowering_twice_changes_nothing_more() {
    let mut m = model();
    lower_conv3d(&mut m);
    let once = m.clone();
    assert_eq!(lower_conv3d(&mut m), Lowered::default());
    assert_eq!(m, once);
}

#[test]
fn a_convolution_the_kernel_does_not_take_is_left_alone() {
    let mut m = model();
    let g = m.graph.as_mut().unwrap();
    // auto_pad: ONNX Runtime's.
    for (i, mode) in [(1, b"SAME_LOWER"), (4, b"SAME_UPPER")] {
        g.node[i].attribute.retain(|a| a.name != "pads");
        g.node[i].attribute.push(pb::AttributeProto {
            name: "auto_pad".into(),
            r#type: 3,
            s: mode.to_vec(),
            ..Default::default()
        });
    }
    let before = m.clone();
    let done = lower_conv3d(&mut m);
    assert_eq!(done, Lowered { convolutions: 1, batch_norms: 1, relus: 0 });
    let g = m.graph.as_ref().unwrap();
    assert_eq!(g.node.iter().filter(|n| n.op_type == "Conv").count(), 3);
    assert_eq!(run_ort(&m).len(), run_ort(&before).len());
    assert_same(&run_ort(&m), &run_ort(&before), "ONNX Runtime, partly lowered");
}

/// The encoders' 2D convolutions as the tract loader lowers them (`lower_convolutions(.., &[2])`):
/// 3x3 with BatchNormalization and ReLU, stride 2 without bias, 1x1, dilation 2; a 5-D one (a
/// rank not asked for, here dilated along H and W) stays ONNX's until `tes convert`'s pass, which
/// leaves the 4-D ones alone.
#[test]
fn two_d_convolutions_lower_to_conv2d() {
    const X2: [i64; 4] = [1, 5, 13, 37];
    let mut inits = vec![
        init("w1", &[6, 5, 3, 3], lcg(1, 6 * 5 * 9, 0.4, 0.0)),
        init("b1", &[6], lcg(2, 6, 1.0, 0.0)),
        init("w2", &[7, 6, 3, 3], lcg(3, 7 * 6 * 9, 0.4, 0.0)),
        init("w3", &[4, 7, 1, 1], lcg(4, 4 * 7, 0.4, 0.0)),
        init("b3", &[4], lcg(5, 4, 1.0, 0.0)),
        init("wd", &[3, 6, 3, 3], lcg(6, 3 * 6 * 9, 0.4, 0.0)),
        // int64 [1, 1, 6, 13, 37]: the 6-channel map as a 5-D volume of one channel.
        pb::TensorProto { name: "shape5".into(), dims: vec![5], data_type: 7, int64_data: vec![1, 1, 6, 13, 37], ..Default::default() },
        init("w5", &[2, 1, 3, 3, 3], lcg(7, 2 * 27, 0.4, 0.0)),
    ];
    inits.extend(bn_params("bn1", 6, 10));
    let nodes = vec![
        node("Conv", &["x", "w1", "b1"], "y1", vec![ints("pads", &[1; 4]), ints("kernel_shape", &[3, 3])]),
        bn("bn1", "y1", "y2"),
        node("Relu", &["y2"], "y3", vec![]),
        node("Conv", &["y3", "w2"], "s1", vec![ints("pads", &[1; 4]), ints("strides", &[2, 2])]),
        node("Conv", &["s1", "w3", "b3"], "p1", vec![]),
        node("Conv", &["y3", "wd"], "d1", vec![ints("pads", &[2; 4]), ints("dilations", &[2, 2])]),
        node("Reshape", &["y3", "shape5"], "v1", vec![]),
        node("Conv", &["v1", "w5"], "c1", vec![ints("pads", &[1, 2, 2, 1, 2, 2]), ints("dilations", &[1, 2, 2])]),
    ];
    let names = ["p1", "d1", "c1"];
    let original = graph_model("conv2d_cases", nodes, inits, &X2, &names);
    let mut convert = original.clone();
    assert_eq!(lower_conv3d(&mut convert), Lowered { convolutions: 1, batch_norms: 0, relus: 0 });
    let mut lowered = original.clone();
    assert_eq!(lower_convolutions(&mut lowered, &[2]), Lowered { convolutions: 4, batch_norms: 1, relus: 1 });
    let ops: Vec<&str> = lowered.graph.as_ref().unwrap().node.iter().map(|n| n.op_type.as_str()).collect();
    assert_eq!(ops, ["Conv2d", "Conv2d", "Conv2d", "Conv2d", "Reshape", "Conv"]);
    let dilated = &lowered.graph.as_ref().unwrap().node[3];
    assert!(dilated.attribute.iter().any(|a| a.name == "dilations" && a.ints == [2, 2]));
    assert!(!lowered.graph.as_ref().unwrap().node[0].attribute.iter().any(|a| a.name == "dilations"));

    let reference = run_ort_with(&original, &X2, &names);
    assert_eq!(reference[0].0, [1, 4, 7, 19]);
    assert_same(&run_ort_with(&lowered, &X2, &names), &reference, "ONNX Runtime, 2D lowered");
    #[cfg(feature = "tract")]
    assert_same(&run_tract_with(&lowered, &X2), &reference, "tract, 2D lowered");
    // Both ranks: the dilated 5-D convolution on the kernel too.
    assert_eq!(lower_conv3d(&mut lowered).convolutions, 1);
    assert_same(&run_ort_with(&lowered, &X2, &names), &reference, "ONNX Runtime, 2D and 3D lowered");
}

/// What the runtime lowers on ONNX Runtime (`lower_convolutions_where` with
/// `Conv3dGeometry::runs_winograd`): on an AVX2 machine the stride-1 3x3 convolutions with at
/// least 4 output and 16 input channels, dilated ones too where the pads are multiples of the
/// dilation; not a pad of 1 with dilation 2, a strided one or one with 4 input channels. The
/// outputs are ONNX Runtime's own, with the lowered nodes on the Winograd path.
#[test]
fn the_convolutions_winograd_runs_lower_for_onnx_runtime() {
    const X2: [i64; 4] = [1, 16, 11, 37];
    let mut inits = vec![
        init("wa", &[16, 16, 3, 3], lcg(1, 16 * 16 * 9, 0.3, 0.0)),
        init("wb", &[6, 16, 3, 3], lcg(2, 6 * 16 * 9, 0.3, 0.0)),
        init("bb", &[6], lcg(3, 6, 1.0, 0.0)),
        init("wc", &[12, 16, 3, 3], lcg(4, 12 * 16 * 9, 0.3, 0.0)),
        init("wd", &[4, 16, 3, 3], lcg(5, 4 * 16 * 9, 0.3, 0.0)),
        init("we", &[8, 4, 3, 3], lcg(6, 8 * 4 * 9, 0.3, 0.0)),
    ];
    inits.extend(bn_params("bna", 16, 10));
    let nodes = vec![
        node("Conv", &["x", "wa"], "a1", vec![ints("pads", &[1; 4])]),
        bn("bna", "a1", "a2"),
        node("Relu", &["a2"], "a3", vec![]),
        node("Conv", &["a3", "wb", "bb"], "b1", vec![ints("pads", &[2; 4]), ints("dilations", &[2, 2])]),
        node("Conv", &["a3", "wc"], "c1", vec![ints("pads", &[1; 4]), ints("dilations", &[2, 2])]),
        node("Conv", &["a3", "wd"], "d1", vec![ints("pads", &[1; 4]), ints("strides", &[2, 2])]),
        node("Conv", &["d1", "we"], "e1", vec![ints("pads", &[1; 4])]),
    ];
    let names = ["b1", "c1", "e1"];
    let original = graph_model("winograd_cases", nodes, inits, &X2, &names);
    let mut lowered = original.clone();
    let done = tes_model::lower::lower_convolutions_where(&mut lowered, &[2], |g, w, _| g.runs_winograd(w));
    let ops: Vec<&str> = lowered.graph.as_ref().unwrap().node.iter().map(|n| n.op_type.as_str()).collect();
    if tes_kernels::cpu::level() >= tes_kernels::cpu::Level::Avx2 {
        assert_eq!(done, Lowered { convolutions: 2, batch_norms: 1, relus: 1 });
        assert_eq!(ops, ["Conv2d", "Conv2d", "Conv", "Conv", "Conv"]);
    } else {
        // Elsewhere the kernel has no Winograd path and ONNX Runtime keeps its convolutions.
        assert_eq!(done, Lowered::default());
    }
    let reference = run_ort_with(&original, &X2, &names);
    assert_same(&run_ort_with(&lowered, &X2, &names), &reference, "ONNX Runtime, Winograd's lowered");
    // The input shapes the predicate is given: the graph input's, none where no value info
    // states one (the runtime then keeps ONNX Runtime's node).
    let seen = std::cell::RefCell::new(Vec::new());
    tes_model::lower::lower_convolutions_where(&mut original.clone(), &[2], |_, _, x| {
        seen.borrow_mut().push(x.map(<[i64]>::to_vec));
        false
    });
    assert_eq!(seen.into_inner(), [Some(X2.to_vec()), None, None, None, None]);
}
