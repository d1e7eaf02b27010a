//! Lowering ONNX's convolutions to the `tes` convolution operators (`Conv3d`,
//! `ConvTranspose3d`, `Conv2d`, `tes_kernels::conv3d`): the 5-D ones by `tes convert` on every
//! subgraph and on the fused graph; the 4-D ones by the runtime when it loads a graph: on
//! tract all of them (its own 2D convolutions ran the encoders 2.5x slower than ONNX
//! Runtime), on ONNX Runtime those the kernel runs by Winograd on the machine at hand, on
//! large enough planes ([`lower_convolutions_where`] with `Conv3dGeometry::runs_winograd`;
//! ONNX Runtime's own are as fast as the direct kernel), so a package keeps them as ONNX wrote
//! them.
//!
//! The cost-volume aggregation of the network (Table B1: the 3D convolutions, the hourglasses'
//! strided and transposed convolutions, the classifiers) is most of a frame, and ONNX Runtime
//! and tract run these small-channel convolutions through im2col + GEMM. A lowered node is the
//! same function: the convolution, a BatchNormalization that reads only its output folded into
//! its weights and bias (`W' = W a`, `b' = (b - mean) a + beta`, `a = scale / sqrt(var + eps)`
//! per output channel, computed in f64), and a ReLU that reads only that fused output. A tensor
//! that is a graph output is never fused away, so every tensor a package exposes keeps its
//! meaning. Anything else (groups, `auto_pad`, `output_shape`, weights that are not float
//! constants) stays the standard node.

use std::collections::{HashMap, HashSet};

use crate::graph::{TES_DOMAIN_VERSION, is_standard_domain, node_reads, static_shape};
use crate::weights::tensor_bytes;
use tes_onnx as pb;

/// What [`lower_conv3d`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Lowered {
    /// Convolutions replaced by `tes` nodes.
    pub convolutions: usize,
    /// BatchNormalizations folded into them.
    pub batch_norms: usize,
    /// ReLUs fused into them.
    pub relus: usize,
}

fn attr<'a>(n: &'a pb::NodeProto, name: &str) -> Option<&'a pb::AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

fn ints_attr(name: &str, ints: Vec<i64>) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints,
        ..Default::default()
    }
}

fn int_attr(name: &str, i: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i,
        ..Default::default()
    }
}

/// The constant tensors of a graph by name: its initializers, `Constant` nodes' values, and
/// (torch writes shared parameters so) `Identity` nodes of either, followed to their source.
fn constants(g: &pb::GraphProto) -> HashMap<&str, &pb::TensorProto> {
    let mut c: HashMap<&str, &pb::TensorProto> = g.initializer.iter().map(|t| (t.name.as_str(), t)).collect();
    for n in &g.node {
        if n.op_type == "Constant" && is_standard_domain(&n.domain) && n.output.len() == 1 {
            if let Some(t) = attr(n, "value").and_then(|a| a.t.as_ref()) {
                c.insert(n.output[0].as_str(), t);
            }
        }
    }
    // Nodes are in topological order: an Identity's source is known before it.
    for n in &g.node {
        if n.op_type == "Identity" && is_standard_domain(&n.domain) && n.input.len() == 1 && n.output.len() == 1 {
            if let Some(&t) = c.get(n.input[0].as_str()) {
                c.insert(n.output[0].as_str(), t);
            }
        }
    }
    c
}

/// A float constant's values and dims.
fn floats(inits: &HashMap<&str, &pb::TensorProto>, name: &str) -> Option<(Vec<i64>, Vec<f32>)> {
    let t = inits.get(name)?;
    if t.data_type != pb::tensor_proto::DataType::Float as i32 {
        return None;
    }
    let bytes = tensor_bytes(t).ok()?;
    Some((t.dims.clone(), bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()))
}

/// The attributes of a convolution node as `tes` attributes, if the kernel computes it.
fn geometry_attributes(n: &pb::NodeProto, kernel: &[i64], transposed: bool) -> Option<Vec<pb::AttributeProto>> {
    let spatial = kernel.len();
    let ints = |name: &str, default: Vec<i64>| attr(n, name).map_or(default, |a| a.ints.clone());
    let known = ["group", "dilations", "auto_pad", "kernel_shape", "strides", "pads", "output_padding"];
    if n.attribute.iter().any(|a| !known.contains(&a.name.as_str())) {
        return None; // output_shape, or anything newer: left to the runtime
    }
    if attr(n, "group").is_some_and(|a| a.i != 1)
        || attr(n, "auto_pad").is_some_and(|a| a.s != b"NOTSET")
        || attr(n, "kernel_shape").is_some_and(|a| a.ints != kernel)
    {
        return None;
    }
    let strides = ints("strides", vec![1; spatial]);
    let dilations = ints("dilations", vec![1; spatial]);
    if dilations.len() != spatial || dilations.iter().any(|&d| d < 1) {
        return None;
    }
    let pads = ints("pads", vec![0; 2 * spatial]);
    if strides.len() != spatial
        || strides.iter().any(|&s| s < 1)
        || pads.len() != 2 * spatial
        || pads.iter().any(|&p| p < 0)
    {
        return None;
    }
    let mut out = vec![ints_attr("strides", strides.clone()), ints_attr("pads", pads)];
    // Written only where a tap is skipped: the undilated packages stay as they were.
    if dilations.iter().any(|&d| d != 1) {
        out.push(ints_attr("dilations", dilations));
    }
    if transposed {
        let op = ints("output_padding", vec![0; spatial]);
        if op.len() != spatial || op.iter().zip(&strides).any(|(&o, &s)| o < 0 || o >= s) {
            return None;
        }
        out.push(ints_attr("output_padding", op));
    } else if attr(n, "output_padding").is_some() {
        return None;
    }
    Some(out)
}

/// Whether `take` accepts the geometry of the `tes` attributes `attrs` with weights `w_dims`.
fn take_geometry(
    op: &tes_kernels::ConvOperator,
    attrs: &[pb::AttributeProto],
    w_dims: &[i64],
    x_shape: Option<&[i64]>,
    take: &impl Fn(&tes_kernels::Conv3dGeometry, [usize; 5], Option<&[i64]>) -> bool,
) -> bool {
    let ints = |name: &str| attrs.iter().find(|a| a.name == name).map(|a| a.ints.clone());
    let Ok(g) = op.geometry(ints("strides"), ints("pads"), ints("output_padding"), ints("dilations"), None) else {
        return false;
    };
    let d: Vec<usize> = w_dims.iter().map(|&d| d.max(0) as usize).collect();
    take(&g, op.lift(&d, 1), x_shape)
}

/// A name not yet used in the graph.
fn fresh(used: &mut HashSet<String>, base: String) -> String {
    let mut name = base.clone();
    let mut k = 1;
    while used.contains(&name) {
        name = format!("{base}_{k}");
        k += 1;
    }
    used.insert(name.clone());
    name
}

fn float_tensor(name: String, dims: Vec<i64>, values: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name,
        dims,
        data_type: pb::tensor_proto::DataType::Float as i32,
        raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

/// [`lower_convolutions`] of the 5-D convolutions: what `tes convert` writes into a package.
pub fn lower_conv3d(model: &mut pb::ModelProto) -> Lowered {
    lower_convolutions(model, &[3])
}

/// Replaces every `Conv` / `ConvTranspose` of `model`'s graph with a number of spatial axes in
/// `spatial` (3: 5-D tensors, 2: 4-D ones) that a `tes` operator computes (one group,
/// explicit or no pads, constant float weights; `tes::Conv3d`, `tes::ConvTranspose3d`, `tes::Conv2d`,
/// [`tes_kernels::CONV_OPERATORS`]), with its BatchNormalization and ReLU fused as the module
/// comment says. Initializers no node reads any more are removed (the `Identity` and
/// `Constant` nodes that only forwarded weights too); the model imports domain `tes` when a
/// node was lowered.
pub fn lower_convolutions(model: &mut pb::ModelProto, spatial: &[usize]) -> Lowered {
    lower_convolutions_where(model, spatial, |_, _, _| true)
}

/// [`lower_convolutions`] of the nodes whose geometry, 5-D weight shape (a 2D convolution's as
/// one of depth 1) and input shape (from the graph's value infos, `None` where they do not
/// give it) `take` accepts.
pub fn lower_convolutions_where(
    model: &mut pb::ModelProto,
    spatial: &[usize],
    take: impl Fn(&tes_kernels::Conv3dGeometry, [usize; 5], Option<&[i64]>) -> bool,
) -> Lowered {
    let mut done = Lowered::default();
    let Some(g) = model.graph.as_mut() else {
        return done;
    };
    let graph_outputs: HashSet<String> = g.output.iter().map(|o| o.name.clone()).collect();
    let mut consumers: HashMap<String, Vec<usize>> = HashMap::new();
    for (i, n) in g.node.iter().enumerate() {
        for t in node_reads(n) {
            consumers.entry(t).or_default().push(i);
        }
    }
    // The one node that reads `t`, if `t` is not also a graph output.
    let only_reader = |t: &str| match consumers.get(t).map(Vec::as_slice) {
        Some(&[c]) if !graph_outputs.contains(t) => Some(c),
        _ => None,
    };
    let mut used: HashSet<String> = g.initializer.iter().map(|t| t.name.clone()).collect();
    for n in &g.node {
        used.extend(n.output.iter().cloned());
        used.extend(n.input.iter().cloned());
    }
    // Static shapes the graph states (value infos, inputs), for `take`.
    let shapes: HashMap<String, Vec<i64>> = g
        .value_info
        .iter()
        .chain(&g.input)
        .filter_map(|v| static_shape(v).map(|(_, dims)| (v.name.clone(), dims)))
        .collect();
    let mut new_inits = Vec::new();
    let mut replaced: Vec<(usize, pb::NodeProto)> = Vec::new();
    let mut removed: HashSet<usize> = HashSet::new();
    {
        let inits = constants(g);
        for (i, n) in g.node.iter().enumerate() {
            if !matches!(n.op_type.as_str(), "Conv" | "ConvTranspose") {
                continue;
            }
            if !is_standard_domain(&n.domain) || n.input.len() < 2 || n.output.len() != 1 || removed.contains(&i) {
                continue;
            }
            // The operator of this op type and the weights' rank, if asked for (before the
            // weights are decoded: the tract loader sees every 5-D one again).
            let rank = inits.get(n.input[1].as_str()).map(|t| t.dims.len());
            let Some(op) = tes_kernels::CONV_OPERATORS.iter().find(|op| {
                op.lowers == n.op_type && Some(op.rank()) == rank && spatial.contains(&op.spatial)
            }) else {
                continue;
            };
            let Some((w_dims, mut w)) = floats(&inits, &n.input[1]) else {
                continue;
            };
            // A zero dimension leaves nothing to compute, and folding a BatchNormalization in
            // would divide by it: such a node stays as the graph has it.
            if w.is_empty() {
                continue;
            }
            let transposed = op.transposed;
            let Some(mut attrs) = geometry_attributes(n, &w_dims[2..], transposed) else {
                continue;
            };
            if !take_geometry(op, &attrs, &w_dims, shapes.get(n.input[0].as_str()).map(Vec::as_slice), &take) {
                continue;
            }
            let cout = if transposed { w_dims[1] } else { w_dims[0] } as usize;
            let mut b = match n.input.get(2).filter(|s| !s.is_empty()) {
                None => vec![0.0f32; cout],
                Some(name) => match floats(&inits, name) {
                    Some((d, v)) if d == [cout as i64] => v,
                    _ => continue,
                },
            };
            let mut out = n.output[0].clone();
            let mut fused_nodes = Vec::new();
            // BatchNormalization (inference form) reading only this output.
            if let Some(j) = only_reader(&out) {
                let bn = &g.node[j];
                let params: Option<Vec<Vec<f32>>> = (bn.op_type == "BatchNormalization"
                    && is_standard_domain(&bn.domain)
                    && bn.input.len() == 5
                    && bn.input[0] == out
                    && bn.output.iter().skip(1).all(String::is_empty)
                    && attr(bn, "training_mode").is_none_or(|a| a.i == 0))
                .then(|| {
                    bn.input[1..]
                        .iter()
                        .map(|p| floats(&inits, p).filter(|(d, _)| *d == [cout as i64]).map(|(_, v)| v))
                        .collect()
                })
                .flatten();
                if let Some(p) = params {
                    let eps = attr(bn, "epsilon").map_or(1e-5, |a| a.f) as f64;
                    let (scale, beta, mean, var) = (&p[0], &p[1], &p[2], &p[3]);
                    let a: Vec<f64> = (0..cout).map(|c| scale[c] as f64 / (var[c] as f64 + eps).sqrt()).collect();
                    let per_co = w.len() / w_dims[0] as usize; // values per first-axis index
                    let taps = w_dims[2..].iter().product::<i64>() as usize;
                    for (k, v) in w.iter_mut().enumerate() {
                        let co = if transposed { k / taps % cout } else { k / per_co };
                        *v = (*v as f64 * a[co]) as f32;
                    }
                    for c in 0..cout {
                        b[c] = ((b[c] as f64 - mean[c] as f64) * a[c] + beta[c] as f64) as f32;
                    }
                    out = bn.output[0].clone();
                    fused_nodes.push(j);
                    done.batch_norms += 1;
                }
            }
            let mut relu = 0;
            if let Some(j) = only_reader(&out) {
                let r = &g.node[j];
                if r.op_type == "Relu" && is_standard_domain(&r.domain) && r.input.len() == 1 && r.output.len() == 1 {
                    out = r.output[0].clone();
                    fused_nodes.push(j);
                    relu = 1;
                    done.relus += 1;
                }
            }
            attrs.push(int_attr("relu", relu));
            let w_name = fresh(&mut used, format!("{}.tes_weight", n.output[0]));
            let b_name = fresh(&mut used, format!("{}.tes_bias", n.output[0]));
            new_inits.push(float_tensor(w_name.clone(), w_dims.clone(), &w));
            new_inits.push(float_tensor(b_name.clone(), vec![cout as i64], &b));
            replaced.push((
                i,
                pb::NodeProto {
                    name: n.name.clone(),
                    op_type: op.name.into(),
                    domain: "tes".into(),
                    input: vec![n.input[0].clone(), w_name, b_name],
                    output: vec![out],
                    attribute: attrs,
                    doc_string: format!("{} lowered by tes convert", n.op_type),
                    ..Default::default()
                },
            ));
            removed.extend(fused_nodes);
            done.convolutions += 1;
        }
    }
    if done.convolutions == 0 {
        return done;
    }
    for (i, node) in replaced {
        g.node[i] = node;
    }
    let mut k = 0;
    g.node.retain(|_| {
        k += 1;
        !removed.contains(&(k - 1))
    });
    g.initializer.extend(new_inits);
    // The Identity and Constant nodes that only forwarded folded weights, then the initializers
    // (and the graph inputs older IRs list them as) that nothing reads any more.
    let read = loop {
        let mut read: HashSet<String> = graph_outputs.clone();
        for n in &g.node {
            read.extend(node_reads(n));
        }
        let dead = |n: &pb::NodeProto| {
            matches!(n.op_type.as_str(), "Identity" | "Constant")
                && is_standard_domain(&n.domain)
                && n.output.iter().all(|o| !read.contains(o))
        };
        let before = g.node.len();
        g.node.retain(|n| !dead(n));
        if g.node.len() == before {
            break read;
        }
    };
    let dropped: HashSet<String> = g.initializer.iter().map(|t| t.name.clone()).filter(|t| !read.contains(t)).collect();
    g.initializer.retain(|t| !dropped.contains(&t.name));
    g.input.retain(|i| !dropped.contains(&i.name));
    // Value infos of the tensors that vanished inside fused nodes.
    let mut live: HashSet<String> = read;
    for n in &g.node {
        live.extend(n.output.iter().cloned());
    }
    g.value_info.retain(|v| live.contains(&v.name));
    if !model.opset_import.iter().any(|o| o.domain == "tes") {
        model.opset_import.push(pb::OperatorSetIdProto { domain: "tes".into(), version: TES_DOMAIN_VERSION });
    }
    done
}
