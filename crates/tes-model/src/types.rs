//! Element types and shapes of the tensors a cut exposes: from the graph's value infos, its
//! initializers and Constant nodes, the `tes` operators' shape rules (docs/contract.md), an
//! element-type propagation for standard ops, and tract's shape analysis of each subgraph
//! ([`crate::cut`] runs it).

use crate::graph::{is_standard_domain, value_info_dims, CheckedGraph, TES_DOMAIN};
use crate::error::PackageError;
use crate::manifest::{Dim, TensorSpec};
use std::collections::HashMap;
use tes_kernels::operators::OutputDim;
use tes_onnx as pb;

/// Element type (ONNX `TensorProto.DataType`) and shape (`None`: rank unknown).
#[derive(Debug, Clone, PartialEq)]
pub struct TypeInfo {
    pub elem_type: i32,
    pub shape: Option<Vec<Dim>>,
}

impl TypeInfo {
    pub fn is_fully_static(&self) -> bool {
        self.shape.as_ref().is_some_and(|s| s.iter().all(|d| d.fixed().is_some()))
    }
    pub fn static_dims(&self) -> Option<Vec<i64>> {
        self.shape.as_ref()?.iter().map(|d| d.fixed()).collect()
    }
    pub fn spec(&self, name: &str) -> TensorSpec {
        TensorSpec { name: name.into(), dtype: dtype_name(self.elem_type).into(), shape: self.shape.clone() }
    }
    pub fn to_value_info(&self, name: &str) -> pb::ValueInfoProto {
        use pb::tensor_shape_proto::{dimension::Value, Dimension};
        let shape = self.shape.as_ref().map(|dims| pb::TensorShapeProto {
            dim: dims
                .iter()
                .map(|d| Dimension {
                    denotation: String::new(),
                    value: match d {
                        Dim::Fixed(v) => Some(Value::DimValue(*v)),
                        Dim::Symbolic(s) if s != "?" => Some(Value::DimParam(s.clone())),
                        Dim::Symbolic(_) => None,
                    },
                })
                .collect(),
        });
        pb::ValueInfoProto {
            name: name.into(),
            r#type: Some(pb::TypeProto {
                denotation: String::new(),
                value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                    elem_type: self.elem_type,
                    shape,
                })),
            }),
            ..Default::default()
        }
    }
}

/// ONNX data type names, lower case (as numpy spells most of them).
pub fn dtype_name(t: i32) -> &'static str {
    match t {
        1 => "float32",
        2 => "uint8",
        3 => "int8",
        4 => "uint16",
        5 => "int16",
        6 => "int32",
        7 => "int64",
        8 => "string",
        9 => "bool",
        10 => "float16",
        11 => "float64",
        12 => "uint32",
        13 => "uint64",
        16 => "bfloat16",
        _ => "unknown",
    }
}

/// Dims of a tensor proto as manifest dims.
pub fn tensor_type(t: &pb::TensorProto) -> TypeInfo {
    TypeInfo { elem_type: t.data_type, shape: Some(t.dims.iter().map(|&d| Dim::Fixed(d)).collect()) }
}

fn attr<'a>(n: &'a pb::NodeProto, name: &str) -> Option<&'a pb::AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

/// Output type of a `tes` node from its input types: the table's output rule
/// (`tes_kernels::operators`), float32 like every input.
pub fn tes_output_type(op_type: &str, inputs: &[Option<&TypeInfo>]) -> Option<TypeInfo> {
    let op = tes_kernels::operators::operator(op_type)?;
    let first = inputs.first()?.as_ref()?;
    let dim = |(i, ax): (usize, usize)| -> Option<Dim> {
        let s = inputs.get(i)?.as_ref()?.shape.as_ref()?;
        (s.len() == op.inputs[i].1).then(|| s[ax].clone())
    };
    let shape = op
        .output_dims
        .iter()
        .map(|&o| match o {
            OutputDim::Of(a) => dim(a),
            OutputDim::Times(a, k) => dim(a).map(|d| times(&d, k)),
        })
        .collect::<Option<Vec<Dim>>>();
    Some(TypeInfo { elem_type: first.elem_type, shape })
}

/// A dimension `k` times as large (a symbolic one becomes unknown, `?`).
fn times(d: &Dim, k: usize) -> Dim {
    match d {
        Dim::Fixed(v) if *v >= 0 => v.checked_mul(k as i64).map_or(Dim::Symbolic("?".into()), Dim::Fixed),
        _ => Dim::Symbolic("?".into()),
    }
}

/// The element type of a standard node's outputs where it follows from the op alone or its
/// first typed input (shape left to tract's analysis).
fn standard_output_elem(n: &pb::NodeProto, input_elem: Option<i32>) -> Option<i32> {
    match n.op_type.as_str() {
        "Shape" | "Size" | "NonZero" | "ArgMax" | "ArgMin" | "NonMaxSuppression" => Some(7),
        "Equal" | "Less" | "LessOrEqual" | "Greater" | "GreaterOrEqual" | "Not" | "And" | "Or" | "Xor"
        | "IsNaN" | "IsInf" => Some(9),
        "Cast" => attr(n, "to").map(|a| a.i as i32),
        "CastLike" | "Where" => None,
        "Constant" => attr(n, "value").and_then(|a| a.t.as_ref()).map(|t| t.data_type).or_else(|| {
            if attr(n, "value_float").is_some() || attr(n, "value_floats").is_some() {
                Some(1)
            } else if attr(n, "value_int").is_some() || attr(n, "value_ints").is_some() {
                Some(7)
            } else {
                None
            }
        }),
        "ConstantOfShape" => Some(attr(n, "value").and_then(|a| a.t.as_ref()).map_or(1, |t| t.data_type)),
        _ => input_elem,
    }
}

/// Types of every tensor of the graph that can be told without running a shape analysis.
pub fn initial_types(c: &CheckedGraph<'_>) -> HashMap<String, TypeInfo> {
    let mut types: HashMap<String, TypeInfo> = HashMap::new();
    let g = c.graph;
    for vi in g.input.iter().chain(&g.output).chain(&g.value_info) {
        if let Some((elem_type, shape)) = value_info_dims(vi) {
            if elem_type != 0 {
                types.insert(vi.name.clone(), TypeInfo { elem_type, shape });
            }
        }
    }
    for t in &g.initializer {
        types.insert(t.name.clone(), tensor_type(t));
    }
    for &i in &c.order {
        let n = &g.node[i];
        if n.domain == TES_DOMAIN {
            let ins: Vec<Option<&TypeInfo>> = n.input.iter().map(|s| types.get(s)).collect();
            if let Some(t) = tes_output_type(&n.op_type, &ins) {
                types.entry(n.output[0].clone()).or_insert(t);
            }
            continue;
        }
        if !is_standard_domain(&n.domain) {
            continue;
        }
        if n.op_type == "If" {
            // If's outputs are its branch's outputs.
            if let Some(branch) = attr(n, "then_branch").and_then(|a| a.g.as_ref()) {
                for (o, vi) in n.output.iter().zip(&branch.output) {
                    if let Some((elem_type, shape)) = value_info_dims(vi) {
                        if !o.is_empty() && elem_type != 0 {
                            types.entry(o.clone()).or_insert(TypeInfo { elem_type, shape });
                        }
                    }
                }
            }
            continue;
        }
        if matches!(n.op_type.as_str(), "Loop" | "Scan") {
            continue;
        }
        if n.op_type == "Constant" {
            if let Some(t) = attr(n, "value").and_then(|a| a.t.as_ref()) {
                if let Some(o) = n.output.first() {
                    types.entry(o.clone()).or_insert_with(|| tensor_type(t));
                }
                continue;
            }
        }
        let first = n.input.iter().filter(|s| !s.is_empty()).find_map(|s| types.get(s)).map(|t| t.elem_type);
        if let Some(e) = standard_output_elem(n, first) {
            for o in n.output.iter().filter(|s| !s.is_empty()) {
                types.entry(o.clone()).or_insert(TypeInfo { elem_type: e, shape: None });
            }
        }
    }
    types
}

#[cfg(feature = "tract")]
fn onnx_elem_type(dt: tract_onnx::prelude::DatumType) -> Option<i32> {
    use tract_onnx::prelude::DatumType as D;
    Some(match dt {
        D::F32 => 1,
        D::U8 => 2,
        D::I8 => 3,
        D::U16 => 4,
        D::I16 => 5,
        D::I32 => 6,
        D::I64 => 7,
        D::Bool => 9,
        D::F16 => 10,
        D::F64 => 11,
        D::U32 => 12,
        D::U64 => 13,
        _ => return None,
    })
}

/// Types of the tensors of a standard-op model as tract's shape analysis finds them (only
/// those it knows fully: element type and every dimension). A model tract cannot load gives
/// an empty table: the analysis only adds information, it never decides validity. A build
/// without the `tract` feature has no analysis: [`PackageError::NoShapeAnalysis`].
#[cfg(feature = "tract")]
pub fn analyse_with_tract(model: &pb::ModelProto) -> Result<HashMap<String, TypeInfo>, PackageError> {
    use prost::Message;
    use tract_onnx::prelude::*;
    use tract_onnx::tract_hir::infer::Factoid;
    // tract decodes with its own (older) copy of the schema: hand it the bytes.
    let bytes = model.encode_to_vec();
    let run = || -> TractResult<HashMap<String, TypeInfo>> {
        let proto = tract_onnx::pb::ModelProto::decode(bytes.as_slice())?;
        let mut m = tract_onnx::onnx().model_for_proto_model(&proto)?;
        // Obstinate: keep what is known even where some node cannot be analysed.
        let _ = m.analyse(true);
        let mut out = HashMap::new();
        for (outlet, label) in &m.outlet_labels {
            let fact = m.outlet_fact(*outlet)?;
            let Some(elem_type) = fact.datum_type.concretize().and_then(onnx_elem_type) else { continue };
            let Some(dims) = fact.shape.concretize() else { continue };
            let Some(dims) = dims.iter().map(|d| d.to_i64().ok().map(Dim::Fixed)).collect::<Option<Vec<_>>>() else {
                continue;
            };
            out.insert(label.clone(), TypeInfo { elem_type, shape: Some(dims) });
        }
        Ok(out)
    };
    // tract is a third-party analyser: a panic in it must not take the converter down.
    Ok(std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)).ok().and_then(|r| r.ok()).unwrap_or_default())
}

#[cfg(not(feature = "tract"))]
pub fn analyse_with_tract(_model: &pb::ModelProto) -> Result<HashMap<String, TypeInfo>, PackageError> {
    Err(PackageError::NoShapeAnalysis)
}
