//! Manifest-then-load fuzzing: mutated manifests of a tiny TES step package (sizes, bins,
//! states, names, plan) go all the way through `Model::load` (tract), a fallibly allocated
//! stream and one step. Each must return `Ok` or a typed error: a panic or an abort (an
//! allocation of a declared size) fails the test. A step that succeeds gives a finite
//! disparity of the manifest's sensor size.
//!
//! Runs for `TES_FUZZ_SECS` seconds (default 3); `TES_FUZZ_SEED` picks the seed.

#[path = "../../tes-model/tests/common/mod.rs"]
mod graphs;

use std::time::{Duration, Instant};
use tes_runtime::{Backend, Model, ModelOptions};
use tes_fuzzkit::Rng;

/// Sizes that aborted or panicked before they were checked, and ordinary ones.
const SIZES: &[i64] = &[-1, 0, 1, 2, 3, 4, 5, 6, 7, 100_000, 1 << 31, 1 << 40, 1 << 62, i64::MAX];

/// One mutation of a size-bearing field of the manifest.
fn mutate(rng: &mut Rng, m: &mut serde_json::Value) {
    use serde_json::json;
    let size = |rng: &mut Rng| SIZES[rng.below(SIZES.len())];
    match rng.below(8) {
        0 => {
            let k = ["height", "width", "padded_height", "padded_width"][rng.below(4)];
            m["input"][k] = json!(size(rng));
        }
        1 | 2 => {
            // A dim of a graph input (voxel grids or the state), possibly the same in the state.
            let inputs = m["inputs"].as_array_mut().unwrap();
            let i = rng.below(inputs.len());
            let dims = inputs[i]["shape"].as_array_mut().unwrap();
            let d = rng.below(dims.len());
            dims[d] = json!(size(rng));
            if rng.below(2) == 0 && inputs[i]["name"] == "prev_f" {
                let s = inputs[i]["shape"].clone();
                m["states"][0]["shape"] = s;
            }
        }
        3 => {
            let dims = m["states"][0]["shape"].as_array_mut().unwrap();
            let d = rng.below(dims.len());
            dims[d] = json!(size(rng));
        }
        4 => {
            let dims = m["states"][0]["shape"].as_array_mut().unwrap();
            if rng.below(2) == 0 {
                dims.pop();
            } else {
                dims.push(json!(size(rng)));
            }
        }
        5 => {
            let names = ["voxel_left", "voxel_right", "prev_f", "next_f", "disparity", "x"];
            let k = ["input", "output"][rng.below(2)];
            m["states"][0][k] = json!(names[rng.below(names.len())]);
        }
        6 => {
            let t = ["float64", "int64", "float32"][rng.below(3)];
            let inputs = m["inputs"].as_array_mut().unwrap();
            let i = rng.below(inputs.len());
            inputs[i]["dtype"] = json!(t);
        }
        _ => {
            // Both voxel grids to one shape (a consistent but wrong manifest).
            let dims = json!([1, size(rng), size(rng), size(rng)]);
            for t in m["inputs"].as_array_mut().unwrap() {
                if t["name"] == "voxel_left" || t["name"] == "voxel_right" {
                    t["shape"] = dims.clone();
                }
            }
        }
    }
}

#[test]
fn fuzz_manifest_then_load_and_step() {
    let secs: f64 = std::env::var("TES_FUZZ_SECS").ok().and_then(|s| s.parse().ok()).unwrap_or(3.0);
    let seed: u64 = std::env::var("TES_FUZZ_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(0x51_0ad);
    let mut rng = Rng(seed | 1);
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("m.onnx");
    std::fs::write(&src, tes_model::graph::encode_model(&graphs::tiny_step())).unwrap();
    let good = dir.path().join("good");
    tes_model::convert(&src, &good, &Default::default()).unwrap();
    let manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(good.join("manifest.json")).unwrap()).unwrap();
    let opts = ModelOptions { intra_threads: 1, ..Default::default() };
    // The seed package itself loads and steps: what the mutations are measured against.
    let m = Model::load(&good, Backend::Tract, &opts).unwrap();
    let z = ndarray::ArrayD::<f32>::zeros(vec![2, 3, 5]);
    assert_eq!(m.try_stream().unwrap().step(z.view(), z.view()).unwrap().dim(), (3, 5));
    let deadline = Instant::now() + Duration::from_secs_f64(secs);
    let (mut cases, mut loaded, mut stepped) = (0u64, 0u64, 0u64);
    while Instant::now() < deadline {
        let mut mm = manifest.clone();
        for _ in 0..1 + rng.below(2) {
            mutate(&mut rng, &mut mm);
        }
        std::fs::write(good.join("manifest.json"), serde_json::to_vec(&mm).unwrap()).unwrap();
        cases += 1;
        let Ok(model) = Model::load(&good, Backend::Tract, &opts) else { continue };
        loaded += 1;
        let Ok(mut stream) = model.try_stream() else { continue };
        let i = model.input_size();
        let (h, w) = (i.height as usize, i.width as usize);
        let z = ndarray::ArrayD::<f32>::zeros(vec![model.bins(), h, w]);
        if let Ok(d) = stream.step(z.view(), z.view()) {
            stepped += 1;
            assert_eq!(d.dim(), (h, w));
            assert!(d.iter().all(|v| v.is_finite()));
        }
    }
    std::fs::write(good.join("manifest.json"), serde_json::to_vec(&manifest).unwrap()).unwrap();
    eprintln!("fuzz: {cases} manifest cases in {secs} s (seed {seed}): {loaded} loaded, {stepped} stepped");
    assert!(cases > 0);
}
