//! What the model-loading subcommands share: the `--backend` and `--mode` values (listed in
//! `--help`), and finding ONNX Runtime (`tes_runtime::locate`) with tract as the fallback.

use anyhow::{bail, Result};
use clap::builder::{PossibleValuesParser, TypedValueParser};
use std::path::{Path, PathBuf};
use tes_runtime::locate::{self, OrtLibrarySource};
use tes_runtime::{Backend, Mode};

/// `--backend`'s values, listed in `--help`.
pub fn backend_parser() -> impl TypedValueParser<Value = Backend> {
    PossibleValuesParser::new(["ort", "tract"]).map(|s| if s == "tract" { Backend::Tract } else { Backend::Ort })
}

/// `--mode`'s values, listed in `--help`.
pub fn mode_parser() -> impl TypedValueParser<Value = Mode> {
    PossibleValuesParser::new(["split", "fused"]).map(|s| if s == "fused" { Mode::Fused } else { Mode::Split })
}

/// The ONNX Runtime library for `--ort-lib` and the search of `tes_runtime::locate`; says on
/// stderr where a searched-for one came from. `None` when none is found.
pub fn find_ort(ort_lib: Option<&Path>) -> Option<PathBuf> {
    let (path, source) = locate::ort_library(ort_lib)?;
    if !matches!(source, OrtLibrarySource::Given | OrtLibrarySource::Environment) {
        eprintln!("ONNX Runtime: {} (from {source})", path.display());
    }
    Some(path)
}

/// The backends to run and the ONNX Runtime library for them. `given` empty: ort when a
/// library is found, else tract (said on stderr, with how to get ONNX Runtime). ort given but
/// no library found: an error that says how to get one.
pub fn choose_backends(given: &[Backend], default: &[Backend], ort_lib: Option<&Path>) -> Result<(Vec<Backend>, Option<PathBuf>)> {
    let wanted: &[Backend] = if given.is_empty() { default } else { given };
    if !wanted.contains(&Backend::Ort) {
        return Ok((wanted.to_vec(), None));
    }
    if let Some(lib) = find_ort(ort_lib) {
        return Ok((wanted.to_vec(), Some(lib)));
    }
    if !given.is_empty() {
        bail!("--backend ort: {}; or run on tract (--backend tract)", locate::not_found_message());
    }
    eprintln!("note: running on tract (pure Rust, slower): {}", locate::not_found_message());
    let mut rest: Vec<Backend> = wanted.iter().copied().filter(|b| *b != Backend::Ort).collect();
    if rest.is_empty() {
        rest.push(Backend::Tract);
    }
    Ok((rest, None))
}

/// [`choose_backends`] for the commands that run one backend (default ort).
pub fn choose_backend(given: Option<Backend>, ort_lib: Option<&Path>) -> Result<(Backend, Option<PathBuf>)> {
    let (b, lib) = choose_backends(given.as_slice(), &[Backend::Ort], ort_lib)?;
    Ok((b[0], lib))
}
