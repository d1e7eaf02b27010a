"""`tes eval` on hand-computed cases (DSEC metrics from PNG folders, MVSEC metrics from .npy
stacks) and `tes eval --check-submission` on good and broken DSEC submissions.

Needs the `tes` binary: `$TES_BIN` if set, else built with `cargo build -p tes-cli --bin tes`
(found through cargo's JSON artifact messages, so any CARGO_TARGET_DIR works)."""

from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tes():
    if os.environ.get("TES_BIN"):
        exe = Path(os.environ["TES_BIN"])
        assert exe.is_file(), f"TES_BIN={exe} does not exist"
        return exe
    cmd = ["cargo", "build", "-p", "tes-cli", "--bin", "tes", "--message-format=json"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, f"`{' '.join(cmd)}` failed:\n{r.stderr[-3000:]}"
    for line in r.stdout.splitlines():
        m = json.loads(line)
        if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "tes" and m.get("executable"):
            return Path(m["executable"])
    raise AssertionError("cargo did not report the tes executable")


def png(path, disp):
    Image.fromarray(np.round(np.asarray(disp, np.float64) * 256).astype(np.uint16)).save(path)


def test_dsec_metrics_hand_computed(tmp_path, tes):
    gt, pred = tmp_path / "gt", tmp_path / "pred"
    gt.mkdir(), pred.mkdir()
    # frame 0: valid gt 4, 8, 2, 10 (0 = invalid); errors 0.5, 3, 0, 2.5
    png(gt / "000000.png", [[4, 0, 8], [2, 10, 0]])
    png(pred / "000000.png", [[4.5, 7, 5], [2, 12.5, 1]])
    # frame 1: 5 valid, errors 0, 0, 0, 0, 1.25
    png(gt / "000001.png", [[1, 1, 1], [1, 1, 0]])
    png(pred / "000001.png", [[1, 1, 1], [1, 2.25, 3]])
    png(pred / "000009.png", [[1, 1, 1], [1, 1, 1]])  # no ground truth: ignored, reported
    r = subprocess.run([tes, "eval", pred, gt, "--dataset", "dsec", "--json", "--per-frame"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    s = out["summary"]
    assert (s["frames"], s["valid_pixels"], out["unused_predictions"]) == (2, 9, 1)
    m, p = s["mean_over_frames"], s["pooled"]
    rmse0, rmse1 = math.sqrt(15.5 / 4), math.sqrt(1.5625 / 5)
    assert m["1PE"] == pytest.approx(35.0) and m["2PE"] == pytest.approx(25.0)
    assert m["MAE"] == pytest.approx(0.875) and m["RMSE"] == pytest.approx((rmse0 + rmse1) / 2)
    assert p["1PE"] == pytest.approx(300 / 9) and p["2PE"] == pytest.approx(200 / 9)
    assert p["MAE"] == pytest.approx(7.25 / 9) and p["RMSE"] == pytest.approx(math.sqrt(17.0625 / 9))
    assert out["per_frame"][0]["metrics"]["1PE"] == pytest.approx(50.0)
    text = subprocess.run([tes, "eval", pred, gt, "--dataset", "dsec"], capture_output=True, text=True)
    assert text.returncode == 0 and "1PE" in text.stdout and "35.000" in text.stdout, text.stdout


def test_mvsec_metrics_hand_computed_npy(tmp_path, tes):
    nan = np.nan
    gt = np.array([[[10, nan], [20, 5]], [[nan, nan], [nan, nan]]], np.float32)
    pred = np.array([[[11, 3], [20, 5.5]], [[1, 1], [1, 1]]], np.float32)
    np.save(tmp_path / "gt.npy", gt)
    np.save(tmp_path / "pred.npy", pred)
    r = subprocess.run([tes, "eval", tmp_path / "pred.npy", tmp_path / "gt.npy", "--dataset", "mvsec", "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)["summary"]
    assert (s["frames"], s["frames_without_gt"], s["valid_pixels"]) == (1, 1, 3)
    z = lambda d: 19.941772 / (d + 1e-7)  # noqa: E731
    # float32 inputs, as the files hold them
    errs = sorted(abs(z(float(np.float32(a))) - z(float(np.float32(b)))) * 100 for a, b in ((11, 10), (20, 20), (5.5, 5)))
    m = s["mean_over_frames"]
    assert m["mean_depth_error_cm"] == pytest.approx(sum(errs) / 3, rel=1e-9)
    assert m["median_depth_error_cm"] == pytest.approx(errs[1], rel=1e-9)
    assert m["mean_disparity_error_px"] == pytest.approx(0.5)
    assert m["1PA"] == pytest.approx(100.0)
    assert s["pooled"]["median_depth_error_cm"] is None


def test_eval_errors(tmp_path, tes):
    (tmp_path / "gt").mkdir(), (tmp_path / "pred").mkdir()
    png(tmp_path / "gt" / "000003.png", [[1, 2]])
    png(tmp_path / "pred" / "000004.png", [[1, 2]])
    r = subprocess.run([tes, "eval", tmp_path / "pred", tmp_path / "gt", "--dataset", "dsec"], capture_output=True, text=True)
    assert r.returncode == 1 and "no prediction" in r.stderr and "000003" in r.stderr, r.stderr
    png(tmp_path / "pred" / "000003.png", [[1, 2, 3]])
    r = subprocess.run([tes, "eval", tmp_path / "pred", tmp_path / "gt", "--dataset", "dsec"], capture_output=True, text=True)
    assert r.returncode == 1 and "prediction is 1x3, ground truth 1x2" in r.stderr, r.stderr


def test_check_submission(tmp_path, tes):
    csvs = tmp_path / "test_timestamps"
    csvs.mkdir()
    (csvs / "interlaken_00_a.csv").write_text("# timestamp_us, file_index\n100, 0\n200, 2\n")
    (csvs / "thun_01_a.csv").write_text("# timestamp_us, file_index\n50, 10\n")
    sub = tmp_path / "sub"
    for seq, idx in (("interlaken_00_a", 0), ("interlaken_00_a", 2), ("thun_01_a", 10)):
        (sub / seq).mkdir(parents=True, exist_ok=True)
        png(sub / seq / f"{idx:06d}.png", np.full((480, 640), 3.5))
    r = subprocess.run([tes, "eval", "--check-submission", sub, "--test-csv", csvs], capture_output=True, text=True)
    assert r.returncode == 0 and "2 sequences, 3 files" in r.stdout, r.stderr
    (sub / "thun_01_a" / "000010.png").unlink()
    png(sub / "interlaken_00_a" / "000002.png", np.full((240, 320), 3.5))
    r = subprocess.run([tes, "eval", "--check-submission", sub, "--test-csv", csvs], capture_output=True, text=True)
    assert r.returncode == 1, r.stdout
    assert "thun_01_a/000010.png missing" in r.stderr and "is 240x320, expected 480x640" in r.stderr, r.stderr
