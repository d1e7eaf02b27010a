"""The authors' released DSEC network from a checkpoint to a checked DSEC submission, as
docs/official-model.md tells a user to do it: `python -m tes_export export --config ...
--checkpoint dsec_best.tar --size 480x640`, `tes convert`, then `tes run --protocol clip:4
--dsec-submission` on a DSEC-layout test sequence at the benchmark's 480 x 640.

- the package records the official representation, so `tes run` grids the events as their
  preprocessing does without being told;
- `--events` is a test-set folder (two sequence folders) and `--test-csv` the folder of
  `<sequence>.csv`: one run writes the whole submission, one folder per sequence with one
  16-bit PNG per csv row named by file index, and it passes the checker (`tes run`'s own and
  `tes eval --check-submission`);
- every written disparity is the same clip (four windows ending at the row, zero state) done by
  hand through the libraries (tests/test_protocol.py: examples/clip_by_hand.rs), and the PNGs
  are its DSEC encoding (round(256 d)).

The checkpoint is the one the tests write in their layout (seeded random weights and BatchNorm
statistics); the network is built with 64 disparities instead of their 192 (the same
checkpoint, conftest.OFFICIAL_TEST_MAX_DISP) so that the 480 x 640 export stays short on 2 cores.
Needs the `tes` binary (`cargo build -p tes-cli`)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from conftest import official_test_config
from event_files import write_dsec_folder, write_test_csv
from runtime_helpers import convert, read_npy_frames, tes
from test_protocol import clips_through_the_library

ROOT = Path(__file__).resolve().parents[1]
H, W = 480, 640
T_OFFSET = 7_000_000_000
WIN = 50_000
# Two test sequences, a row each (a 480 x 640 frame costs seconds on 2 cores; several rows of one
# sequence are tests/test_protocol.py's), the csvs in a folder as the benchmark ships them.
SEQUENCES = {"interlaken_00_b": [(T_OFFSET + 260_000, 6)],
             "zurich_city_14_c": [(T_OFFSET + 1_000_000, 20)]}


def scene(rng):
    """Events of a textured plane, the right camera's 9 px to the left, over 1.4 s."""
    cams, maps = {}, {}
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    n = 60_000
    t = np.sort(rng.integers(0, 1_400_000, n))
    x = rng.integers(20, W - 20, n)
    y = rng.integers(0, H, n)
    p = rng.integers(0, 2, n).astype(np.uint8)
    for side, shift in (("left", 0), ("right", -9)):
        cams[side] = dict(x=(x + shift).astype(np.uint16), y=y.astype(np.uint16), t=t.astype(np.uint32), p=p)
        maps[side] = np.stack([xx * 0.998 + 0.6, yy + 0.3 * np.sin(xx / 50)], -1).astype(np.float32)
    return cams, maps


def test_official_model_writes_a_checked_submission(official_checkpoint, tmp_path):
    export = tmp_path / "dsec-official-export"
    cmd = [sys.executable, "-m", "tes_export", "export", "--config", str(official_test_config(tmp_path)),
           "--checkpoint", str(official_checkpoint), "--size", f"{H}x{W}", "--ops", "tes", "--frames", "1",
           "--golden", "light", "--out", str(export)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    pkg = convert(export, tmp_path / "dsec-official")
    cfg = json.loads((pkg / "manifest.json").read_text())["config"]
    assert (cfg["family"], cfg["representation"], cfg["bins"]) == ("dsec-official", "dsec-official", 15)

    test_set, csvs = tmp_path / "test_events", tmp_path / "test_disparity_timestamps"
    csvs.mkdir()
    for k, (name, rows) in enumerate(SEQUENCES.items()):
        cams, maps = scene(np.random.default_rng(11 + k))
        write_dsec_folder(test_set / name, cams, maps, 1_400_000, T_OFFSET)
        write_test_csv(csvs / f"{name}.csv", rows)
    sub, out = tmp_path / "submission", tmp_path / "run"
    r = tes("run", pkg, "--events", test_set, "--test-csv", csvs, "--protocol", "clip:4", "--dsec-submission", sub,
            "--npy", "--out", out, check=True)
    assert f"DSEC submission {sub}: 2 sequence(s), 2 files, checker passed" in r.stderr, r.stderr
    assert "of 2 sequence(s)" in r.stderr and "2 reset(s)" in r.stderr, r.stderr  # one zero state per clip
    assert sorted(p.name for p in sub.iterdir()) == sorted(SEQUENCES)
    r = tes("eval", "--check-submission", sub, "--test-csv", csvs)
    assert r.returncode == 0, r.stdout + r.stderr

    for name, rows in SEQUENCES.items():
        assert sorted(f.name for f in (sub / name).iterdir()) == [f"{fi:06d}.png" for _, fi in rows]
        written = read_npy_frames(out / name)
        assert written.shape == (len(rows), H, W) and np.isfinite(written).all()
        ends = [[t - (3 - j) * WIN for j in range(4)] for t, _ in rows]
        by_hand = clips_through_the_library(pkg, test_set / name, ends, tmp_path)
        np.testing.assert_array_equal(written, by_hand)
        for k, (_, fi) in enumerate(rows):
            with Image.open(sub / name / f"{fi:06d}.png") as im:
                png = np.asarray(im)
            assert png.dtype == np.uint16 and png.shape == (H, W)
            want = np.where(by_hand[k] > 0, np.floor(by_hand[k].astype(np.float64) * 256 + 0.5), 0)
            np.testing.assert_array_equal(png, np.clip(want, 0, 65535).astype(np.uint16))
