//! Cutting a graph at its custom nodes into standard-op subgraphs and an ordered plan.
//!
//! The cut is generic: it only knows which nodes are standard (domain `""`/`ai.onnx`) and which
//! are custom. Each node gets an earliest *level* `lo`: the largest number of custom nodes on any
//! path from the graph inputs to it,
//! `lo(n) = max over producers p of n's inputs of lo(p) + [p is custom]` (0 without one).
//! Custom nodes run at `lo`: the custom nodes of level `L` run after subgraph `S_L` and before
//! `S_{L+1}`. A standard node may run at any level in `[lo(n), hi(n)]`, `hi(n)` = the level of the
//! first custom node that needs it (directly or through standard nodes; the last level if none).
//! The fewest levels that meet every such interval (greedy by `hi`, which is optimal for
//! interval stabbing) are the subgraphs; each node takes the first chosen level `>= lo`, which is
//! monotone along standard edges. So a subgraph is a maximal set of standard nodes that can run
//! before the next custom node that needs them, the plan is acyclic, and no subgraph both feeds
//! and depends on the same custom node: `S_L` reads only from `S_<=L` and customs of level `< L`,
//! and feeds only customs of level `>= L` and `S_>L`.
//!
//! Constant nodes (standard nodes that read only initializers and other constant nodes) are not
//! levelled: each subgraph gets its own copy of the constants it reads, so a shape constant never
//! crosses a cut. Constants or initializers read by a custom node or a graph output are exported
//! by the first subgraph.

use crate::error::GraphError;
use crate::graph::{is_standard_domain, CheckedGraph};
use crate::types::{tes_output_type, TypeInfo};
use std::collections::{BTreeMap, HashMap, HashSet};
use tes_onnx as pb;

/// One standard-op subgraph of the plan.
#[derive(Debug, Clone, PartialEq)]
pub struct SubgraphCut {
    /// Node indices of the source graph, in topological order.
    pub nodes: Vec<usize>,
    /// Tensors it reads from graph inputs or earlier steps.
    pub inputs: Vec<String>,
    /// Tensors it gives to later steps or the graph outputs.
    pub outputs: Vec<String>,
    /// Initializers it exports as outputs (through an `Identity`), for custom nodes and graph
    /// outputs that read an initializer directly.
    pub exported_initializers: Vec<String>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum CutStep {
    Subgraph(SubgraphCut),
    /// A custom node, by index in the source graph.
    Custom(usize),
}

/// The ordered plan of a cut graph.
#[derive(Debug, Clone, PartialEq)]
pub struct Cut {
    pub steps: Vec<CutStep>,
}

fn is_constant_node(n: &pb::NodeProto) -> bool {
    is_standard_domain(&n.domain)
        && !n.op_type.starts_with("Random")
        && !matches!(n.op_type.as_str(), "Multinomial" | "Bernoulli")
        && n.attribute.iter().all(|a| a.g.is_none() && a.graphs.is_empty())
}

/// Plans the cut of a checked graph.
pub fn plan(c: &CheckedGraph<'_>) -> Cut {
    let g = c.graph;
    let n = g.node.len();
    let mut is_const = vec![false; n];
    for &i in &c.order {
        is_const[i] = is_constant_node(&g.node[i])
            && c.reads[i].iter().all(|t| c.initializers.contains(t) || c.producer.get(t).is_some_and(|&p| is_const[p]));
    }
    let mut level = vec![0usize; n];
    for &i in &c.order {
        if is_const[i] {
            continue;
        }
        level[i] = c.reads[i]
            .iter()
            .filter_map(|t| c.producer.get(t).copied())
            .filter(|&p| !is_const[p])
            .map(|p| level[p] + usize::from(c.is_custom(p)))
            .max()
            .unwrap_or(0);
    }
    let pos: HashMap<usize, usize> = c.order.iter().enumerate().map(|(k, &i)| (i, k)).collect();

    // Standard nodes may move later than their earliest level, up to the level of the first
    // custom node that needs them (`hi`); the fewest levels that stab every [lo, hi] interval
    // (greedy by hi) give the fewest subgraphs, and each node takes the first chosen level >= lo.
    let top = (0..n).filter(|&i| !is_const[i] && !c.is_custom(i)).map(|i| level[i]).max().unwrap_or(0);
    let mut consumers: Vec<Vec<usize>> = vec![Vec::new(); n];
    for j in 0..n {
        for t in &c.reads[j] {
            if let Some(&p) = c.producer.get(t) {
                if !consumers[p].contains(&j) {
                    consumers[p].push(j);
                }
            }
        }
    }
    let mut hi = vec![top; n];
    for &i in c.order.iter().rev() {
        if is_const[i] || c.is_custom(i) {
            continue;
        }
        for &j in &consumers[i] {
            let bound = if c.is_custom(j) { level[j] } else { hi[j] };
            hi[i] = hi[i].min(bound);
        }
    }
    let mut intervals: Vec<(usize, usize)> =
        (0..n).filter(|&i| !is_const[i] && !c.is_custom(i)).map(|i| (hi[i], level[i])).collect();
    intervals.sort_unstable();
    let mut points: Vec<usize> = Vec::new();
    for (h, l) in intervals {
        if points.last().is_none_or(|&p| p < l) {
            points.push(h);
        }
    }
    for &i in &c.order {
        if !is_const[i] && !c.is_custom(i) {
            level[i] = *points.iter().find(|&&p| p >= level[i]).expect("a stabbing point above lo");
        }
    }

    // Levelled nodes, in topological order.
    let mut standard: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    let mut custom: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for &i in &c.order {
        if is_const[i] {
            continue;
        }
        if c.is_custom(i) {
            custom.entry(level[i]).or_default().push(i);
        } else {
            standard.entry(level[i]).or_default().push(i);
        }
    }

    // Constants and initializers that custom nodes or graph outputs read: the first subgraph
    // provides them.
    let mut provided_consts: Vec<String> = Vec::new();
    let mut provided_inits: Vec<String> = Vec::new();
    let direct_reads = custom.values().flatten().flat_map(|&i| c.reads[i].iter()).chain(c.outputs.iter());
    for t in direct_reads {
        if c.initializers.contains(t) {
            if !provided_inits.contains(t) {
                provided_inits.push(t.clone());
            }
        } else if c.producer.get(t).is_some_and(|&p| is_const[p]) && !provided_consts.contains(t) {
            provided_consts.push(t.clone());
        }
    }
    // The provider is the first subgraph if it runs before every custom node, else a new one.
    let provider = if provided_consts.is_empty() && provided_inits.is_empty() {
        None
    } else {
        let first_custom = custom.keys().next().copied().unwrap_or(usize::MAX);
        let l = standard.keys().next().copied().filter(|&l| l <= first_custom).unwrap_or(0);
        standard.entry(l).or_default();
        Some(l)
    };

    // The constant closure of a set of tensors.
    let const_closure = |seeds: &mut Vec<usize>, members: &mut HashSet<usize>| {
        while let Some(i) = seeds.pop() {
            for t in &c.reads[i] {
                if let Some(&p) = c.producer.get(t) {
                    if is_const[p] && members.insert(p) {
                        seeds.push(p);
                    }
                }
            }
        }
    };

    let mut sets: Vec<(usize, HashSet<usize>)> = Vec::new();
    for (&l, nodes) in &standard {
        let mut members: HashSet<usize> = nodes.iter().copied().collect();
        let mut seeds: Vec<usize> = nodes.clone();
        if Some(l) == provider {
            for t in &provided_consts {
                let p = c.producer[t];
                if members.insert(p) {
                    seeds.push(p);
                }
            }
        }
        const_closure(&mut seeds, &mut members);
        sets.push((l, members));
    }

    // Who produces each non-constant tensor: step kind by node; constants are local to each set.
    let step_level_of_set: Vec<usize> = sets.iter().map(|(l, _)| *l).collect();
    let graph_outputs: HashSet<&String> = c.outputs.iter().collect();
    let mut steps = Vec::new();
    let mut set_iter = 0;
    let max_level = standard.keys().chain(custom.keys()).copied().max().unwrap_or(0);
    for l in 0..=max_level {
        if set_iter < sets.len() && step_level_of_set[set_iter] == l {
            let members = &sets[set_iter].1;
            let mut nodes: Vec<usize> = members.iter().copied().collect();
            nodes.sort_by_key(|i| pos[i]);
            let mut inputs: Vec<String> = Vec::new();
            for &i in &nodes {
                for t in &c.reads[i] {
                    let produced_here = c.producer.get(t).is_some_and(|p| members.contains(p));
                    if !produced_here && !c.initializers.contains(t) && !inputs.contains(t) {
                        inputs.push(t.clone());
                    }
                }
            }
            let input_pos = |t: &String| {
                c.inputs.iter().position(|x| x == t).map_or_else(|| (1, pos[&c.producer[t]]), |k| (0, k))
            };
            inputs.sort_by_key(|t| input_pos(t));
            let mut outputs: Vec<String> = Vec::new();
            for &i in &nodes {
                for t in g.node[i].output.iter().filter(|s| !s.is_empty()) {
                    let needed = if is_const[i] {
                        Some(l) == provider && provided_consts.contains(t)
                    } else {
                        graph_outputs.contains(t)
                            || (0..n).any(|j| {
                                !members.contains(&j) && !is_const[j] && c.reads[j].contains(t)
                            })
                    };
                    if needed && !outputs.contains(t) {
                        outputs.push(t.clone());
                    }
                }
            }
            let exported_initializers = if Some(l) == provider { provided_inits.clone() } else { Vec::new() };
            outputs.extend(exported_initializers.iter().cloned());
            steps.push(CutStep::Subgraph(SubgraphCut { nodes, inputs, outputs, exported_initializers }));
            set_iter += 1;
        }
        if let Some(cs) = custom.get(&l) {
            steps.extend(cs.iter().map(|&i| CutStep::Custom(i)));
        }
    }
    Cut { steps }
}

/// Builds the standalone ONNX model of one subgraph: its nodes, the initializers they read, and
/// typed inputs and outputs. Types come from `types`; a tensor that crosses the cut without a
/// known element type is an error.
pub fn subgraph_model(
    c: &CheckedGraph<'_>,
    types: &HashMap<String, TypeInfo>,
    sub: &SubgraphCut,
    name: &str,
) -> Result<pb::ModelProto, GraphError> {
    let g = c.graph;
    let mut missing = Vec::new();
    let mut typed = |t: &String| match types.get(t) {
        Some(ti) if ti.elem_type != 0 => ti.to_value_info(t),
        _ => {
            missing.push(t.clone());
            TypeInfo { elem_type: 0, shape: None }.to_value_info(t)
        }
    };
    let input: Vec<pb::ValueInfoProto> = sub.inputs.iter().map(&mut typed).collect();
    let output: Vec<pb::ValueInfoProto> = sub.outputs.iter().map(&mut typed).collect();
    if !missing.is_empty() {
        return Err(GraphError::Metadata {
            key: "value_info".into(),
            message: format!("no element type known for tensors crossing a cut: {}", missing.join(", ")),
        });
    }
    let mut node: Vec<pb::NodeProto> = sub.nodes.iter().map(|&i| g.node[i].clone()).collect();
    let read: HashSet<&String> = sub.nodes.iter().flat_map(|&i| c.reads[i].iter()).collect();
    let mut initializer: Vec<pb::TensorProto> =
        g.initializer.iter().filter(|t| read.contains(&t.name)).cloned().collect();
    for name in &sub.exported_initializers {
        // The graph output takes the initializer's name; the initializer is renamed in here.
        let inner = format!("{name}__tes_initializer");
        if let Some(t) = g.initializer.iter().find(|t| &t.name == name) {
            let mut t = t.clone();
            t.name = inner.clone();
            initializer.push(t);
        }
        node.push(pb::NodeProto {
            input: vec![inner],
            output: vec![name.clone()],
            name: format!("{name}__tes_export"),
            op_type: "Identity".into(),
            ..Default::default()
        });
    }
    let own: HashSet<&String> = sub.nodes.iter().flat_map(|&i| g.node[i].output.iter()).collect();
    let io: HashSet<&String> = sub.inputs.iter().chain(&sub.outputs).collect();
    let mut value_info: Vec<pb::ValueInfoProto> = Vec::new();
    for t in own.iter().filter(|t| !io.contains(*t)) {
        if let Some(ti) = types.get(*t).filter(|ti| ti.elem_type != 0 && ti.shape.is_some()) {
            value_info.push(ti.to_value_info(t));
        }
    }
    value_info.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(pb::ModelProto {
        ir_version: c.model.ir_version,
        opset_import: c.model.opset_import.iter().filter(|o| is_standard_domain(&o.domain)).cloned().collect(),
        producer_name: "tes convert".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(pb::GraphProto {
            node,
            name: name.into(),
            initializer,
            input,
            output,
            value_info,
            ..Default::default()
        }),
        functions: c.model.functions.clone(),
        ..Default::default()
    })
}

/// Propagates types through a custom step (docs/contract.md shape rules).
pub fn custom_step_types(c: &CheckedGraph<'_>, node: usize, types: &mut HashMap<String, TypeInfo>) {
    let n = &c.graph.node[node];
    let ins: Vec<Option<&TypeInfo>> = n.input.iter().map(|s| types.get(s)).collect();
    if let Some(t) = tes_output_type(&n.op_type, &ins) {
        let known = types.get(&n.output[0]);
        if known.is_none_or(|k| k.shape.is_none() && t.shape.is_some()) {
            types.insert(n.output[0].clone(), t);
        }
    }
}
