"""Voxel grid E_t: export/tes_export/data/voxel.py against an independent per-event reference
written here (the DSEC reference loop, 1 - |corner - coordinate| weights), and the Rust grid
(tes-events, through its `dump_windows` example) against voxel.py within 1e-6.

The Rust side is built with `cargo build -p tes-events --example dump_windows` (found through
cargo's JSON artifact messages, so any CARGO_TARGET_DIR works)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "export"))
from tes_export.data import voxel  # noqa: E402


from conftest import cargo_example  # noqa: E402


def reference_grid(x, y, t, p, t0, t1, bins, h, w):
    """Per-event loop over the 8 corners (independent of voxel.py's vectorised bincount)."""
    g = np.zeros((bins, h, w), dtype=np.float64)
    for xi, yi, ti, pi in zip(x, y, t, p):
        if not (t0 <= ti < t1):
            continue
        tn = (bins - 1) * (ti - t0) / (t1 - t0)
        v = 1.0 if pi > 0 else -1.0
        for xl in (math.floor(xi), math.floor(xi) + 1):
            for yl in (math.floor(yi), math.floor(yi) + 1):
                for tl in (math.floor(tn), math.floor(tn) + 1):
                    if 0 <= xl < w and 0 <= yl < h and 0 <= tl < bins:
                        g[tl, yl, xl] += v * (1 - abs(xl - xi)) * (1 - abs(yl - yi)) * (1 - abs(tl - tn))
    nz = g != 0
    if nz.sum() > 1:
        vals = g[nz]
        s = vals.std(ddof=1)
        g[nz] = (vals - vals.mean()) / s if s > 0 else vals - vals.mean()
    return g


def random_events(n, h, w, t0, t1, seed, margin=1.5):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-margin, w - 1 + margin, n).astype(np.float32)
    y = rng.uniform(-margin, h - 1 + margin, n).astype(np.float32)
    t = np.sort(rng.integers(t0, t1, n)).astype(np.int64)
    p = np.where(rng.random(n) < 0.5, 1, -1).astype(np.int8)
    return x, y, t, p


@pytest.mark.parametrize("bins,h,w,seed", [(5, 7, 9, 0), (15, 6, 11, 1), (2, 3, 3, 2)])
def test_voxel_py_matches_independent_reference(bins, h, w, seed):
    t0, t1 = 10_000, 60_000
    x, y, t, p = random_events(400, h, w, t0, t1, seed)
    ref = reference_grid(x.astype(np.float64), y.astype(np.float64), t, p, t0, t1, bins, h, w)
    got = voxel.voxel_grid(x, y, t, p, t0, t1, bins, h, w)
    assert got.dtype == np.float32 and got.shape == (bins, h, w)
    # voxel.py forms the weights in float32 (as the Rust kernel does): ~1e-7 relative each.
    np.testing.assert_allclose(got, ref, atol=2e-6, rtol=5e-6)


def test_voxel_window_bounds_and_one_event():
    # t = t0 goes fully to bin 0; t outside [t0, t1) is ignored; one event: only the mean is subtracted.
    g = voxel.accumulate([1.0, 1.0], [1.0, 1.0], [0, 100], [1, 1], 0, 100, 3, 3, 3)
    assert g[0, 1, 1] == 1.0 and g.sum() == 1.0
    n = voxel.voxel_grid([1.0], [1.0], [0], [1], 0, 100, 3, 3, 3)
    assert np.all(n == 0)  # the single non-zero cell minus its own mean
    with pytest.raises(ValueError):
        voxel.voxel_grid([1.0], [1.0], [0], [1], 5, 5, 3, 3, 3)


def test_rust_voxel_matches_python(tmp_path):
    exe = cargo_example("dump_windows")
    h, w, bins = 20, 30, 15
    t0 = 1_000_000
    xl, yl, tl, pl = random_events(3000, h, w, t0, t0 + 120_000, 3)
    xr, yr, tr, pr = random_events(2500, h, w, t0, t0 + 120_000, 4)
    npz = tmp_path / "pair.npz"
    np.savez(npz, left_x=xl, left_y=yl, left_t=tl, left_p=(pl > 0).astype(np.uint8),
             right_x=xr, right_y=yr, right_t=tr, right_p=pr, height=h, width=w)
    out = tmp_path / "out"
    r = subprocess.run([str(exe), "--npz", str(npz), "--bins", str(bins), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(s) for s in r.stdout.splitlines()]
    wins, drops = lines[:-1], lines[-1]["drops"]
    # out-of-sensor events (margin) are dropped by the reader and counted
    inside = lambda x, y: (x >= 0) & (y >= 0) & (x < w) & (y < h)  # noqa: E731
    assert drops["outside_sensor"] == int((~inside(xl, yl)).sum() + (~inside(xr, yr)).sum())
    start = max(tl[0], tr[0])
    assert wins[0]["t0"] == start and all(v["t1"] - v["t0"] == 50_000 for v in wins)
    worst = 0.0
    for win in wins:
        for side, (x, y, t, p) in (("left", (xl, yl, tl, pl)), ("right", (xr, yr, tr, pr))):
            k = inside(x, y) & (t >= win["t0"]) & (t < win["t1"])
            stem = out / f"w{win['index']:04d}_{side}"
            assert win[side] == int(k.sum())
            np.testing.assert_array_equal(np.fromfile(f"{stem}_t.i64", np.int64), t[k])
            g_rust = np.fromfile(f"{stem}_voxel.f32", np.float32).reshape(bins, h, w)
            g_py = voxel.voxel_grid(x[k], y[k], t[k], p[k], win["t0"], win["t1"], bins, h, w)
            worst = max(worst, float(np.abs(g_rust - g_py).max()))
    assert worst <= 1e-6, worst
