//! What the model-loading subcommands share: the `--backend` and `--mode` values (listed in
//! `--help`), and finding ONNX Runtime (`tes_runtime::locate`) with tract as the fallback.

use anyhow::{bail, Context, Result};
use clap::builder::{PossibleValuesParser, TypedValueParser};
use std::collections::HashMap;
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

/// The backends to run and the ONNX Runtime library for them. `given` empty: `default` less
/// the backends this build lacks, and without an ONNX Runtime library tract alone (said on
/// stderr, with how to get ONNX Runtime). A backend given that cannot run (ort with no library
/// found, tract in a build without it): an error that says what to do.
pub fn choose_backends(given: &[Backend], default: &[Backend], ort_lib: Option<&Path>) -> Result<(Vec<Backend>, Option<PathBuf>)> {
    if let Some(b) = given.iter().find(|b| !b.is_built()) {
        bail!("--backend {}: {}", b.name(), tes_runtime::RuntimeError::BackendNotBuilt { backend: b.name() });
    }
    let wanted: Vec<Backend> =
        if given.is_empty() { default.iter().copied().filter(|b| b.is_built()).collect() } else { given.to_vec() };
    if !wanted.contains(&Backend::Ort) {
        return Ok((wanted, None));
    }
    if let Some(lib) = find_ort(ort_lib) {
        return Ok((wanted, Some(lib)));
    }
    if !given.is_empty() {
        bail!("--backend ort: {}; or run on tract (--backend tract)", locate::not_found_message());
    }
    if !Backend::Tract.is_built() {
        bail!("{} (this build of tes has no tract backend to fall back on)", locate::not_found_message());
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

/// The types of a graph's tensors for converting it, where this build needs them given: `None`
/// with tract (its analysis types the cut), else one run of the graph on ONNX Runtime
/// (`tes_runtime::shapes`; the library from `--ort-lib`, or found), so the lean build can convert.
pub fn tensor_types_for(
    model_bytes: &[u8],
    model: &Path,
    ort_lib: Option<&Path>,
) -> Result<Option<HashMap<String, tes_model::types::TypeInfo>>> {
    if Backend::Tract.is_built() {
        return Ok(None);
    }
    let Some(lib) = find_ort(ort_lib) else {
        bail!("{} (this build of tes has no tract to analyse the graph's shapes)", locate::not_found_message());
    };
    let proto = tes_model::graph::decode_model(model_bytes).with_context(|| format!("reading {}", model.display()))?;
    let types = tes_runtime::shapes::tensor_types_by_running(&proto, Some(&lib))
        .with_context(|| format!("finding the tensor shapes of {} on ONNX Runtime", model.display()))?;
    Ok(Some(types))
}

/// `tes_model::convert` in any build, the tensors typed by [`tensor_types_for`].
pub fn convert_package(
    model: &Path,
    out: &Path,
    mut opts: tes_model::ConvertOptions,
    ort_lib: Option<&Path>,
) -> Result<tes_model::ConvertedPackage> {
    if opts.tensor_types.is_none() && !Backend::Tract.is_built() {
        // Refused before the run, which takes seconds at full size.
        if out.exists() {
            return Err(tes_model::PackageError::Exists(out.to_path_buf()).into());
        }
        let bytes = std::fs::read(model).with_context(|| format!("reading {}", model.display()))?;
        opts.tensor_types = tensor_types_for(&bytes, model, ort_lib)?;
    }
    Ok(tes_model::convert(model, out, &opts)?)
}
