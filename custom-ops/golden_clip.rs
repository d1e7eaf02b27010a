//! Shared by the `ort_golden_clip` and `tract_golden_clip` examples (included with `#[path]`):
//! the golden clip of an exported step graph (`python -m tes_export export`, docs/contract.md),
//! run frame by frame with the state carried, compared with torch.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::Path;

#[path = "testdata.rs"]
mod testdata;

/// `golden.safetensors`: every tensor, by key `f{i:03}/{name}`.
pub struct Golden {
    pub frames: usize,
    tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
}

impl Golden {
    pub fn load(path: &Path) -> Result<Golden, String> {
        let tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)> =
            testdata::read_f32(path)?.into_iter().map(|(k, a)| (k, (a.shape, a.data))).collect();
        let frames = (0..).take_while(|i| tensors.contains_key(&format!("f{i:03}/disparity"))).count();
        if frames == 0 {
            return Err(format!("{}: no f000/disparity", path.display()));
        }
        Ok(Golden { frames, tensors })
    }

    pub fn get(&self, frame: usize, name: &str) -> Option<&(Vec<usize>, Vec<f32>)> {
        self.tensors.get(&format!("f{frame:03}/{name}"))
    }
}

/// One step: graph inputs by name -> graph outputs by name.
pub type Step<'a> = dyn FnMut(&BTreeMap<String, (Vec<usize>, Vec<f32>)>) -> Result<BTreeMap<String, (Vec<usize>, Vec<f32>)>, String> + 'a;

/// Runs the clip with the state carried (`prev_X` of frame i+1 = `next_X` of frame i; frame 0's
/// `prev_*` from the golden file, all zeros); returns the worst |error| of each graph output
/// against torch over all frames.
pub fn run_clip(golden: &Golden, input_names: &[String], step: &mut Step<'_>) -> Result<BTreeMap<String, f32>, String> {
    let mut state: BTreeMap<String, (Vec<usize>, Vec<f32>)> = BTreeMap::new();
    let mut worst: BTreeMap<String, f32> = BTreeMap::new();
    for frame in 0..golden.frames {
        let mut feeds = BTreeMap::new();
        for name in input_names {
            let value = if let (true, Some(v)) = (frame > 0, state.get(name)) {
                v.clone()
            } else {
                golden.get(frame, name).ok_or_else(|| format!("golden has no f{frame:03}/{name}"))?.clone()
            };
            feeds.insert(name.clone(), value);
        }
        let outputs = step(&feeds)?;
        for (name, (shape, data)) in &outputs {
            if let Some((want_shape, want)) = golden.get(frame, name) {
                if want_shape != shape {
                    return Err(format!("frame {frame} {name}: shape {shape:?}, torch {want_shape:?}"));
                }
                let e = data.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0f32, |m, e| if e.is_nan() { f32::INFINITY } else { m.max(e) });
                let w = worst.entry(name.clone()).or_insert(0.0);
                *w = w.max(e);
            }
            if let Some(s) = name.strip_prefix("next_") {
                state.insert(format!("prev_{s}"), (shape.clone(), data.clone()));
            }
        }
    }
    Ok(worst)
}

/// Prints the errors; fails when the disparity is off by more than `tol` px.
pub fn report(runtime: &str, golden: &Golden, worst: &BTreeMap<String, f32>, tol: f32) -> std::process::ExitCode {
    println!("{runtime}: {} frames, state carried; max |error| against torch:", golden.frames);
    for (k, v) in worst {
        println!("  {k:16} {v:.3e}");
    }
    match worst.get("disparity") {
        Some(&e) if e <= tol => std::process::ExitCode::SUCCESS,
        Some(&e) => {
            eprintln!("{runtime}: disparity differs from torch by {e} px > {tol}");
            std::process::ExitCode::FAILURE
        }
        None => {
            eprintln!("{runtime}: the graph has no `disparity` output");
            std::process::ExitCode::FAILURE
        }
    }
}
