"""``python -m tes_export evaluate``: its scores equal hand computations and an independent
streaming loop on a tiny held-out sequence."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch

from tes_export import evaluate, synth
from tes_export.config import load_config
from tes_export.data.voxel import voxel_grid
from tes_export.data.dsec import DsecSequence
from tes_export.network import TESNet
from tes_export.train import save_weights_atomic


def test_score_by_hand():
    pred = np.array([[1.0, 2.0], [3.0, 4.0]])
    gt = np.array([[1.5, 0.0], [5.0, 50.0]])  # 0: no GT; 50: beyond max_disp 48
    s = evaluate.Score()
    s.add(pred, gt, evaluate.valid_pixels(gt, 48))
    m = s.as_dict()
    assert m["pixels"] == 2
    assert m["mean_disp_error_px"] == pytest.approx((0.5 + 2.0) / 2)
    assert m["one_pa_percent"] == pytest.approx(50.0)
    # Constant baseline 2 on two frames: |1.5-2|, |5-2|, |3-2|: mean 4.5 / 3.
    frames = [gt, np.array([[3.0, 0.0], [0.0, 0.0]])]
    c = evaluate.Score()
    for g in frames:
        c.add(np.full_like(g, 2.0), g, evaluate.valid_pixels(g, 48))
    assert c.as_dict()["mean_disp_error_px"] == pytest.approx(4.5 / 3)
    assert evaluate.median_disparity(frames, 48) == pytest.approx(3.0)


def test_binned_score_by_hand():
    gt = np.array([[2.0, 3.0, 9.0], [47.0, 0.0, 60.0]])  # 0: no GT; 60: beyond max_disp
    pred = np.array([[3.0, 1.0, 5.0], [40.0, 7.0, 7.0]])
    b = evaluate.BinnedScore((0, 4, 8, 48))
    b.add(pred, gt, evaluate.valid_pixels(gt, 48))
    rows = b.as_list()
    assert [r["gt_px"] for r in rows] == [[0, 4], [8, 48]]  # the empty 4-8 bin is left out
    assert [r["pixels"] for r in rows] == [2, 2]
    assert rows[0]["mean_disp_error_px"] == pytest.approx(1.5) and rows[0]["bias_px"] == pytest.approx(-0.5)
    assert rows[1]["mean_disp_error_px"] == pytest.approx(5.5) and rows[1]["bias_px"] == pytest.approx(-5.5)
    assert rows[1]["share_percent"] == pytest.approx(50.0)
    c = evaluate.BinnedScore((0, 4, 8, 48))
    c.merge(b)
    c.merge(b)
    assert [r["pixels"] for r in c.as_list()] == [4, 4] and c.as_list()[1]["bias_px"] == pytest.approx(-5.5)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("heldout")
    cfg = synth.SynthConfig(height=72, width=72, duration_s=0.25)  # the network needs 64x64 at least
    synth.generate(root / "heldout-walls", cfg, 1, seed=5, family="heldout-walls")
    torch.manual_seed(0)
    net = TESNet(load_config("mvsec").with_(input_height=72, input_width=72))
    net.eval()
    weights = root / "w.safetensors"
    save_weights_atomic(net, weights)
    return root, weights, net


def _reference_errors(seq_dir, net, temporal):
    """Independent loop: DSEC reader -> voxel grids -> net.step, errors against ground_truth.h5."""
    with h5py.File(seq_dir / "synthetic" / "ground_truth.h5") as f:
        gt = f["disparity"][()]
    seq = DsecSequence(seq_dir, window_us=50_000, rectify=False)
    state, errs = None, []
    with torch.no_grad():
        for i in range(len(seq)):
            w = seq[i]
            vox = [torch.from_numpy(voxel_grid(*(w[s][k] for k in "xytp"), w["t0"], w["t1"], 5, 72, 72))[None]
                   for s in ("left", "right")]
            disp, new, _ = net.step(vox[0], vox[1], state)
            state = new if temporal else None
            m = (gt[i] > 0) & (gt[i] < 48)
            errs.append(np.abs(disp[0].numpy() - gt[i])[m])
    return np.concatenate(errs), gt


def test_evaluate_cli_matches_independent_computation(tiny, tmp_path, capsys):
    root, weights, net = tiny
    out = tmp_path / "metrics.json"
    rc = evaluate.main(["--weights", str(weights), "--data", str(root / "heldout-walls"), "--constant", "5",
                        "--json", str(out)])
    assert rc == 0
    table = capsys.readouterr().out
    assert "| heldout-walls | full |" in table and "| heldout-walls | constant (oracle) |" in table
    res = json.loads(out.read_text())["families"]["heldout-walls"]
    seq_dir = root / "heldout-walls" / "seq_000"
    full, gt = _reference_errors(seq_dir, net, temporal=True)
    single, _ = _reference_errors(seq_dir, net, temporal=False)
    assert res["full"]["mean_disp_error_px"] == pytest.approx(full.mean(), rel=1e-5)
    assert res["full"]["one_pa_percent"] == pytest.approx(100 * (full <= 1).mean(), rel=1e-5)
    assert res["single-frame"]["mean_disp_error_px"] == pytest.approx(single.mean(), rel=1e-5)
    assert res["full"]["mean_disp_error_px"] != res["single-frame"]["mean_disp_error_px"]  # the state matters
    valid = gt[(gt > 0) & (gt < 48)]
    assert res["constant (train median)"]["mean_disp_error_px"] == pytest.approx(np.abs(valid - 5.0).mean(), rel=1e-6)
    med = np.median(valid)
    assert res["constant (oracle)"]["mean_disp_error_px"] == pytest.approx(np.abs(valid - med).mean(), rel=1e-6)
    assert res["full"]["pixels"] == valid.size
    # The breakdown covers the full row's pixels, and its pixel-weighted mean is the full row's.
    bins = json.loads(out.read_text())["full_by_disparity"]["heldout-walls"]
    assert sum(b["pixels"] for b in bins) == valid.size
    weighted = sum(b["pixels"] * b["mean_disp_error_px"] for b in bins) / valid.size
    assert weighted == pytest.approx(full.mean(), rel=1e-5)
    assert "by ground-truth disparity" in table


def test_training_median_reads_ground_truth(tiny):
    root, _, _ = tiny
    with h5py.File(root / "heldout-walls" / "seq_000" / "synthetic" / "ground_truth.h5") as f:
        gt = f["disparity"][()]
    assert evaluate.training_median(root / "heldout-walls", 48) == pytest.approx(float(np.median(gt[(gt > 0) & (gt < 48)])))


def test_evaluate_errors_are_readable(tmp_path, capsys):
    rc = evaluate.main(["--weights", str(tmp_path / "none.safetensors"), "--data", str(tmp_path), "--constant", "1"])
    assert rc == 2
    assert "no synthetic sequences" in capsys.readouterr().err
