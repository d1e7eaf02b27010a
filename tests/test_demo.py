"""`tes demo` end to end: the shipped model on the built-in synthetic sequence."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import numpy as np
from PIL import Image

from conftest import ROOT, tes_binary


def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    env = dict(os.environ, TES_ROOT=str(ROOT), TES_PYTHON=sys.executable)
    res = subprocess.run(
        [str(tes_binary()), "demo", "--out", str(out)], env=env, capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stderr
    m = re.search(r"(\d+) windows of 50 ms, (\d+)x(\d+)", res.stdout)
    assert m, res.stdout
    windows, h, w = (int(g) for g in m.groups())
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == windows == 40
    img = np.asarray(Image.open(pngs[10]))
    assert img.shape == (h, 2 * w + 4, 3)
    # Prediction (left) and ground truth (right) both carry structure, not a constant colour
    assert img[:, :w].std() > 1 and img[:, w + 4:].std() > 1
    mean_err = float(re.search(r"mean disparity error ([\d.]+) px", res.stdout).group(1))
    one_pa = float(re.search(r"1PA ([\d.]+) %", res.stdout).group(1))
    # The shipped model is a small CPU-trained one (models/mvsec-synthetic/README.md); measured
    # 4.68 px / 27.4 % on this sequence (a `classic`-family scene; the model was fine-tuned on the
    # `randomized` family; the previous one 6.08 px / 21.9 %), where the untrained network of the
    # golden export gives 14.2 px / 3.2 %: the bounds catch a broken pipeline or a wrong model,
    # not a change of a few tenths.
    assert 0 < mean_err < 5.2 and 22.0 < one_pa <= 100
    assert re.search(r"([\d.]+) FPS model only", res.stdout)


def test_demo_refuses_existing_output(tmp_path):
    out = tmp_path / "demo"
    out.mkdir()
    res = subprocess.run([str(tes_binary()), "demo", "--out", str(out)], capture_output=True, text=True,
                         env=dict(os.environ, TES_ROOT=str(ROOT)))
    assert res.returncode != 0 and "already exists" in res.stderr
