"""DSEC sequence folders written with h5py + hdf5plugin Blosc-ZSTD (filter 32001, as DSEC ships
them; tests/event_files.py), read by the Rust reader (tes-events `dump_windows` example) and by
export/tes_export/data/dsec.py; both checked against the expected windows computed here from
the raw arrays, and against each other. Bad input: defined errors and counted drops."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "export"))
from tes_export.data import dsec, voxel  # noqa: E402

from conftest import cargo_example  # noqa: E402
from event_files import write_dsec_folder, write_events_h5, write_rectify_map  # noqa: E402

H, W = 480, 640
SH, SW = 24, 32  # small frame for the tests that are not about DSEC's size
T_OFFSET = 5_000_000_000


@pytest.fixture(scope="module")
def exe():
    return cargo_example("dump_windows")


def make_camera(rng, n, duration_us, t_dtype, outside=0, H=H, W=W):
    t = np.sort(rng.integers(0, duration_us, n)).astype(np.int64)
    x = rng.integers(0, W, n).astype(np.uint16)
    y = rng.integers(0, H, n).astype(np.uint16)
    if outside:
        idx = rng.choice(n, outside, replace=False)
        x[idx] = W + 5  # raw coordinates outside the sensor
    p = rng.integers(0, 2, n).astype(np.uint8)
    return dict(x=x, y=y, t=t.astype(t_dtype), p=p)


def rect_map(shift, H=H, W=W):
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    return np.stack([xs + 0.3 * np.sin(ys / 50.0) + shift, ys * 0.998 + 0.4], -1).astype(np.float32)


def write_sequence(root: Path, seed=0, outside=0, n=(20000, 17000), gt_times=(100_000, 200_000, 300_000), H=H, W=W):
    """A sequence folder; tests other than the full-size one use a small frame (--size)."""
    rng = np.random.default_rng(seed)
    dur = 320_000
    cams = {"left": make_camera(rng, n[0], dur, np.uint32, outside, H, W),  # DSEC stores t as uint32
            "right": make_camera(rng, n[1], dur, np.int64, 0, H, W)}
    maps = {"left": rect_map(-0.25, H, W), "right": rect_map(0.6, H, W)}
    gts = []
    for _ in gt_times:
        v = rng.integers(0, 40 * 256, (H, W)).astype(np.uint16)
        v[rng.random((H, W)) < 0.3] = 0
        gts.append(v)
    write_dsec_folder(root, cams, maps, dur, T_OFFSET, gt=[(T_OFFSET + t, v) for t, v in zip(gt_times, gts)])
    return cams, maps, gts


def expected(cam, m, t0, t1):
    t = cam["t"].astype(np.int64) + T_OFFSET
    x, y = cam["x"].astype(np.int64), cam["y"].astype(np.int64)
    k = (t >= t0) & (t < t1) & (x < m.shape[1]) & (y < m.shape[0])
    xy = m[y[k], x[k]]
    return xy[:, 0], xy[:, 1], t[k], np.where(cam["p"][k] == 1, 1, -1)


def run(exe, *args):
    return subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True)


def load(out, idx, side):
    s = out / f"w{idx:04d}_{side}"
    return (np.fromfile(f"{s}_x.f32", np.float32), np.fromfile(f"{s}_y.f32", np.float32),
            np.fromfile(f"{s}_t.i64", np.int64), np.fromfile(f"{s}_p.i8", np.int8))


def test_blosc_zstd_sequence_read_by_rust_and_python(tmp_path, exe):
    seq = tmp_path / "zurich_city_00_a"
    cams, maps, gts = write_sequence(seq, outside=7)
    # the file really uses filter 32001 (Blosc) with ZSTD
    with h5py.File(seq / "events/left/events.h5") as f:
        assert "32001" in str(f["events/x"]._filters)
    out = tmp_path / "out"
    r = run(exe, "--dsec", seq, "--bins", 3, "--out", out)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(s) for s in r.stdout.splitlines()]
    wins, drops = lines[:-1], lines[-1]["drops"]
    assert [w["t1"] for w in wins] == [T_OFFSET + t for t in (100_000, 200_000, 300_000)]
    py = dsec.DsecSequence(seq)
    assert len(py) == 3
    dropped_expected = 0
    for w in wins:
        pw = py[w["index"]]
        assert (pw["t0"], pw["t1"]) == (w["t0"], w["t1"])
        for side in ("left", "right"):
            ex, ey, et, ep = expected(cams[side], maps[side], w["t0"], w["t1"])
            rx, ry, rt, rp = load(out, w["index"], side)
            np.testing.assert_array_equal(rt, et)
            np.testing.assert_array_equal(rx, ex)
            np.testing.assert_array_equal(ry, ey)
            np.testing.assert_array_equal(rp, ep)
            e = pw[side]
            np.testing.assert_array_equal(e["x"], ex)
            np.testing.assert_array_equal(e["t"], et)
            dropped_expected += e["dropped"]
            g_rust = np.fromfile(out / f"w{w['index']:04d}_{side}_voxel.f32", np.float32).reshape(3, H, W)
            g_py = voxel.voxel_grid(e["x"], e["y"], e["t"], e["p"], w["t0"], w["t1"], 3, H, W)
            assert np.abs(g_rust - g_py).max() <= 1e-6
        gt = np.fromfile(out / f"w{w['index']:04d}_gt.f32", np.float32).reshape(H, W)
        raw = gts[w["index"]]
        np.testing.assert_array_equal(np.isnan(gt), raw == 0)
        np.testing.assert_array_equal(gt[raw > 0], raw[raw > 0] / 256.0)
        np.testing.assert_array_equal(np.isnan(pw["gt"]), raw == 0)
        assert w["gt_valid"] == int((raw > 0).sum())
    assert drops["outside_sensor"] == dropped_expected
    assert dropped_expected > 0


def test_test_csv_windows_carry_file_index(tmp_path, exe):
    seq = tmp_path / "seq"
    write_sequence(seq, n=(2000, 2000), H=SH, W=SW)
    csv = tmp_path / "seq.csv"
    csv.write_text(f"# timestamp_us, file_index\n{T_OFFSET + 150_000}, 8\n{T_OFFSET + 250_000}, 10\n")
    r = run(exe, "--dsec", seq, "--test-csv", csv, "--size", SH, SW)
    assert r.returncode == 0, r.stderr
    wins = [json.loads(s) for s in r.stdout.splitlines()][:-1]
    assert [(w["t1"], w["file_index"], w["gt_valid"]) for w in wins] == [
        (T_OFFSET + 150_000, 8, None), (T_OFFSET + 250_000, 10, None)]
    py = dsec.DsecSequence(seq, test_csv=csv, height=SH, width=SW)
    assert [py[i]["file_index"] for i in range(len(py))] == [8, 10]


def test_python_reader_takes_the_frame_size_from_the_rectify_map(tmp_path):
    # A 24 x 32 sequence read without a size: the frame is the rectify map's, not 480 x 640.
    seq = tmp_path / "seq"
    cams, maps, gts = write_sequence(seq, n=(3000, 2500), outside=4, H=SH, W=SW)
    py = dsec.DsecSequence(seq)
    assert (py.height, py.width) == (SH, SW) == dsec.rectify_map_size(seq / "events/left/rectify_map.h5")
    for i in range(len(py)):
        w = py[i]
        for side in ("left", "right"):
            ex, ey, et, ep = expected(cams[side], maps[side], w["t0"], w["t1"])
            np.testing.assert_array_equal(w[side]["x"], ex)
            np.testing.assert_array_equal(w[side]["y"], ey)
            np.testing.assert_array_equal(w[side]["t"], et)
            np.testing.assert_array_equal(w[side]["p"], ep)
        assert w["gt"].shape == (SH, SW)
        left, right = py.voxel(i, bins=3)
        assert left.shape == right.shape == (3, SH, SW)
    assert sum(py[i]["left"]["dropped"] for i in range(len(py))) > 0  # x = W + 5 is outside 24 x 32
    # an explicit size must match the map; both maps must agree
    with pytest.raises(ValueError, match=r"rectify_map has shape \(24, 32, 2\), expected \(480, 640, 2\)"):
        dsec.DsecSequence(seq, height=480, width=640)
    write_rectify_map(seq / "events/right/rectify_map.h5", rect_map(0.0, SH + 1, SW))
    with pytest.raises(ValueError, match="the left rectify map is 24x32, the right one 25x32"):
        dsec.DsecSequence(seq)
    write_rectify_map(seq / "events/right/rectify_map.h5", np.zeros((SH, SW), np.float32))
    with pytest.raises(ValueError, match=r"expected \(H, W, 2\)"):
        dsec.DsecSequence(seq)
    # without rectification the size is the caller's (default DSEC's)
    assert (dsec.DsecSequence(seq, rectify=False).height, dsec.DsecSequence(seq, rectify=False).width) == (480, 640)


def test_dense_schedule_and_empty_windows(tmp_path, exe):
    # A ground-truth time far past the events: its window is empty (zeros), counted, not an error.
    seq = tmp_path / "seq"
    write_sequence(seq, n=(2000, 2000), gt_times=(100_000, 200_000, 900_000), H=SH, W=SW)
    r = run(exe, "--dsec", seq, "--dense", 50_000, 1, "--bins", 3, "--out", tmp_path / "o", "--size", SH, SW)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(s) for s in r.stdout.splitlines()]
    wins, drops = lines[:-1], lines[-1]["drops"]
    ends = [w["t1"] - T_OFFSET for w in wins]
    assert ends[:5] == [50_000, 100_000, 150_000, 200_000, 250_000] and ends[-1] == 900_000
    assert [w["gt_valid"] is not None for w in wins] == [e in (100_000, 200_000, 900_000) for e in ends]
    empty = [w for w in wins if w["left"] == 0]
    assert len(empty) == drops["empty_left_windows"] > 0
    g = np.fromfile(tmp_path / "o" / f"w{empty[-1]['index']:04d}_left_voxel.f32", np.float32)
    assert g.size == 3 * SH * SW and np.all(g == 0)


def corrupt(tmp_path, how):
    seq = tmp_path / how
    cams, _, _ = write_sequence(seq, n=(3000, 3000), H=SH, W=SW)
    p = seq / "events/right/events.h5"
    ev = cams["right"]
    if how == "missing_key":
        p.unlink()
        write_events_h5(p, ev, 320_000, T_OFFSET, drop=("ms_to_idx",))
    elif how == "backwards":
        ev = dict(ev)
        t = ev["t"].copy()
        t[1500], t[1501] = t[1501] + 10, t[1500]  # swap out of order inside one window
        ev["t"] = t
        p.unlink()
        write_events_h5(p, ev, 320_000, T_OFFSET)
    elif how == "truncated":
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 2])
    elif how == "lengths":
        ev = dict(ev)
        ev["x"] = ev["x"][:-5]
        p.unlink()
        write_events_h5(p, ev, 320_000, T_OFFSET)
    elif how == "png_count":
        (seq / "disparity/event/000002.png").unlink()
    elif how == "no_rectify_map":
        (seq / "events/left/rectify_map.h5").unlink()
    return seq


@pytest.mark.parametrize("how,message", [
    ("missing_key", "missing dataset `ms_to_idx`"),
    ("backwards", "timestamps go backwards"),
    ("truncated", "HDF5"),
    ("lengths", "different lengths"),
    ("png_count", "3 timestamps but 2 PNGs"),
    ("no_rectify_map", "rectify_map.h5"),
])
def test_bad_input_is_a_clear_error(tmp_path, exe, how, message):
    seq = corrupt(tmp_path, how)
    r = run(exe, "--dsec", seq, "--size", SH, SW)
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert message in r.stderr, r.stderr
    assert "panicked" not in r.stderr
    with pytest.raises((KeyError, ValueError, OSError, FileNotFoundError)):
        s = dsec.DsecSequence(seq, height=SH, width=SW)
        for i in range(len(s)):
            s[i]
