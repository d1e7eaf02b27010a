//! `tract_golden_clip DIR [TOL]`: runs `DIR/model.onnx` (an `--ops tes` export) in tract with the
//! tes operators over `DIR/golden.safetensors`, state carried, and fails if the disparity
//! differs from torch by more than TOL px (default 1e-4).

#[path = "../../golden_clip.rs"]
mod golden_clip;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use tract_onnx::prelude::*;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let Some(dir) = args.get(1).map(PathBuf::from) else {
        eprintln!("usage: tract_golden_clip DIR [TOL]");
        return ExitCode::from(2);
    };
    let tol: f32 = args.get(2).and_then(|t| t.parse().ok()).unwrap_or(1e-4);
    match run(&dir) {
        Ok((golden, worst)) => golden_clip::report("tract", &golden, &worst, tol),
        Err(e) => {
            eprintln!("tract_golden_clip: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(dir: &std::path::Path) -> Result<(golden_clip::Golden, BTreeMap<String, f32>), String> {
    let e = |e: TractError| format!("{e:?}");
    let mut onnx = tract_onnx::onnx();
    tes_ops_tract::register(&mut onnx);
    let model = onnx.model_for_path(dir.join("model.onnx")).map_err(e)?;
    let input_names: Vec<String> =
        model.input_outlets().map_err(e)?.iter().map(|o| model.node(o.node).name.clone()).collect();
    let output_names: Vec<String> = model
        .output_outlets()
        .map_err(e)?
        .iter()
        .map(|o| model.outlet_label(*o).map(str::to_string).unwrap_or_else(|| model.node(o.node).name.clone()))
        .collect();
    let plan = model.into_optimized().map_err(e)?.into_runnable().map_err(e)?;
    let golden = golden_clip::Golden::load(&dir.join("golden.safetensors"))?;
    let worst = golden_clip::run_clip(&golden, &input_names, &mut |feeds| {
        let mut values = TVec::new();
        for name in &input_names {
            let (shape, data) = &feeds[name];
            values.push(Tensor::from_shape(shape, data).map_err(e)?.into_tvalue());
        }
        let outputs = plan.run(values).map_err(e)?;
        let mut out = BTreeMap::new();
        for (name, t) in output_names.iter().zip(outputs) {
            let data = t.try_as_plain_ram().map_err(e)?.as_slice::<f32>().map_err(e)?.to_vec();
            out.insert(name.clone(), (t.shape().to_vec(), data));
        }
        Ok(out)
    })?;
    Ok((golden, worst))
}
