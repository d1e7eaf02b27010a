//! The element type and shape of every tensor of an exported graph, found by running it once on
//! ONNX Runtime (the `tes` operators registered) on zero inputs. `tes convert` needs the types
//! of the tensors it cuts the graph at; tract's static analysis gives them in a full build, this
//! gives them where tract is not built (the demo's lean build). The exported graphs have static
//! shapes (docs/contract.md), so one run on any input finds every shape.

use crate::engine::{build_session, OrtConfig};
use crate::error::{ort_err, Result, RuntimeError};
use ndarray::ArrayD;
use ort::session::SessionInputValue;
use ort::value::{Tensor, TensorElementType, ValueType};
use std::collections::{HashMap, HashSet};
use std::path::Path;
use tes_model::manifest::Dim;
use tes_model::pb;
use tes_model::types::TypeInfo;

/// Types of every tensor a node of `model` produces, by one run of `model` on ONNX Runtime
/// (library: `ort_library`, else `ORT_DYLIB_PATH`) with every graph input zero. Inputs must be
/// float32 with static shapes, as the exporter writes them.
pub fn tensor_types_by_running(model: &pb::ModelProto, ort_library: Option<&Path>) -> Result<HashMap<String, TypeInfo>> {
    // First: any ort call before the library is loaded would make ort load one by itself.
    let env = crate::ort_env::environment(ort_library)?;
    let mut model = model.clone();
    let produced: Vec<String> = model
        .graph
        .as_ref()
        .ok_or_else(|| RuntimeError::Unsupported("the model has no graph".into()))?
        .node
        .iter()
        .flat_map(|n| n.output.iter().filter(|o| !o.is_empty()).cloned())
        .collect();
    // Every node output becomes a graph output, untyped: ONNX Runtime takes the type it infers.
    let produced: Vec<&str> = produced.iter().map(String::as_str).collect();
    crate::plan::expose_outputs(&mut model, &produced, false);
    let graph = model.graph.as_ref().expect("checked above");
    let initializers: HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let mut inputs: Vec<(String, SessionInputValue<'static>)> = Vec::new();
    for vi in graph.input.iter().filter(|vi| !initializers.contains(vi.name.as_str())) {
        let (elem_type, dims) = tes_model::graph::static_shape(vi).ok_or_else(|| {
            RuntimeError::Unsupported(format!("graph input `{}` has no static shape to run the graph on", vi.name))
        })?;
        if elem_type != 1 {
            return Err(RuntimeError::Unsupported(format!(
                "graph input `{}` is {}, not float32",
                vi.name,
                tes_model::types::dtype_name(elem_type)
            )));
        }
        let dims: Vec<usize> = dims.iter().map(|&d| d as usize).collect();
        let zeros = Tensor::from_array(ArrayD::<f32>::zeros(dims))
            .map_err(ort_err(format!("graph input `{}`", vi.name)))?;
        inputs.push((vi.name.clone(), zeros.into()));
    }
    let bytes = tes_model::graph::encode_model(&model);
    let config = OrtConfig { env, intra_threads: 1, custom_ops: true, profile: None };
    let mut session = build_session(&config, &bytes, "the graph (finding its tensors' shapes)")?;
    let outputs = session.run(inputs).map_err(ort_err("running the graph to find its tensors' shapes"))?;
    let mut types = HashMap::new();
    for (name, value) in &outputs {
        if let ValueType::Tensor { ty, shape, .. } = value.dtype() {
            let Some(elem_type) = onnx_elem_type(*ty) else { continue };
            let shape = shape.iter().map(|&d| Dim::Fixed(d)).collect();
            types.insert(name.to_string(), TypeInfo { elem_type, shape: Some(shape) });
        }
    }
    Ok(types)
}

/// ONNX's `TensorProto.DataType` number of an element type (the ones a graph of ours can hold).
fn onnx_elem_type(ty: TensorElementType) -> Option<i32> {
    use TensorElementType as T;
    Some(match ty {
        T::Float32 => 1,
        T::Uint8 => 2,
        T::Int8 => 3,
        T::Uint16 => 4,
        T::Int16 => 5,
        T::Int32 => 6,
        T::Int64 => 7,
        T::Bool => 9,
        T::Float16 => 10,
        T::Float64 => 11,
        T::Uint32 => 12,
        T::Uint64 => 13,
        _ => return None,
    })
}
