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

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        // xorshift64*
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        if n == 0 { 0 } else { (self.next() % n as u64) as usize }
    }
}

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
                for _ in 0..1 + rng.below(8) {
                    match rng.below(4) {
                        0 if !b.is_empty() => {
                            let k = rng.below(b.len());
                            b[k] ^= 1 << rng.below(8);
                        }
                        1 => {
                            let k = rng.below(b.len() + 1);
                            b.truncate(k);
                        }
                        2 => {
                            let k = rng.below(b.len() + 1);
                            b.insert(k, rng.next() as u8);
                        }
                        _ if !b.is_empty() => {
                            let k = rng.below(b.len());
                            b.remove(k);
                        }
                        _ => {}
                    }
                }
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
