//! `ort_golden_clip DIR [TOL]`: runs `DIR/model.onnx` (an `--ops tes` export) in ONNX Runtime
//! with the tes operators over `DIR/golden.safetensors`, state carried, and fails if the
//! disparity differs from torch by more than TOL px (default 1e-4). `ORT_DYLIB_PATH` names the
//! ONNX Runtime library (default: the workspace `.venv`'s wheel).

#[path = "../../golden_clip.rs"]
mod golden_clip;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use ort::session::Session;
use ort::value::TensorRef;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let Some(dir) = args.get(1).map(PathBuf::from) else {
        eprintln!("usage: ort_golden_clip DIR [TOL]");
        return ExitCode::from(2);
    };
    let tol: f32 = args.get(2).and_then(|t| t.parse().ok()).unwrap_or(1e-4);
    match run(&dir) {
        Ok((golden, worst)) => golden_clip::report("ort", &golden, &worst, tol),
        Err(e) => {
            eprintln!("ort_golden_clip: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(dir: &std::path::Path) -> Result<(golden_clip::Golden, BTreeMap<String, f32>), String> {
    let lib = std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../../.venv/lib/python3.11/site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1")
    });
    let env = ort::init_from(&lib).map_err(|e| format!("{}: {e}", lib.display()))?.build().map_err(|e| e.to_string())?;
    let e = |e: ort::Error| e.to_string();
    let builder = Session::builder(&env).map_err(e)?;
    let mut session =
        tes_ops_ort::commit_with_operators(builder, |b| b.commit_from_file(dir.join("model.onnx"))).map_err(e)?;
    let golden = golden_clip::Golden::load(&dir.join("golden.safetensors"))?;
    let input_names: Vec<String> = session.inputs().iter().map(|i| i.name().to_string()).collect();
    let output_names: Vec<String> = session.outputs().iter().map(|o| o.name().to_string()).collect();
    let worst = golden_clip::run_clip(&golden, &input_names, &mut |feeds| {
        let mut values = Vec::new();
        for name in &input_names {
            let (shape, data) = &feeds[name];
            values.push((name.clone(), TensorRef::from_array_view((shape.clone(), &data[..])).map_err(e)?));
        }
        let outputs = session.run(values).map_err(e)?;
        let mut out = BTreeMap::new();
        for name in &output_names {
            let (shape, data) = outputs[name.as_str()].try_extract_tensor::<f32>().map_err(e)?;
            out.insert(name.clone(), (shape.iter().map(|&d| d as usize).collect(), data.to_vec()));
        }
        Ok(out)
    })?;
    Ok((golden, worst))
}
