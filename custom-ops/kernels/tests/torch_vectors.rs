//! Each kernel against the torch reference (`export/tes_export/ops.py`), within 1e-5 (the
//! disparity within 1e-4 px: `testdata::tolerance`), and
//! SpatialWarp against the ONNX backend GridSample cases with its semantics.

#[path = "../../testdata.rs"]
mod testdata;

use testdata::{assert_close, cases, crop, load};

fn arr4(s: &[usize]) -> [usize; 4] {
    s.try_into().expect("rank 4")
}

fn arr5(s: &[usize]) -> [usize; 5] {
    s.try_into().expect("rank 5")
}

#[test]
fn spatial_warp_matches_torch() {
    let v = load("spatial_warp");
    assert!(cases(&v).len() >= 4);
    for k in cases(&v) {
        let (x, flow, want) = (&v[&format!("{k}/x")], &v[&format!("{k}/flow")], &v[&format!("{k}/out")]);
        let mut out = vec![f32::NAN; want.data.len()];
        tes_kernels::spatial_warp(&x.data, arr4(&x.shape), &flow.data, &mut out).unwrap();
        assert_close(&out, &want.data, 1e-5, &format!("spatial_warp/{k}"));
    }
}

#[test]
fn cost_volume_warp_matches_torch() {
    let v = load("cost_volume_warp");
    assert!(cases(&v).len() >= 3);
    for k in cases(&v) {
        let (cost, sf, want) = (&v[&format!("{k}/cost")], &v[&format!("{k}/sf")], &v[&format!("{k}/out")]);
        let mut out = vec![f32::NAN; want.data.len()];
        tes_kernels::cost_volume_warp(&cost.data, arr5(&cost.shape), &sf.data, &mut out).unwrap();
        assert_close(&out, &want.data, 1e-5, &format!("cost_volume_warp/{k}"));
    }
}

#[test]
fn entropy_matches_torch() {
    let v = load("entropy");
    assert!(cases(&v).len() >= 3);
    for k in cases(&v) {
        let (logits, want) = (&v[&format!("{k}/logits")], &v[&format!("{k}/out")]);
        let mut out = vec![f32::NAN; want.data.len()];
        tes_kernels::entropy(&logits.data, arr5(&logits.shape), &mut out).unwrap();
        assert_close(&out, &want.data, 1e-5, &format!("entropy/{k}"));
    }
}

#[test]
fn disparity_regression_matches_torch() {
    let v = load("disparity_regression");
    assert!(cases(&v).len() >= 3);
    for k in cases(&v) {
        let (logits, want) = (&v[&format!("{k}/logits")], &v[&format!("{k}/out")]);
        let mut out = vec![f32::NAN; want.data.len()];
        tes_kernels::disparity_regression(&logits.data, arr5(&logits.shape), &mut out).unwrap();
        assert_close(&out, &want.data, testdata::tolerance("disparity_regression"), &format!("disparity_regression/{k}"));
    }
}

#[test]
fn entropy_fusion_matches_torch() {
    let v = load("entropy_fusion");
    assert!(cases(&v).len() >= 2);
    for k in cases(&v) {
        let g = |t: &str| &v[&format!("{k}/{t}")];
        let mut out = vec![f32::NAN; g("out").data.len()];
        tes_kernels::entropy_fusion(&g("cost").data, &g("warped_cost").data, arr5(&g("cost").shape), &g("w").data, &mut out)
            .unwrap();
        assert_close(&out, &g("out").data, 1e-5, &format!("entropy_fusion/{k}"));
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
