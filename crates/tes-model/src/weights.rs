//! Initializers as safetensors: replacing a graph's initializers by name (`tes convert
//! --weights`), and writing every initializer to the package's `weights.safetensors`.

use crate::error::WeightsError;
use crate::types::dtype_name;
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, HashSet};
use tes_onnx as pb;

fn onnx_to_st(t: i32) -> Option<Dtype> {
    Some(match t {
        1 => Dtype::F32,
        2 => Dtype::U8,
        3 => Dtype::I8,
        4 => Dtype::U16,
        5 => Dtype::I16,
        6 => Dtype::I32,
        7 => Dtype::I64,
        9 => Dtype::BOOL,
        10 => Dtype::F16,
        11 => Dtype::F64,
        12 => Dtype::U32,
        13 => Dtype::U64,
        16 => Dtype::BF16,
        _ => return None,
    })
}

/// The little-endian bytes of an initializer, whichever field of the proto holds them.
pub fn tensor_bytes(t: &pb::TensorProto) -> Result<Vec<u8>, WeightsError> {
    let err = |message: String| WeightsError::Initializer { name: t.name.clone(), message };
    if t.data_location == Some(pb::tensor_proto::DataLocation::External as i32) || !t.external_data.is_empty() {
        return Err(err("external data is not supported; save the model with its weights inside".into()));
    }
    let count = t.dims.iter().try_fold(1usize, |acc, &d| usize::try_from(d).ok().and_then(|d| acc.checked_mul(d)));
    let count = count.ok_or_else(|| err(format!("invalid dims {:?}", t.dims)))?;
    let dtype = onnx_to_st(t.data_type).ok_or_else(|| err(format!("unsupported data type {}", t.data_type)))?;
    let expected = count.checked_mul(dtype.bitsize() / 8).ok_or_else(|| err("size overflows".into()))?;
    let bytes: Vec<u8> = if !t.raw_data.is_empty() || expected == 0 {
        t.raw_data.clone()
    } else {
        match t.data_type {
            1 => t.float_data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            11 => t.double_data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            7 => t.int64_data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            13 => t.uint64_data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            12 => t.uint64_data.iter().flat_map(|v| (*v as u32).to_le_bytes()).collect(),
            6 => t.int32_data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            // int32_data holds the narrower types one value per element.
            2 | 3 | 9 => t.int32_data.iter().map(|v| *v as u8).collect(),
            4 | 5 | 10 | 16 => t.int32_data.iter().flat_map(|v| (*v as u16).to_le_bytes()).collect(),
            _ => Vec::new(),
        }
    };
    if bytes.len() != expected {
        return Err(err(format!("holds {} bytes, its dims {:?} need {expected}", bytes.len(), t.dims)));
    }
    Ok(bytes)
}

/// Serializes every initializer of `graph` to safetensors (names as in the graph).
pub fn initializers_to_safetensors(graph: &pb::GraphProto) -> Result<Vec<u8>, WeightsError> {
    let mut data: BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)> = BTreeMap::new();
    for t in &graph.initializer {
        let bytes = tensor_bytes(t)?;
        let dtype = onnx_to_st(t.data_type).expect("checked by tensor_bytes");
        data.insert(t.name.clone(), (dtype, t.dims.iter().map(|&d| d as usize).collect(), bytes));
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = data
        .iter()
        .map(|(k, (dt, shape, bytes))| {
            safetensors::tensor::TensorView::new(*dt, shape.clone(), bytes)
                .map(|v| (k.clone(), v))
                .map_err(|e| WeightsError::Parse(e.to_string()))
        })
        .collect::<Result<_, _>>()?;
    safetensors::serialize(views, None).map_err(|e| WeightsError::Parse(e.to_string()))
}

/// Replaces the initializers of `model` by the tensors of a safetensors file, by name.
///
/// Every tensor of the file must name an initializer (or an `Identity` alias of one, which
/// becomes an initializer of its own: torch's exporter shares equal initializers that way),
/// with the same dtype and shape, and every initializer must be given. All mismatches are
/// reported together. Returns the number of tensors replaced.
pub fn replace_initializers(model: &mut pb::ModelProto, safetensors_bytes: &[u8]) -> Result<usize, WeightsError> {
    let st = SafeTensors::deserialize(safetensors_bytes).map_err(|e| WeightsError::Parse(e.to_string()))?;
    let graph = model.graph.as_mut().ok_or_else(|| WeightsError::Parse("model has no graph".into()))?;
    let init_names: HashSet<String> = graph.initializer.iter().map(|t| t.name.clone()).collect();
    let mut problems = Vec::new();
    let mut given: HashSet<String> = HashSet::new();
    let mut names: Vec<String> = st.names().into_iter().map(String::from).collect();
    names.sort();
    // Aliases first: `Identity(init) -> name` for a name of the file that is no initializer.
    for name in &names {
        if init_names.contains(name) {
            continue;
        }
        let alias = graph.node.iter().position(|n| {
            n.op_type == "Identity" && crate::graph::is_standard_domain(&n.domain) && n.output.first() == Some(name)
                && n.input.first().is_some_and(|i| init_names.contains(i))
        });
        match alias {
            Some(k) => {
                let node = graph.node.remove(k);
                let src = graph.initializer.iter().find(|t| t.name == node.input[0]).expect("alias of an initializer").clone();
                graph.initializer.push(pb::TensorProto { name: name.clone(), ..src });
            }
            None => problems.push(format!("`{name}`: unknown (no initializer of the graph has this name)")),
        }
    }
    for t in graph.initializer.iter_mut() {
        let Ok(view) = st.tensor(&t.name) else { continue };
        given.insert(t.name.clone());
        let want_dtype = onnx_to_st(t.data_type);
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        if want_dtype != Some(view.dtype()) {
            problems.push(format!(
                "`{}`: dtype {:?}, the graph has {}",
                t.name,
                view.dtype(),
                dtype_name(t.data_type)
            ));
            continue;
        }
        if shape != t.dims {
            problems.push(format!("`{}`: shape {:?}, the graph has {:?}", t.name, shape, t.dims));
            continue;
        }
        t.raw_data = view.data().to_vec();
        t.float_data.clear();
        t.double_data.clear();
        t.int32_data.clear();
        t.int64_data.clear();
        t.uint64_data.clear();
    }
    let mut missing: Vec<&String> = graph.initializer.iter().map(|t| &t.name).filter(|n| !given.contains(*n)).collect();
    missing.sort();
    problems.extend(missing.into_iter().map(|n| format!("`{n}`: missing (the graph has this initializer, the file does not)")));
    if problems.is_empty() {
        Ok(given.len())
    } else {
        Err(WeightsError::Mismatch(problems))
    }
}
