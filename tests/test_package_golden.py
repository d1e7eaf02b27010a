"""The MVSEC golden clip through a package: subgraphs in onnxruntime-Python, custom steps by the
torch reference ops (export/tes_export/ops.py), state carried by the manifest's state pairs,
following the manifest's plan. Every named tensor matches torch's golden within 1e-4, with the
5-D convolutions lowered to `tes::Conv3d` (the default; Python onnxruntime runs them through the
tes library) and kept as ONNX's (`tes convert --standard-conv3d`)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from safetensors.numpy import load_file

from test_package_common import run_plan, run_tes, torch_custom_ops

TOL = 1e-4


@pytest.fixture(scope="module", params=["lowered", "standard-conv3d"])
def mvsec_pkg(mvsec_tes_export, tmp_path_factory, request):
    out = tmp_path_factory.mktemp("pkg") / "mvsec"
    flags = ["--standard-conv3d"] if request.param == "standard-conv3d" else []
    run_tes("convert", mvsec_tes_export / "model.onnx", "--out", out,
            "--golden", mvsec_tes_export / "golden.safetensors", *flags, check=True)
    return out


def test_convolutions_are_lowered_unless_asked_not_to(mvsec_pkg, request):
    import onnx

    m = json.loads((mvsec_pkg / "manifest.json").read_text())
    ops = {}
    for s in m["plan"]:
        if s["kind"] == "subgraph":
            for n in onnx.load(mvsec_pkg / s["file"]).graph.node:
                ops[(n.domain, n.op_type)] = ops.get((n.domain, n.op_type), 0) + 1
    five_d = ops.get(("tes", "Conv3d"), 0) + ops.get(("tes", "ConvTranspose3d"), 0)
    if request.node.callspec.params["mvsec_pkg"] == "standard-conv3d":
        assert five_d == 0 and ops[("", "ConvTranspose")] == 3
    else:
        # 24 3D convolutions and 3 transposed ones (Table B1), their BatchNormalizations folded in.
        assert (ops[("tes", "Conv3d")], ops[("tes", "ConvTranspose3d")]) == (24, 3)
        assert ("", "ConvTranspose") not in ops


def test_mvsec_plan_shape(mvsec_pkg):
    m = json.loads((mvsec_pkg / "manifest.json").read_text())
    customs = [s["op_type"] for s in m["plan"] if s["kind"] == "custom"]
    assert sorted(customs) == sorted(["SpatialWarp"] * 3 + ["CostVolumeWarp", "Entropy", "Entropy", "EntropyFusion",
                                                            "DisparityRegression"])
    # Entropy(logits1) -> weights -> EntropyFusion -> hourglass 2 -> Entropy(final) and
    # DisparityRegression -> Identity(next_entropy, disparity): four custom levels, so five
    # subgraphs (the last one only names the final entropy `next_entropy` and `disparity`).
    assert sum(s["kind"] == "subgraph" for s in m["plan"]) == 5
    assert {s["input"] for s in m["states"]} == {"prev_feat_left", "prev_feat_right", "prev_cost",
                                                 "prev_entropy", "prev_valid"}
    assert m["config"]["name"] == "mvsec"
    assert m["input"] == {"height": 72, "width": 96, "padded_height": 72, "padded_width": 96}


def test_mvsec_golden_clip_through_package(mvsec_pkg):
    m = json.loads((mvsec_pkg / "manifest.json").read_text())
    golden = load_file(mvsec_pkg / m["golden"])
    frames = sorted({k.split("/")[0] for k in golden})
    stream_inputs = [t["name"] for t in m["inputs"] if t["name"] not in {s["input"] for s in m["states"]}]
    state = {s["input"]: np.zeros(s["shape"], np.float32) for s in m["states"]}
    custom = torch_custom_ops()
    compared = 0
    for f in frames:
        feeds = {k: golden[f"{f}/{k}"] for k in stream_inputs}
        feeds.update(state)
        env = run_plan(mvsec_pkg, feeds, custom)
        for key, want in golden.items():
            fr, name = key.split("/", 1)
            if fr != f or name not in env:
                continue
            err = float(np.max(np.abs(env[name] - want))) if want.size else 0.0
            assert err <= TOL, f"{key}: max abs error {err}"
            compared += 1
        state = {s["input"]: env[s["output"]] for s in m["states"]}
    assert compared >= len(frames) * 10
