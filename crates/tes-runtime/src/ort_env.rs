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
    register_shared_arena(&env)
        .map_err(|e| RuntimeError::OrtLibraryLoad { path: path.clone(), message: format!("shared CPU arena: {e}") })?;
    *guard = Some((env.clone(), path));
    Ok(env)
}

/// Registers one CPU arena allocator in the environment, which every session uses
/// (`session.use_env_allocators`), growing by powers of two.
///
/// Why: a split package runs several sessions one after another, and by default each keeps an
/// arena of its own; for MVSEC that held ~125 MB more than a frame needs (docs/runtime.md,
/// memory). Without any arena, large buffers go back to the system and are faulted in again
/// every frame (~17 % slower). Growing by exactly what is asked fragments the arena with the
/// DSEC network's volumes of ever different sizes (peak 2.3 GB instead of 1.8).
fn register_shared_arena(env: &ort::environment::Environment) -> std::result::Result<(), ort::Error> {
    use ort::AsPointer;
    use ort::memory::{AllocationDevice, AllocatorType, MemoryInfo, MemoryType};
    let api = ort::api();
    let keys = [c"arena_extend_strategy".as_ptr()];
    let values = [0usize]; // kNextPowerOfTwo
    let mut cfg = std::ptr::null_mut();
    let info = MemoryInfo::new(AllocationDevice::CPU, 0, AllocatorType::Arena, MemoryType::Default)?;
    // SAFETY: plain ONNX Runtime C API calls on live objects: the key/value arrays outlive the
    // call, `cfg` is released once the allocator (which copies it) is registered, and `env` is
    // the environment every session of this process is built on.
    unsafe {
        ort::Error::result_from_status((api.CreateArenaCfgV2)(keys.as_ptr(), values.as_ptr(), keys.len(), &mut cfg))?;
        let registered = ort::Error::result_from_status((api.CreateAndRegisterAllocator)(env.ptr().cast_mut(), info.ptr(), cfg));
        (api.ReleaseArenaCfg)(cfg);
        registered
    }
}

/// The library the environment was loaded from, if it is loaded.
pub fn loaded_library() -> Option<PathBuf> {
    ENV.lock().unwrap_or_else(|p| p.into_inner()).as_ref().map(|(_, p)| p.clone())
}
