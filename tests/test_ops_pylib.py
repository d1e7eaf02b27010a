"""Python onnxruntime with the tes custom-op library (custom-ops/pylib): the four operators
against torch, the ONNX GridSample cases, bad input (issue: custom-ops).

The library is `$TES_OPS_LIBRARY`, else custom-ops/pylib/target/debug/libtes_ops_pylib.so, built
by `cargo build --manifest-path custom-ops/pylib/Cargo.toml` (scripts/setup.sh does it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from safetensors.numpy import load_file

from tes_export import ops
from test_package_common import ops_library

ROOT = Path(__file__).resolve().parents[1]
TESTDATA = ROOT / "custom-ops" / "testdata"

# Every operator with vectors: `single_<op>.onnx` (its inputs named as in the operator table,
# tes_kernels::operators) and `<op>.safetensors`, written by `tes_export.op_vectors`.
OPS = sorted(p.stem[len("single_"):] for p in TESTDATA.glob("single_*.onnx"))


def library() -> Path:
    return ops_library()


def session(model: Path | str) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.register_custom_ops_library(str(library()))
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(model), so, providers=["CPUExecutionProvider"])


def cases(v: dict) -> list[str]:
    return sorted({k.split("/")[0] for k in v})


def test_each_vector_graph_holds_its_operator():
    import onnx

    assert OPS, f"no single_*.onnx in {TESTDATA}"
    for op in OPS:
        (node,) = onnx.load(str(TESTDATA / f"single_{op}.onnx")).graph.node
        assert (node.domain, node.op_type) == ("tes", "".join(w.capitalize() for w in op.split("_"))), op


@pytest.mark.parametrize("op", OPS)
def test_operator_matches_torch(op):
    v = load_file(str(TESTDATA / f"{op}.safetensors"))
    s = session(TESTDATA / f"single_{op}.onnx")
    ref = getattr(ops, f"{op}_ref")
    names = [i.name for i in s.get_inputs()]
    for k in cases(v):
        feeds = {n: v[f"{k}/{n}"] for n in names}
        (got,) = s.run(["out"], feeds)
        # torch itself, in float64 (its float32 grid_sample round trip alone is ~1e-5 off)
        want = ref(*(torch.from_numpy(feeds[n]).double() for n in names)).float().numpy()
        # the disparity (pixels, up to 47) within the contract's 1e-4 px (custom-ops/testdata.rs)
        atol = 1e-4 if op == "disparity_regression" else 1e-5
        np.testing.assert_allclose(got, want, rtol=0, atol=atol, err_msg=f"{op}/{k}")


def test_spatial_warp_passes_onnx_gridsample_cases():
    v = load_file(str(TESTDATA / "gridsample.safetensors"))
    s = session(TESTDATA / "single_spatial_warp.onnx")
    for k in cases(v):
        (got,) = s.run(["out"], {"x": v[f"{k}/x"], "flow": v[f"{k}/flow"]})
        exp = v[f"{k}/expected"]
        np.testing.assert_allclose(got[..., : exp.shape[2], : exp.shape[3]], exp, rtol=0, atol=1e-5, err_msg=k)


def test_four_op_graph_matches_torch():
    v = load_file(str(TESTDATA / "four_ops.safetensors"))
    s = session(TESTDATA / "four_ops.onnx")
    names = ["feat", "flow", "prev_cost", "sf", "logits", "cost", "w"]
    got = s.run(["warped_feat", "warped_entropy", "fused_cost"], {n: v[n] for n in names})
    from tes_export.op_vectors import FourOps

    with torch.no_grad():
        want = FourOps()(*(torch.from_numpy(v[n]).double() for n in names))
    for g, w, name in zip(got, want, ["warped_feat", "warped_entropy", "fused_cost"]):
        np.testing.assert_allclose(g, w.float().numpy(), rtol=0, atol=1e-5, err_msg=name)


@pytest.mark.parametrize("name", ["bad_dtype", "bad_domain", "bad_version"])
def test_unrunnable_graphs_are_refused_at_load(name):
    with pytest.raises(Exception):
        session(TESTDATA / f"{name}.onnx")


def test_statically_mismatched_shapes_are_refused():
    # ONNX Runtime does not fail a session on a custom op's shape-inference error (it drops the
    # inferred shape), so the check that always holds is the kernel's, at run.
    try:
        s = session(TESTDATA / "bad_static_shape.onnx")
    except Exception as e:
        assert "SpatialWarp" in str(e)
        return
    with pytest.raises(Exception, match="SpatialWarp: input `flow` must have shape"):
        s.run(["out"], {"x": np.zeros((1, 3, 4, 5), np.float32), "flow": np.zeros((1, 2, 4, 6), np.float32)})


def test_mismatched_shapes_raise_at_run():
    s = session(TESTDATA / "single_spatial_warp.onnx")
    x = np.ones((1, 2, 4, 5), np.float32)
    for shape in [(1, 2, 4, 6), (1, 3, 4, 5), (2, 2, 4, 5), (1, 2, 5, 4)]:
        with pytest.raises(Exception, match="SpatialWarp: input `flow` must have shape"):
            s.run(["out"], {"x": x, "flow": np.zeros(shape, np.float32)})
    s = session(TESTDATA / "single_entropy_fusion.onnx")
    cost = np.ones((1, 2, 3, 4, 5), np.float32)
    with pytest.raises(Exception, match="EntropyFusion"):
        s.run(["out"], {"cost": cost, "warped_cost": cost[:, :, :2].copy(), "w": np.zeros((1, 2, 4, 5), np.float32)})


def test_nan_and_huge_flows_give_zeros():
    s = session(TESTDATA / "single_spatial_warp.onnx")
    x = np.ones((1, 1, 2, 2), np.float32)
    flow = np.array([np.nan, np.inf, 1e30, 0, 0, 0, 0, -1e38], np.float32).reshape(1, 2, 2, 2)
    (got,) = s.run(["out"], {"x": x, "flow": flow})
    np.testing.assert_array_equal(got, np.zeros_like(x))
