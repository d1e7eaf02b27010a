//! Finding what the tools need on this machine, in one place: the repository checkout, its
//! Python (for the exporter and the Python benchmarks) and the ONNX Runtime shared library.
//! Every `tes` command that loads a model asks here. [`crate::Model::load`] itself searches
//! nothing (its library is `ModelOptions::ort_library`, else `ORT_DYLIB_PATH`): a library does
//! not start `python3` behind its caller's back; the command-line tool does, once.

use std::path::{Path, PathBuf};

use crate::error::ORT_LIBRARY_HINT;

/// The file name ONNX Runtime's wheel ships and `ort` (API 31) was built against.
pub const ORT_LIBRARY_FILE: &str = "libonnxruntime.so.1.31.1";

/// The repository checkout: `$TES_ROOT`, else the first ancestor of the working directory or of
/// the running executable (`target/debug/tes` lies inside it) that holds `export/pyproject.toml`
/// and `models/`.
pub fn repo_root() -> Option<PathBuf> {
    if let Some(r) = std::env::var_os("TES_ROOT").filter(|r| !r.is_empty()) {
        return Some(PathBuf::from(r));
    }
    let mut starts = Vec::new();
    starts.extend(std::env::current_dir().ok());
    starts.extend(std::env::current_exe().ok().and_then(|e| e.canonicalize().ok()));
    starts.into_iter().find_map(|start| {
        start.ancestors().find(|d| d.join("export/pyproject.toml").is_file() && d.join("models").is_dir()).map(Path::to_path_buf)
    })
}

/// The Python with `tes_export`: `$TES_PYTHON`, else the repository's `.venv/bin/python`, else
/// `python3`.
pub fn python(root: Option<&Path>) -> PathBuf {
    if let Some(p) = std::env::var_os("TES_PYTHON").filter(|p| !p.is_empty()) {
        return p.into();
    }
    if let Some(venv) = root.map(|r| r.join(".venv/bin/python")).filter(|p| p.exists()) {
        return venv;
    }
    "python3".into()
}

/// Where a found ONNX Runtime library came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum OrtLibrarySource {
    /// Given by the caller (`--ort-lib`).
    Given,
    /// `$ORT_DYLIB_PATH`.
    Environment,
    /// The `onnxruntime` wheel in the repository's `.venv`.
    RepoVenv,
    /// The `onnxruntime` package importable by `python3`.
    Python,
    /// A directory of the system's library path.
    System,
}

impl std::fmt::Display for OrtLibrarySource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            OrtLibrarySource::Given => "given",
            OrtLibrarySource::Environment => "ORT_DYLIB_PATH",
            OrtLibrarySource::RepoVenv => "the repository's .venv",
            OrtLibrarySource::Python => "python3's onnxruntime",
            OrtLibrarySource::System => "the system library path",
        })
    }
}

/// The ONNX Runtime library file in a wheel's `onnxruntime/capi` folder.
fn in_capi(capi: &Path) -> Option<PathBuf> {
    let exact = capi.join(ORT_LIBRARY_FILE);
    if exact.is_file() {
        return Some(exact);
    }
    let mut found: Vec<PathBuf> = std::fs::read_dir(capi)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("libonnxruntime.so")))
        .collect();
    found.sort();
    found.pop()
}

/// `ROOT/.venv/lib/python3.*/site-packages/onnxruntime/capi/libonnxruntime.so*`.
fn in_venv(root: &Path) -> Option<PathBuf> {
    let lib = root.join(".venv/lib");
    let mut pythons: Vec<PathBuf> = std::fs::read_dir(&lib).ok()?.filter_map(|e| e.ok().map(|e| e.path())).collect();
    pythons.sort();
    pythons.iter().rev().find_map(|p| in_capi(&p.join("site-packages/onnxruntime/capi")))
}

/// The library of the `onnxruntime` package `python3` imports, if any.
fn from_python(python: &Path) -> Option<PathBuf> {
    let out = std::process::Command::new(python)
        .args(["-c", "import onnxruntime, os; print(os.path.dirname(onnxruntime.__file__))"])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let dir = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
    in_capi(&dir.join("capi"))
}

/// `libonnxruntime.so*` in `$LD_LIBRARY_PATH` or the usual system library directories.
fn on_system_path() -> Option<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::env::var_os("LD_LIBRARY_PATH").map(|v| std::env::split_paths(&v).collect()).unwrap_or_default();
    for d in ["/usr/local/lib", "/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib"] {
        dirs.push(d.into());
    }
    dirs.iter().find_map(|d| {
        let exact = d.join(ORT_LIBRARY_FILE);
        if exact.is_file() {
            return Some(exact);
        }
        let plain = d.join("libonnxruntime.so");
        plain.is_file().then_some(plain)
    })
}

/// The ONNX Runtime library to load: `explicit`, then `$ORT_DYLIB_PATH`, then the `onnxruntime`
/// wheel in the repository's `.venv`, then the one `python3` imports, then the system library
/// path; `None` when none is found ([`NOT_FOUND`] says how to get one). A given path is
/// returned as given, existing or not (loading it reports what is wrong).
pub fn ort_library(explicit: Option<&Path>) -> Option<(PathBuf, OrtLibrarySource)> {
    if let Some(p) = explicit {
        return Some((p.to_path_buf(), OrtLibrarySource::Given));
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return Some((p.into(), OrtLibrarySource::Environment));
    }
    if let Some(p) = repo_root().as_deref().and_then(in_venv) {
        return Some((p, OrtLibrarySource::RepoVenv));
    }
    if let Some(p) = from_python(Path::new("python3")) {
        return Some((p, OrtLibrarySource::Python));
    }
    on_system_path().map(|p| (p, OrtLibrarySource::System))
}

/// What [`ort_library`] looked at, and how to get the library, for when it found none.
pub const NOT_FOUND: &str = "no ONNX Runtime library found (looked at --ort-lib, ORT_DYLIB_PATH, an onnxruntime wheel \
in the repository's .venv, python3's onnxruntime, and the system library path)";

/// [`NOT_FOUND`] with the instructions.
pub fn not_found_message() -> String {
    format!("{NOT_FOUND}: {ORT_LIBRARY_HINT}")
}
