//! Decoding and re-encoding `every_field.onnx` (every field of every message of onnx.proto set,
//! written by the `onnx` package's protobuf; `make_every_field.py`) gives the same bytes: a
//! field the types lacked would be dropped, a wrong number, type or packing would encode
//! differently. The files the repository ships decode, and their re-encoding is a fixed point;
//! it is not their bytes, since a proto2 writer keeps fields explicitly set to their default
//! (torch writes `i: 0` attributes), which plain-value types cannot tell from absent ones.

use prost::Message;
use std::path::{Path, PathBuf};
use tes_onnx::ModelProto;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn assert_roundtrip(path: &Path) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let model = ModelProto::decode(bytes.as_slice()).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let again = model.encode_to_vec();
    if again != bytes {
        let at = again.iter().zip(&bytes).position(|(a, b)| a != b).unwrap_or(again.len().min(bytes.len()));
        panic!("{}: re-encoded {} bytes differ from the {} read, first at byte {at}", path.display(), again.len(), bytes.len());
    }
}

#[test]
fn every_field_survives() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/every_field.onnx");
    assert_roundtrip(&path);
    // And the fixture is what it says: a few of the fields older schemas lacked.
    let m = ModelProto::decode(std::fs::read(&path).unwrap().as_slice()).unwrap();
    assert!(!m.functions.is_empty() && !m.configuration.is_empty() && !m.training_info.is_empty());
    let g = m.graph.as_ref().unwrap();
    assert!(!g.sparse_initializer.is_empty() && !g.metadata_props.is_empty());
    assert!(g.node.iter().all(|n| !n.metadata_props.is_empty() && !n.device_configurations.is_empty()));
}

#[test]
fn shipped_models_survive() {
    let mut seen = 0;
    for dir in ["models", "custom-ops/testdata"] {
        let mut stack = vec![root().join(dir)];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.extension().is_some_and(|x| x == "onnx") {
                    let m = ModelProto::decode(std::fs::read(&p).unwrap().as_slice())
                        .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                    let once = m.encode_to_vec();
                    let again = ModelProto::decode(once.as_slice()).unwrap();
                    assert!(again == m && again.encode_to_vec() == once, "{}: not a fixed point", p.display());
                    assert!(m.graph.as_ref().is_some_and(|g| !g.node.is_empty()), "{}: no nodes decoded", p.display());
                    seen += 1;
                }
            }
        }
    }
    assert!(seen >= 10, "expected the shipped models and the operator test graphs, found {seen} files");
}

#[test]
fn a_truncated_model_is_an_error() {
    let bytes = std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/every_field.onnx")).unwrap();
    for cut in [1, bytes.len() / 3, bytes.len() - 1] {
        assert!(ModelProto::decode(&bytes[..cut]).is_err(), "decoding the first {cut} bytes should fail");
    }
}
