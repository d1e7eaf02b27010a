//! Writing a package (`tes convert`) and loading one with its format version and checksums
//! verified.

use crate::cut::{custom_step_types, plan, subgraph_model, CutStep};
use crate::error::{io_err, PackageError};
use crate::graph::{check, decode_model, encode_model, static_shape, CheckedGraph};
use crate::manifest::{Manifest, StateInit, StateSpec, Step, TensorSpec, FORMAT_VERSION};
use crate::types::{analyse_with_tract, dtype_name, initial_types, TypeInfo};
use crate::weights::{initializers_to_safetensors, replace_initializers};
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use tes_onnx as pb;

pub const MANIFEST_FILE: &str = "manifest.json";
pub const FUSED_FILE: &str = "fused.onnx";
pub const WEIGHTS_FILE: &str = "weights.safetensors";
pub const GOLDEN_FILE: &str = "golden.safetensors";

pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Optional inputs of a conversion.
#[derive(Debug, Clone, Default)]
pub struct ConvertOptions {
    /// safetensors whose tensors replace the graph's initializers by name.
    pub weights: Option<PathBuf>,
    /// Golden vectors to ship with the package (copied as they are).
    pub golden: Option<PathBuf>,
    /// The types of the graph's tensors, found elsewhere (`tes_runtime::shapes`, by running the
    /// graph); `None`: tract's analysis of each subgraph (the `tract` feature).
    pub tensor_types: Option<HashMap<String, TypeInfo>>,
    /// Keep ONNX's 5-D convolutions as they are instead of lowering them to the `tes`
    /// convolution kernels ([`crate::lower`]): a package whose subgraphs any ONNX runtime runs
    /// without the `tes` operators.
    pub standard_conv3d: bool,
}

/// A converted package in memory: its manifest and the bytes of every file.
#[derive(Debug, Clone)]
pub struct ConvertedPackage {
    pub manifest: Manifest,
    pub files: BTreeMap<String, Vec<u8>>,
    /// Decoded subgraph models, by file name (for `tes inspect` without writing).
    pub subgraphs: BTreeMap<String, pb::ModelProto>,
}

/// Checks and cuts a model given as bytes (weights replaced by `weights`, a safetensors
/// buffer, if given), its tensors typed by tract's analysis. Writes nothing.
pub fn convert_bytes(
    model_bytes: &[u8],
    weights: Option<&[u8]>,
    golden: Option<&[u8]>,
) -> Result<ConvertedPackage, PackageError> {
    convert_bytes_typed(model_bytes, weights, golden, None, true)
}

/// [`convert_bytes`] with the tensors' types given (`tensor_types`, see
/// [`ConvertOptions::tensor_types`]) instead of analysed, and the 5-D convolutions lowered to
/// the `tes` kernels (`lower_conv3d`) or not ([`ConvertOptions::standard_conv3d`]).
pub fn convert_bytes_typed(
    model_bytes: &[u8],
    weights: Option<&[u8]>,
    golden: Option<&[u8]>,
    tensor_types: Option<&HashMap<String, TypeInfo>>,
    lower_conv3d: bool,
) -> Result<ConvertedPackage, PackageError> {
    let mut model = decode_model(model_bytes)?;
    if let Some(w) = weights {
        replace_initializers(&mut model, w)?;
    }
    let checked = check(&model)?;
    let mut files = BTreeMap::new();
    let (manifest_parts, mut subgraphs) = cut_to_steps(&checked, tensor_types)?;
    let mut fused = None;
    if lower_conv3d {
        for m in subgraphs.values_mut() {
            crate::lower::lower_conv3d(m);
        }
        let mut lowered = model.clone();
        if crate::lower::lower_conv3d(&mut lowered).convolutions > 0 {
            fused = Some(encode_model(&lowered));
        }
    }
    // The source's own bytes where nothing changed them.
    let fused_bytes = match (fused, weights) {
        (Some(bytes), _) => bytes,
        (None, Some(_)) => encode_model(&model),
        (None, None) => model_bytes.to_vec(),
    };
    let mut sub_files = BTreeMap::new();
    for (name, m) in &subgraphs {
        sub_files.insert(name.clone(), encode_model(m));
    }
    files.extend(sub_files);
    files.insert(FUSED_FILE.to_string(), fused_bytes);
    files.insert(WEIGHTS_FILE.to_string(), initializers_to_safetensors(checked.graph)?);
    if let Some(g) = golden {
        safetensors::SafeTensors::deserialize(g).map_err(|e| PackageError::Golden {
            path: GOLDEN_FILE.into(),
            message: format!("not a safetensors file: {e}"),
        })?;
        files.insert(GOLDEN_FILE.to_string(), g.to_vec());
    }
    let (inputs, outputs, states, plan) = manifest_parts;
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        producer: format!("tes-model {}", env!("CARGO_PKG_VERSION")),
        config: checked.config.clone(),
        input: checked.input_size,
        inputs,
        outputs,
        states,
        plan,
        fused_graph: FUSED_FILE.into(),
        weights: WEIGHTS_FILE.into(),
        golden: golden.map(|_| GOLDEN_FILE.into()),
        files: files.iter().map(|(k, v)| (k.clone(), sha256_hex(v))).collect(),
    };
    Ok(ConvertedPackage { manifest, files, subgraphs })
}

type Parts = (Vec<TensorSpec>, Vec<TensorSpec>, Vec<StateSpec>, Vec<Step>);

/// Cuts a checked graph and builds the typed subgraph models, propagating types step by step
/// (`known` types, else tract's analysis, for subgraphs; the contract's rules for custom nodes).
fn cut_to_steps(
    c: &CheckedGraph<'_>,
    known: Option<&HashMap<String, TypeInfo>>,
) -> Result<(Parts, BTreeMap<String, pb::ModelProto>), PackageError> {
    let cut = plan(c);
    let mut types: HashMap<String, TypeInfo> = initial_types(c);
    // A type found replaces one the graph declares only where it says more (a static shape).
    let learn = |types: &mut HashMap<String, TypeInfo>, found: HashMap<String, TypeInfo>| {
        for (t, ti) in found {
            let better = types.get(&t).is_none_or(|old| !old.is_fully_static());
            if better && !c.initializers.contains(&t) {
                types.insert(t, ti);
            }
        }
    };
    if let Some(k) = known {
        learn(&mut types, k.clone());
    }
    let mut subgraphs = BTreeMap::new();
    let mut steps = Vec::new();
    let mut k = 0;
    for step in &cut.steps {
        match step {
            CutStep::Subgraph(sub) => {
                let file = format!("subgraph_{k:02}.onnx");
                let name = format!("subgraph_{k:02}");
                if known.is_none() {
                    // A first model with what is known, analysed by tract, then the final one.
                    let probe = probe_model(c, &types, sub, &name);
                    learn(&mut types, analyse_with_tract(&probe)?);
                }
                let model = subgraph_model(c, &types, sub, &name)?;
                steps.push(Step::Subgraph { file: file.clone(), inputs: sub.inputs.clone(), outputs: sub.outputs.clone() });
                subgraphs.insert(file, model);
                k += 1;
            }
            CutStep::Custom(i) => {
                custom_step_types(c, *i, &mut types);
                let n = &c.graph.node[*i];
                steps.push(Step::Custom {
                    name: n.name.clone(),
                    domain: n.domain.clone(),
                    op_type: n.op_type.clone(),
                    version: crate::graph::TES_DOMAIN_VERSION,
                    inputs: n.input.clone(),
                    outputs: n.output.clone(),
                });
            }
        }
    }
    let spec = |name: &String| {
        types.get(name).map(|t| t.spec(name)).unwrap_or(TensorSpec { name: name.clone(), dtype: "unknown".into(), shape: None })
    };
    let inputs: Vec<TensorSpec> = c.inputs.iter().map(spec).collect();
    let outputs: Vec<TensorSpec> = c.outputs.iter().map(spec).collect();
    let states = c
        .states
        .iter()
        .map(|s| {
            let vi = c.graph.input.iter().find(|v| v.name == s.input).expect("checked state input");
            let (elem, shape) = static_shape(vi).expect("checked static shape");
            StateSpec {
                input: s.input.clone(),
                output: s.output.clone(),
                dtype: dtype_name(elem).into(),
                shape,
                init: StateInit::Zeros,
            }
        })
        .collect();
    Ok(((inputs, outputs, states, steps), subgraphs))
}

/// The subgraph with every tensor it produces listed as an output, so tract's analysis reports
/// all of them; unknown input types are left open.
fn probe_model(
    c: &CheckedGraph<'_>,
    types: &HashMap<String, TypeInfo>,
    sub: &crate::cut::SubgraphCut,
    name: &str,
) -> pb::ModelProto {
    let mut t = types.clone();
    for i in &sub.inputs {
        t.entry(i.clone()).or_insert(TypeInfo { elem_type: 1, shape: None });
    }
    for o in &sub.outputs {
        t.entry(o.clone()).or_insert(TypeInfo { elem_type: 1, shape: None });
    }
    match subgraph_model(c, &t, sub, name) {
        Ok(mut m) => {
            // Outputs typed only by name: tract must not take a guessed type as given.
            if let Some(g) = m.graph.as_mut() {
                for o in g.output.iter_mut() {
                    if !types.contains_key(&o.name) {
                        o.r#type = None;
                    }
                }
            }
            m
        }
        Err(_) => pb::ModelProto::default(),
    }
}

/// Converts `model_path` into a package directory `out`, written to a temporary directory
/// beside it and renamed into place, so a failed conversion leaves no `out`.
pub fn convert(model_path: &Path, out: &Path, opts: &ConvertOptions) -> Result<ConvertedPackage, PackageError> {
    if out.exists() {
        return Err(PackageError::Exists(out.to_path_buf()));
    }
    let model = std::fs::read(model_path).map_err(io_err(model_path))?;
    let weights = opts.weights.as_ref().map(|p| std::fs::read(p).map_err(io_err(p))).transpose()?;
    let golden = opts.golden.as_ref().map(|p| std::fs::read(p).map_err(io_err(p))).transpose()?;
    let types = opts.tensor_types.as_ref();
    let pkg = convert_bytes_typed(&model, weights.as_deref(), golden.as_deref(), types, !opts.standard_conv3d)
        .map_err(|e| match e {
            PackageError::Golden { message, .. } => {
                PackageError::Golden { path: opts.golden.clone().unwrap_or_default(), message }
            }
            e => e,
        })?;
    write_dir(&pkg, out)?;
    Ok(pkg)
}

fn write_dir(pkg: &ConvertedPackage, out: &Path) -> Result<(), PackageError> {
    let staging = tes_staging::Staging::new(out).map_err(|e| match e {
        tes_staging::StagingError::Exists(p) => PackageError::Exists(p),
        e => PackageError::Staging(e),
    })?;
    {
        let _hold = staging.hold();
        for (name, bytes) in &pkg.files {
            let p = staging.dir().join(name);
            std::fs::write(&p, bytes).map_err(io_err(&p))?;
        }
        let json = serde_json::to_vec_pretty(&pkg.manifest).expect("manifest serializes");
        let p = staging.dir().join(MANIFEST_FILE);
        std::fs::write(&p, json).map_err(io_err(&p))?;
    }
    staging.commit()?;
    Ok(())
}

/// A loaded package: its directory and manifest, every file checked against its sha256.
#[derive(Debug, Clone)]
pub struct Package {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

fn plain_name(name: &str) -> bool {
    !name.is_empty()
        && name != "."
        && name != ".."
        && !name.contains(['/', '\\'])
        && name != MANIFEST_FILE
}

/// Refuses a package file that is not a regular file (a FIFO would block the read, a device
/// never end it) or a symlink whose target lies outside the package folder.
fn check_inside(dir: &Path, p: &Path) -> Result<(), PackageError> {
    let meta = std::fs::symlink_metadata(p).map_err(io_err(p))?;
    if meta.file_type().is_symlink() {
        let target = p.canonicalize().map_err(io_err(p))?;
        let root = dir.canonicalize().map_err(io_err(dir))?;
        if !target.starts_with(&root) {
            return Err(PackageError::NotInside { path: p.to_path_buf(), target });
        }
    }
    if !std::fs::metadata(p).map_err(io_err(p))?.is_file() {
        return Err(PackageError::NotRegular(p.to_path_buf()));
    }
    Ok(())
}

impl Package {
    /// Loads `dir/manifest.json`, checks the format version, that every file the manifest names
    /// is listed with a checksum, and that every listed file has that sha256.
    pub fn load(dir: impl AsRef<Path>) -> Result<Package, PackageError> {
        let dir = dir.as_ref().to_path_buf();
        let mpath = dir.join(MANIFEST_FILE);
        check_inside(&dir, &mpath)?;
        let text = std::fs::read(&mpath).map_err(io_err(&mpath))?;
        // The version first, so a future format is reported as such, not as a parse error.
        let raw: serde_json::Value =
            serde_json::from_slice(&text).map_err(|source| PackageError::Manifest { path: mpath.clone(), source })?;
        let found = raw.get("format_version").and_then(|v| v.as_u64()).ok_or_else(|| {
            PackageError::Invalid("`format_version` is missing or not an integer".into())
        })?;
        if found != FORMAT_VERSION as u64 {
            return Err(PackageError::FormatVersion { found: found.min(u32::MAX as u64) as u32, expected: FORMAT_VERSION });
        }
        let manifest: Manifest =
            serde_json::from_value(raw).map_err(|source| PackageError::Manifest { path: mpath.clone(), source })?;
        for name in manifest.files.keys() {
            if !plain_name(name) {
                return Err(PackageError::BadFileName(name.clone()));
            }
        }
        for name in manifest.referenced_files() {
            if !plain_name(name) {
                return Err(PackageError::BadFileName(name.into()));
            }
            if !manifest.files.contains_key(name) {
                return Err(PackageError::Unlisted(name.into()));
            }
        }
        let pkg = Package { dir, manifest };
        for name in pkg.manifest.files.keys() {
            pkg.read_verified(name)?;
        }
        Ok(pkg)
    }

    /// Path of a file of the package.
    pub fn path(&self, file: &str) -> PathBuf {
        self.dir.join(file)
    }

    /// Reads a file of the package and checks it against the manifest's sha256 again (so a file
    /// changed after [`Package::load`] is still refused).
    pub fn read_verified(&self, file: &str) -> Result<Vec<u8>, PackageError> {
        let expected = self.manifest.files.get(file).ok_or_else(|| PackageError::Unlisted(file.into()))?;
        let p = self.path(file);
        check_inside(&self.dir, &p)?;
        let bytes = std::fs::read(&p).map_err(io_err(&p))?;
        let actual = sha256_hex(&bytes);
        if &actual != expected {
            return Err(PackageError::Checksum { file: file.into(), expected: expected.clone(), actual });
        }
        Ok(bytes)
    }

    /// The ONNX bytes of a subgraph step (verified).
    pub fn subgraph_bytes(&self, step: &Step) -> Result<Vec<u8>, PackageError> {
        match step {
            Step::Subgraph { file, .. } => self.read_verified(file),
            Step::Custom { name, .. } => Err(PackageError::Invalid(format!("step `{name}` is a custom step, not a subgraph"))),
        }
    }

    /// The decoded model of a subgraph step.
    pub fn subgraph_model(&self, step: &Step) -> Result<pb::ModelProto, PackageError> {
        Ok(decode_model(&self.subgraph_bytes(step)?)?)
    }

    pub fn fused_graph_path(&self) -> PathBuf {
        self.path(&self.manifest.fused_graph)
    }

    pub fn fused_graph_bytes(&self) -> Result<Vec<u8>, PackageError> {
        self.read_verified(&self.manifest.fused_graph)
    }

    pub fn weights_path(&self) -> PathBuf {
        self.path(&self.manifest.weights)
    }

    pub fn golden_path(&self) -> Option<PathBuf> {
        self.manifest.golden.as_ref().map(|g| self.path(g))
    }
}
