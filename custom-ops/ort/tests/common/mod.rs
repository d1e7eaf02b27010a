//! The ONNX Runtime environment of the ort test binaries (each binary is one process, with one
//! environment).
//!
//! The library is `$ORT_DYLIB_PATH`, else the Python wheel's copy in the workspace's `.venv`
//! (what `scripts/setup.sh` exports); the tests fail if neither exists.
#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::session::Session;

pub fn ort_library() -> PathBuf {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        return p.into();
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../.venv/lib/python3.11/site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1")
}

pub fn env() -> &'static Environment {
    static ENV: OnceLock<Environment> = OnceLock::new();
    ENV.get_or_init(|| {
        let lib = ort_library();
        assert!(lib.exists(), "ONNX Runtime library {} not found: set ORT_DYLIB_PATH", lib.display());
        ort::init_from(&lib)
            .unwrap_or_else(|e| panic!("loading {}: {e}", lib.display()))
            .build()
            .expect("ONNX Runtime environment")
    })
}

/// A one-thread session of `custom-ops/testdata/<name>` with the tes operators.
pub fn session(dir: &std::path::Path, name: &str) -> ort::Result<Session> {
    let path = dir.join(name);
    let builder = Session::builder(env())?.with_intra_threads(1).map_err(ort::Error::<()>::from)?;
    tes_ops_ort::commit_with_operators(builder, |b| b.commit_from_file(path))
}
