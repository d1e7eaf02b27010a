//! `shapes::tensor_types_by_running` (how a build without tract types the tensors `convert`
//! cuts at) against tract's static analysis, on the shipped model: the same package interface,
//! the same types wherever tract knows one, and a package that reproduces torch's golden clip.

mod common;

use std::collections::HashMap;
use tes_model::{pb, ConvertOptions, Package, Step};
use tes_runtime::golden::{compare, golden_frames, run_clip, GoldenClip, Tolerance};
use tes_runtime::{shapes, Backend, Mode, Model, RuntimeError};

fn shipped() -> std::path::PathBuf {
    common::root().join("models/mvsec-synthetic")
}

fn convert_into(name: &str, tensor_types: Option<HashMap<String, tes_model::types::TypeInfo>>) -> std::path::PathBuf {
    let out = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("tes-shapes-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let opts = ConvertOptions { golden: Some(shipped().join("golden.safetensors")), tensor_types, ..Default::default() };
    tes_model::convert(&shipped().join("model.onnx"), &out, &opts).unwrap();
    out
}

fn load_model() -> pb::ModelProto {
    tes_model::graph::decode_model(&std::fs::read(shipped().join("model.onnx")).unwrap()).unwrap()
}

#[test]
#[cfg_attr(not(feature = "tract"), ignore = "compares with tract's analysis: the `tract` feature")]
fn running_types_make_the_package_tract_makes() {
    let lib = common::ort_library().expect("ONNX Runtime library: set ORT_DYLIB_PATH");
    let types = shapes::tensor_types_by_running(&load_model(), Some(&lib)).unwrap();
    let by_tract = convert_into("tract", None);
    let by_running = convert_into("running", Some(types));
    let (a, b) = (Package::load(&by_tract).unwrap(), Package::load(&by_running).unwrap());
    let (mut ma, mut mb) = (a.manifest.clone(), b.manifest.clone());
    ma.files.clear();
    mb.files.clear();
    assert_eq!(serde_json::to_value(&ma).unwrap(), serde_json::to_value(&mb).unwrap(), "manifests differ");
    for step in a.manifest.plan.iter().filter(|s| matches!(s, Step::Subgraph { .. })) {
        let (ga, gb) = (a.subgraph_model(step).unwrap(), b.subgraph_model(step).unwrap());
        let (ga, gb) = (ga.graph.unwrap(), gb.graph.unwrap());
        assert_eq!(ga.node, gb.node);
        assert_eq!((&ga.input, &ga.output), (&gb.input, &gb.output), "{step:?}: interface differs");
        // Running knows every tensor's type; tract some: each of tract's is found, the same.
        let known: HashMap<&str, &pb::ValueInfoProto> = gb.value_info.iter().map(|v| (v.name.as_str(), v)).collect();
        for v in &ga.value_info {
            assert_eq!(known.get(v.name.as_str()).copied(), Some(v), "{step:?}: `{}`", v.name);
        }
    }
    // And the package runs torch's golden clip.
    let m = Model::load(&by_running, Backend::Ort, &common::options(Mode::Split)).unwrap();
    let clip = GoldenClip::of_package(&by_running).unwrap();
    let got = run_clip(&m, &clip).unwrap();
    let cmp = compare(&golden_frames(&clip, &b.manifest.states), &got, Tolerance::default());
    assert!(cmp.first_divergence.is_none(), "{:?}", cmp.first_divergence);
    let d = cmp.tensors.iter().find(|t| t.name == "disparity").unwrap();
    assert!(d.max_abs <= 1e-4 && d.frames == clip.frames.len(), "{d:?}");
    let _ = std::fs::remove_dir_all(by_tract);
    let _ = std::fs::remove_dir_all(by_running);
}

#[test]
fn a_dynamic_input_is_refused() {
    let lib = common::ort_library().expect("ONNX Runtime library: set ORT_DYLIB_PATH");
    let mut m = load_model();
    let g = m.graph.as_mut().unwrap();
    let input = g.input.iter_mut().find(|i| i.name == "voxel_left").expect("voxel_left input");
    let Some(pb::TypeProto { value: Some(pb::type_proto::Value::TensorType(t)), .. }) = input.r#type.as_mut() else {
        panic!("voxel_left is not a tensor")
    };
    t.shape.as_mut().unwrap().dim[2].value = Some(pb::tensor_shape_proto::dimension::Value::DimParam("height".into()));
    match shapes::tensor_types_by_running(&m, Some(&lib)) {
        Err(RuntimeError::Unsupported(msg)) => assert!(msg.contains("voxel_left") && msg.contains("static"), "{msg}"),
        other => panic!("expected Unsupported, got {:?}", other.map(|t| t.len())),
    }
}
