//! A missing ONNX Runtime library is a typed error that says how to provide it (own test
//! binary: the library is loaded once per process).

mod common;

use tes_runtime::{Backend, Mode, Model, ModelOptions, RuntimeError};

#[test]
fn missing_library_is_a_typed_error_with_instructions() {
    let pkg = common::package();
    // Neither an option nor ORT_DYLIB_PATH.
    std::env::remove_var("ORT_DYLIB_PATH");
    let opts = ModelOptions { mode: Mode::Split, ort_library: None, ..Default::default() };
    let e = Model::load(pkg, Backend::Ort, &opts).err().expect("no library: refused");
    assert!(matches!(e, RuntimeError::OrtLibraryMissing), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("ORT_DYLIB_PATH") && msg.contains("onnxruntime==1.31.1") && msg.contains("libonnxruntime.so.1.31.1"), "{msg}");
    // A path that is not a library.
    let bogus = std::env::temp_dir().join("no-such-libonnxruntime.so");
    let opts = ModelOptions { ort_library: Some(bogus.clone()), ..opts };
    let e = Model::load(pkg, Backend::Ort, &opts).err().expect("bad path: refused");
    assert!(matches!(e, RuntimeError::OrtLibraryLoad { ref path, .. } if *path == bogus), "{e}");
    assert!(e.to_string().contains("ORT_DYLIB_PATH"), "{e}");
    // tract needs no library (whatever else it may say about the graph).
    if let Err(e) = Model::load(pkg, Backend::Tract, &opts) {
        assert!(!matches!(e, RuntimeError::OrtLibraryMissing | RuntimeError::OrtLibraryLoad { .. }), "{e}");
    }
    // After the failures, the right library still loads (failures are not cached).
    if let Some(lib) = common::ort_library() {
        let opts = ModelOptions { ort_library: Some(lib), ..opts };
        Model::load(pkg, Backend::Ort, &opts).expect("loads with the library");
    }
}
