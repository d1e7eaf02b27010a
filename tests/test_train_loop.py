"""Training loop, checkpoints, teacher densification, evaluation and the ablation command, on a
tiny network and a tiny synthetic sequence (a few steps each).

References: the loss before vs after training; a run interrupted and resumed vs the same run
uninterrupted (bit-identical); stereoscopic-flow errors recomputed here from the generator's
ground_truth.h5; hand-made densification cases.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from tes_export import ablation, evalflow, synth, train
from tes_export.config import load_config
from tes_export.datasets import ClipDataset, DatasetError, collate, open_sources
from tes_export.network import TESNet, load_weights

TINY = {
    "name": "tiny", "bins": 3, "max_disp": 24, "stage_channels": [4, 4, 6], "feature_channels": 4,
    "cost_channels": 4, "hourglass_channels": 4, "flow_channels": 4, "flow_layers": 2, "weight_channels": 4,
    "pool_sizes": [8, 4], "input_height": 36, "input_width": 48,
}
SIZE = (36, 48)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Single-threaded torch: on a shared 2-core machine extra threads only spin."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    cfg_path = root / "tiny.json"
    cfg_path.write_text(json.dumps(TINY))
    data = root / "synthetic"
    cfg = synth.SynthConfig(height=36, width=48, duration_s=0.6, max_disp=24)
    synth.generate(data, cfg, sequences=1, seed=3)
    return {"root": root, "config": cfg_path, "data": data}


def settings(tiny, out: Path, ablation_name: str = "full", **kw) -> train.TrainSettings:
    cfg = train.variant_config(load_config(tiny["config"]), ablation_name)
    return train.TrainSettings(config=cfg, size=SIZE, out=out, batch_size=2, progress=False, **kw)


def dataset(tiny, bins: int = 3, train_mode: bool = True) -> ClipDataset:
    return ClipDataset(open_sources("synthetic", tiny["data"], bins), SIZE, train=train_mode)


def test_dataset_clips_have_documented_shapes(tiny):
    ds = dataset(tiny)
    assert len(ds) == 12 - 4 + 1  # 0.6 s of 50 ms windows, clips of 4 frames, stride 1
    b = collate([ds[0], ds[1]])
    assert b["voxel_left"].shape == (2, 4, 3, 36, 48)
    assert b["disparity"].shape == (2, 4, 36, 48)
    assert b["stereo_flow"].shape == (2, 4, 9, 12)
    assert b["events_left"].xytp.shape[0] == 2 and b["events_left"].mask.any()
    t = b["events_left"].xytp[..., 2][b["events_left"].mask]
    assert t.min() >= 0 and t.max() < 1
    with h5py.File(tiny["data"] / "seq_000" / "synthetic" / "ground_truth.h5") as f:
        np.testing.assert_array_equal(b["disparity"][1, 3].numpy(), f["disparity"][4])
    # Padding to a larger size: zeros (no ground truth) at the bottom and right.
    big = ClipDataset(open_sources("synthetic", tiny["data"], 3), (48, 60), train=True)
    item = big[0]
    assert item["disparity"].shape == (4, 48, 60) and (item["disparity"][:, 36:] == 0).all()
    with pytest.raises(DatasetError):
        open_sources("synthetic", tiny["root"] / "missing", 3)


def test_tiny_training_lowers_the_loss(tiny, tmp_path):
    ds = dataset(tiny)
    s = settings(tiny, tmp_path / "run", steps=8)
    fixed = collate([ds[i] for i in (0, 3, 5, 8)])

    def loss_of(net):
        net.train()  # the loss is defined in training mode (heads 0 and 1)
        with torch.no_grad():
            return train.clip_losses(net, net, fixed, s)["stereo"].item()

    torch.manual_seed(s.seed)
    before = loss_of(TESNet(s.config))
    net = train.run_training(s, ds, log=lambda m: None)
    # weights.safetensors is the plain state dict the exporter loads.
    other = TESNet(s.config)
    load_weights(other, tmp_path / "run" / "weights.safetensors")
    for k, v in net.state_dict().items():
        assert torch.equal(v, other.state_dict()[k]), k
    after = loss_of(net)
    assert after < 0.9 * before
    log = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert log[0].split(",")[:4] == ["step", "epoch", "loss", "stereo"] and len(log) == 9
    info = json.loads((tmp_path / "run" / "train.json").read_text())
    assert info["steps"] == 8 and info["size"] == {"height": 36, "width": 48} and info["ablation"] == "full"


def test_checkpoint_resume_is_bit_identical(tiny, tmp_path):
    ds = dataset(tiny)
    straight = train.run_training(settings(tiny, tmp_path / "a", steps=4, checkpoint_every=2), ds, log=lambda m: None)
    train.run_training(settings(tiny, tmp_path / "b", steps=2, checkpoint_every=2), ds, log=lambda m: None)
    ckpt = tmp_path / "b" / "checkpoint.safetensors"
    resumed = train.run_training(settings(tiny, tmp_path / "b", steps=4, checkpoint_every=2, resume=ckpt), ds,
                                 log=lambda m: None)
    for k, v in straight.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k
    # The checkpoint itself restores weights and Adam state exactly.
    net = TESNet(straight.cfg)
    opt = torch.optim.Adam(net.parameters(), lr=8e-4)
    meta = train.load_checkpoint(tmp_path / "a" / "checkpoint.safetensors", net, opt)
    assert meta["step"] == 4
    for k, v in straight.state_dict().items():
        assert torch.equal(v, net.state_dict()[k]), k
    assert all(len(st) == 3 for st in opt.state_dict()["state"].values())  # step, exp_avg, exp_avg_sq
    log = (tmp_path / "b" / "log.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in log[1:]] == ["1", "2", "3", "4"]


def test_checkpoint_errors_are_typed(tiny, tmp_path):
    net = TESNet(settings(tiny, tmp_path).config)
    with pytest.raises(train.TrainError, match="no such file"):
        train.load_checkpoint(tmp_path / "none.safetensors", net, None)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(train.TrainError, match="unreadable"):
        train.load_checkpoint(bad, net, None)
    ds = dataset(tiny)
    train.run_training(settings(tiny, tmp_path / "s", "single", steps=1), ds, log=lambda m: None)
    with pytest.raises(train.TrainError, match="config differs"):
        train.load_checkpoint(tmp_path / "s" / "checkpoint.safetensors", net, None)


def test_densify_fills_only_missing_ground_truth():
    gt = torch.tensor([[[0.0, 3.0], [float("nan"), 30.0]]])  # max_disp 24: 30 is no GT either
    teacher = torch.tensor([[[5.0, 9.0], [7.0, 8.0]]])
    out = train.densify(gt, teacher, 24)
    assert out.tolist() == [[[5.0, 3.0], [7.0, 8.0]]]
    assert train.densify(gt, None, 24) is gt


def test_training_with_a_teacher(tiny, tmp_path):
    ds = dataset(tiny)
    train.run_training(settings(tiny, tmp_path / "teacher", "single", steps=1), ds, log=lambda m: None)
    teacher = tmp_path / "teacher" / "weights.safetensors"
    s = settings(tiny, tmp_path / "student", steps=1, teacher=teacher)
    train.run_training(s, ds, log=lambda m: None)
    assert json.loads((tmp_path / "student" / "train.json").read_text())["teacher"] == str(teacher)
    # A teacher of the wrong network is a typed error.
    with pytest.raises(train.TrainError, match="teacher"):
        train.load_teacher(teacher, load_config("mvsec"))


def test_cli_reports_bad_input(tiny, tmp_path, capsys):
    assert train.main(["--data", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert train.main(["--config", str(tiny["config"]), "--data", str(tiny["data"]), "--out", str(tmp_path / "o"),
                       "--resume", str(tmp_path / "none.safetensors"), "--steps", "1", "--no-progress"]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main(["--data", str(tiny["data"]), "--size", "30x40"])  # not multiples of 12


def test_cli_train_then_evalflow(tiny, tmp_path, capsys):
    out = tmp_path / "cli"
    assert train.main(["--config", str(tiny["config"]), "--data", str(tiny["data"]), "--out", str(out),
                       "--steps", "2", "--no-progress", "--ablation", "cost"]) == 0
    js = tmp_path / "m.json"
    assert evalflow.main(["--weights", str(out / "weights.safetensors"), "--data", str(tiny["data"]),
                          "--json", str(js)]) == 0
    m = json.loads(js.read_text())
    assert m["clips"] == 3 and 0 <= m["one_pa_percent"] <= 100 and m["mean_disp_error_px"] > 0
    assert "EPE left" in capsys.readouterr().out


def test_flow_errors_hand_computed():
    gt = torch.zeros(1, 4, 1, 2)
    pred = torch.zeros(1, 4, 1, 2)
    pred[0, 0, 0, 0], pred[0, 2, 0, 0] = 3.0, 4.0  # left EPE 5 at cell 0
    pred[0, 1, 0, 1] = 1.0  # right EPE 1 at cell 1; dxL - dxR errs by 3 and 1
    e = evalflow.flow_errors(pred, gt, torch.ones(1, 1, 2, dtype=torch.bool))
    assert e == {"epe_left": 5.0, "epe_right": 1.0, "err_dxl_minus_dxr": 4.0, "cells": 2}


def test_evaluate_against_ground_truth_file(tiny):
    cfg = train.variant_config(load_config(tiny["config"]), "full")
    torch.manual_seed(0)
    net = TESNet(cfg).eval()
    ds = ClipDataset(open_sources("synthetic", tiny["data"], cfg.bins), SIZE, stride=4, train=False)
    m = evalflow.evaluate(net, ds)
    # The zero-flow reference recomputed from ground_truth.h5: last frames of clips 0-3, 4-7, 8-11.
    with h5py.File(tiny["data"] / "seq_000" / "synthetic" / "ground_truth.h5") as f:
        sf = f["stereo_flow"][[3, 7, 11]]
        disp = f["disparity"][[3, 7, 11]]
    assert m["flow_zero"]["epe_left"] == pytest.approx(np.hypot(sf[:, 0], sf[:, 2]).mean(), rel=1e-5)
    assert m["flow_zero"]["err_dxl_minus_dxr"] == pytest.approx(np.abs(sf[:, 0] - sf[:, 1]).mean(), rel=1e-5)
    # An untrained flow head outputs zeros (zero-initialised last layer): same errors.
    assert m["flow"]["epe_right"] == pytest.approx(m["flow_zero"]["epe_right"], rel=1e-6)
    # Disparity metrics recomputed here.
    with torch.no_grad():
        errs = []
        for i in range(len(ds)):
            b = collate([ds[i]])
            state = None
            for k in range(4):
                d, state, _ = net.step(b["voxel_left"][:, k], b["voxel_right"][:, k], state)
            errs.append((d[0] - torch.from_numpy(disp[i])).abs()[torch.from_numpy(disp[i] > 0)])
    errs = torch.cat(errs)
    assert m["mean_disp_error_px"] == pytest.approx(errs.mean().item(), rel=1e-5)
    assert m["one_pa_percent"] == pytest.approx(100 * (errs <= 1).float().mean().item(), rel=1e-5)


def test_ablation_command_writes_the_table(tiny, tmp_path):
    out = tmp_path / "abl"
    args = ["--train", str(tiny["data"]), "--test", str(tiny["data"]), "--out", str(out), "--config", str(tiny["config"]),
            "--size", "36x48", "--steps", "2", "--variants", "single,full", "--no-progress"]
    assert ablation.main(args) == 0
    table = (out / "ablation.md").read_text()
    assert "| single frame |" in table and "| + entropy fusion (full) |" in table
    results = json.loads((out / "ablation.json").read_text())
    assert set(results) == {"single", "full"}
    mtime = (out / "full" / "weights.safetensors").stat().st_mtime_ns
    assert ablation.main(args) == 0  # finished variants are reused, not retrained
    assert (out / "full" / "weights.safetensors").stat().st_mtime_ns == mtime


def test_epoch_batches_split_clips_between_ranks():
    b0 = train.epoch_batches(10, 2, 0, 0, 0, 2)
    b1 = train.epoch_batches(10, 2, 0, 0, 1, 2)
    assert len(b0) == len(b1) == 2  # 5 clips per rank, batches of 2 (the last partial one dropped)
    assert not set(sum(b0, [])) & set(sum(b1, []))
    assert train.epoch_batches(10, 2, 0, 0, 0, 2) == b0  # the order is a function of (seed, epoch)
    assert train.epoch_batches(10, 2, 0, 1, 0, 2) != b0
    assert sorted(sum(train.epoch_batches(10, 2, 0, 0, 0, 1), [])) == list(range(10))


def test_cosine_schedule_by_hand():
    s = settings_stub = train.TrainSettings(config=None, size=SIZE, out=Path("."), lr=1e-3, lr_schedule="cosine",
                                            warmup_steps=10, lr_floor=0.1)
    assert train.learning_rate(s, 0, 110) == pytest.approx(1e-4)  # warmup: (step + 1) / 10
    assert train.learning_rate(s, 9, 110) == pytest.approx(1e-3)
    assert train.learning_rate(s, 10, 110) == pytest.approx(1e-3)
    assert train.learning_rate(s, 60, 110) == pytest.approx(1e-4 + 0.9e-3 * 0.5)  # half way: cos = 0
    assert train.learning_rate(s, 110, 110) == pytest.approx(1e-4)
    # A time budget moves the decay on when time runs faster than steps.
    timed = dataclasses.replace(settings_stub, time_budget_s=100.0)
    assert train.learning_rate(timed, 10, 10_000, elapsed_s=50.0) == pytest.approx(1e-4 + 0.9e-3 * 0.5)
    assert train.learning_rate(timed, 10, 10_000, elapsed_s=500.0) == pytest.approx(1e-4)
    const = dataclasses.replace(settings_stub, lr_schedule="constant")
    assert train.learning_rate(const, 5, 10) == 1e-3


def test_polarity_flip_negates_voxels_and_events(tiny):
    plain = dataset(tiny)
    flip = ClipDataset(open_sources("synthetic", tiny["data"], 3), SIZE, train=True, polarity_flip=True)
    flipped = [i for i in range(len(flip)) if flip._flipped(i)]
    assert 0 < len(flipped) < len(flip)
    for i in (flipped[0], next(i for i in range(len(flip)) if not flip._flipped(i))):
        a, b = plain[i], flip[i]
        sign = -1.0 if flip._flipped(i) else 1.0
        torch.testing.assert_close(b["voxel_left"], sign * a["voxel_left"], rtol=0, atol=0)
        torch.testing.assert_close(b["voxel_right"], sign * a["voxel_right"], rtol=0, atol=0)
        torch.testing.assert_close(b["events_left"][:, 3], sign * a["events_left"][:, 3], rtol=0, atol=0)
        torch.testing.assert_close(b["disparity"], a["disparity"], rtol=0, atol=0)
    # Evaluation datasets never flip.
    assert not ClipDataset(open_sources("synthetic", tiny["data"], 3), SIZE, train=False, polarity_flip=True)._flipped(0)


def test_time_budget_and_initial_weights(tiny, tmp_path):
    first = train.run_training(settings(tiny, tmp_path / "a", steps=2), dataset(tiny), log=lambda m: None)
    save = tmp_path / "init.safetensors"
    train.save_weights_atomic(first, save)
    # A zero budget stops before the first step: the weights are the initial ones, unchanged.
    net = train.run_training(settings(tiny, tmp_path / "b", steps=5, time_budget_s=0.0, init_weights=save),
                             dataset(tiny), log=lambda m: None)
    for k, v in first.state_dict().items():
        torch.testing.assert_close(net.state_dict()[k], v, rtol=0, atol=0)
    info = json.loads((tmp_path / "b" / "train.json").read_text())
    assert info["steps"] == 0 and info["time_budget_s"] == 0.0 and info["init_weights"] == str(save)
