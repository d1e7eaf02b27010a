//! The build without the `tract` feature (the demo's): tract is refused with a typed error, a
//! conversion without given types says it needs the analysis, and one typed by running the
//! graph on ONNX Runtime works. In the full build the same calls succeed. CI runs this file
//! both ways (`scripts/test.sh`).

mod common;

use tes_model::{ConvertOptions, PackageError};
use tes_runtime::{shapes, Backend, Mode, Model, RuntimeError};

fn shipped() -> std::path::PathBuf {
    common::root().join("models/mvsec-synthetic")
}

fn out_dir(name: &str) -> std::path::PathBuf {
    let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("tes-lean-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn tract_is_there_exactly_when_built() {
    assert_eq!(Backend::Tract.is_built(), cfg!(feature = "tract"));
    assert!(Backend::Ort.is_built());
    let lib = common::ort_library().expect("ONNX Runtime library: set ORT_DYLIB_PATH");
    let types = shapes::tensor_types_by_running(
        &tes_model::graph::decode_model(&std::fs::read(shipped().join("model.onnx")).unwrap()).unwrap(),
        Some(&lib),
    )
    .unwrap();
    let pkg = out_dir("pkg");
    tes_model::convert(&shipped().join("model.onnx"), &pkg, &ConvertOptions { tensor_types: Some(types), ..Default::default() })
        .unwrap();
    let loaded = Model::load(&pkg, Backend::Tract, &common::options(Mode::Split));
    if cfg!(feature = "tract") {
        loaded.expect("tract loads the package");
    } else {
        match loaded {
            Err(e @ RuntimeError::BackendNotBuilt { backend: "tract" }) => {
                assert!(e.to_string().contains("cargo build --release -p tes-cli"), "{e}")
            }
            other => panic!("expected BackendNotBuilt, got {:?}", other.err()),
        }
    }
    Model::load(&pkg, Backend::Ort, &common::options(Mode::Split)).expect("ort loads the package in every build");
    let _ = std::fs::remove_dir_all(pkg);
}

#[test]
fn converting_without_types_needs_tract() {
    let out = out_dir("untyped");
    let r = tes_model::convert(&shipped().join("model.onnx"), &out, &ConvertOptions::default());
    if cfg!(feature = "tract") {
        r.expect("tract's analysis types the cut");
    } else {
        assert!(matches!(r, Err(PackageError::NoShapeAnalysis)), "{:?}", r.err());
        assert!(!out.exists(), "a refused conversion leaves nothing");
    }
    let _ = std::fs::remove_dir_all(out);
}
