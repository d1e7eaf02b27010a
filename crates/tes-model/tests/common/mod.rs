//! Hand-made ONNX graphs built with the prost types, for the cut and fuzz tests.
#![allow(dead_code)]

use tes_model::pb;

pub fn vi(name: &str, dims: &[i64]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{dimension::Value, Dimension};
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            denotation: String::new(),
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: 1,
                shape: Some(pb::TensorShapeProto {
                    dim: dims.iter().map(|&d| Dimension { denotation: String::new(), value: Some(Value::DimValue(d)) }).collect(),
                }),
            })),
        }),
        ..Default::default()
    }
}

pub fn node(op: &str, domain: &str, name: &str, inputs: &[&str], outputs: &[&str]) -> pb::NodeProto {
    pb::NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: outputs.iter().map(|s| s.to_string()).collect(),
        name: name.into(),
        op_type: op.into(),
        domain: domain.into(),
        ..Default::default()
    }
}

pub fn f32_init(name: &str, dims: &[i64], values: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        dims: dims.to_vec(),
        data_type: 1,
        name: name.into(),
        raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

pub fn model(nodes: Vec<pb::NodeProto>, inputs: Vec<pb::ValueInfoProto>, outputs: Vec<pb::ValueInfoProto>,
             inits: Vec<pb::TensorProto>) -> pb::ModelProto {
    pb::ModelProto {
        ir_version: 9,
        opset_import: vec![
            pb::OperatorSetIdProto { domain: String::new(), version: 20 },
            pb::OperatorSetIdProto { domain: "tes".into(), version: 1 },
        ],
        graph: Some(pb::GraphProto { node: nodes, name: "g".into(), input: inputs, output: outputs, initializer: inits, ..Default::default() }),
        ..Default::default()
    }
}

/// Two custom nodes in parallel branches (warp of Relu(x), warp of x*c), a custom node feeding
/// another (Entropy -> SpatialWarp) and standard nodes after them.
pub fn branches() -> pb::ModelProto {
    model(
        vec![
            node("Relu", "", "relu", &["x"], &["a"]),
            node("Mul", "", "mul", &["x", "c"], &["b"]),
            node("SpatialWarp", "tes", "warp_a", &["a", "flow"], &["wa"]),
            node("SpatialWarp", "tes", "warp_b", &["b", "flow"], &["wb"]),
            node("Entropy", "tes", "entropy", &["logits"], &["e"]),
            node("SpatialWarp", "tes", "warp_e", &["e", "flow"], &["we"]),
            node("Add", "", "add", &["wa", "wb"], &["s"]),
            node("Sigmoid", "", "sigmoid", &["s"], &["sg"]),
            node("Add", "", "add2", &["sg", "we"], &["y"]),
        ],
        vec![vi("x", &[1, 3, 4, 5]), vi("flow", &[1, 2, 4, 5]), vi("logits", &[1, 1, 6, 4, 5])],
        vec![vi("y", &[1, 3, 4, 5]), vi("e", &[1, 1, 4, 5])],
        vec![f32_init("c", &[1, 3, 1, 1], &[1.0, 2.0, 3.0])],
    )
}

pub fn i64_init(name: &str, values: &[i64]) -> pb::TensorProto {
    pb::TensorProto {
        dims: vec![values.len() as i64],
        data_type: 7,
        name: name.into(),
        raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

/// A tiny TES step graph: voxel grids [1, 2, 4, 6] (sensor 3 x 5 padded to 4 x 6), one state
/// `prev_f` -> `next_f` through a SpatialWarp, and a `disparity` [1, 4, 6] output.
pub fn tiny_step() -> pb::ModelProto {
    let mut m = model(
        vec![
            node("Sub", "", "sub", &["voxel_left", "voxel_right"], &["d"]),
            node("Add", "", "add", &["d", "prev_f"], &["s"]),
            node("SpatialWarp", "tes", "warp", &["s", "voxel_right"], &["next_f"]),
            node("ReduceMean", "", "mean", &["next_f", "axes"], &["m"]),
            node("Squeeze", "", "squeeze", &["m", "axes"], &["disparity"]),
        ],
        vec![vi("voxel_left", &[1, 2, 4, 6]), vi("voxel_right", &[1, 2, 4, 6]), vi("prev_f", &[1, 2, 4, 6])],
        vec![vi("disparity", &[1, 4, 6]), vi("next_f", &[1, 2, 4, 6])],
        vec![i64_init("axes", &[1])],
    );
    let meta = |k: &str, v: &str| pb::StringStringEntryProto { key: k.into(), value: v.into() };
    m.metadata_props = vec![
        meta("tes.config", r#"{"max_disp": 8}"#),
        meta("tes.input", r#"{"height": 3, "width": 5, "padded_height": 4, "padded_width": 6}"#),
        meta("tes.states", r#"[{"input": "prev_f", "output": "next_f"}]"#),
    ];
    m
}
