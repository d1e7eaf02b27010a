"""Conformance: the golden clip (torch, 8 frames, state carried) through ort and tract, split
and fused (`tes conformance --json`), onnxruntime-Python on the `--ops standard` graph, and torch
itself: disparity within 1e-4 px pairwise, every named intermediate compared, and the first
divergence reported by tensor name (checked by corrupting one golden tensor and one weight).

Needs the `tes` binary (`cargo build -p tes-cli`; TES_BIN overrides) and the ONNX Runtime
library (ORT_DYLIB_PATH, else the onnxruntime wheel's)."""

from __future__ import annotations


import numpy as np
import onnx
import onnxruntime as ort
import pytest
from safetensors.numpy import load_file, save_file

from runtime_helpers import assert_conforms, conformance, convert, golden_voxels, read_npy_frames, tes, write_voxel_safetensors

NAMED = ["feat_left", "feat_right", "flow", "warped_feat_left", "warped_feat_right", "next_feat_left",
         "next_feat_right", "cost_init", "logits1", "entropy", "warped_entropy", "warped_cost",
         "fusion_weights", "fused_cost", "next_cost", "logits_final", "next_entropy", "disparity"]
RUNS = ["ort-split", "ort-fused", "tract-split", "tract-fused"]
DISP_TOL = 1e-4


@pytest.fixture(scope="module")
def pkg(mvsec_tes_export, tmp_path_factory):
    return convert(mvsec_tes_export, tmp_path_factory.mktemp("conf") / "pkg")


def test_every_backend_and_mode_matches_torch(pkg):
    assert_conforms(*conformance(pkg), frames=8, runs=RUNS, named=NAMED, disp_tol=DISP_TOL)


def test_corrupted_golden_tensor_is_the_first_divergence(pkg, tmp_path):
    golden = load_file(str(pkg / "golden.safetensors"))
    golden["f002/warped_cost"] = golden["f002/warped_cost"].copy()
    golden["f002/warped_cost"].flat[1234] += 0.5
    bad = tmp_path / "golden.safetensors"
    save_file(golden, str(bad))
    r, report = conformance(pkg, "--golden", bad, "--backends", "ort,tract", "--modes", "split")
    assert r.returncode != 0 and not report["ok"]
    for run in report["runs"]:
        d = run["vs_golden"]["first_divergence"]
        assert (d["frame"], d["tensor"]) == (2, "warped_cost"), run["label"]
        assert abs(d["max_abs"] - 0.5) < 1e-3
        bad_tensors = [t["name"] for t in run["vs_golden"]["tensors"] if not t["ok"]]
        assert bad_tensors == ["warped_cost"]
    # The runs still agree with each other.
    assert all(p["first_divergence"] is None for p in report["pairwise"])
    assert "frame 2 tensor `warped_cost`" in r.stderr


def test_corrupted_weight_diverges_first_at_the_flow(mvsec_tes_export, tmp_path):
    # One weight of the stereoscopic-flow head changed: the encoder features still match, the
    # flow is the first named tensor that differs (frame 0).
    w = load_file(str(mvsec_tes_export / "weights.safetensors"))
    key = "flow.flow1.weight"  # the layer that outputs the stereoscopic flow
    w[key] = w[key] * 3.0
    save_file(w, str(tmp_path / "weights.safetensors"))
    bad_pkg = convert(mvsec_tes_export, tmp_path / "pkg", weights=tmp_path / "weights.safetensors")
    r, report = conformance(bad_pkg, "--backends", "ort", "--modes", "split,fused")
    assert r.returncode != 0
    for run in report["runs"]:
        d = run["vs_golden"]["first_divergence"]
        assert (d["frame"], d["tensor"]) == (0, "flow"), (key, run["label"], d)
        ok = {t["name"]: t["ok"] for t in run["vs_golden"]["tensors"]}
        assert ok["feat_left"] and ok["feat_right"] and not ok["flow"]


def ort_python_clip(export_dir, golden):
    """The golden clip through onnxruntime-Python on the standard graph, every named tensor
    exposed as an output, state carried."""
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


def test_torch_onnxruntime_python_and_rust_pairwise(pkg, mvsec_standard_export, tmp_path):
    golden = load_file(str(pkg / "golden.safetensors"))
    standard_golden = load_file(str(mvsec_standard_export / "golden.safetensors"))
    # Both exports are the same seeded network: torch gives the same clip either way.
    assert max(float(np.max(np.abs(golden[k] - standard_golden[k]))) for k in golden) == 0.0
    frames, py = ort_python_clip(mvsec_standard_export, golden)
    # onnxruntime-Python vs torch, every named tensor.
    for f, env in zip(frames, py):
        for n in NAMED:
            want = golden[f"{f}/{n}"]
            err = float(np.max(np.abs(env[n] - want)))
            tol = DISP_TOL if n == "disparity" else 1e-4 + 1e-4 * float(np.max(np.abs(want)))
            assert err <= tol, f"onnxruntime-python {f}/{n}: {err}"
    disp = {"torch": np.stack([golden[f"{f}/disparity"][0] for f in frames]),
            "onnxruntime-python": np.stack([env["disparity"][0] for env in py])}
    left, right = golden_voxels(golden)
    voxels = write_voxel_safetensors(tmp_path / "clip.safetensors", left, right)
    for run in RUNS:
        backend, mode = run.split("-")
        out = tmp_path / run
        tes("run", pkg, "--events", voxels, "--out", out, "--backend", backend, "--mode", mode, "--npy", check=True)
        disp[run] = read_npy_frames(out)
    names = list(disp)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            err = float(np.max(np.abs(disp[a] - disp[b])))
            assert err <= DISP_TOL, f"{a} vs {b}: {err} px"
