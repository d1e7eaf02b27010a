//! The tract executor of a standard ONNX graph (the `tract` feature): pure Rust, no native
//! library. Without the feature `no_tract.rs` takes its place and refuses to build one.

use crate::error::{tract_err, Result, RuntimeError};
use ndarray::ArrayD;
use prost::Message;
use std::sync::Arc;
use tes_model::pb;
use tract_onnx::prelude::*;

/// One graph on tract: an optimised plan, immutable and shared by every thread (each run
/// spawns its own state).
pub(crate) struct TractGraph {
    plan: Arc<TypedSimplePlan>,
    inputs: Vec<String>,
    /// Graph outputs in the proto's order (tract keeps it).
    outputs: Vec<String>,
    label: String,
}

impl TractGraph {
    /// The `tes` operators are registered for a graph that imports domain `tes` once its 2D
    /// convolutions are lowered (below), the one rule for every graph.
    pub fn new(model: &pb::ModelProto, label: String) -> Result<Self> {
        let ctx = || format!("loading {label}");
        let mut model = model.clone();
        fold_static_ifs(&mut model);
        // The 2D convolutions (feature extraction, flow head) on the tes kernel: tract's own
        // took 130 of the MVSEC frame's 260 ms, the kernel 75 (docs/runtime.md).
        tes_model::lower::lower_convolutions(&mut model, &[2]);
        // tract decodes with its own (older) copy of the ONNX schema: hand it the bytes.
        let bytes = tes_model::graph::encode_model(&model);
        let mut onnx = tract_onnx::onnx();
        if model.opset_import.iter().any(|o| o.domain == "tes") {
            tes_ops_tract::register(&mut onnx);
        }
        let graph = model.graph.as_ref().ok_or_else(|| RuntimeError::Unsupported(format!("{label} has no graph")))?;
        let inits: std::collections::HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
        let inputs: Vec<String> =
            graph.input.iter().filter(|i| !inits.contains(i.name.as_str())).map(|i| i.name.clone()).collect();
        let outputs: Vec<String> = graph.output.iter().map(|o| o.name.clone()).collect();
        // tract is third-party code: a panic in its analysis is reported, not propagated.
        let built = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| -> TractResult<Arc<TypedSimplePlan>> {
            let proto = tract_onnx::pb::ModelProto::decode(bytes.as_slice())?;
            onnx.model_for_proto_model(&proto)?.into_optimized()?.into_runnable()
        }));
        let plan = match built {
            Ok(r) => r.map_err(tract_err(ctx()))?,
            Err(_) => return Err(RuntimeError::Tract { context: ctx(), message: "tract panicked while loading the graph".into() }),
        };
        Ok(TractGraph { plan, inputs, outputs, label })
    }

    pub fn run(&self, inputs: &[(&str, &ArrayD<f32>)], outputs: &[String]) -> Result<Vec<ArrayD<f32>>> {
        let mut values: TVec<TValue> = tvec![];
        for name in &self.inputs {
            let a = inputs
                .iter()
                .find(|(n, _)| n == name)
                .ok_or_else(|| RuntimeError::MissingTensor { step: self.label.clone(), name: name.clone() })?
                .1;
            // tract takes its inputs by value.
            values.push(Tensor::from(a.clone()).into_tvalue());
        }
        let plan = &self.plan;
        let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| plan.run(values)));
        let out = match run {
            Ok(r) => r.map_err(tract_err(format!("running {}", self.label)))?,
            Err(_) => {
                return Err(RuntimeError::Tract { context: format!("running {}", self.label), message: "tract panicked".into() })
            }
        };
        let names = &self.outputs;
        let mut result = Vec::with_capacity(outputs.len());
        for want in outputs {
            let k = names
                .iter()
                .position(|n| n == want)
                .ok_or_else(|| RuntimeError::MissingTensor { step: self.label.clone(), name: want.clone() })?;
            let t = out[k].clone().into_tensor();
            if t.datum_type() != f32::datum_type() {
                return Err(RuntimeError::DataType {
                    step: self.label.clone(),
                    name: want.clone(),
                    dtype: format!("{:?}", t.datum_type()),
                });
            }
            let a = t.into_plain_array::<f32>().map_err(tract_err(format!("output `{want}` of {}", self.label)))?;
            result.push(a);
        }
        Ok(result)
    }
}

/// Replaces each `If` whose condition is `Equal(Gather(Shape(x), i), c)` with `x`'s shape
/// static (torch's export of `squeeze(dim)`) by the branch it takes: tract refuses an `If`
/// whose branches differ in rank even when the condition is constant. Anything else is left.
pub(crate) fn fold_static_ifs(model: &mut pb::ModelProto) -> usize {
    use std::collections::HashMap;
    let Some(g) = model.graph.as_mut() else { return 0 };
    let mut shapes: HashMap<String, Vec<i64>> = HashMap::new();
    for vi in g.input.iter().chain(&g.value_info).chain(&g.output) {
        if let Some((_, dims)) = tes_model::graph::static_shape(vi) {
            shapes.insert(vi.name.clone(), dims);
        }
    }
    let scalar = |t: &pb::TensorProto| -> Option<i64> {
        if t.dims.iter().product::<i64>() != 1 {
            return None;
        }
        match t.data_type {
            7 => t
                .int64_data
                .first()
                .copied()
                .or_else(|| t.raw_data.get(..8).and_then(|b| b.try_into().ok()).map(i64::from_le_bytes)),
            6 => t.int32_data.first().map(|&v| v as i64),
            _ => None,
        }
    };
    let mut consts: HashMap<String, i64> = HashMap::new();
    for t in &g.initializer {
        if let Some(v) = scalar(t) {
            consts.insert(t.name.clone(), v);
        }
    }
    for n in &g.node {
        if n.op_type == "Constant" {
            if let Some(v) = n.attribute.iter().find(|a| a.name == "value").and_then(|a| a.t.as_ref()).and_then(scalar) {
                consts.insert(n.output[0].clone(), v);
            }
        }
    }
    let producer: HashMap<String, usize> =
        g.node.iter().enumerate().flat_map(|(i, n)| n.output.iter().map(move |o| (o.clone(), i))).collect();
    let decide = |cond: &str| -> Option<bool> {
        let eq = &g.node[*producer.get(cond)?];
        if eq.op_type != "Equal" || eq.input.len() != 2 {
            return None;
        }
        let c = *consts.get(&eq.input[1])?;
        let ga = &g.node[*producer.get(&eq.input[0])?];
        let axis = ga.attribute.iter().find(|a| a.name == "axis").map_or(0, |a| a.i);
        if ga.op_type != "Gather" || axis != 0 {
            return None;
        }
        let idx = *consts.get(&ga.input[1])?;
        let sh = &g.node[*producer.get(&ga.input[0])?];
        if sh.op_type != "Shape" || !sh.attribute.is_empty() {
            return None;
        }
        let dims = shapes.get(&sh.input[0])?;
        let i = if idx < 0 { idx + dims.len() as i64 } else { idx };
        Some(dims.get(usize::try_from(i).ok()?)? == &c)
    };
    let mut replaced = Vec::new();
    for (k, n) in g.node.iter().enumerate() {
        if n.op_type != "If" {
            continue;
        }
        let Some(take) = decide(&n.input[0]) else { continue };
        let name = if take { "then_branch" } else { "else_branch" };
        let Some(branch) = n.attribute.iter().find(|a| a.name == name).and_then(|a| a.g.as_ref()) else { continue };
        if branch.output.len() != n.output.len() || !branch.initializer.is_empty() {
            continue;
        }
        let mut nodes = branch.node.clone();
        for (bo, o) in branch.output.iter().zip(&n.output) {
            nodes.push(pb::NodeProto {
                input: vec![bo.name.clone()],
                output: vec![o.clone()],
                name: format!("{}__folded_{}", n.name, o),
                op_type: "Identity".into(),
                ..Default::default()
            });
        }
        replaced.push((k, nodes));
    }
    let count = replaced.len();
    for (k, nodes) in replaced.into_iter().rev() {
        g.node.splice(k..k + 1, nodes);
    }
    count
}
