//! `tes_runtime::locate`: the ONNX Runtime library's search order on a fake repository (own test
//! binary, one test: it sets process-wide environment variables).

use std::path::PathBuf;

use tes_runtime::locate::{ort_library, python, repo_root, OrtLibrarySource, ORT_LIBRARY_FILE};

#[test]
fn search_order_given_then_environment_then_the_repositorys_venv() {
    let repo = std::env::temp_dir().join(format!("tes-locate-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&repo);
    let capi = repo.join(".venv/lib/python3.11/site-packages/onnxruntime/capi");
    std::fs::create_dir_all(&capi).unwrap();
    std::fs::create_dir_all(repo.join(".venv/bin")).unwrap();
    std::fs::write(capi.join(ORT_LIBRARY_FILE), b"").unwrap();
    std::fs::write(repo.join(".venv/bin/python"), b"").unwrap();
    std::env::set_var("TES_ROOT", &repo);
    std::env::remove_var("ORT_DYLIB_PATH");
    std::env::remove_var("TES_PYTHON");

    assert_eq!(repo_root(), Some(repo.clone()));
    // The wheel in the repository's .venv, when nothing is given.
    assert_eq!(ort_library(None), Some((capi.join(ORT_LIBRARY_FILE), OrtLibrarySource::RepoVenv)));
    // A wheel of another ONNX Runtime version: its library, whatever its suffix.
    std::fs::remove_file(capi.join(ORT_LIBRARY_FILE)).unwrap();
    std::fs::write(capi.join("libonnxruntime.so.1.32.0"), b"").unwrap();
    assert_eq!(ort_library(None), Some((capi.join("libonnxruntime.so.1.32.0"), OrtLibrarySource::RepoVenv)));
    // ORT_DYLIB_PATH before the .venv; an empty one counts as unset.
    std::env::set_var("ORT_DYLIB_PATH", "/elsewhere/libonnxruntime.so");
    assert_eq!(ort_library(None), Some((PathBuf::from("/elsewhere/libonnxruntime.so"), OrtLibrarySource::Environment)));
    std::env::set_var("ORT_DYLIB_PATH", "");
    assert_eq!(ort_library(None).map(|(_, s)| s), Some(OrtLibrarySource::RepoVenv));
    // A given path before everything, returned as given (loading it says what is wrong).
    let given = PathBuf::from("/given/libonnxruntime.so");
    assert_eq!(ort_library(Some(&given)), Some((given, OrtLibrarySource::Given)));
    // The repository's Python is its .venv's, unless TES_PYTHON names one.
    assert_eq!(python(Some(&repo)), repo.join(".venv/bin/python"));
    std::env::set_var("TES_PYTHON", "/opt/py/bin/python3");
    assert_eq!(python(Some(&repo)), PathBuf::from("/opt/py/bin/python3"));

    std::fs::remove_dir_all(&repo).unwrap();
}
