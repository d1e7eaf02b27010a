"""The committed conformance vectors (custom-ops/testdata, read by `cargo test`) still match the
torch reference operators of export/tes_export/ops.py (issue: custom-ops)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from safetensors.numpy import load_file

from tes_export import op_vectors, ops

ROOT = Path(__file__).resolve().parents[1]
TESTDATA = ROOT / "custom-ops" / "testdata"


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("op-vectors") / "testdata"
    assert op_vectors.main(["--out", str(out)]) == 0
    return out


@pytest.mark.parametrize(
    "name", ["spatial_warp", "cost_volume_warp", "entropy", "entropy_fusion", "disparity_regression", "gridsample",
             "four_ops"]
)
def test_committed_vectors_match_regenerated(regenerated, name):
    committed = load_file(str(TESTDATA / f"{name}.safetensors"))
    fresh = load_file(str(regenerated / f"{name}.safetensors"))
    assert committed.keys() == fresh.keys()
    for k in committed:
        np.testing.assert_allclose(committed[k], fresh[k], rtol=0, atol=1e-6, err_msg=k)


def test_committed_graphs_match_regenerated(regenerated):
    for path in sorted(TESTDATA.glob("*.onnx")):
        a, b = onnx.load(str(path)), onnx.load(str(regenerated / path.name))
        assert [(n.op_type, n.domain) for n in a.graph.node] == [(n.op_type, n.domain) for n in b.graph.node], path.name
        assert {(o.domain, o.version) for o in a.opset_import} == {(o.domain, o.version) for o in b.opset_import}


def test_vectors_exercise_out_of_range_and_fractional_flows():
    v = load_file(str(TESTDATA / "spatial_warp.safetensors"))
    flow = v["batch/flow"]
    _, _, h, w = flow.shape
    xs = np.arange(w)[None, :] + flow[:, 0]
    assert (xs < -1).any() and (xs > w).any(), "flows must leave the image on both sides"
    assert (np.abs(flow - np.round(flow)) > 0.1).mean() > 0.5, "most flows must be fractional"
    cw = load_file(str(TESTDATA / "cost_volume_warp.safetensors"))
    dd = ops.disparity_flow(torch.from_numpy(cw["deep/sf"]), cw["deep/cost"].shape[2]).numpy()
    d = cw["deep/cost"].shape[2]
    zd = np.arange(d)[None, :, None, None] + dd
    assert (zd < 0).any() and (zd > d - 1).any(), "disparity coordinates must hit both borders"


def test_gridsample_cases_are_the_onnx_backend_ones():
    cases = load_file(str(TESTDATA / "gridsample.safetensors"))
    names = {k.split("/")[0] for k in cases}
    assert "test_gridsample_aligncorners_true" in names
    # the conversion itself: a plain torch grid_sample on the canvas reproduces the expected output
    for name in names:
        x = torch.from_numpy(cases[f"{name}/x"])
        flow = torch.from_numpy(cases[f"{name}/flow"]).double()
        y = ops.spatial_warp_ref(x.double(), flow)
        exp = cases[f"{name}/expected"]
        np.testing.assert_allclose(y[..., : exp.shape[2], : exp.shape[3]].numpy(), exp, atol=1e-5)
