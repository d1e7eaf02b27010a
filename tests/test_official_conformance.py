"""The authors' DSEC network, imported from a checkpoint in their layout, at its smallest valid
size (256 x 256, 64 disparities: conftest.OFFICIAL_TEST_MAX_DISP) through torch, onnxruntime-Python (`--ops standard`), and ort and tract, split
and fused (`tes conformance`): every named tensor and the disparity agree over six frames with
state carried, the first frame giving their pred2 and every later frame pred3.

Needs the `tes` binary (`cargo build -p tes-cli`; TES_BIN overrides) and the ONNX Runtime
library (ORT_DYLIB_PATH, else the onnxruntime wheel's)."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from safetensors.numpy import load_file

from conftest import OFFICIAL_FRAMES, OFFICIAL_TEST_MAX_DISP
from runtime_helpers import assert_conforms, conformance, convert

NAMED = ["feat_left", "feat_right", "flow", "warped_feat_left", "warped_feat_right", "next_feat_left",
         "next_feat_right", "cost_init", "logits_init", "warped_cost", "refined_cost", "logits_final",
         "next_cost", "disparity"]
RUNS = ["ort-split", "ort-fused", "tract-split", "tract-fused"]
DISP_TOL = 1e-4


@pytest.fixture(scope="module")
def pkg(official_tes_export, tmp_path_factory):
    return convert(official_tes_export, tmp_path_factory.mktemp("official-conf") / "pkg")


def test_package_records_family_and_representation(pkg):
    manifest = json.loads((pkg / "manifest.json").read_text())
    cfg = manifest["config"]
    assert (cfg["family"], cfg["representation"], cfg["bins"]) == ("dsec-official", "dsec-official", 15)
    assert cfg["max_disp"] == OFFICIAL_TEST_MAX_DISP
    assert [s["input"] for s in manifest["states"]] == ["prev_feat_left", "prev_feat_right", "prev_cost", "prev_valid"]
    shapes = {s["input"]: s["shape"] for s in manifest["states"]}
    assert shapes["prev_cost"] == [1, 32, OFFICIAL_TEST_MAX_DISP // 4, 64, 64]
    assert shapes["prev_feat_left"] == [1, 32, 64, 64]
    custom = [s["op_type"] for s in manifest["plan"] if s["kind"] == "custom"]
    assert sorted(custom) == ["CostVolumeWarp", "SpatialWarp", "SpatialWarp"]


def test_every_backend_and_mode_matches_torch(pkg):
    # Four runs (ort, tract; split, fused) of the 192-disparity network in a debug build: minutes.
    r, report = conformance(pkg, timeout=1800)
    assert_conforms(r, report, frames=OFFICIAL_FRAMES, runs=RUNS, named=NAMED, disp_tol=DISP_TOL)


def ort_python_clip(export_dir, golden):
    model = onnx.load(str(export_dir / "model.onnx"))
    present = {o.name for o in model.graph.output}
    for n in NAMED:
        if n not in present:
            model.graph.output.append(onnx.helper.make_tensor_value_info(n, onnx.TensorProto.FLOAT, None))
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    outs = [o.name for o in sess.get_outputs()]
    frames = sorted({k.split("/")[0] for k in golden})
    state = {i.name: np.zeros(i.shape, np.float32) for i in sess.get_inputs() if i.name.startswith("prev_")}
    result = []
    for f in frames:
        feed = {"voxel_left": golden[f"{f}/voxel_left"], "voxel_right": golden[f"{f}/voxel_right"], **state}
        env = dict(zip(outs, sess.run(None, feed)))
        result.append(env)
        state = {k: env["next_" + k[5:]] for k in state}
    return frames, result


def test_torch_and_onnxruntime_python(pkg, official_standard_export):
    golden = load_file(str(pkg / "golden.safetensors"))
    # The standard export is the same checkpoint: torch gives the same first frame.
    first = load_file(str(official_standard_export / "golden.safetensors"))
    assert all(np.array_equal(first[k], golden[k]) for k in first)
    frames, py = ort_python_clip(official_standard_export, golden)
    assert len(frames) == OFFICIAL_FRAMES
    for f, env in zip(frames, py):
        for n in NAMED:
            want = golden[f"{f}/{n}"]
            err = float(np.max(np.abs(env[n] - want)))
            tol = DISP_TOL if n == "disparity" else 1e-4 + 1e-4 * float(np.max(np.abs(want)))
            assert err <= tol, f"onnxruntime-python {f}/{n}: {err}"
    # First frame pred2, later frames pred3 (the Rust runtimes match the same golden
    # disparity in test_every_backend_and_mode_matches_torch).
    pred2, pred3 = torch_heads(golden, frames)
    disp = np.stack([env["disparity"][0] for env in py])
    assert np.abs(disp[0] - pred2[0]).max() <= DISP_TOL
    assert np.abs(disp[1:] - pred3[1:]).max() <= DISP_TOL
    assert np.abs(disp[1:] - pred2[1:]).max() > 1e-2


def torch_heads(golden, frames):
    """pred2 and pred3 of every frame: their regression of the golden clip's two heads' logits."""
    import torch

    from tes_export.network import regress_disparity

    def regress(name):
        return np.stack([regress_disparity(torch.from_numpy(golden[f"{f}/{name}"]), OFFICIAL_TEST_MAX_DISP)[0].numpy() for f in frames])

    return regress("logits_init"), regress("logits_final")
