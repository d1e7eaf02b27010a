"""MVSEC hdf5, AEDAT4 and npy/npz stereo streams, written in their real formats (the writers of
tests/event_files.py; AEDAT4 hand-written per the format with the `flatbuffers` package), read by
the Rust readers (tes-events `dump_windows` example) and checked against expectations computed
from the raw arrays (and export/tes_export/data/mvsec.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "export"))
from tes_export.data import mvsec  # noqa: E402

from conftest import cargo_example  # noqa: E402
from event_files import aedat4_bytes, aedat_events, write_mvsec as write_mvsec_file  # noqa: E402


@pytest.fixture(scope="module")
def exe():
    return cargo_example("dump_windows")


def run(exe, *args):
    r = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True)
    lines = [json.loads(s) for s in r.stdout.splitlines()] if r.returncode == 0 else []
    return r, lines[:-1], (lines[-1]["drops"] if lines else None)


def load(out, idx, side):
    s = out / f"w{idx:04d}_{side}"
    return (np.fromfile(f"{s}_x.f32", np.float32), np.fromfile(f"{s}_y.f32", np.float32),
            np.fromfile(f"{s}_t.i64", np.int64), np.fromfile(f"{s}_p.i8", np.int8))


# ---------------------------------------------------------------- MVSEC

MH, MW = 260, 346
T0_S = 1506117000.0  # MVSEC stores unix seconds


def mvsec_events(rng, n, dur_s):
    t = T0_S + np.sort(rng.uniform(0, dur_s, n))
    x = rng.integers(0, MW, n).astype(np.float64)
    y = rng.integers(0, MH, n).astype(np.float64)
    p = np.where(rng.random(n) < 0.5, 1.0, -1.0)
    return np.stack([x, y, t, p], 1)


def write_mvsec(path, left, right, nframes=4, backwards=False, drop_ts=False):
    rng = np.random.default_rng(5)
    depth = rng.uniform(0.8, 6.0, (nframes, MH, MW))
    depth[rng.random(depth.shape) < 0.4] = np.nan
    ts = T0_S + 0.06 + 0.05 * np.arange(nframes)
    if backwards:
        left = left.copy()
        left[[100, 101], 2] = left[[101, 100], 2]
    write_mvsec_file(path, left, right, depth, ts, drop=("davis/left/depth_image_rect_ts",) if drop_ts else ())
    return depth, ts


def test_mvsec_windows_events_and_disparity(tmp_path, exe):
    rng = np.random.default_rng(1)
    left, right = mvsec_events(rng, 6000, 0.3), mvsec_events(rng, 5000, 0.3)
    left[7, 0] = 400.0  # outside the 346-wide sensor: dropped, counted
    h5 = tmp_path / "indoor_flying1_data.hdf5"
    depth, ts = write_mvsec(h5, left, right)
    out = tmp_path / "out"
    r, wins, drops = run(exe, "--mvsec", h5, h5, "--frames", 1, 4, "--out", out)
    assert r.returncode == 0, r.stderr
    t_end = np.round(ts * 1e6).astype(np.int64)
    assert [w["t1"] for w in wins] == list(t_end[1:4])
    py = mvsec.MvsecSequence(h5, frames=(1, 4))
    for w in wins:
        frame = 1 + w["index"]
        for side, ev in (("left", left), ("right", right)):
            t_us = np.round(ev[:, 2] * 1e6).astype(np.int64)
            k = (t_us >= w["t0"]) & (t_us < w["t1"]) & (ev[:, 0] < MW)
            rx, ry, rt, rp = load(out, w["index"], side)
            np.testing.assert_array_equal(rt, t_us[k])
            np.testing.assert_array_equal(rx, ev[k, 0].astype(np.float32))
            np.testing.assert_array_equal(rp, ev[k, 3].astype(np.int8))
            np.testing.assert_array_equal(py[w["index"]][side]["t"], t_us[k])
        gt = np.fromfile(out / f"w{w['index']:04d}_gt.f32", np.float32).reshape(MH, MW)
        want = (19.941772 / depth[frame]).astype(np.float32)
        np.testing.assert_array_equal(np.isnan(gt), np.isnan(depth[frame]))
        np.testing.assert_allclose(gt[~np.isnan(gt)], want[~np.isnan(want)], rtol=1e-6)
        np.testing.assert_array_equal(py[w["index"]]["gt"], gt)
    win_hit = any(w["t0"] <= round(left[7, 2] * 1e6) < w["t1"] for w in wins)
    assert drops["outside_sensor"] == int(win_hit)


@pytest.mark.parametrize("how,message", [("backwards", "timestamps go backwards"),
                                         ("drop_ts", "missing dataset `davis/left/depth_image_rect_ts`")])
def test_mvsec_bad_input(tmp_path, exe, how, message):
    rng = np.random.default_rng(2)
    h5 = tmp_path / "bad.hdf5"
    write_mvsec(h5, mvsec_events(rng, 3000, 0.3), mvsec_events(rng, 3000, 0.3), **{how: True})
    r, _, _ = run(exe, "--mvsec", h5, h5)
    assert r.returncode == 1 and message in r.stderr, r.stderr
    with pytest.raises((KeyError, ValueError)):
        mvsec.MvsecSequence(h5)


# ---------------------------------------------------------------- AEDAT4

def test_aedat4_pair(tmp_path, exe):
    rng = np.random.default_rng(3)
    w, h = 64, 48
    left = aedat_events(rng, 4000, 1_000_000, 180_000, w, h)
    right = aedat_events(rng, 3000, 1_020_000, 200_000, w, h)
    (tmp_path / "l.aedat4").write_bytes(aedat4_bytes(left, w, h))
    (tmp_path / "r.aedat4").write_bytes(aedat4_bytes(right, w, h, per_packet=333))
    out = tmp_path / "out"
    r, wins, drops = run(exe, "--aedat4", tmp_path / "l.aedat4", tmp_path / "r.aedat4", "--bins", 3, "--out", out)
    assert r.returncode == 0, r.stderr
    start = max(left[0][0], right[0][0])
    last = min(left[-1][0], right[-1][0])
    assert wins[0]["t0"] == start and wins[-1]["t0"] <= last < wins[-1]["t1"]
    assert (wins[0]["height"], wins[0]["width"]) == (h, w)
    for win in wins:
        for side, ev in (("left", left), ("right", right)):
            a = np.array(ev)
            k = (a[:, 0] >= win["t0"]) & (a[:, 0] < win["t1"])
            rx, ry, rt, rp = load(out, win["index"], side)
            np.testing.assert_array_equal(rt, a[k, 0])
            np.testing.assert_array_equal(rx, a[k, 1])
            np.testing.assert_array_equal(ry, a[k, 2])
            np.testing.assert_array_equal(rp, np.where(a[k, 3] > 0, 1, -1))
    assert drops["outside_sensor"] == 0


def test_aedat4_bad_input(tmp_path, exe):
    rng = np.random.default_rng(4)
    good = aedat4_bytes(aedat_events(rng, 1000, 0, 100_000, 32, 24), 32, 24)
    (tmp_path / "ok.aedat4").write_bytes(good)
    (tmp_path / "magic.aedat4").write_bytes(b"#!AER-DAT3.1\r\n" + good[14:])
    r, _, _ = run(exe, "--aedat4", tmp_path / "ok.aedat4", tmp_path / "magic.aedat4")
    assert r.returncode == 1 and "wrong magic number" in r.stderr, r.stderr
    # cut inside a packet body: an error, not a silent short stream
    (tmp_path / "cut.aedat4").write_bytes(good[: len(good) - 100])
    r, _, _ = run(exe, "--aedat4", tmp_path / "ok.aedat4", tmp_path / "cut.aedat4")
    assert r.returncode == 1 and "AEDAT4" in r.stderr and "panicked" not in r.stderr, r.stderr
    ev = aedat_events(rng, 1000, 0, 100_000, 32, 24)
    ev[500] = (ev[400][0] - 1, *ev[500][1:])
    (tmp_path / "back.aedat4").write_bytes(aedat4_bytes(sorted(ev[:400]) + ev[400:], 32, 24))
    r, _, _ = run(exe, "--aedat4", tmp_path / "ok.aedat4", tmp_path / "back.aedat4")
    assert r.returncode == 1 and "timestamps go backwards" in r.stderr, r.stderr
    (tmp_path / "big.aedat4").write_bytes(aedat4_bytes(aedat_events(rng, 10, 0, 10, 64, 48), 64, 48))
    r, _, _ = run(exe, "--aedat4", tmp_path / "ok.aedat4", tmp_path / "big.aedat4")
    assert r.returncode == 1 and "left is 24x32, right is 48x64" in r.stderr, r.stderr


# ---------------------------------------------------------------- npy / npz

def test_npy_per_camera_and_npz_pair_agree(tmp_path, exe):
    rng = np.random.default_rng(6)
    h, w = 30, 40

    def cam(n):
        t = np.sort(rng.integers(0, 140_000, n))
        return np.stack([rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n), t, rng.integers(0, 2, n)], 1)

    L, R = cam(900), cam(800)
    np.save(tmp_path / "l.npy", L)
    np.save(tmp_path / "r.npy", R.astype(np.float32))  # float32 t is exact below 2^24
    np.savez(tmp_path / "pair.npz", left_x=L[:, 0], left_y=L[:, 1], left_t=L[:, 2].astype(np.int64),
             left_p=L[:, 3].astype(np.uint8), right_x=R[:, 0].astype(np.float32), right_y=R[:, 1],
             right_t=R[:, 2], right_p=np.where(R[:, 3] > 0, 1, -1), height=h, width=w)
    r1, w1, _ = run(exe, "--cameras", tmp_path / "l.npy", tmp_path / "r.npy", "--size", h, w, "--out", tmp_path / "a")
    r2, w2, _ = run(exe, "--npz", tmp_path / "pair.npz", "--out", tmp_path / "b")
    assert r1.returncode == 0 and r2.returncode == 0, (r1.stderr, r2.stderr)
    assert w1 == w2 and len(w1) == 3
    for win in w1:
        for side, C in (("left", L), ("right", R)):
            k = (C[:, 2] >= win["t0"]) & (C[:, 2] < win["t1"])
            a, b = load(tmp_path / "a", win["index"], side), load(tmp_path / "b", win["index"], side)
            for u, v in zip(a, b):
                np.testing.assert_array_equal(u, v)
            np.testing.assert_array_equal(a[2], C[k, 2].astype(np.int64))
            np.testing.assert_array_equal(a[3], np.where(C[k, 3] > 0, 1, -1))


def test_npz_bad_input(tmp_path, exe):
    np.savez(tmp_path / "len.npz", left_x=np.zeros(3), left_y=np.zeros(2), left_t=np.arange(3), left_p=np.ones(3),
             right_x=np.zeros(3), right_y=np.zeros(3), right_t=np.arange(3), right_p=np.ones(3), height=4, width=4)
    r, _, _ = run(exe, "--npz", tmp_path / "len.npz")
    assert r.returncode == 1 and "different lengths" in r.stderr, r.stderr
    np.savez(tmp_path / "nosize.npz", left_x=np.zeros(3))
    r, _, _ = run(exe, "--npz", tmp_path / "nosize.npz")
    assert r.returncode == 1 and "height" in r.stderr, r.stderr
    np.savez(tmp_path / "back.npz", left_x=np.zeros(3), left_y=np.zeros(3), left_t=np.array([0, 5, 4]),
             left_p=np.ones(3), right_x=np.zeros(3), right_y=np.zeros(3), right_t=np.arange(3),
             right_p=np.ones(3), height=4, width=4)
    r, _, _ = run(exe, "--npz", tmp_path / "back.npz")
    assert r.returncode == 1 and "left events: timestamps go backwards at event 2" in r.stderr, r.stderr
    np.save(tmp_path / "bad.npy", np.zeros((5, 3)))
    r, _, _ = run(exe, "--cameras", tmp_path / "bad.npy", tmp_path / "bad.npy", "--size", 4, 4)
    assert r.returncode == 1 and "expected [N, 4]" in r.stderr, r.stderr
