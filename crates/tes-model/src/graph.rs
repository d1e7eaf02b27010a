//! Decoding an ONNX model (prost, the `tes-onnx` messages) and checking the rules `tes convert`
//! relies on: IR and opset versions, the `tes` operators, unique names, no dangling names, no
//! cycle, and the metadata (`tes.config`, `tes.input`, `tes.states`) of docs/contract.md.

use crate::error::GraphError;
use crate::manifest::{Dim, InputSize};
use prost::Message;
use std::collections::{BTreeSet, HashMap, HashSet};
use tes_onnx as pb;

pub const TES_DOMAIN: &str = "tes";
pub const TES_DOMAIN_VERSION: i64 = 1;
/// Standard-domain opsets accepted (the exporter writes 20; onnxruntime and tract run these).
pub const MIN_OPSET: i64 = 13;
pub const MAX_OPSET: i64 = 22;

/// The custom operators of domain `tes` (docs/contract.md) and their inputs; each has one
/// output and no attributes. The list is tes-kernels', which every runtime adapter reads.
pub use tes_kernels::operators::OPERATORS as TES_OPS;

pub fn is_standard_domain(domain: &str) -> bool {
    domain.is_empty() || domain == "ai.onnx"
}

/// Decodes a serialized `ModelProto`.
pub fn decode_model(bytes: &[u8]) -> Result<pb::ModelProto, GraphError> {
    let model = pb::ModelProto::decode(bytes)?;
    if model.graph.is_none() {
        return Err(GraphError::NoGraph);
    }
    Ok(model)
}

pub fn encode_model(model: &pb::ModelProto) -> Vec<u8> {
    model.encode_to_vec()
}

/// A readable name for node `i` (its name, or `#i op_type` when unnamed).
pub fn node_label(node: &pb::NodeProto, i: usize) -> String {
    if node.name.is_empty() {
        format!("#{i} {}", node.op_type)
    } else {
        node.name.clone()
    }
}

/// A state pair as the graph's `tes.states` metadata lists it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Deserialize)]
pub struct StatePair {
    pub input: String,
    pub output: String,
}

/// A graph that passed [`check`]: its nodes in a topological order and the dependency tables
/// the cut needs.
#[derive(Debug)]
pub struct CheckedGraph<'a> {
    pub model: &'a pb::ModelProto,
    pub graph: &'a pb::GraphProto,
    /// Node indices in a topological order (stable: the file's order where it is already one).
    pub order: Vec<usize>,
    /// Every tensor a node reads: its non-empty inputs and the outer-scope names its subgraph
    /// attributes (If/Loop/Scan bodies) use.
    pub reads: Vec<Vec<String>>,
    /// Producing node of every node output.
    pub producer: HashMap<String, usize>,
    pub initializers: HashSet<String>,
    /// Graph inputs that are not initializers, in graph order.
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
    pub config: serde_json::Value,
    pub input_size: Option<InputSize>,
    pub states: Vec<StatePair>,
    /// Standard-domain opset version (0 if the model imports none and uses no standard op).
    pub opset: i64,
}

impl CheckedGraph<'_> {
    pub fn is_custom(&self, node: usize) -> bool {
        !is_standard_domain(&self.graph.node[node].domain)
    }
}

/// Names a graph body reads from an enclosing scope.
fn outer_refs(g: &pb::GraphProto, out: &mut BTreeSet<String>) {
    let mut defined: HashSet<&str> = HashSet::new();
    defined.extend(g.input.iter().map(|v| v.name.as_str()));
    defined.extend(g.initializer.iter().map(|t| t.name.as_str()));
    defined.extend(g.sparse_initializer.iter().filter_map(|t| t.values.as_ref()).map(|t| t.name.as_str()));
    for n in &g.node {
        defined.extend(n.output.iter().map(|s| s.as_str()));
    }
    for n in &g.node {
        let mut inner = BTreeSet::new();
        node_reads_into(n, &mut inner);
        for name in inner {
            if !defined.contains(name.as_str()) {
                out.insert(name);
            }
        }
    }
}

fn node_reads_into(n: &pb::NodeProto, out: &mut BTreeSet<String>) {
    out.extend(n.input.iter().filter(|s| !s.is_empty()).cloned());
    for a in &n.attribute {
        for g in a.g.iter().chain(a.graphs.iter()) {
            outer_refs(g, out);
        }
    }
}

/// Every tensor `n` reads, inputs first (in order), then implicit outer-scope names.
pub fn node_reads(n: &pb::NodeProto) -> Vec<String> {
    let mut v: Vec<String> = Vec::new();
    for i in n.input.iter().filter(|s| !s.is_empty()) {
        if !v.contains(i) {
            v.push(i.clone());
        }
    }
    let mut implicit = BTreeSet::new();
    for a in &n.attribute {
        for g in a.g.iter().chain(a.graphs.iter()) {
            outer_refs(g, &mut implicit);
        }
    }
    for i in implicit {
        if !v.contains(&i) {
            v.push(i);
        }
    }
    v
}

fn metadata<'a>(model: &'a pb::ModelProto, key: &str) -> Option<&'a str> {
    model.metadata_props.iter().find(|p| p.key == key).map(|p| p.value.as_str())
}

fn meta_err(key: &str, message: impl Into<String>) -> GraphError {
    GraphError::Metadata { key: key.into(), message: message.into() }
}

/// Static shape of a value info, if every dimension is a known size.
pub fn static_shape(vi: &pb::ValueInfoProto) -> Option<(i32, Vec<i64>)> {
    // Sequences, maps and the other non-tensor types have no tensor shape.
    let Some(pb::type_proto::Value::TensorType(t)) = vi.r#type.as_ref()?.value.as_ref() else { return None };
    let dims = t
        .shape
        .as_ref()?
        .dim
        .iter()
        .map(|d| match d.value {
            Some(pb::tensor_shape_proto::dimension::Value::DimValue(v)) if v >= 0 => Some(v),
            _ => None,
        })
        .collect::<Option<Vec<_>>>()?;
    Some((t.elem_type, dims))
}

/// The shape of a value info as manifest dims (`None`: no shape given).
pub fn value_info_dims(vi: &pb::ValueInfoProto) -> Option<(i32, Option<Vec<Dim>>)> {
    let Some(pb::type_proto::Value::TensorType(t)) = vi.r#type.as_ref()?.value.as_ref() else { return None };
    let shape = t.shape.as_ref().map(|s| {
        s.dim
            .iter()
            .map(|d| match &d.value {
                Some(pb::tensor_shape_proto::dimension::Value::DimValue(v)) => Dim::Fixed(*v),
                Some(pb::tensor_shape_proto::dimension::Value::DimParam(p)) if !p.is_empty() => Dim::Symbolic(p.clone()),
                _ => Dim::Symbolic("?".into()),
            })
            .collect()
    });
    Some((t.elem_type, shape))
}

/// Checks `model` and returns its dependency tables. Every error names what is wrong.
pub fn check(model: &pb::ModelProto) -> Result<CheckedGraph<'_>, GraphError> {
    let graph = model.graph.as_ref().ok_or(GraphError::NoGraph)?;
    if !(crate::MIN_IR_VERSION..=crate::MAX_IR_VERSION).contains(&model.ir_version) {
        return Err(GraphError::IrVersion(model.ir_version));
    }

    // Opsets.
    let mut opset = 0i64;
    let mut tes_version = None;
    let mut seen_domains = HashSet::new();
    for o in &model.opset_import {
        let key = if is_standard_domain(&o.domain) { "" } else { o.domain.as_str() };
        if !seen_domains.insert(key.to_string()) {
            return Err(GraphError::Opset(format!("domain `{}` is imported twice", o.domain)));
        }
        if key.is_empty() {
            if !(MIN_OPSET..=MAX_OPSET).contains(&o.version) {
                return Err(GraphError::Opset(format!(
                    "standard ONNX opset {} (supported: {MIN_OPSET}..={MAX_OPSET})",
                    o.version
                )));
            }
            opset = o.version;
        } else if key == TES_DOMAIN {
            tes_version = Some(o.version);
        }
    }
    let uses_tes = graph.node.iter().any(|n| n.domain == TES_DOMAIN);
    let uses_standard = graph.node.iter().any(|n| is_standard_domain(&n.domain));
    if uses_standard && opset == 0 {
        return Err(GraphError::Opset("the model uses standard ops but imports no standard opset".into()));
    }
    if uses_tes {
        match tes_version {
            Some(TES_DOMAIN_VERSION) => {}
            Some(v) => {
                return Err(GraphError::Opset(format!(
                    "domain `tes` version {v} (supported: {TES_DOMAIN_VERSION})"
                )))
            }
            None => return Err(GraphError::Opset("the model uses `tes` ops but does not import domain `tes`".into())),
        }
    }

    // Node domains and the tes operators.
    for (i, n) in graph.node.iter().enumerate() {
        if is_standard_domain(&n.domain) {
            continue;
        }
        if n.domain != TES_DOMAIN {
            return Err(GraphError::UnknownDomain { node: node_label(n, i), domain: n.domain.clone() });
        }
        let Some(arity) = tes_kernels::operators::operator(&n.op_type).map(|op| op.arity()) else {
            return Err(GraphError::UnknownTesOp { node: node_label(n, i), op_type: n.op_type.clone() });
        };
        if n.input.len() != arity || n.output.len() != 1 || n.input.iter().chain(&n.output).any(|s| s.is_empty()) {
            return Err(GraphError::TesArity {
                node: node_label(n, i),
                op_type: n.op_type.clone(),
                expected_inputs: arity,
                inputs: n.input.iter().filter(|s| !s.is_empty()).count(),
                outputs: n.output.iter().filter(|s| !s.is_empty()).count(),
            });
        }
        if !n.attribute.is_empty() {
            return Err(GraphError::TesAttributes {
                node: node_label(n, i),
                op_type: n.op_type.clone(),
                attributes: n.attribute.iter().map(|a| a.name.clone()).collect(),
            });
        }
    }

    // Unique names: every tensor is defined once (SSA), nodes and outputs are named once.
    let mut dup = Vec::new();
    let mut initializers = HashSet::new();
    for t in &graph.initializer {
        if !initializers.insert(t.name.clone()) {
            dup.push(format!("initializer `{}` appears twice", t.name));
        }
    }
    let mut input_names = HashSet::new();
    let mut inputs = Vec::new();
    for v in &graph.input {
        if !input_names.insert(v.name.clone()) {
            dup.push(format!("graph input `{}` appears twice", v.name));
        } else if !initializers.contains(&v.name) {
            inputs.push(v.name.clone());
        }
    }
    let mut producer: HashMap<String, usize> = HashMap::new();
    let mut node_names = HashSet::new();
    for (i, n) in graph.node.iter().enumerate() {
        if !n.name.is_empty() && !node_names.insert(n.name.as_str()) {
            dup.push(format!("node name `{}` is used twice", n.name));
        }
        for o in n.output.iter().filter(|s| !s.is_empty()) {
            if input_names.contains(o) || initializers.contains(o) {
                dup.push(format!("tensor `{o}` is both a graph input/initializer and the output of node `{}`", node_label(n, i)));
            } else if let Some(&j) = producer.get(o) {
                dup.push(format!(
                    "tensor `{o}` is produced by both `{}` and `{}`",
                    node_label(&graph.node[j], j),
                    node_label(n, i)
                ));
            } else {
                producer.insert(o.clone(), i);
            }
        }
    }
    let mut outputs = Vec::new();
    let mut output_names = HashSet::new();
    for v in &graph.output {
        if !output_names.insert(v.name.clone()) {
            dup.push(format!("graph output `{}` appears twice", v.name));
        } else {
            outputs.push(v.name.clone());
        }
    }
    if !dup.is_empty() {
        return Err(GraphError::Duplicate(dup));
    }
    if outputs.is_empty() {
        return Err(GraphError::NoOutputs);
    }

    // Dangling names.
    let defined = |name: &str| producer.contains_key(name) || input_names.contains(name) || initializers.contains(name);
    let reads: Vec<Vec<String>> = graph.node.iter().map(node_reads).collect();
    let mut dangling = Vec::new();
    for (i, r) in reads.iter().enumerate() {
        for name in r {
            if !defined(name) {
                dangling.push(format!("`{name}` (read by node `{}`)", node_label(&graph.node[i], i)));
            }
        }
    }
    for o in &outputs {
        if !defined(o) {
            dangling.push(format!("`{o}` (graph output)"));
        }
    }
    if !dangling.is_empty() {
        return Err(GraphError::Dangling(dangling));
    }

    // Topological order (Kahn; ties broken by file position so a sorted file keeps its order).
    let n = graph.node.len();
    let mut indegree = vec![0usize; n];
    let mut consumers: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (i, r) in reads.iter().enumerate() {
        let mut preds: Vec<usize> = r.iter().filter_map(|t| producer.get(t).copied()).collect();
        preds.sort_unstable();
        preds.dedup();
        indegree[i] = preds.len();
        for p in preds {
            consumers[p].push(i);
        }
    }
    let mut ready: std::collections::BinaryHeap<std::cmp::Reverse<usize>> =
        (0..n).filter(|&i| indegree[i] == 0).map(std::cmp::Reverse).collect();
    let mut order = Vec::with_capacity(n);
    while let Some(std::cmp::Reverse(i)) = ready.pop() {
        order.push(i);
        for &c in &consumers[i] {
            indegree[c] -= 1;
            if indegree[c] == 0 {
                ready.push(std::cmp::Reverse(c));
            }
        }
    }
    if order.len() != n {
        let mut stuck: Vec<String> =
            (0..n).filter(|&i| indegree[i] > 0).map(|i| format!("`{}`", node_label(&graph.node[i], i))).collect();
        stuck.truncate(20);
        return Err(GraphError::Cycle(stuck));
    }

    // Metadata.
    let config = match metadata(model, "tes.config") {
        None => serde_json::Value::Null,
        Some(s) => {
            let v: serde_json::Value = serde_json::from_str(s).map_err(|e| meta_err("tes.config", e.to_string()))?;
            if !v.is_object() {
                return Err(meta_err("tes.config", "not a JSON object"));
            }
            v
        }
    };
    let input_size = match metadata(model, "tes.input") {
        None => None,
        Some(s) => {
            let v: InputSize = serde_json::from_str(s).map_err(|e| meta_err("tes.input", e.to_string()))?;
            if v.height == 0 || v.width == 0 || v.padded_height < v.height || v.padded_width < v.width {
                return Err(meta_err("tes.input", format!("inconsistent sizes {v:?} (padded must be >= sensor, > 0)")));
            }
            Some(v)
        }
    };
    let states: Vec<StatePair> = match metadata(model, "tes.states") {
        None => Vec::new(),
        Some(s) => serde_json::from_str(s).map_err(|e| meta_err("tes.states", e.to_string()))?,
    };
    check_states(graph, &states)?;

    Ok(CheckedGraph {
        model,
        graph,
        order,
        reads,
        producer,
        initializers,
        inputs,
        outputs,
        config,
        input_size,
        states,
        opset,
    })
}

/// The state contract of docs/contract.md: `prev_X` is a graph input, `next_X` a graph output of
/// the same static type, each named once.
fn check_states(graph: &pb::GraphProto, states: &[StatePair]) -> Result<(), GraphError> {
    let mut problems = Vec::new();
    let mut seen_in = HashSet::new();
    let mut seen_out = HashSet::new();
    let init: HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    for s in states {
        if !seen_in.insert(&s.input) {
            problems.push(format!("state input `{}` is listed twice", s.input));
        }
        if !seen_out.insert(&s.output) {
            problems.push(format!("state output `{}` is listed twice", s.output));
        }
        match (s.input.strip_prefix("prev_"), s.output.strip_prefix("next_")) {
            (Some(a), Some(b)) if a == b && !a.is_empty() => {}
            _ => problems.push(format!("state `{}` -> `{}` does not pair `prev_X` with `next_X`", s.input, s.output)),
        }
        let vin = graph.input.iter().find(|v| v.name == s.input && !init.contains(v.name.as_str()));
        let vout = graph.output.iter().find(|v| v.name == s.output);
        match (vin, vout) {
            (None, _) => problems.push(format!("state input `{}` is not a graph input", s.input)),
            (_, None) => problems.push(format!("state output `{}` is not a graph output", s.output)),
            (Some(vi), Some(vo)) => match (static_shape(vi), static_shape(vo)) {
                (None, _) => problems.push(format!("state input `{}` has no static shape", s.input)),
                (Some(a), Some(b)) if a != b => problems.push(format!(
                    "state `{}` {:?} and `{}` {:?} differ in type or shape",
                    s.input, a, s.output, b
                )),
                _ => {}
            },
        }
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(GraphError::State(problems))
    }
}
