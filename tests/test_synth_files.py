"""Synthetic sequences on disk: the DSEC layout of docs/contract.md, its keys, dtypes and filter."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import h5py
import hdf5plugin  # noqa: F401  registers Blosc (32001) with h5py
import numpy as np
import pytest
from PIL import Image

from tes_export import synth
from tes_export.data.dsec import DsecCamera, read_disparity_png

ARGS = ["--sequences", "2", "--seed", "5", "--size", "32x48", "--duration-s", "0.5"]
CFG = synth.SynthConfig(height=32, width=48, duration_s=0.5)
# hdf5-blosc cd_values: [version, version, typesize, size, clevel, shuffle, compressor]; zstd = 5.
BLOSC_ZSTD = 5


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    assert synth.main(["--out", str(root), *ARGS]) == 0
    return root


def test_layout(out):
    assert sorted(p.name for p in out.iterdir()) == ["seq_000", "seq_001"]  # no temporaries left
    seq = out / "seq_000"
    for rel in ("events/left/events.h5", "events/right/events.h5", "events/left/rectify_map.h5",
                "events/right/rectify_map.h5", "disparity/timestamps.txt", "synthetic/ground_truth.h5"):
        assert (seq / rel).is_file(), rel
    pngs = sorted((seq / "disparity" / "event").glob("*.png"))
    assert [p.name for p in pngs] == [f"{i:06d}.png" for i in range(CFG.num_windows)]


@pytest.mark.parametrize("side", ["left", "right"])
def test_events_h5_keys_dtypes_filter_and_index(out, side):
    with h5py.File(out / "seq_000" / "events" / side / "events.h5", "r") as f:
        dtypes = {k: f["events"][k].dtype for k in ("x", "y", "t", "p")}
        assert dtypes == {"x": np.uint16, "y": np.uint16, "t": np.int64, "p": np.uint8}
        assert f["ms_to_idx"].dtype == np.uint64
        assert f["t_offset"].dtype == np.int64 and f["t_offset"].shape == ()
        assert int(f["t_offset"][()]) == CFG.t_offset_us
        for name in ("events/x", "events/y", "events/t", "events/p", "ms_to_idx"):
            fid, _, cd, _ = f[name].id.get_create_plist().get_filter(0)
            assert fid == synth.BLOSC_FILTER_ID == 32001
            assert cd[6] == BLOSC_ZSTD and cd[4] == 5 and cd[5] == 1, cd
        x, y, t, p = (f["events"][k][()] for k in ("x", "y", "t", "p"))
        ms = f["ms_to_idx"][()]
    assert len(t) > 100 and len(x) == len(y) == len(p) == len(t)
    assert (np.diff(t) >= 0).all() and t[0] >= 0 and t[-1] < CFG.duration_us
    assert x.max() < CFG.width and y.max() < CFG.height and set(np.unique(p)) <= {0, 1}
    # DSEC: ms_to_idx[m] is the first event at or after m ms, for m = 0 .. duration.
    assert len(ms) == CFG.duration_us // 1000 + 1
    for m in range(len(ms)):
        assert ms[m] == int(np.count_nonzero(t < 1000 * m))


def test_files_hold_the_simulated_sequence(out):
    """What is on disk is exactly simulate(config, seed, index), and the DSEC reader sees it."""
    for index in (0, 1):
        seq = synth.simulate(CFG, 5, index)
        root = out / synth.sequence_name(index)
        for side, ev in (("left", seq.left), ("right", seq.right)):
            with h5py.File(root / "events" / side / "events.h5", "r") as f:
                for k in ("x", "y", "t", "p"):
                    np.testing.assert_array_equal(f["events"][k][()], getattr(ev, k))
            cam = DsecCamera(root / "events" / side / "events.h5", root / "events" / side / "rectify_map.h5",
                             height=CFG.height, width=CFG.width)
            t1 = CFG.t_offset_us + 2 * CFG.window_us
            w = cam.window(t1 - CFG.window_us, t1)
            m = (ev.t >= CFG.window_us) & (ev.t < 2 * CFG.window_us)
            np.testing.assert_array_equal(w["x"], ev.x[m].astype(np.float32))
            np.testing.assert_array_equal(w["t"], ev.t[m] + CFG.t_offset_us)
            np.testing.assert_array_equal(w["p"], np.where(ev.p[m] == 1, 1, -1))
        with h5py.File(root / "synthetic" / "ground_truth.h5", "r") as f:
            np.testing.assert_array_equal(f["disparity"][()], seq.gt.disparity)
            np.testing.assert_array_equal(f["stereo_flow"][()], seq.gt.stereo_flow)


def test_rectify_map_is_identity(out):
    with h5py.File(out / "seq_000" / "events" / "left" / "rectify_map.h5", "r") as f:
        m = f["rectify_map"][()]
    assert m.dtype == np.float32 and m.shape == (CFG.height, CFG.width, 2)
    ys, xs = np.mgrid[0:CFG.height, 0:CFG.width]
    np.testing.assert_array_equal(m[..., 0], xs)
    np.testing.assert_array_equal(m[..., 1], ys)


def test_disparity_pngs_timestamps_and_ground_truth(out):
    seq = out / "seq_001"
    stamps = np.loadtxt(seq / "disparity" / "timestamps.txt", dtype=np.int64)
    expected = CFG.t_offset_us + CFG.window_us * np.arange(1, CFG.num_windows + 1)
    np.testing.assert_array_equal(stamps, expected)
    n, h, w = CFG.num_windows, CFG.height, CFG.width
    with h5py.File(seq / "synthetic" / "ground_truth.h5", "r") as f:
        np.testing.assert_array_equal(f["timestamps"][()], stamps)
        shapes = {k: (f[k].shape, f[k].dtype) for k in ("disparity", "flow_left", "flow_right", "stereo_flow")}
        assert shapes == {"disparity": ((n, h, w), np.float32), "flow_left": ((n, 2, h, w), np.float32),
                          "flow_right": ((n, 2, h, w), np.float32),
                          "stereo_flow": ((n, 4, h // 4, w // 4), np.float32)}
        disp = f["disparity"][()]
        focal, baseline = float(f.attrs["focal_px"]), float(f.attrs["baseline_m"])
        np.testing.assert_allclose(disp, focal * baseline / f["depth"][()], rtol=1e-6)
    for i in (0, n - 1):
        with Image.open(seq / "disparity" / "event" / f"{i:06d}.png") as im:
            raw = np.array(im)
        assert raw.dtype == np.uint16
        np.testing.assert_array_equal(raw, np.rint(disp[i].astype(np.float64) * 256).astype(np.uint16))
        np.testing.assert_allclose(read_disparity_png(seq / "disparity" / "event" / f"{i:06d}.png"), disp[i],
                                   atol=0.5 / 256 + 1e-6)


def test_existing_output_needs_overwrite(out, capsys):
    before = (out / "seq_000" / "disparity" / "timestamps.txt").stat().st_mtime_ns
    assert synth.main(["--out", str(out), *ARGS]) == 2
    assert "exists" in capsys.readouterr().err
    assert (out / "seq_000" / "disparity" / "timestamps.txt").stat().st_mtime_ns == before
    assert synth.main(["--out", str(out), *ARGS[:-4], "--size", "32x48", "--duration-s", "0.5", "--overwrite"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["seq_000", "seq_001"]


@pytest.mark.parametrize("bad, message", [(["--size", "30x48"], "multiples of 4"),
                                          (["--duration-s", "0.05"], "at least 2"),
                                          (["--contrast", "0.0"], "contrast")])
def test_bad_settings_are_readable_errors(tmp_path, capsys, bad, message):
    assert synth.main(["--out", str(tmp_path / "o"), "--size", "32x48", "--duration-s", "0.5", *bad]) == 2
    err = capsys.readouterr().err
    assert "error" in err and message in err
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_module_command_line(tmp_path):
    """``python -m tes_export synth`` dispatches to this module."""
    export_dir = Path(synth.__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-m", "tes_export", "synth", "--out", str(tmp_path), "--size", "16x16",
                        "--duration-s", "0.1", "--seed", "1"], cwd=export_dir, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "seq_000" / "synthetic" / "ground_truth.h5").is_file()
    r = subprocess.run([sys.executable, "-m", "tes_export", "synth", "--out", str(tmp_path), "--size", "abc"],
                       cwd=export_dir, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "HxW" in r.stderr


def test_parallel_jobs_write_the_same_files(out, tmp_path):
    assert synth.main(["--out", str(tmp_path), *ARGS, "--jobs", "2"]) == 0
    for index in (0, 1):
        name = synth.sequence_name(index)
        for side in ("left", "right"):
            with h5py.File(out / name / "events" / side / "events.h5", "r") as a, \
                    h5py.File(tmp_path / name / "events" / side / "events.h5", "r") as b:
                for k in ("x", "y", "t", "p"):
                    np.testing.assert_array_equal(a["events"][k][()], b["events"][k][()])
        assert (out / name / "disparity" / "timestamps.txt").read_text() == \
            (tmp_path / name / "disparity" / "timestamps.txt").read_text()
