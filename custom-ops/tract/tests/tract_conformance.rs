//! The tes operators through tract: the torch vectors, the ONNX GridSample cases, the four-op
//! graph, and bad input (a tract error, or the documented output, never a panic).

#[path = "../../testdata.rs"]
mod testdata;

use testdata::{Array, arr, assert_close, cases, crop, load};
use tract_onnx::prelude::*;

fn onnx() -> tract_onnx::Onnx {
    let mut onnx = tract_onnx::onnx();
    tes_ops_tract::register(&mut onnx);
    onnx
}

fn model(name: &str) -> TractResult<Arc<TypedRunnableModel>> {
    onnx().model_for_path(testdata::dir().join(name))?.into_optimized()?.into_runnable()
}

fn run(model: &Arc<TypedRunnableModel>, inputs: &[&Array]) -> TractResult<TVec<Array>> {
    let values = inputs
        .iter()
        .map(|a| Ok(Tensor::from_shape(&a.shape, &a.data)?.into_tvalue()))
        .collect::<TractResult<TVec<_>>>()?;
    model
        .run(values)?
        .into_iter()
        .map(|t| Ok(Array { shape: t.shape().to_vec(), data: t.try_as_plain_ram()?.as_slice::<f32>()?.to_vec() }))
        .collect()
}

#[test]
fn torch_vectors_through_tract() {
    for (op, inputs, _) in testdata::ops() {
        let op = op.as_str();
        let v = load(op);
        let m = model(&format!("single_{op}.onnx")).unwrap();
        for k in cases(&v) {
            let ins: Vec<&Array> = inputs.iter().map(|&i| &v[&format!("{k}/{i}")]).collect();
            let got = run(&m, &ins).unwrap();
            let want = &v[&format!("{k}/out")];
            assert_eq!(got[0].shape, want.shape, "{op}/{k}");
            assert_close(&got[0].data, &want.data, testdata::tolerance(op), &format!("tract {op}/{k}"));
        }
    }
}

#[test]
fn onnx_gridsample_cases_through_tract() {
    let v = load("gridsample");
    let m = model("single_spatial_warp.onnx").unwrap();
    for k in cases(&v) {
        let (x, flow, want) = (&v[&format!("{k}/x")], &v[&format!("{k}/flow")], &v[&format!("{k}/expected")]);
        let got = run(&m, &[x, flow]).unwrap();
        assert_close(&crop(&got[0], want.shape[2], want.shape[3]), &want.data, 1e-5, &k);
    }
}

#[test]
fn four_op_graph_matches_torch() {
    let v = load("four_ops");
    let m = model("four_ops.onnx").unwrap();
    let names = ["feat", "flow", "prev_cost", "sf", "logits", "cost", "w"];
    let got = run(&m, &names.map(|n| &v[n])).unwrap();
    for (out, g) in ["warped_feat", "warped_entropy", "fused_cost"].iter().zip(&got) {
        assert_eq!(g.shape, v[*out].shape, "{out}");
        assert_close(&g.data, &v[*out].data, 1e-5, out);
    }
}

#[test]
fn graphs_the_operators_cannot_run_are_refused_at_load() {
    for (file, needle) in [
        ("bad_dtype.onnx", ""),
        ("bad_static_shape.onnx", ""),
        ("bad_domain.onnx", "registered for domain \"tes\" only"),
        ("bad_version.onnx", "version 1 or later"),
    ] {
        let err = model(file).err().unwrap_or_else(|| panic!("{file} loaded"));
        assert!(format!("{err:?}").contains(needle), "{file}: {err:?}");
    }
}

#[test]
fn mismatched_shapes_are_an_error_at_run() {
    let m = model("single_spatial_warp.onnx").unwrap();
    let x = arr(&[1, 2, 4, 5], vec![1.0; 40]);
    // The graph names N, H, W once for both inputs, so tract itself refuses a clash on those
    // symbols while setting the inputs (before any node runs; ONNX Runtime leaves that to the
    // kernel); the two-channel flow is only the kernel's rule.
    for (flow_shape, needle) in [
        ([1, 2, 4, 6], "Clashing resolution for expression. W=5 != 6"),
        ([1, 3, 4, 5], "SpatialWarp: input `flow` must have shape"),
        ([2, 2, 4, 5], "Clashing resolution for expression. N=1 != 2"),
        ([1, 2, 5, 4], "Clashing resolution for expression. H=4 != 5"),
    ] {
        let flow = arr(&flow_shape, vec![0.0; flow_shape.iter().product()]);
        let err = run(&m, &[&x, &flow]).unwrap_err();
        assert!(format!("{err:?}").contains(needle), "{flow_shape:?}: {err:?}");
    }
    let flow3 = arr(&[1, 2, 20], vec![0.0; 40]);
    assert!(run(&m, &[&x, &flow3]).is_err());

    let m = model("single_cost_volume_warp.onnx").unwrap();
    let cost = arr(&[1, 2, 3, 4, 5], vec![1.0; 120]);
    let sf = arr(&[1, 2, 4, 5], vec![0.0; 40]);
    let err = run(&m, &[&cost, &sf]).unwrap_err();
    assert!(format!("{err:?}").contains("CostVolumeWarp"), "{err:?}");

    let m = model("single_entropy.onnx").unwrap();
    let logits = arr(&[1, 2, 3, 4, 5], vec![0.0; 120]);
    let err = run(&m, &[&logits]).unwrap_err();
    assert!(format!("{err:?}").contains("Entropy"), "{err:?}");

    let m = model("single_entropy_fusion.onnx").unwrap();
    let w = arr(&[1, 2, 4, 5], vec![0.5; 40]);
    let warped = arr(&[1, 2, 2, 4, 5], vec![1.0; 80]);
    let err = run(&m, &[&cost, &warped, &w]).unwrap_err();
    // `cost` and `warped_cost` share D in the graph: tract's clash, as above.
    assert!(format!("{err:?}").contains("Clashing resolution for expression. D=3 != 2"), "{err:?}");
    let w3 = arr(&[1, 3, 4, 5], vec![0.5; 60]);
    let err = run(&m, &[&cost, &cost, &w3]).unwrap_err();
    assert!(format!("{err:?}").contains("EntropyFusion: input `w` must have shape"), "{err:?}");
}

#[test]
fn wrong_dtype_at_run_is_an_error() {
    let m = model("single_spatial_warp.onnx").unwrap();
    let x = Tensor::from_shape(&[1, 1, 2, 2], &[1.0f64; 4]).unwrap().into_tvalue();
    let flow = Tensor::from_shape(&[1, 2, 2, 2], &[0.0f32; 8]).unwrap().into_tvalue();
    assert!(m.run(tvec![x, flow]).is_err());
}

#[test]
fn nan_and_huge_flows_give_the_documented_output() {
    let m = model("single_spatial_warp.onnx").unwrap();
    let x = arr(&[1, 1, 2, 2], vec![1.0; 4]);
    let flow = arr(&[1, 2, 2, 2], vec![f32::NAN, f32::INFINITY, 1e30, 0.0, 0.0, 0.0, 0.0, -1e38]);
    assert_eq!(run(&m, &[&x, &flow]).unwrap()[0].data, vec![0.0; 4]);

    let m = model("single_cost_volume_warp.onnx").unwrap();
    let cost = arr(&[1, 1, 3, 1, 4], (0..12).map(|v| v as f32).collect());
    let mut sf = vec![0.0; 16];
    sf[4..8].fill(-1e30);
    let got = run(&m, &[&cost, &arr(&[1, 4, 1, 4], sf.clone())]).unwrap();
    assert_eq!(got[0].data, [8., 9., 10., 11.].repeat(3));
    sf[0] = f32::NAN;
    let got = run(&m, &[&cost, &arr(&[1, 4, 1, 4], sf)]).unwrap();
    assert_eq!(got[0].data, [0., 9., 10., 11.].repeat(3));

    let m = model("single_entropy.onnx").unwrap();
    let logits = arr(&[1, 1, 3, 1, 2], vec![1.0, f32::NAN, f32::NEG_INFINITY, 2.0, 1.0, 2.0]);
    let got = run(&m, &[&logits]).unwrap();
    assert!((got[0].data[0] - 2f32.ln()).abs() < 1e-6, "{:?}", got[0].data);
    assert!(got[0].data[1].is_nan(), "{:?}", got[0].data);
}
