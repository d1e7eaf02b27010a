//! `libtes_ops_pylib.so`: the tes operators (domain `tes`, version 1) for Python onnxruntime.
//!
//! ```python
//! so = onnxruntime.SessionOptions()
//! so.register_custom_ops_library("custom-ops/pylib/target/debug/libtes_ops_pylib.so")
//! session = onnxruntime.InferenceSession("model.onnx", so)
//! ```
//!
//! The operators are the ort adapter of `custom-ops/ort` (its source, compiled here against an
//! ort that takes its C API from the host process instead of loading a library).

// One adapter source for both ort configurations.
#[path = "../../ort/src/lib.rs"]
mod adapter;

use std::ffi::CString;
use std::panic::{AssertUnwindSafe, catch_unwind};

use ort::AsPointer;
use ort::sys::{OrtApiBase, OrtErrorCode, OrtSessionOptions, OrtStatusPtr};

/// Entry point called by `SessionOptions.register_custom_ops_library`.
///
/// # Safety
/// `options` and `api_base` must be the valid pointers ONNX Runtime passes.
#[no_mangle]
pub unsafe extern "C" fn RegisterCustomOps(options: *mut OrtSessionOptions, api_base: *const OrtApiBase) -> OrtStatusPtr {
    // A panic must not unwind into ONNX Runtime's C++ frames.
    // SAFETY: the pointers are ONNX Runtime's (this function's contract), passed on as they are.
    match catch_unwind(AssertUnwindSafe(|| unsafe { register(options, api_base) })) {
        Ok(Ok(())) => OrtStatusPtr::default(),
        // SAFETY: `api_base` as ONNX Runtime passed it (checked for null inside).
        Ok(Err(msg)) => unsafe { status(api_base, &msg) },
        // SAFETY: as above.
        Err(_) => unsafe { status(api_base, "tes custom ops: panic while registering") },
    }
}

/// # Safety
/// `options` and `api_base` are null or the valid pointers ONNX Runtime passes.
unsafe fn register(options: *mut OrtSessionOptions, api_base: *const OrtApiBase) -> Result<(), String> {
    if options.is_null() || api_base.is_null() {
        return Err("tes custom ops: null session options or API base".into());
    }
    // SAFETY: `api_base` is non-null (checked) and valid (the contract); `GetApi` takes any version.
    let api = unsafe { ((*api_base).GetApi)(ort::sys::ORT_API_VERSION) };
    if api.is_null() {
        return Err(format!("tes custom ops: this ONNX Runtime does not provide API version {}", ort::sys::ORT_API_VERSION));
    }
    // Only the first registration in a process installs the API; later ones reuse it.
    // SAFETY: `api` is non-null and points to ONNX Runtime's API table, which lives as long as
    // the process; reading it copies the table of function pointers.
    let _ = ort::set_api(unsafe { std::ptr::read(api) });
    let domain = adapter::operator_domain().map_err(|e| format!("tes custom ops: {e}"))?;
    // SAFETY: `options` is non-null and valid (checked, the contract); the domain is a live
    // custom-op domain, kept alive below.
    let status = unsafe { (ort::api().AddCustomOpDomain)(options, domain.ptr().cast_mut()) };
    if !status.0.is_null() {
        // SAFETY: a non-null status holds a NUL-terminated message until it is released.
        let msg = unsafe { std::ffi::CStr::from_ptr((ort::api().GetErrorMessage)(status.0)) }.to_string_lossy().into_owned();
        // SAFETY: the status is ours to release, once.
        unsafe { (ort::api().ReleaseStatus)(status.0) };
        return Err(format!("tes custom ops: AddCustomOpDomain: {msg}"));
    }
    // The session options keep a raw pointer to the domain for the life of every session made
    // from them; nothing tells the library when that ends, so the domain is never freed.
    std::mem::forget(domain);
    Ok(())
}

/// An error status carrying `msg` (none where the API cannot be reached).
///
/// # Safety
/// `api_base` is null or the valid pointer ONNX Runtime passes.
unsafe fn status(api_base: *const OrtApiBase, msg: &str) -> OrtStatusPtr {
    if api_base.is_null() {
        return OrtStatusPtr::default();
    }
    // SAFETY: `api_base` is non-null (checked) and valid (the contract).
    let api = unsafe { ((*api_base).GetApi)(ort::sys::ORT_API_VERSION) };
    if api.is_null() {
        return OrtStatusPtr::default();
    }
    let msg = CString::new(msg.replace('\0', " ")).unwrap_or_default();
    // SAFETY: `api` is non-null and valid; `CreateStatus` copies the NUL-terminated message.
    unsafe { ((*api).CreateStatus)(OrtErrorCode::ORT_FAIL, msg.as_ptr()) }
}
