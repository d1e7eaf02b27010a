"""`tes convert` on hand-made graphs: the plan of the cut, subgraphs valid for onnx.checker and
runnable alone in onnxruntime, the plan's result equal to the uncut graph's, decode-encode
equivalence, `--weights`, and `tes inspect`."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import helper
from safetensors.numpy import save_file

from test_package_common import (
    branches_feeds,
    branches_graph,
    init,
    model,
    reference_eval,
    run_plan,
    run_tes,
    torch_custom_ops,
    vi,
)


@pytest.fixture(scope="module")
def branches_pkg(tmp_path_factory):
    d = tmp_path_factory.mktemp("branches")
    onnx.save(branches_graph(), d / "model.onnx")
    run_tes("convert", d / "model.onnx", "--out", d / "pkg", check=True)
    return d / "pkg"


def test_plan_of_parallel_and_chained_custom_nodes(branches_pkg):
    m = json.loads((branches_pkg / "manifest.json").read_text())
    plan = [(s["kind"], s.get("name", s.get("file"))) for s in m["plan"]]
    # Hand-computed (see branches_graph): the parallel warps and the Entropy run after S0, the
    # warp that Entropy feeds after them, everything else (Sigmoid included) after it.
    assert plan == [
        ("subgraph", "subgraph_00.onnx"),
        ("custom", "warp_a"),
        ("custom", "warp_b"),
        ("custom", "entropy"),
        ("custom", "warp_e"),
        ("subgraph", "subgraph_01.onnx"),
    ]
    s0, s1 = m["plan"][0], m["plan"][5]
    assert s0["inputs"] == ["x", "prev_logits"]
    assert sorted(s0["outputs"]) == ["a", "b", "l2", "next_logits"]
    assert sorted(s1["inputs"]) == ["wa", "wb", "we"]
    assert s1["outputs"] == ["z"]
    sub1 = onnx.load(branches_pkg / "subgraph_01.onnx")
    assert sorted(n.op_type for n in sub1.graph.node) == ["Add", "Add", "Constant", "Reshape", "Sigmoid"]
    assert m["states"] == [{"input": "prev_logits", "output": "next_logits", "dtype": "float32",
                            "shape": [1, 1, 6, 4, 5], "init": "zeros"}]


def test_subgraphs_pass_onnx_checker_with_typed_io(branches_pkg):
    m = json.loads((branches_pkg / "manifest.json").read_text())
    for step in m["plan"]:
        if step["kind"] != "subgraph":
            continue
        sub = onnx.load(branches_pkg / step["file"])
        onnx.checker.check_model(sub, full_check=True)
        assert [i.name for i in sub.graph.input] == step["inputs"]
        assert [o.name for o in sub.graph.output] == step["outputs"]
        assert all(n.domain in ("", "ai.onnx") for n in sub.graph.node)
        for v in list(sub.graph.input) + list(sub.graph.output):
            assert v.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
            assert len(v.type.tensor_type.shape.dim) > 0, v.name
    # The warp outputs' shapes come from the contract's rule (shape of x), Entropy drops D.
    sub1 = onnx.load(branches_pkg / "subgraph_01.onnx")
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim] for v in sub1.graph.input}
    assert shapes == {"wa": [1, 3, 4, 5], "wb": [1, 3, 4, 5], "we": [1, 1, 4, 5]}


def test_manifest_lists_sha256_of_every_file(branches_pkg):
    m = json.loads((branches_pkg / "manifest.json").read_text())
    on_disk = {p.name for p in branches_pkg.iterdir()} - {"manifest.json"}
    assert set(m["files"]) == on_disk
    for name, digest in m["files"].items():
        assert hashlib.sha256((branches_pkg / name).read_bytes()).hexdigest() == digest
    assert (branches_pkg / m["fused_graph"]).read_bytes() == (branches_pkg.parent / "model.onnx").read_bytes()


def test_plan_walk_matches_uncut_graph(branches_pkg):
    custom = torch_custom_ops()
    feeds = branches_feeds()
    want = reference_eval(branches_graph(), feeds, custom)
    got = run_plan(branches_pkg, feeds, custom)
    for name, ref in want.items():
        np.testing.assert_allclose(got[name], ref, rtol=1e-6, atol=1e-6, err_msg=name)


def small_convnet(with_value_info=True):
    rng = np.random.default_rng(3)
    nodes = [
        helper.make_node("Conv", ["x", "w1", "b1"], ["c1"], name="conv1", pads=[1, 1, 1, 1], strides=[2, 2]),
        helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
        helper.make_node("ConvTranspose", ["r1", "w2"], ["c2"], name="deconv", strides=[2, 2], kernel_shape=[2, 2]),
        helper.make_node("Shape", ["c2"], ["sh"], name="shape"),
        helper.make_node("Reshape", ["c2", "flat"], ["f"], name="flatten"),
        helper.make_node("MatMul", ["f", "m"], ["y"], name="matmul"),
    ]
    inits = [
        init("w1", rng.standard_normal((4, 2, 3, 3)).astype(np.float32)),
        init("b1", rng.standard_normal(4).astype(np.float32)),
        init("w2", rng.standard_normal((4, 3, 2, 2)).astype(np.float32)),
        init("flat", np.array([1, 3 * 8, 10], np.int64)),
        init("m", rng.standard_normal((10, 7)).astype(np.float32)),
    ]
    return model(nodes, [vi("x", [1, 2, 8, 10])], [vi("y", [1, 24, 7]), vi("sh", [4], onnx.TensorProto.INT64)],
                 inits, tes=False)


def test_decode_encode_keeps_graph_equivalent(tmp_path):
    """A graph without custom nodes becomes one subgraph: the whole graph decoded by prost and
    encoded again. onnxruntime gives the same outputs for both."""
    src = small_convnet()
    onnx.save(src, tmp_path / "m.onnx")
    run_tes("convert", tmp_path / "m.onnx", "--out", tmp_path / "pkg", check=True)
    m = json.loads((tmp_path / "pkg" / "manifest.json").read_text())
    assert [s["kind"] for s in m["plan"]] == ["subgraph"]
    sub = onnx.load(tmp_path / "pkg" / "subgraph_00.onnx")
    onnx.checker.check_model(sub, full_check=True)
    x = np.random.default_rng(4).standard_normal((1, 2, 8, 10)).astype(np.float32)
    a = ort.InferenceSession(str(tmp_path / "m.onnx")).run(None, {"x": x})
    b = ort.InferenceSession(str(tmp_path / "pkg" / "subgraph_00.onnx")).run(["y", "sh"], {"x": x})
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)


def test_inspect_counts_flops_and_parameters(tmp_path):
    onnx.save(small_convnet(), tmp_path / "m.onnx")
    r = run_tes("inspect", tmp_path / "m.onnx", "--json", check=True)
    rep = json.loads(r.stdout)
    (step,) = rep["plan"]
    # Hand-computed: conv1 out [1,4,4,5], C_in/g * k = 2*3*3 -> 2*80*18 = 2880;
    # deconv in [1,4,4,5], C_out/g * k = 3*2*2 -> 2*80*12 = 1920; matmul out [1,24,7], K=10 -> 3360.
    assert step["flops"] == 2880 + 1920 + 3360
    assert step["parameters"] == 4 * 2 * 9 + 4 + 4 * 3 * 4 + 3 + 70
    assert step["op_counts"] == {"Conv": 1, "ConvTranspose": 1, "MatMul": 1, "Relu": 1, "Reshape": 1, "Shape": 1}
    assert step["flops_uncounted"] == []
    text = run_tes("inspect", tmp_path / "m.onnx", check=True).stdout
    assert "subgraph_00.onnx" in text and "MFLOPs" in text


def test_inspect_package_shows_plan_and_states(branches_pkg):
    rep = json.loads(run_tes("inspect", branches_pkg, "--json", check=True).stdout)
    assert rep["format_version"] == 1
    assert [s["kind"] for s in rep["plan"]] == ["subgraph"] + ["custom"] * 4 + ["subgraph"]
    assert rep["plan"][1]["op"] == "tes::SpatialWarp"
    assert rep["plan"][1]["outputs"][0]["shape"] == [1, 3, 4, 5]
    assert rep["states"][0]["input"] == "prev_logits"


def test_weights_replace_initializers(tmp_path):
    onnx.save(small_convnet(), tmp_path / "m.onnx")
    rng = np.random.default_rng(9)
    new = {t.name: rng.standard_normal(t.dims).astype(np.float32)
           for t in small_convnet().graph.initializer if t.data_type == onnx.TensorProto.FLOAT}
    new["flat"] = np.array([1, 24, 10], np.int64)
    save_file(new, tmp_path / "w.safetensors")
    run_tes("convert", tmp_path / "m.onnx", "--out", tmp_path / "pkg", "--weights", tmp_path / "w.safetensors",
            check=True)
    # Reference: the same graph with the new values put in by onnx.
    ref = small_convnet()
    for t in ref.graph.initializer:
        t.CopyFrom(onnx.numpy_helper.from_array(new[t.name], t.name))
    x = np.random.default_rng(4).standard_normal((1, 2, 8, 10)).astype(np.float32)
    want = ort.InferenceSession(ref.SerializeToString()).run(["y"], {"x": x})[0]
    got = ort.InferenceSession(str(tmp_path / "pkg" / "subgraph_00.onnx")).run(["y"], {"x": x})[0]
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    fused = ort.InferenceSession(str(tmp_path / "pkg" / "fused.onnx")).run(["y"], {"x": x})[0]
    np.testing.assert_allclose(fused, want, rtol=1e-6, atol=1e-6)
    from safetensors.numpy import load_file
    shipped = load_file(tmp_path / "pkg" / "weights.safetensors")
    assert set(shipped) == set(new)
    np.testing.assert_array_equal(shipped["w1"], new["w1"])


def test_weights_mismatch_lists_every_problem(tmp_path):
    onnx.save(small_convnet(), tmp_path / "m.onnx")
    g = small_convnet().graph
    bad = {t.name: onnx.numpy_helper.to_array(t) for t in g.initializer}
    bad["w1"] = np.zeros((4, 2, 3, 2), np.float32)   # wrong shape
    bad["b1"] = bad["b1"].astype(np.float64)           # wrong dtype
    del bad["m"]                                       # missing
    bad["nonexistent"] = np.zeros(3, np.float32)       # unknown
    save_file(bad, tmp_path / "w.safetensors")
    r = run_tes("convert", tmp_path / "m.onnx", "--out", tmp_path / "pkg", "--weights", tmp_path / "w.safetensors")
    assert r.returncode != 0
    for needle in ("`w1`: shape", "`b1`: dtype", "`m`: missing", "`nonexistent`: unknown"):
        assert needle in r.stderr, r.stderr
    assert not (tmp_path / "pkg").exists()
