//! A stable-Rust mutation fuzzer over decoding, checking and cutting: random bytes, byte-level
//! mutations of encoded seed graphs, and structural mutations of their nodes. Decoding, the
//! checker, the cut and the package build must return `Ok` or a typed error, never panic; an
//! accepted graph's plan must read every tensor after it is produced.
//!
//! Runs for `TES_FUZZ_SECS` seconds (default 3; CI keeps the default). `TES_FUZZ_SEED` picks
//! the seed (default: fixed, so a failure reproduces).

mod common;
use common::*;
use std::time::{Duration, Instant};
use tes_model::graph::{decode_model, encode_model};
use tes_model::pb;
use tes_fuzzkit::Rng;

fn seeds() -> Vec<pb::ModelProto> {
    let chain = model(
        vec![
            node("Neg", "", "neg", &["x"], &["a"]),
            node("SpatialWarp", "tes", "w1", &["a", "flow"], &["b"]),
            node("Relu", "", "relu", &["b"], &["c"]),
            node("Entropy", "tes", "e", &["logits"], &["d"]),
            node("EntropyFusion", "tes", "f", &["c", "c", "flow"], &["y"]),
        ],
        vec![vi("x", &[1, 1, 2, 2]), vi("flow", &[1, 2, 2, 2]), vi("logits", &[1, 1, 3, 2, 2])],
        vec![vi("y", &[1, 1, 2, 2]), vi("d", &[1, 1, 2, 2])],
        vec![f32_init("k", &[1], &[2.0])],
    );
    vec![branches(), chain]
}

/// Checks the invariant of an accepted graph's plan.
fn assert_plan_consistent(bytes: &[u8]) {
    if let Ok(pkg) = tes_model::convert_bytes(bytes, None, None) {
        let mut avail: Vec<String> = pkg.manifest.inputs.iter().map(|t| t.name.clone()).collect();
        for s in &pkg.manifest.plan {
            for i in s.inputs() {
                assert!(avail.contains(i), "plan reads {i} before it is produced");
            }
            avail.extend(s.outputs().iter().cloned());
        }
        for o in &pkg.manifest.outputs {
            assert!(avail.contains(&o.name), "graph output {} never produced", o.name);
        }
    }
}

fn mutate_structure(rng: &mut Rng, m: &mut pb::ModelProto, names: &[String]) {
    let g = m.graph.as_mut().unwrap();
    match rng.below(9) {
        0 if !g.node.is_empty() => {
            let k = rng.below(g.node.len());
            g.node.remove(k);
        }
        1 if !g.node.is_empty() => {
            let k = rng.below(g.node.len());
            let n = &mut g.node[k];
            if !n.input.is_empty() {
                let j = rng.below(n.input.len());
                n.input[j] = names[rng.below(names.len())].clone();
            }
        }
        2 if !g.node.is_empty() => {
            let k = rng.below(g.node.len());
            let n = &mut g.node[k];
            if !n.output.is_empty() {
                n.output[0] = names[rng.below(names.len())].clone();
            }
        }
        3 if !g.node.is_empty() => {
            let k = rng.below(g.node.len());
            g.node[k].input.push(names[rng.below(names.len())].clone());
        }
        4 if !g.node.is_empty() => {
            let k = rng.below(g.node.len());
            let j = rng.below(g.node.len());
            g.node.swap(k, j);
        }
        5 if !g.node.is_empty() => {
            let k = rng.below(g.node.len());
            let d = ["", "tes", "ai.onnx", "x"][rng.below(4)];
            g.node[k].domain = d.into();
        }
        6 => {
            let n = g.output.len();
            if n > 0 {
                g.output[rng.below(n)].name = names[rng.below(names.len())].clone();
            }
        }
        7 if !g.node.is_empty() => {
            let k = rng.below(g.node.len());
            let dup = g.node[k].clone();
            g.node.push(dup);
        }
        _ => {
            m.opset_import[0].version = [1, 13, 20, 22, 30][rng.below(5)];
        }
    }
}

#[test]
fn fuzz_decode_check_cut() {
    let secs: f64 = std::env::var("TES_FUZZ_SECS").ok().and_then(|s| s.parse().ok()).unwrap_or(3.0);
    let seed: u64 = std::env::var("TES_FUZZ_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(0x7e5_f022);
    let mut rng = Rng(seed | 1);
    let seeds = seeds();
    let encoded: Vec<Vec<u8>> = seeds.iter().map(encode_model).collect();
    let names: Vec<String> = ["x", "a", "b", "c", "d", "e", "y", "wa", "we", "flow", "logits", "k", "", "s"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let deadline = Instant::now() + Duration::from_secs_f64(secs);
    let mut cases = 0u64;
    while Instant::now() < deadline {
        let bytes: Vec<u8> = match rng.below(3) {
            0 => (0..rng.below(512)).map(|_| rng.next() as u8).collect(),
            1 => {
                let mut b = encoded[rng.below(encoded.len())].clone();
                tes_fuzzkit::mutate(&mut rng, &mut b);
                b
            }
            _ => {
                let mut m = seeds[rng.below(seeds.len())].clone();
                for _ in 0..1 + rng.below(4) {
                    mutate_structure(&mut rng, &mut m, &names);
                }
                encode_model(&m)
            }
        };
        if let Ok(m) = decode_model(&bytes) {
            let _ = tes_model::graph::check(&m).map(|c| tes_model::cut::plan(&c));
        }
        assert_plan_consistent(&bytes);
        cases += 1;
    }
    eprintln!("fuzz: {cases} cases in {secs} s (seed {seed})");
    assert!(cases > 0);
}

/// Interesting JSON numbers: the sizes that aborted or panicked before they were checked.
const NUMBERS: &[f64] = &[-1.0, 0.0, 1.0, 2.0, 3.0, 7.0, 1e9, 4294967296.0, 4.611686018427388e18, 1.8446744073709552e19, 1e300, 0.5];

fn mutate_json(rng: &mut Rng, v: &mut serde_json::Value, depth: usize) {
    use serde_json::Value;
    let here = depth > 6 || rng.below(3) == 0;
    match v {
        Value::Object(map) if !map.is_empty() && !here => {
            let k = map.keys().nth(rng.below(map.len())).cloned().unwrap_or_default();
            if rng.below(12) == 0 {
                map.remove(&k);
            } else if let Some(c) = map.get_mut(&k) {
                mutate_json(rng, c, depth + 1);
            }
        }
        Value::Array(a) if !a.is_empty() && !here => match rng.below(10) {
            0 => {
                let k = rng.below(a.len());
                a.remove(k);
            }
            1 => {
                let k = rng.below(a.len());
                let dup = a[k].clone();
                a.push(dup);
            }
            2 => {
                let (i, j) = (rng.below(a.len()), rng.below(a.len()));
                a.swap(i, j);
            }
            _ => {
                let k = rng.below(a.len());
                mutate_json(rng, &mut a[k], depth + 1);
            }
        },
        Value::Number(_) | Value::Null | Value::Bool(_) => {
            *v = match rng.below(6) {
                0 => Value::String("?".into()),
                1 => Value::Null,
                _ => serde_json::json!(NUMBERS[rng.below(NUMBERS.len())] as i64).clone(),
            };
            if rng.below(6) == 0 {
                *v = serde_json::Number::from_f64(NUMBERS[rng.below(NUMBERS.len())]).map_or(Value::Null, Value::Number);
            }
        }
        Value::String(s) => {
            let names = ["voxel_left", "voxel_right", "prev_f", "next_f", "disparity", "s", "d", "subgraph_00.onnx", "fused.onnx", "../x", "", "tes", "SpatialWarp", "Entropy", "float64"];
            *s = names[rng.below(names.len())].into();
        }
        _ => {
            *v = serde_json::json!([1, 2, 4, 6]);
        }
    }
}

/// Mutated manifests (and, with their checksum updated, mutated subgraphs) of a tiny TES step
/// package: loading, the runnable check and inspect return `Ok` or a typed error, never panic;
/// a package that passes the check has the shapes a stream allocates.
#[test]
fn fuzz_manifest_then_load() {
    let secs: f64 = std::env::var("TES_FUZZ_SECS").ok().and_then(|s| s.parse().ok()).unwrap_or(3.0);
    let seed: u64 = std::env::var("TES_FUZZ_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(0x3a_41f);
    let mut rng = Rng(seed | 1);
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("m.onnx");
    std::fs::write(&src, encode_model(&tiny_step())).unwrap();
    let good = dir.path().join("good");
    tes_model::convert(&src, &good, &Default::default()).unwrap();
    let good_pkg = tes_model::Package::load(&good).unwrap();
    let spec = tes_model::check_runnable(&good_pkg).expect("the seed package is runnable");
    assert_eq!((spec.bins, spec.input.height, spec.input.padded_width), (2, 3, 6));
    let manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(good.join("manifest.json")).unwrap()).unwrap();
    let files: Vec<String> = good_pkg.manifest.files.keys().cloned().collect();
    let pkg = dir.path().join("pkg");
    std::fs::create_dir(&pkg).unwrap();
    for f in &files {
        std::fs::copy(good.join(f), pkg.join(f)).unwrap();
    }
    let deadline = Instant::now() + Duration::from_secs_f64(secs);
    let (mut cases, mut runnable) = (0u64, 0u64);
    while Instant::now() < deadline {
        let mut m = manifest.clone();
        for _ in 0..1 + rng.below(3) {
            mutate_json(&mut rng, &mut m, 0);
        }
        let mut touched = None;
        if rng.below(4) == 0 {
            // A garbage or mutated subgraph whose checksum matches.
            let f = &files[rng.below(files.len())];
            let mut b = std::fs::read(good.join(f)).unwrap();
            if rng.below(3) == 0 {
                b = (0..rng.below(64)).map(|_| rng.next() as u8).collect();
            } else {
                tes_fuzzkit::mutate(&mut rng, &mut b);
            }
            std::fs::write(pkg.join(f), &b).unwrap();
            if let Some(files) = m.get_mut("files").and_then(|v| v.as_object_mut()) {
                files.insert(f.clone(), tes_model::package::sha256_hex(&b).into());
            }
            touched = Some(f.clone());
        }
        let text = if rng.below(10) == 0 {
            let mut t = serde_json::to_vec(&m).unwrap();
            let k = rng.below(t.len() + 1);
            t.truncate(k);
            t
        } else {
            serde_json::to_vec(&m).unwrap()
        };
        std::fs::write(pkg.join("manifest.json"), text).unwrap();
        if let Ok(p) = tes_model::Package::load(&pkg) {
            let _ = tes_model::inspect::inspect_package(&p);
            if let Ok(spec) = tes_model::check_runnable(&p) {
                runnable += 1;
                // What a stream allocates is what the graphs take, within the bounds.
                let i = spec.input;
                assert!(i.height >= 1 && i.height <= i.padded_height && i.width >= 1 && i.width <= i.padded_width);
                assert!(spec.bins >= 1);
                for s in &p.manifest.states {
                    let n = s.shape.iter().try_fold(1u64, |a, &d| u64::try_from(d).ok().and_then(|d| a.checked_mul(d)));
                    assert!(n.is_some_and(|n| n * 4 <= tes_model::runnable::MAX_STREAM_BYTES), "{:?}", s.shape);
                }
            }
        }
        if let Some(f) = touched {
            std::fs::copy(good.join(&f), pkg.join(&f)).unwrap();
        }
        cases += 1;
    }
    eprintln!("fuzz: {cases} manifest cases in {secs} s (seed {seed}), {runnable} passed the runnable check");
    assert!(cases > 0);
}
