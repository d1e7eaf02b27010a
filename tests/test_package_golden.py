"""The MVSEC golden clip through a package: subgraphs in onnxruntime-Python, custom steps by the
torch reference ops (export/tes_export/ops.py), state carried by the manifest's state pairs,
following the manifest's plan. Every named tensor matches torch's golden within 1e-4."""

from __future__ import annotations

import json

import numpy as np
import pytest
from safetensors.numpy import load_file

from test_package_common import run_plan, run_tes, torch_custom_ops

TOL = 1e-4


@pytest.fixture(scope="module")
def mvsec_pkg(mvsec_tes_export, tmp_path_factory):
    out = tmp_path_factory.mktemp("pkg") / "mvsec"
    run_tes("convert", mvsec_tes_export / "model.onnx", "--out", out,
            "--golden", mvsec_tes_export / "golden.safetensors", check=True)
    return out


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
