//! The cut on hand-made graphs (prost types): plan order, grouping, typed subgraph I/O.

mod common;
use common::*;
use std::collections::HashMap;
use tes_model::cut::{plan, CutStep};
use tes_model::graph::check;
use tes_model::{convert_bytes, GraphError, PackageError, Step};

fn names(m: &tes_model::pb::ModelProto, steps: &[CutStep]) -> Vec<String> {
    let g = m.graph.as_ref().unwrap();
    steps
        .iter()
        .map(|s| match s {
            CutStep::Custom(i) => g.node[*i].name.clone(),
            CutStep::Subgraph(sub) => {
                let mut v: Vec<&str> = sub.nodes.iter().map(|&i| g.node[i].name.as_str()).collect();
                v.sort();
                format!("[{}]", v.join(" "))
            }
        })
        .collect()
}

#[test]
fn parallel_and_chained_custom_nodes() {
    let m = branches();
    let c = check(&m).unwrap();
    let cut = plan(&c);
    // Hand-computed: warps of both branches and Entropy after S0, the warp Entropy feeds after
    // them; Add and Sigmoid wait for the last custom node so one subgraph holds the rest.
    assert_eq!(
        names(&m, &cut.steps),
        ["[mul relu]", "warp_a", "warp_b", "entropy", "warp_e", "[add add2 sigmoid]"]
    );
    let CutStep::Subgraph(s1) = &cut.steps[5] else { panic!() };
    assert_eq!(s1.inputs, ["wa", "wb", "we"]);
    assert_eq!(s1.outputs, ["y"]);
}

#[test]
fn standard_node_between_two_chained_customs_gets_its_own_subgraph() {
    // x -> Entropy -> Relu -> Entropy-like chain: Relu depends on a custom node and feeds one, so
    // it must be a subgraph of its own between them.
    let m = model(
        vec![
            node("Neg", "", "neg", &["x"], &["a"]),
            node("SpatialWarp", "tes", "w1", &["a", "flow"], &["b"]),
            node("Relu", "", "relu", &["b"], &["c"]),
            node("SpatialWarp", "tes", "w2", &["c", "flow"], &["d"]),
            node("Exp", "", "exp", &["d"], &["y"]),
        ],
        vec![vi("x", &[1, 1, 2, 2]), vi("flow", &[1, 2, 2, 2])],
        vec![vi("y", &[1, 1, 2, 2])],
        vec![],
    );
    let c = check(&m).unwrap();
    assert_eq!(names(&m, &plan(&c).steps), ["[neg]", "w1", "[relu]", "w2", "[exp]"]);
}

#[test]
fn every_step_reads_only_what_earlier_steps_give() {
    let pkg = convert_bytes(&tes_model::graph::encode_model(&branches()), None, None).unwrap();
    let mut avail: Vec<String> = pkg.manifest.inputs.iter().map(|t| t.name.clone()).collect();
    for s in &pkg.manifest.plan {
        for i in s.inputs() {
            assert!(avail.contains(i), "{i} read before it is produced");
        }
        for o in s.outputs() {
            assert!(!avail.contains(o), "{o} produced twice");
            avail.push(o.clone());
        }
    }
    for o in &pkg.manifest.outputs {
        assert!(avail.contains(&o.name));
    }
    // Custom outputs typed by the contract's rules: warp keeps x's shape, Entropy drops D.
    let types: HashMap<_, _> = pkg
        .subgraphs
        .values()
        .flat_map(|m| m.graph.as_ref().unwrap().input.clone())
        .map(|v| (v.name.clone(), tes_model::graph::static_shape(&v).unwrap().1))
        .collect();
    assert_eq!(types["wa"], [1, 3, 4, 5]);
    assert_eq!(types["we"], [1, 1, 4, 5]);
    assert!(matches!(pkg.manifest.plan[0], Step::Subgraph { .. }));
}

#[test]
fn wrong_arity_is_refused() {
    let m = model(
        vec![node("EntropyFusion", "tes", "f", &["a", "b"], &["y"])],
        vec![vi("a", &[1]), vi("b", &[1])],
        vec![vi("y", &[1])],
        vec![],
    );
    match check(&m) {
        Err(GraphError::TesArity { expected_inputs: 3, inputs: 2, .. }) => {}
        other => panic!("{other:?}"),
    }
}

#[test]
fn tampered_package_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("m.onnx");
    std::fs::write(&src, tes_model::graph::encode_model(&branches())).unwrap();
    let out = dir.path().join("pkg");
    tes_model::convert(&src, &out, &Default::default()).unwrap();
    let pkg = tes_model::Package::load(&out).unwrap();
    assert_eq!(pkg.manifest.plan.len(), 6);
    let f = out.join("weights.safetensors");
    let mut bytes = std::fs::read(&f).unwrap();
    *bytes.last_mut().unwrap() ^= 0xff;
    std::fs::write(&f, bytes).unwrap();
    match tes_model::Package::load(&out) {
        Err(PackageError::Checksum { file, .. }) => assert_eq!(file, "weights.safetensors"),
        other => panic!("{other:?}"),
    }
}
