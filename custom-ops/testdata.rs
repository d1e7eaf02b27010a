//! Shared by the conformance tests of tes-kernels, tes-ops-ort and tes-ops-tract (included with
//! `#[path]`): reads the vectors of `custom-ops/testdata`, written by
//! `python -m tes_export.op_vectors --out custom-ops/testdata` from the torch reference ops.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::PathBuf;

/// `custom-ops/testdata`.
pub fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../testdata")
}

/// A named f32 array.
#[derive(Clone, Debug)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// An array from a shape and its data.
pub fn arr(shape: &[usize], data: Vec<f32>) -> Array {
    Array { shape: shape.to_vec(), data }
}

/// Each operator of the table with its vector file (`testdata/<op>.safetensors`, graph
/// `single_<op>.onnx`: the op type in snake case), its input names, in order, and its entry. A
/// new operator without vectors fails here.
pub fn ops() -> Vec<(String, Vec<&'static str>, &'static tes_kernels::operators::OpSignature)> {
    tes_kernels::operators::OPERATORS
        .iter()
        .map(|op| {
            let mut file = String::new();
            for (i, c) in op.name.char_indices() {
                if c.is_ascii_uppercase() && i > 0 {
                    file.push('_');
                }
                file.push(c.to_ascii_lowercase());
            }
            (file, op.inputs.iter().map(|&(name, _)| name).collect(), op)
        })
        .collect()
}

/// How far an operator's output may be from the float64 torch reference: 1e-5, except the
/// disparity of `DisparityRegression` (pixels, up to 4d - 1), which may be 1e-4 px off, the
/// contract's disparity tolerance: its float32 softmax over up to 48 upsampled logits of
/// magnitude ~100 rounds to ~1e-5 px.
pub fn tolerance(op: &str) -> f32 {
    if op == "disparity_regression" { 1e-4 } else { 1e-5 }
}

/// Every tensor of `testdata/<name>.safetensors`, keyed by name.
pub fn load(name: &str) -> BTreeMap<String, Array> {
    let path = dir().join(format!("{name}.safetensors"));
    read_f32(&path).unwrap_or_else(|e| panic!("{e}; regenerate with `python -m tes_export.op_vectors --out custom-ops/testdata`"))
}

/// Every tensor of a float32 safetensors file, keyed by name (the vectors and golden clips).
pub fn read_f32(path: &std::path::Path) -> Result<BTreeMap<String, Array>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    st.tensors()
        .into_iter()
        .map(|(k, v)| {
            if v.dtype() != safetensors::Dtype::F32 {
                return Err(format!("{}: {k} is {:?}, not F32", path.display(), v.dtype()));
            }
            let data = v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            Ok((k, Array { shape: v.shape().to_vec(), data }))
        })
        .collect()
}

/// Case names (`K` of `K/<tensor>`) in a vector file.
pub fn cases(map: &BTreeMap<String, Array>) -> Vec<String> {
    let mut c: Vec<String> = map.keys().filter_map(|k| k.split_once('/').map(|(a, _)| a.to_string())).collect();
    c.dedup();
    c
}

/// Asserts `|got - want| <= tol` elementwise (NaN only matches NaN).
pub fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst = (0usize, 0f32);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        if g.is_nan() && w.is_nan() {
            continue;
        }
        let e = (g - w).abs();
        // Negated on purpose: a NaN error (one side NaN) must count as the worst.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(e <= worst.1) {
            worst = (i, e);
        }
    }
    assert!(
        worst.1 <= tol,
        "{what}: max |error| {} > {tol} at {} (got {}, want {})",
        worst.1,
        worst.0,
        got[worst.0],
        want[worst.0]
    );
}

/// The top-left `[.., h, w]` crop of a `[n, c, H, W]` array.
pub fn crop(a: &Array, h: usize, w: usize) -> Vec<f32> {
    let [n, c, hh, ww] = a.shape[..] else { panic!("rank 4 expected") };
    let mut out = Vec::with_capacity(n * c * h * w);
    for p in 0..n * c {
        for y in 0..h {
            out.extend_from_slice(&a.data[(p * hh + y) * ww..][..w]);
        }
    }
    out
}
