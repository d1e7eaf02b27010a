"""`tes run --protocol` and the package's representation (docs/official-model.md "Input and
protocol"), on a short DSEC-layout test sequence (h5py + Blosc-ZSTD events, rectify maps, test
csv rows 100 ms apart as DSEC's) with a small package whose configuration names the
`dsec-official` representation:

- `--protocol clip:4` equals four-frame runs done by hand: for each csv row, the four 50 ms
  windows ending at it are cut here from the raw arrays, rectified and voxelised with the Python
  reference (tes_export.data.official_voxel), and run as a fresh 4-frame voxel sequence through
  `tes run` (zero state); the clip run's output is that run's last frame. The stream protocol
  (state carried from row to row) gives other values, so the check can fail;
- `tes run` takes the grid from the package (the hand-made grids are the official ones), and
  `tes voxelize --package` writes the grids `--bins 15 --representation dsec-official` does;
- a package naming a representation this build does not know is refused;
- clip:4 with `--dsec-submission` writes the benchmark layout (one PNG per csv row).

Needs the `tes` binary (`cargo build -p tes-cli`; TES_BIN overrides)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "export"))
from tes_export.data import official_voxel  # noqa: E402

from event_files import write_dsec_folder, write_test_csv  # noqa: E402
from conftest import cargo_example  # noqa: E402
from runtime_helpers import convert, ort_library, read_npy_frames, tes  # noqa: E402

H, W = 66, 90  # the package's sensor (graph 72 x 96)
BINS = 15
WIN = 50_000
T_OFFSET = 3_000_000_000
ROWS = [(260_000, 6), (360_000, 8), (460_000, 10), (560_000, 12)]  # relative time, file_index


def tiny_config(**over):
    cfg = dict(name="tiny-official-input", bins=BINS, max_disp=12, stage_channels=[4, 4, 4], feature_channels=4,
               cost_channels=4, hourglass_channels=4, flow_channels=4, flow_layers=1, weight_channels=4,
               pool_sizes=[16, 8], input_height=H, input_width=W, representation="dsec-official")
    cfg.update(over)
    return cfg


def export_and_convert(d: Path, cfg: dict) -> Path:
    from tes_export.export import export_package_dir

    (d / "cfg.json").write_text(json.dumps(cfg))
    export_package_dir(str(d / "cfg.json"), d / "export", mode="tes", frames=1, golden="light")
    return convert(d / "export", d / "pkg")


@pytest.fixture(scope="module")
def pkg(tmp_path_factory):
    p = export_and_convert(tmp_path_factory.mktemp("official-input"), tiny_config())
    assert json.loads((p / "manifest.json").read_text())["config"]["representation"] == "dsec-official"
    return p


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    """Events over [0, 600 ms) (relative), denser where the scene 'moves', with rectify maps."""
    rng = np.random.default_rng(5)
    root = tmp_path_factory.mktemp("seq") / "zurich_city_test_a"
    cams, maps = {}, {}
    for side, shift in (("left", 0.0), ("right", -2.3)):
        n = 6000
        t = np.sort(rng.integers(0, 600_000, n))
        x = (np.clip(20 + 40 * (t / 600_000) + rng.normal(0, 12, n), 0, W - 1)).astype(np.uint16)
        y = rng.integers(0, H, n).astype(np.uint16)
        cams[side] = dict(x=x, y=y, t=t.astype(np.uint32), p=rng.integers(0, 2, n).astype(np.uint8))
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        maps[side] = np.stack([xx * 1.02 - 0.9 + shift + rng.uniform(-0.2, 0.2, (H, W)),
                               yy + rng.uniform(-0.4, 0.4, (H, W))], -1).astype(np.float32)
    write_dsec_folder(root, cams, maps, 600_000, T_OFFSET, test_rows=[(T_OFFSET + t, i) for t, i in ROWS])
    return root, cams, maps


def official_grids(cams, maps, t0, t1):
    out = []
    for side in ("left", "right"):
        ev = cams[side]
        xr, yr = official_voxel.rectify(ev["x"], ev["y"], maps[side])
        out.append(official_voxel.voxel_grid(xr, yr, ev["t"].astype(np.int64) + T_OFFSET, ev["p"], t0, t1, BINS, H, W))
    return np.stack(out)


def image_timestamps(n=16, seed=2):
    """A DSEC `images/timestamps.txt`: ~50 ms apart with jitter (image times are averages of
    exposure times), exact at the csv rows' file indices."""
    rng = np.random.default_rng(seed)
    ts = T_OFFSET - 40_000 + WIN * np.arange(n) + rng.integers(-700, 700, n)
    for t, i in ROWS:
        ts[i] = T_OFFSET + t
    return ts


def run_clip_by_hand(pkg, cams, maps, ends, tmp_path, tag):
    """`tes run` on the four windows ending at `ends`, from a zero state: the last disparity."""
    frames = np.stack([official_grids(cams, maps, e - WIN, e) for e in ends])
    npy = tmp_path / f"{tag}.npy"
    np.save(npy, frames.astype(np.float32))  # [4, 2, B, H, W]
    tes("run", pkg, "--events", npy, "--npy", "--out", tmp_path / tag, check=True)
    hand = read_npy_frames(tmp_path / tag)
    assert hand.shape == (4, H, W)
    return hand[3]


def clips_through_the_library(pkg, root, clips, tmp_path) -> np.ndarray:
    """Each clip (its windows' ends, oldest first) by hand through tes-events and tes-runtime
    (examples/clip_by_hand.rs: no code of `tes run`'s protocol): the last disparity of each."""
    exe = cargo_example("clip_by_hand", "tes-cli")
    out = tmp_path / "library.npy"
    r = subprocess.run([str(exe), str(pkg), str(root), str(out), str(WIN), *(",".join(map(str, c)) for c in clips)],
                       capture_output=True, text=True, env=dict(os.environ, ORT_DYLIB_PATH=ort_library()))
    assert r.returncode == 0, r.stderr[-3000:]
    return np.load(out)


@pytest.mark.parametrize("images", [False, True], ids=["csv-times", "image-times"])
def test_clip4_equals_four_frame_runs_by_hand(pkg, seq, tmp_path, images):
    root, cams, maps = seq
    if images:  # their loader: the windows end at the image timestamps of file_index - 3 ..= file_index
        root = shutil.copytree(root, tmp_path / root.name)
        (root / "images").mkdir()
        ts = image_timestamps()
        (root / "images" / "timestamps.txt").write_text("".join(f"{t}\n" for t in ts))
    out = tmp_path / "clip"
    r = tes("run", pkg, "--events", root, "--protocol", "clip:4", "--npy", "--out", out, check=True)
    clip = read_npy_frames(out)
    assert clip.shape == (len(ROWS), H, W)
    ends = [int(s.split()[1]) for s in (out / "frames.txt").read_text().splitlines()]
    assert ends == [T_OFFSET + t for t, _ in ROWS]
    assert f"{len(ROWS)} reset(s)" in r.stderr, r.stderr  # one zero state per clip
    all_ends = []
    for k, (t_rel, fi) in enumerate(ROWS):
        end = T_OFFSET + t_rel
        clip_ends = [int(t) for t in ts[fi - 3:fi + 1]] if images else [end - (3 - j) * WIN for j in range(4)]
        all_ends.append(clip_ends)
        np.testing.assert_array_equal(clip[k], run_clip_by_hand(pkg, cams, maps, clip_ends, tmp_path, f"hand{k}"))
    # The same clips through the libraries (DSEC reader, gridder, a fresh runtime stream each).
    np.testing.assert_array_equal(clip, clips_through_the_library(pkg, root, all_ends, tmp_path))
    if images:
        return
    # The stream protocol carries the state from row to row: other values from the second row on.
    stream_out = tmp_path / "stream"
    tes("run", pkg, "--events", root, "--npy", "--out", stream_out, check=True)
    stream = read_npy_frames(stream_out)
    assert stream.shape == clip.shape
    assert not np.allclose(stream[1:], clip[1:], atol=1e-4)


def test_voxelize_takes_the_package_grid(pkg, seq, tmp_path):
    root, cams, maps = seq
    a, b = tmp_path / "a.npy", tmp_path / "b.npy"
    tes("voxelize", "--events", root, "--package", pkg, "--out", a, check=True)
    tes("voxelize", "--events", root, "--bins", BINS, "--representation", "dsec-official", "--out", b, check=True)
    va, vb = np.load(a), np.load(b)
    assert va.shape == (len(ROWS), 2, BINS, H, W)
    np.testing.assert_array_equal(va, vb)
    end = T_OFFSET + ROWS[1][0]
    np.testing.assert_array_equal(va[1], official_grids(cams, maps, end - WIN, end))
    r = tes("voxelize", "--events", root, "--bins", BINS, "--representation", "ev-image", "--out", tmp_path / "c.npy")
    assert r.returncode != 0 and "ev-image" in r.stderr and not (tmp_path / "c.npy").exists()
    r = tes("voxelize", "--events", root, "--bins", BINS, "--out", a)
    assert r.returncode != 0 and "exists" in r.stderr


def test_unknown_representation_is_refused(pkg, seq, tmp_path):
    root, _, _ = seq
    bad = tmp_path / "bad-pkg"
    shutil.copytree(pkg, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["config"]["representation"] = "time-surface"
    (bad / "manifest.json").write_text(json.dumps(m))
    out = tmp_path / "o"
    r = tes("run", bad, "--events", root, "--out", out)
    assert r.returncode != 0 and "time-surface" in r.stderr, r.stderr
    assert not out.exists()
    r = tes("run", pkg, "--events", root, "--protocol", "clip:0", "--out", out)
    assert r.returncode != 0 and "clip:N" in r.stderr


def test_clip4_dsec_submission_layout(tmp_path):
    """480 x 640 (the benchmark's frame) with a tiny network: one PNG per csv row, checked."""
    rng = np.random.default_rng(9)
    p = export_and_convert(tmp_path, tiny_config(input_height=480, input_width=640))
    root = tmp_path / "interlaken_00_a"
    cams, maps = {}, {}
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    for side in ("left", "right"):
        n = 4000
        cams[side] = dict(x=rng.integers(0, 640, n).astype(np.uint16), y=rng.integers(0, 480, n).astype(np.uint16),
                          t=np.sort(rng.integers(0, 400_000, n)).astype(np.uint32),
                          p=rng.integers(0, 2, n).astype(np.uint8))
        maps[side] = np.stack([xx + 0.3, yy - 0.2], -1)
    rows = [(T_OFFSET + 250_000, 4), (T_OFFSET + 350_000, 6)]
    write_dsec_folder(root, cams, maps, 400_000, T_OFFSET, test_rows=rows)
    sub, out = tmp_path / "submission", tmp_path / "run"
    r = tes("run", p, "--events", root, "--protocol", "clip:4", "--dsec-submission", sub, "--npy", "--out", out,
            check=True)
    assert "checker passed" in r.stderr
    assert sorted(f.name for f in (sub / root.name).iterdir()) == ["000004.png", "000006.png"]
    csvs = tmp_path / "csvs"
    csvs.mkdir()
    write_test_csv(csvs / f"{root.name}.csv", rows)
    r = tes("eval", "--check-submission", sub, "--test-csv", csvs)
    assert r.returncode == 0, r.stdout + r.stderr
