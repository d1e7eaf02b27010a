"""Helpers for the model-package tests (test_package_*.py): finding the `tes` binary, walking a
package's plan, and building small hand-made graphs with custom `tes` nodes.

The `tes` binary: $TES_BIN if set, else target/{debug,release}/tes under the repository; if
neither exists it is built with `cargo build -p tes-cli` (the tests fail if that fails).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "export"))


def tes_bin() -> Path:
    env = os.environ.get("TES_BIN")
    if env:
        p = Path(env)
        if not p.is_file():
            pytest.fail(f"TES_BIN={env} does not exist")
        return p
    for profile in ("debug", "release"):
        p = REPO / "target" / profile / "tes"
        if p.is_file():
            return p
    r = subprocess.run(["cargo", "build", "-p", "tes-cli"], cwd=REPO, capture_output=True, text=True)
    p = REPO / "target" / "debug" / "tes"
    if r.returncode != 0 or not p.is_file():
        pytest.fail(f"cannot build the tes binary (cargo build -p tes-cli):\n{r.stderr[-3000:]}")
    return p


def run_tes(*args, check=False) -> subprocess.CompletedProcess:
    r = subprocess.run([str(tes_bin()), *map(str, args)], capture_output=True, text=True, timeout=300)
    if check and r.returncode != 0:
        raise AssertionError(f"tes {' '.join(map(str, args))} failed ({r.returncode}):\n{r.stderr}")
    return r


def torch_custom_ops():
    """The torch reference kernels of the paper's operators (export/tes_export/ops.py)."""
    import torch
    from tes_export import ops

    def wrap(fn):
        def call(*xs):
            with torch.no_grad():
                return fn(*[torch.from_numpy(np.ascontiguousarray(x)) for x in xs]).numpy()
        return call

    return {
        "SpatialWarp": wrap(ops.spatial_warp_ref),
        "CostVolumeWarp": wrap(ops.cost_volume_warp_ref),
        "Entropy": wrap(ops.entropy_ref),
        "EntropyFusion": wrap(ops.entropy_fusion_ref),
        "DisparityRegression": wrap(ops.disparity_regression_ref),
    }


def ops_library() -> Path:
    """The tes custom-op library for Python onnxruntime: `$TES_OPS_LIBRARY`, else
    custom-ops/pylib/target/debug/libtes_ops_pylib.so (scripts/setup.sh builds it)."""
    path = Path(os.environ.get("TES_OPS_LIBRARY", REPO / "custom-ops/pylib/target/debug/libtes_ops_pylib.so"))
    if not path.exists():
        pytest.fail(
            f"{path} not built: run `cargo build --manifest-path custom-ops/pylib/Cargo.toml` (scripts/setup.sh does)"
        )
    return path


def run_plan(pkg: Path, feeds: dict, custom: dict, keep_all=True) -> dict:
    """Runs a package step by step as its manifest says: subgraphs in onnxruntime (with the tes
    library where a subgraph imports domain `tes`: its lowered `tes::Conv3d` nodes), custom
    steps by `custom[op_type]`. Returns every tensor by name."""
    import onnxruntime as ort

    manifest = json.loads((pkg / "manifest.json").read_text())
    env = dict(feeds)
    for step in manifest["plan"]:
        if step["kind"] == "subgraph":
            so = ort.SessionOptions()
            if any(o.domain == "tes" for o in onnx.load(pkg / step["file"]).opset_import):
                so.register_custom_ops_library(str(ops_library()))
            sess = ort.InferenceSession(str(pkg / step["file"]), so, providers=["CPUExecutionProvider"])
            outs = sess.run(step["outputs"], {k: env[k] for k in step["inputs"]})
            env.update(zip(step["outputs"], outs))
        else:
            assert step["domain"] == "tes"
            env[step["outputs"][0]] = custom[step["op_type"]](*[env[k] for k in step["inputs"]])
    return env


def reference_eval(model: onnx.ModelProto, feeds: dict, custom: dict) -> dict:
    """The whole graph in onnx's reference evaluator, custom nodes by `custom` (an
    independent evaluation of the uncut graph)."""
    from onnx.reference import ReferenceEvaluator
    from onnx.reference.op_run import OpRun

    classes = []
    for op_type, fn in custom.items():
        def _run(self, *xs, _fn=fn):
            return (_fn(*xs),)
        classes.append(type(op_type, (OpRun,), {"op_domain": "tes", "_run": _run}))
    ev = ReferenceEvaluator(model, new_ops=classes)
    names = [o.name for o in model.graph.output]
    return dict(zip(names, ev.run(None, feeds)))


def vi(name, shape, dtype=TensorProto.FLOAT):
    return helper.make_tensor_value_info(name, dtype, shape)


def init(name, array):
    return numpy_helper.from_array(np.asarray(array), name)


def model(nodes, inputs, outputs, initializers=(), opset=20, metadata=None, tes=True):
    g = helper.make_graph(nodes, "handmade", inputs, outputs, initializer=list(initializers))
    opsets = [helper.make_opsetid("", opset)] + ([helper.make_opsetid("tes", 1)] if tes else [])
    m = helper.make_model(g, opset_imports=opsets, ir_version=9)
    for k, v in (metadata or {}).items():
        m.metadata_props.add(key=k, value=v if isinstance(v, str) else json.dumps(v))
    return m


def branches_graph() -> onnx.ModelProto:
    """Two custom nodes in parallel branches (SpatialWarp of Relu(x) and of x*c), a custom
    node feeding another (Entropy -> SpatialWarp), a standard node (Sigmoid) that can wait for a
    later custom node, a Constant shape used after the last cut, and a state pair.

    Levels (hand-computed): S0 = {Relu, Mul, Mul2}; customs of level 0 = {warp_a, warp_b,
    entropy}; custom of level 1 = {warp_e}; the Sigmoid(s) after Add(warp_a, warp_b) may run as
    late as level 2, so S2 = {Add, Sigmoid, Add2, Reshape(+Constant), Identity}: 2 subgraphs.
    """
    N, C, H, W, D = 1, 3, 4, 5, 6
    nodes = [
        helper.make_node("Relu", ["x"], ["a"], name="relu"),
        helper.make_node("Mul", ["x", "c0"], ["b"], name="mul"),
        helper.make_node("Mul", ["prev_logits", "two"], ["l2"], name="mul2"),
        helper.make_node("SpatialWarp", ["a", "flow"], ["wa"], name="warp_a", domain="tes"),
        helper.make_node("SpatialWarp", ["b", "flow"], ["wb"], name="warp_b", domain="tes"),
        helper.make_node("Entropy", ["l2"], ["e"], name="entropy", domain="tes"),
        helper.make_node("SpatialWarp", ["e", "flow"], ["we"], name="warp_e", domain="tes"),
        helper.make_node("Add", ["wa", "wb"], ["s"], name="add"),
        helper.make_node("Sigmoid", ["s"], ["sg"], name="sigmoid"),
        helper.make_node("Add", ["sg", "we"], ["y"], name="add2"),
        helper.make_node("Constant", [], ["shape"], name="shape_const",
                         value=numpy_helper.from_array(np.array([1, -1], np.int64))),
        helper.make_node("Reshape", ["y", "shape"], ["z"], name="reshape"),
        helper.make_node("Identity", ["l2"], ["next_logits"], name="state_out"),
    ]
    rng = np.random.default_rng(0)
    inits = [init("c0", rng.standard_normal((1, C, 1, 1)).astype(np.float32)), init("two", np.float32(2.0))]
    return model(
        nodes,
        [vi("x", [N, C, H, W]), vi("flow", [N, 2, H, W]), vi("prev_logits", [N, 1, D, H, W])],
        [vi("z", None), vi("e", None), vi("next_logits", [N, 1, D, H, W])],
        inits,
        metadata={"tes.states": [{"input": "prev_logits", "output": "next_logits"}]},
    )


def branches_feeds(seed=1) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "x": rng.standard_normal((1, 3, 4, 5)).astype(np.float32),
        "flow": (rng.standard_normal((1, 2, 4, 5)) * 1.5).astype(np.float32),
        "prev_logits": rng.standard_normal((1, 1, 6, 4, 5)).astype(np.float32),
    }


def test_binary_is_found():
    assert tes_bin().is_file()
