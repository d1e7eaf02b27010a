//! What a runtime needs from a package, checked before anything is allocated or compiled:
//! `tes inspect` and `Model::load` run the same check, so a package that inspects clean loads.
//!
//! Every declared size is checked against the graphs themselves: each subgraph's own inputs
//! and outputs must be the plan step's, the voxel and state shapes the manifest declares must
//! be the ones the graphs take, the sensor size must fit the padded size, and the memory a
//! stream allocates for its inputs and state is bounded by [`MAX_STREAM_BYTES`].

use crate::error::PackageError;
use crate::graph::{decode_model, static_shape, TES_DOMAIN, TES_DOMAIN_VERSION, TES_OPS};
use crate::manifest::{Dim, InputSize, Step};
use crate::Package;
use std::collections::{HashMap, HashSet};

/// The most bytes a stream's input buffers and carried state may take (8 GiB; the paper's
/// DSEC model carries about 0.2 GB at 480 x 648).
pub const MAX_STREAM_BYTES: u64 = 8 << 30;
/// Largest padded side accepted (pixels).
pub const MAX_INPUT_SIDE: u32 = 16_384;
/// Most time bins of a voxel grid accepted.
pub const MAX_BINS: i64 = 1024;

/// What a runtime takes from a checked package.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunSpec {
    pub input: InputSize,
    /// Time bins of the voxel grids.
    pub bins: usize,
}

fn bad(msg: impl Into<String>) -> PackageError {
    PackageError::Invalid(msg.into())
}

fn fixed_dims(shape: &Option<Vec<Dim>>) -> Option<Vec<i64>> {
    shape.as_ref()?.iter().map(|d| d.fixed()).collect()
}

/// Elements of a shape of non-negative dims, `None` on overflow or a negative dim.
fn elements(dims: &[i64]) -> Option<u64> {
    dims.iter().try_fold(1u64, |a, &d| u64::try_from(d).ok().and_then(|d| a.checked_mul(d)))
}

/// Checks `pkg` as a runtime would use it (see the module doc): [`check_package`], then what a
/// TES stream takes (voxel inputs at the padded size, a `disparity` output, bounded buffers).
pub fn check_runnable(pkg: &Package) -> Result<RunSpec, PackageError> {
    // The stream's own rules first (their messages say more), then the package as a whole.
    let m = &pkg.manifest;
    check_input_size(m.input)?;
    let input = m.input.ok_or_else(|| bad("the manifest has no `input` size (tes.input)"))?;
    let spec = |name: &str| m.inputs.iter().find(|t| t.name == name);
    let mut bins = 0;
    let mut stream_bytes: u64 = state_bytes(pkg);
    for name in ["voxel_left", "voxel_right"] {
        let t = spec(name).ok_or_else(|| bad(format!("the graph has no input `{name}`")))?;
        let dims = fixed_dims(&t.shape).ok_or_else(|| bad(format!("input `{name}` has no static shape")))?;
        let want_hw = [input.padded_height as i64, input.padded_width as i64];
        if t.dtype != "float32" || dims.len() != 4 || dims[0] != 1 || dims[2..] != want_hw || !(1..=MAX_BINS).contains(&dims[1]) {
            return Err(bad(format!(
                "input `{name}` is {} {dims:?}, expected float32 [1, B, {}, {}] with B in 1..={MAX_BINS}",
                t.dtype, want_hw[0], want_hw[1]
            )));
        }
        if bins != 0 && bins != dims[1] as usize {
            return Err(bad(format!("voxel_left has {bins} time bins, voxel_right {}", dims[1])));
        }
        bins = dims[1] as usize;
        // Two buffers each: the stream's padded input and the frame handed in.
        stream_bytes = stream_bytes.saturating_add(2 * 4 * elements(&dims).unwrap_or(u64::MAX / 8));
    }
    if !m.outputs.iter().any(|o| o.name == "disparity") {
        return Err(bad("the graph has no output `disparity`"));
    }
    if !m.plan.iter().any(|s| s.outputs().iter().any(|o| o == "disparity")) {
        return Err(bad("no plan step produces `disparity`"));
    }
    if stream_bytes > MAX_STREAM_BYTES {
        return Err(bad(format!(
            "a stream would allocate {} MiB of inputs and state (limit {} MiB)",
            stream_bytes >> 20,
            MAX_STREAM_BYTES >> 20
        )));
    }
    check_package(pkg)?;
    Ok(RunSpec { input, bins })
}

fn check_input_size(input: Option<InputSize>) -> Result<(), PackageError> {
    if let Some(InputSize { height, width, padded_height, padded_width }) = input {
        if height == 0 || width == 0 || height > padded_height || width > padded_width || padded_height > MAX_INPUT_SIDE || padded_width > MAX_INPUT_SIDE {
            return Err(bad(format!(
                "input size {height}x{width} padded to {padded_height}x{padded_width}: the sensor size must be at least 1x1 \
                 and at most the padded size, the padded size at most {MAX_INPUT_SIDE}x{MAX_INPUT_SIDE}"
            )));
        }
    }
    Ok(())
}

/// Bytes a stream holds for the states: the state, its next value and the step's copy.
fn state_bytes(pkg: &Package) -> u64 {
    pkg.manifest
        .states
        .iter()
        .map(|s| elements(&s.shape).unwrap_or(u64::MAX / 16).saturating_mul(4 * 3))
        .fold(0u64, u64::saturating_add)
}

/// What every package must hold together, TES stream or not: the input size (if any) sane,
/// the states static float32 graph inputs of bounded size, the custom steps known, every
/// tensor produced before it is read, each subgraph's own inputs and outputs the plan step's
/// with the shapes the manifest declares, and every graph decodable (named when it is not).
pub fn check_package(pkg: &Package) -> Result<(), PackageError> {
    let m = &pkg.manifest;
    check_input_size(m.input)?;
    let spec = |name: &str| m.inputs.iter().find(|t| t.name == name);
    let mut state_inputs = HashSet::new();
    for s in &m.states {
        if s.dtype != "float32" || elements(&s.shape).is_none() {
            return Err(bad(format!("state `{}` is {} {:?}; only static float32 states are carried", s.input, s.dtype, s.shape)));
        }
        let declared = spec(&s.input).and_then(|t| fixed_dims(&t.shape));
        if declared.as_deref() != Some(&s.shape[..]) {
            return Err(bad(format!(
                "state `{}` is {:?}, but the graph input of that name is {}",
                s.input,
                s.shape,
                declared.map_or("missing or not static".into(), |d| format!("{d:?}"))
            )));
        }
        if !state_inputs.insert(s.input.as_str()) {
            return Err(bad(format!("state `{}` is listed twice", s.input)));
        }
    }
    let sb = state_bytes(pkg);
    if sb > MAX_STREAM_BYTES {
        return Err(bad(format!("the states take {} MiB per stream (limit {} MiB)", sb >> 20, MAX_STREAM_BYTES >> 20)));
    }
    // The plan: known custom ops, every tensor produced before it is read, and each subgraph's
    // own inputs and outputs the step's, with the shapes the manifest declares for graph inputs.
    let declared: HashMap<&str, Option<Vec<i64>>> =
        m.inputs.iter().map(|t| (t.name.as_str(), fixed_dims(&t.shape))).collect();
    let mut known: HashSet<&str> = m.inputs.iter().map(|t| t.name.as_str()).collect();
    for step in &m.plan {
        match step {
            Step::Custom { name, domain, op_type, version, inputs, outputs } => {
                let arity = TES_OPS.iter().find(|s| s.name == op_type).map(|s| s.arity());
                match arity {
                    Some(a) if domain == TES_DOMAIN && *version == TES_DOMAIN_VERSION => {
                        if inputs.len() != a || outputs.len() != 1 {
                            return Err(bad(format!(
                                "custom step `{name}` ({op_type}): {} inputs and {} outputs, expected {a} and 1",
                                inputs.len(),
                                outputs.len()
                            )));
                        }
                    }
                    _ => return Err(bad(format!("custom step `{name}`: unknown operator {domain}::{op_type} v{version}"))),
                }
            }
            Step::Subgraph { file, inputs, outputs } => {
                let bytes = pkg.read_verified(file)?;
                let model = decode_model(&bytes).map_err(|e| bad(format!("{file}: {e}")))?;
                let g = model.graph.as_ref().ok_or_else(|| bad(format!("{file}: the model has no graph")))?;
                let inits: HashSet<&str> = g.initializer.iter().map(|t| t.name.as_str()).collect();
                let own_in: Vec<&str> = g.input.iter().map(|v| v.name.as_str()).filter(|n| !inits.contains(n)).collect();
                let own_out: Vec<&str> = g.output.iter().map(|v| v.name.as_str()).collect();
                let step_in: Vec<&str> = inputs.iter().map(String::as_str).collect();
                let step_out: Vec<&str> = outputs.iter().map(String::as_str).collect();
                if own_in != step_in || own_out != step_out {
                    return Err(bad(format!(
                        "{file} takes {own_in:?} and gives {own_out:?}, the plan says {step_in:?} -> {step_out:?}"
                    )));
                }
                for vi in &g.input {
                    if let Some(Some(want)) = declared.get(vi.name.as_str()) {
                        let got = static_shape(vi).map(|(_, d)| d);
                        if got.as_ref() != Some(want) {
                            return Err(bad(format!(
                                "{file}: input `{}` is {}, the manifest says {want:?}",
                                vi.name,
                                got.map_or("not static".into(), |d| format!("{d:?}"))
                            )));
                        }
                    }
                }
            }
        }
        if let Some(missing) = step.inputs().iter().find(|i| !known.contains(i.as_str())) {
            return Err(bad(format!("a plan step reads `{missing}` before any step produces it")));
        }
        known.extend(step.outputs().iter().map(String::as_str));
    }
    for s in &m.states {
        if !known.contains(s.output.as_str()) {
            return Err(bad(format!("state output `{}` is produced by no step", s.output)));
        }
    }
    let fused = pkg.read_verified(&m.fused_graph)?;
    decode_model(&fused).map_err(|e| bad(format!("{}: {e}", m.fused_graph)))?;
    Ok(())
}
