//! Each operator of the table against the torch reference (`export/tes_export/ops.py`), within 1e-5 (the
//! disparity within 1e-4 px: `testdata::tolerance`), and
//! SpatialWarp against the ONNX backend GridSample cases with its semantics.

#[path = "../../testdata.rs"]
mod testdata;

use testdata::{assert_close, cases, crop, load};

fn arr4(s: &[usize]) -> [usize; 4] {
    s.try_into().expect("rank 4")
}

/// Every operator of the table through its table entry (the shape rule, then the kernel), the
/// way every adapter calls it: output shape and values as torch's.
#[test]
fn every_operator_matches_torch() {
    for (op, inputs, sig) in testdata::ops() {
        let v = load(&op);
        assert!(cases(&v).len() >= 2, "{op}: too few cases");
        for k in cases(&v) {
            let ins: Vec<&testdata::Array> = inputs.iter().map(|i| &v[&format!("{k}/{i}")]).collect();
            let want = &v[&format!("{k}/out")];
            let shapes: Vec<Vec<i64>> = ins.iter().map(|a| tes_kernels::operators::to_i64(&a.shape)).collect();
            let shapes: Vec<&[i64]> = shapes.iter().map(|s| &**s).collect();
            let call = sig.check(&shapes).unwrap();
            assert_eq!(call.output_shape, want.shape, "{op}/{k}");
            let mut out = vec![f32::NAN; want.data.len()];
            let data: Vec<&[f32]> = ins.iter().map(|a| &a.data[..]).collect();
            call.run(&data, &mut out).unwrap();
            assert_close(&out, &want.data, testdata::tolerance(&op), &format!("{op}/{k}"));
        }
    }
}

#[test]
fn spatial_warp_passes_onnx_gridsample_cases() {
    let v = load("gridsample");
    assert!(!cases(&v).is_empty());
    for k in cases(&v) {
        let (x, flow, want) = (&v[&format!("{k}/x")], &v[&format!("{k}/flow")], &v[&format!("{k}/expected")]);
        let mut out = vec![f32::NAN; x.data.len()];
        tes_kernels::spatial_warp(&x.data, arr4(&x.shape), &flow.data, &mut out).unwrap();
        let out = testdata::Array { shape: x.shape.clone(), data: out };
        assert_close(&crop(&out, want.shape[2], want.shape[3]), &want.data, 1e-5, &k);
    }
}
