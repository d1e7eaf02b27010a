//! The tes operators through ONNX Runtime (`ort`): the torch vectors, the ONNX GridSample cases,
//! the four-op graph, and bad input (errors, or the documented output, never a crash).

#[path = "../../testdata.rs"]
mod testdata;
mod common;

use ort::session::Session;
use ort::value::Tensor;
use testdata::{Array, arr, assert_close, cases, crop, load};

fn session(name: &str) -> ort::Result<Session> {
    common::session(&testdata::dir(), name)
}

/// Runs `session` on named inputs; returns output `out_name`.
fn run(session: &mut Session, inputs: &[(&str, &Array)], out_name: &str) -> ort::Result<Array> {
    let mut values = Vec::new();
    for (name, a) in inputs {
        values.push((name.to_string(), Tensor::from_array((a.shape.clone(), a.data.clone()))?));
    }
    let outputs = session.run(values)?;
    let (shape, data) = outputs[out_name].try_extract_tensor::<f32>()?;
    Ok(Array { shape: shape.iter().map(|&d| d as usize).collect(), data: data.to_vec() })
}

#[test]
fn torch_vectors_through_ort() {
    for (op, inputs, _) in testdata::ops() {
        let op = op.as_str();
        let v = load(op);
        let mut s = session(&format!("single_{op}.onnx")).unwrap();
        for k in cases(&v) {
            let ins: Vec<(&str, &Array)> = inputs.iter().map(|&i| (i, &v[&format!("{k}/{i}")])).collect();
            let got = run(&mut s, &ins, "out").unwrap();
            let want = &v[&format!("{k}/out")];
            assert_eq!(got.shape, want.shape, "{op}/{k}");
            assert_close(&got.data, &want.data, testdata::tolerance(op), &format!("ort {op}/{k}"));
        }
    }
}

#[test]
fn onnx_gridsample_cases_through_ort() {
    let v = load("gridsample");
    let mut s = session("single_spatial_warp.onnx").unwrap();
    for k in cases(&v) {
        let (x, flow, want) = (&v[&format!("{k}/x")], &v[&format!("{k}/flow")], &v[&format!("{k}/expected")]);
        let got = run(&mut s, &[("x", x), ("flow", flow)], "out").unwrap();
        assert_close(&crop(&got, want.shape[2], want.shape[3]), &want.data, 1e-5, &k);
    }
}

#[test]
fn four_op_graph_matches_torch() {
    let v = load("four_ops");
    let mut s = session("four_ops.onnx").unwrap();
    let names = ["feat", "flow", "prev_cost", "sf", "logits", "cost", "w"];
    let mut values = Vec::new();
    for n in names {
        values.push((n.to_string(), Tensor::from_array((v[n].shape.clone(), v[n].data.clone())).unwrap()));
    }
    let outputs = s.run(values).unwrap();
    for out in ["warped_feat", "warped_entropy", "fused_cost"] {
        let (shape, data) = outputs[out].try_extract_tensor::<f32>().unwrap();
        assert_eq!(shape.iter().map(|&d| d as usize).collect::<Vec<_>>(), v[out].shape, "{out}");
        assert_close(data, &v[out].data, 1e-5, out);
    }
}

#[test]
fn graphs_the_operators_cannot_run_are_refused_at_load() {
    for file in ["bad_dtype.onnx", "bad_domain.onnx", "bad_version.onnx"] {
        assert!(session(file).is_err(), "{file} loaded");
    }
}

#[test]
fn statically_mismatched_shapes_are_refused() {
    // ONNX Runtime does not fail a session on a custom op's shape-inference error (it drops the
    // inferred shape), so the check that always holds is the kernel's, at run.
    match session("bad_static_shape.onnx") {
        Err(e) => assert!(e.to_string().contains("SpatialWarp"), "{e}"),
        Ok(mut s) => {
            let x = arr(&[1, 3, 4, 5], vec![0.0; 60]);
            let flow = arr(&[1, 2, 4, 6], vec![0.0; 48]);
            let err = run(&mut s, &[("x", &x), ("flow", &flow)], "out").unwrap_err();
            assert!(err.to_string().contains("SpatialWarp: input `flow` must have shape"), "{err}");
        }
    }
}

#[test]
fn mismatched_shapes_are_an_error_status_at_run() {
    let mut s = session("single_spatial_warp.onnx").unwrap();
    let x = arr(&[1, 2, 4, 5], vec![1.0; 40]);
    for flow_shape in [[1, 2, 4, 6], [1, 3, 4, 5], [2, 2, 4, 5], [1, 2, 5, 4]] {
        let flow = arr(&flow_shape, vec![0.0; flow_shape.iter().product()]);
        let err = run(&mut s, &[("x", &x), ("flow", &flow)], "out").unwrap_err();
        assert!(err.to_string().contains("SpatialWarp: input `flow` must have shape"), "{err}");
    }
    let flow3 = arr(&[1, 2, 20], vec![0.0; 40]);
    let err = run(&mut s, &[("x", &x), ("flow", &flow3)], "out").unwrap_err();
    // ONNX Runtime checks the rank the graph declares before the kernel sees it.
    assert!(err.to_string().to_lowercase().contains("rank"), "{err}");

    let mut s = session("single_cost_volume_warp.onnx").unwrap();
    let cost = arr(&[1, 2, 3, 4, 5], vec![1.0; 120]);
    let sf = arr(&[1, 2, 4, 5], vec![0.0; 40]);
    let err = run(&mut s, &[("cost", &cost), ("sf", &sf)], "out").unwrap_err();
    assert!(err.to_string().contains("CostVolumeWarp"), "{err}");

    let mut s = session("single_entropy.onnx").unwrap();
    let logits = arr(&[1, 2, 3, 4, 5], vec![0.0; 120]);
    let err = run(&mut s, &[("logits", &logits)], "out").unwrap_err();
    assert!(err.to_string().contains("Entropy"), "{err}");

    let mut s = session("single_entropy_fusion.onnx").unwrap();
    let w = arr(&[1, 2, 4, 5], vec![0.5; 40]);
    let warped = arr(&[1, 2, 2, 4, 5], vec![1.0; 80]);
    let err = run(&mut s, &[("cost", &cost), ("warped_cost", &warped), ("w", &w)], "out").unwrap_err();
    assert!(err.to_string().contains("EntropyFusion: input `warped_cost`"), "{err}");
}

#[test]
fn nan_and_huge_flows_give_the_documented_output() {
    let mut s = session("single_spatial_warp.onnx").unwrap();
    let x = arr(&[1, 1, 2, 2], vec![1.0; 4]);
    let flow = arr(&[1, 2, 2, 2], vec![f32::NAN, f32::INFINITY, 1e30, 0.0, 0.0, 0.0, 0.0, -1e38]);
    let got = run(&mut s, &[("x", &x), ("flow", &flow)], "out").unwrap();
    assert_eq!(got.data, vec![0.0; 4]);

    let mut s = session("single_cost_volume_warp.onnx").unwrap();
    let cost: Vec<f32> = (0..12).map(|v| v as f32).collect();
    let cost = arr(&[1, 1, 3, 1, 4], cost);
    // dxR = -1e30 everywhere: the disparity coordinate clamps to the last plane (border).
    let mut sf = vec![0.0; 16];
    sf[4..8].fill(-1e30);
    let got = run(&mut s, &[("cost", &cost), ("sf", &arr(&[1, 4, 1, 4], sf.clone()))], "out").unwrap();
    assert_eq!(got.data, [8., 9., 10., 11.].repeat(3));
    sf[0] = f32::NAN; // dxL NaN at column 0: zero for every disparity there
    let got = run(&mut s, &[("cost", &cost), ("sf", &arr(&[1, 4, 1, 4], sf))], "out").unwrap();
    assert_eq!(got.data, [0., 9., 10., 11.].repeat(3));

    let mut s = session("single_entropy.onnx").unwrap();
    let logits = arr(&[1, 1, 3, 1, 2], vec![1.0, f32::NAN, f32::NEG_INFINITY, 2.0, 1.0, 2.0]);
    let got = run(&mut s, &[("logits", &logits)], "out").unwrap();
    // pixel 0: [1, -inf, 1] (a zero probability) -> log 2; pixel 1: [NaN, 2, 2] -> NaN.
    assert!((got.data[0] - 2f32.ln()).abs() < 1e-6, "{:?}", got.data);
    assert!(got.data[1].is_nan(), "{:?}", got.data);
}
