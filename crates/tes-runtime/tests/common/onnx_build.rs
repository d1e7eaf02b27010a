//! Small ONNX graphs written with the prost types (the convolution lowering's test and
//! benchmark): initializers, attributes, nodes, value infos, a batch normalization.
#![allow(dead_code)]

use tes_model::pb;

pub fn lcg(seed: u32, len: usize, scale: f32, offset: f32) -> Vec<f32> {
    let mut s = seed;
    (0..len)
        .map(|_| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            ((s >> 8) as f32 / (1u32 << 24) as f32 - 0.5) * scale + offset
        })
        .collect()
}

pub fn init(name: &str, dims: &[i64], values: Vec<f32>) -> pb::TensorProto {
    assert_eq!(values.len() as i64, dims.iter().product::<i64>());
    pb::TensorProto { name: name.into(), dims: dims.to_vec(), data_type: 1, float_data: values, ..Default::default() }
}

pub fn ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto { name: name.into(), r#type: 7, ints: v.to_vec(), ..Default::default() }
}

pub fn int(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto { name: name.into(), r#type: 2, i: v, ..Default::default() }
}

pub fn node(op: &str, inputs: &[&str], output: &str, attribute: Vec<pb::AttributeProto>) -> pb::NodeProto {
    pb::NodeProto {
        name: format!("{op}_{output}"),
        op_type: op.into(),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        attribute,
        ..Default::default()
    }
}

pub fn value_info(name: &str, dims: Option<&[i64]>) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    let shape = dims.map(|d| pb::TensorShapeProto {
        dim: d.iter().map(|&v| Dimension { value: Some(Value::DimValue(v)), ..Default::default() }).collect(),
    });
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor { elem_type: 1, shape })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// A batch-normalization's four parameters for `c` channels, none trivial.
pub fn bn_params(prefix: &str, c: usize, seed: u32) -> Vec<pb::TensorProto> {
    let c64 = c as i64;
    vec![
        init(&format!("{prefix}.scale"), &[c64], lcg(seed, c, 1.0, 1.0)),
        init(&format!("{prefix}.bias"), &[c64], lcg(seed + 1, c, 1.0, 0.0)),
        init(&format!("{prefix}.mean"), &[c64], lcg(seed + 2, c, 1.0, 0.0)),
        init(&format!("{prefix}.var"), &[c64], lcg(seed + 3, c, 0.5, 0.8)),
    ]
}

pub fn bn(prefix: &str, input: &str, output: &str) -> pb::NodeProto {
    let names: Vec<String> = ["scale", "bias", "mean", "var"].iter().map(|p| format!("{prefix}.{p}")).collect();
    let mut n = node("BatchNormalization", &[input, &names[0], &names[1], &names[2], &names[3]], output, vec![]);
    n.attribute.push(pb::AttributeProto { name: "epsilon".into(), r#type: 1, f: 1e-3, ..Default::default() });
    n
}
