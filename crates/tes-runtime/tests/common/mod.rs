//! Test package: the exporter's small MVSEC step (`--size 72x96`, random golden weights),
//! converted with `tes_model::convert`. Exported once per exporter tree (code and configs) and cached under
//! target/ (`CARGO_TARGET_TMPDIR`); `TES_TEST_PACKAGE` names a ready package instead.
//! The exporter runs with `TES_PYTHON`, else the workspace's `.venv/bin/python`, else `python3`.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("TES_PYTHON") {
        return p.into();
    }
    let venv = root().join(".venv/bin/python");
    if venv.exists() {
        venv
    } else {
        "python3".into()
    }
}

/// A cache key over every input that shapes the package: the whole exporter tree (Python
/// modules at any depth, the network configs, any other data file it reads), its
/// `pyproject.toml` and tes-model's sources, by relative path and content.
fn source_hash() -> String {
    use std::hash::{Hash, Hasher};
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap().filter_map(|e| e.ok()) {
            let p = e.path();
            let name = e.file_name();
            if p.is_dir() {
                if name != "__pycache__" {
                    walk(&p, out);
                }
            } else if p.extension().is_none_or(|x| x != "pyc") {
                out.push(p);
            }
        }
    }
    let export = root().join("export");
    let mut files = vec![export.join("pyproject.toml")];
    walk(&export.join("tes_export"), &mut files);
    files.sort();
    // And the converter: what `tes convert` writes (e.g. its convolution lowering) changes the
    // package as much as the exporter does.
    walk(&root().join("crates/tes-model/src"), &mut files);
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for f in files {
        f.strip_prefix(root()).unwrap().hash(&mut h);
        std::fs::read(&f).unwrap().hash(&mut h);
    }
    format!("{:016x}", h.finish())
}

/// The package directory (built on first use in this process, or found in the cache).
pub fn package() -> &'static Path {
    static PKG: OnceLock<PathBuf> = OnceLock::new();
    PKG.get_or_init(|| {
        if let Some(p) = std::env::var_os("TES_TEST_PACKAGE") {
            return p.into();
        }
        let cache = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("tes-runtime-pkg-{}", source_hash()));
        let pkg = cache.join("pkg");
        if pkg.join("manifest.json").exists() {
            return pkg;
        }
        std::fs::create_dir_all(&cache).unwrap();
        let export = cache.join("export");
        let status = std::process::Command::new(python())
            .args(["-m", "tes_export", "export", "--config", "mvsec", "--size", "72x96", "--ops", "tes", "--frames", "3", "--out"])
            .arg(&export)
            .current_dir(root().join("export"))
            .status()
            .unwrap_or_else(|e| panic!("cannot run the exporter with {}: {e} (set TES_PYTHON)", python().display()));
        assert!(status.success(), "the exporter failed ({status}); set TES_PYTHON to a python with tes_export installed");
        let tmp = cache.join(format!("pkg.tmp{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        tes_model::convert(
            &export.join("model.onnx"),
            &tmp,
            &tes_model::ConvertOptions { golden: Some(export.join("golden.safetensors")), ..Default::default() },
        )
        .expect("tes convert of the exported model");
        if std::fs::rename(&tmp, &pkg).is_err() {
            // Another test process won the race.
            let _ = std::fs::remove_dir_all(&tmp);
        }
        pkg
    })
}

/// A copy of the package with `edit` applied to its manifest JSON (the manifest itself carries
/// no checksum, so this models a hand-edited or differently versioned package).
pub fn edited_package(name: &str, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let src = package();
    let dst = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("tes-runtime-edit-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    let mpath = dst.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(&mpath).unwrap()).unwrap();
    edit(&mut m);
    std::fs::write(&mpath, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    dst
}

pub fn ort_library() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        return Some(p.into());
    }
    let p = root().join(".venv/lib/python3.11/site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1");
    p.exists().then_some(p)
}

pub fn options(mode: tes_runtime::Mode) -> tes_runtime::ModelOptions {
    tes_runtime::ModelOptions {
        mode,
        intra_threads: 1,
        ort_library: Some(ort_library().expect("ONNX Runtime library: set ORT_DYLIB_PATH (see docs/runtime.md)")),
        ..Default::default()
    }
}
