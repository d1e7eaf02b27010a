//! The process-wide ONNX Runtime environment, loaded from a shared library at run time.
//!
//! ONNX Runtime allows one environment per process, so the first [`environment`] call loads the
//! library (from the path given, else `ORT_DYLIB_PATH`) and later calls reuse it; a failed load
//! is not cached, so a caller may retry with another path.

use crate::error::{Result, RuntimeError};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

static ENV: Mutex<Option<(ort::environment::Environment, PathBuf)>> = Mutex::new(None);

/// Which library a load would use: `explicit`, else `ORT_DYLIB_PATH`, else an error saying how
/// to provide one.
pub fn library_path(explicit: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = explicit {
        return Ok(p.to_path_buf());
    }
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if !p.is_empty() => Ok(PathBuf::from(p)),
        _ => Err(RuntimeError::OrtLibraryMissing),
    }
}

/// The ONNX Runtime environment, loading the library on first use.
pub fn environment(explicit: Option<&Path>) -> Result<ort::environment::Environment> {
    let mut guard = ENV.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((env, _)) = guard.as_ref() {
        return Ok(env.clone());
    }
    let path = library_path(explicit)?;
    if !path.is_file() {
        return Err(RuntimeError::OrtLibraryLoad { path, message: "no such file".into() });
    }
    let builder = ort::init_from(&path)
        .map_err(|e| RuntimeError::OrtLibraryLoad { path: path.clone(), message: e.to_string() })?;
    let env = builder
        .with_name("tes")
        .with_telemetry(false)
        .build()
        .map_err(|e| RuntimeError::OrtLibraryLoad { path: path.clone(), message: e.to_string() })?;
    *guard = Some((env.clone(), path));
    Ok(env)
}

/// The library the environment was loaded from, if it is loaded.
pub fn loaded_library() -> Option<PathBuf> {
    ENV.lock().unwrap_or_else(|p| p.into_inner()).as_ref().map(|(_, p)| p.clone())
}
