"""The `dsec-official` voxel grid (the authors' DSEC preprocessing, docs/official-model.md
"Input and protocol"): export/tes_export/data/official_voxel.py against an independent per-event
loop and hand-computed cases, then the Rust grid (`tes voxelize`, which reads the events as
`tes run` does) against it on DSEC-layout folders written with h5py + Blosc-ZSTD: rectification
through a rectify map with fractional and negative coordinates, windows at the disparity
timestamps, a window with a single event, an empty one. Rust and Python must agree to the bit.

Needs the `tes` binary (`cargo build -p tes-cli`; TES_BIN overrides)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "export"))
from tes_export.data import official_voxel, voxel  # noqa: E402

from event_files import write_dsec_folder  # noqa: E402
from runtime_helpers import tes  # noqa: E402

T_OFFSET = 5_000_000_000
WIN = 50_000


def reference_grid(x, y, t, p, t0, t1, bins, h, w):
    """Per-event loop in float64 (independent of the vectorised module): time by the window's
    first and last event, corners by truncation toward zero, one event -> bin 0."""
    g = np.zeros((bins, h, w), dtype=np.float64)
    sel = [i for i in range(len(t)) if t0 <= t[i] < t1]
    if not sel:
        return g
    tf, tl = t[sel[0]], t[sel[-1]]
    for i in sel:
        tn = (bins - 1) * (t[i] - tf) / (tl - tf) if tl > tf else 0.0
        v = 1.0 if p[i] > 0 else -1.0
        xi, yi = float(x[i]), float(y[i])
        if not (math.isfinite(xi) and math.isfinite(yi)):
            continue
        for xc in (math.trunc(xi), math.trunc(xi) + 1):
            for yc in (math.trunc(yi), math.trunc(yi) + 1):
                for bc in (math.trunc(tn), math.trunc(tn) + 1):
                    if 0 <= xc < w and 0 <= yc < h and 0 <= bc < bins:
                        g[bc, yc, xc] += v * (1 - abs(xc - xi)) * (1 - abs(yc - yi)) * (1 - abs(bc - tn))
    nz = g != 0
    if nz.sum() > 1:
        vals = g[nz]
        s = vals.std(ddof=1)
        g[nz] = (vals - vals.mean()) / s if s > 0 else vals - vals.mean()
    else:
        g[nz] = 0.0
    return g


@pytest.mark.parametrize("bins,h,w,seed", [(15, 6, 11, 0), (5, 7, 9, 1), (1, 4, 5, 2)])
def test_python_grid_matches_an_independent_loop(bins, h, w, seed):
    rng = np.random.default_rng(seed)
    n, t0 = 500, 1_000_000
    x = rng.uniform(-2.5, w + 0.5, n).astype(np.float32)  # some outside, some in (-2, 0)
    y = rng.uniform(-2.5, h + 0.5, n).astype(np.float32)
    t = np.sort(rng.integers(t0 - 5_000, t0 + WIN + 5_000, n)).astype(np.int64)  # some outside the window
    p = rng.integers(0, 2, n).astype(np.uint8)  # DSEC's 0 / 1
    ref = reference_grid(x.astype(np.float64), y.astype(np.float64), t, p, t0, t0 + WIN, bins, h, w)
    got = official_voxel.voxel_grid(x, y, t, p, t0, t0 + WIN, bins, h, w)
    assert got.dtype == np.float32 and got.shape == (bins, h, w)
    assert np.count_nonzero(ref) >= min(20, ref.size)
    np.testing.assert_allclose(got, ref, atol=2e-5, rtol=1e-5)


def test_hand_computed_cases():
    acc = official_voxel.accumulate
    # Time by the first and last event: 20 ms and 21 ms in a 50 ms window -> bins 0 and 2 (B=3).
    g = acc([1.0, 2.0], [0.0, 1.0], [20_000, 21_000], [1, 0], 0, WIN, 3, 2, 3)
    assert g[0, 0, 1] == 1.0 and g[2, 1, 2] == -1.0 and np.count_nonzero(g) == 2
    # The TES grid puts the same events by the window's bounds: both near bin 1.
    assert np.count_nonzero(voxel.accumulate([1.0, 2.0], [0.0, 1.0], [20_000, 21_000], [1, 0], 0, WIN, 3, 2, 3)[2]) == 0
    # Truncation: x = -0.5 has corners 0 (weight 0.5) and 1 (weight -0.5), their quirk.
    g = acc([-0.5, 1.0], [0.0, 1.0], [0, 10], [1, 1], 0, 100, 2, 2, 2)
    assert g[0, 0, 0] == 0.5 and g[0, 0, 1] == -0.5 and g[1, 1, 1] == 1.0
    # One event: bin 0 (their 0 / 0 drops it); four cells at fractional coordinates.
    g = acc([1.5], [0.25], [30_000], [0], 0, WIN, 15, 3, 4)
    np.testing.assert_array_equal(g[0, :2, 1:3], [[-0.375, -0.375], [-0.125, -0.125]])
    assert np.count_nonzero(g) == 4
    # One event on a pixel centre: one non-zero cell, minus its own mean -> all zeros.
    assert not official_voxel.voxel_grid([1.0], [2.0], [30_000], [1], 0, WIN, 15, 3, 4).any()
    assert not official_voxel.voxel_grid([], [], [], [], 0, WIN, 15, 3, 4).any()
    with pytest.raises(ValueError):
        official_voxel.voxel_grid([1.0], [1.0], [0], [1], 5, 5, 15, 3, 4)


# ---------------------------------------------------------------- Rust against Python

H, W = 12, 20


def camera_events(rng, windows, single, empty):
    """Raw DSEC events (x, y u16; t u32 relative to t_offset; p 0/1) over the windows ending at
    `windows`: ~300 per window, exactly one in window `single`, none in window `empty`."""
    xs, ys, ts, ps = [], [], [], []
    for k, end in enumerate(windows):
        n = 1 if k == single else 0 if k == empty else 300
        t = np.sort(rng.integers(end - WIN, end, n)) if n > 1 else np.array([end - 17_321] * n)
        xs.append(rng.integers(0, W, n))
        ys.append(rng.integers(0, H, n))
        ts.append(t)
        ps.append(rng.integers(0, 2, n))
    cat = lambda a, dt: np.concatenate(a).astype(dt)  # noqa: E731
    return dict(x=cat(xs, np.uint16), y=cat(ys, np.uint16), t=cat(ts, np.uint32), p=cat(ps, np.uint8))


def rectify_map(rng, shift):
    """A rectify map [H, W, 2] with fractional values, some columns mapped below 0 (into (-2, 0),
    where truncation and floor differ) and some past the frame."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    mx = xx * 1.07 - 1.6 + shift + rng.uniform(-0.3, 0.3, (H, W))
    my = yy * 0.95 - 0.8 + rng.uniform(-0.3, 0.3, (H, W))
    return np.stack([mx, my], axis=-1).astype(np.float32)


def test_rust_grid_equals_python_on_dsec_folders(tmp_path):
    rng = np.random.default_rng(11)
    # Windows ending every 50 ms from 60 ms after t_offset, as DSEC's image timestamps do.
    ends_rel = [60_000 + WIN * k for k in range(6)]
    cams = {"left": camera_events(rng, ends_rel, single=2, empty=4),
            "right": camera_events(rng, ends_rel, single=4, empty=None)}
    maps = {"left": rectify_map(rng, 0.0), "right": rectify_map(rng, -0.45)}
    gt = [(T_OFFSET + e, np.zeros((H, W), np.uint16)) for e in ends_rel]
    seq = write_dsec_folder(tmp_path / "seq", cams, maps, ends_rel[-1] + WIN, T_OFFSET, gt=gt)
    out = tmp_path / "vox.safetensors"
    r = tes("voxelize", "--events", seq, "--bins", 15, "--representation", "dsec-official", "--out", out, check=True)
    got = load_file(str(out))
    assert list(got["t_us"]) == [e + T_OFFSET for e, _ in zip(ends_rel, gt)]
    assert got["voxel_left"].shape == (6, 15, H, W) and got["voxel_left"].dtype == np.float32
    worst = 0
    for side in ("left", "right"):
        ev, m = cams[side], maps[side]
        xr, yr = official_voxel.rectify(ev["x"], ev["y"], m)
        t_abs = ev["t"].astype(np.int64) + T_OFFSET
        for k, end in enumerate(got["t_us"]):
            want = official_voxel.voxel_grid(xr, yr, t_abs, ev["p"], int(end) - WIN, int(end), 15, H, W)
            have = got[f"voxel_{side}"][k]
            worst = max(worst, int(np.count_nonzero(have.view(np.uint32) != want.view(np.uint32))))
            if (side, k) in (("left", 2), ("right", 4)):  # the single-event windows: bin 0 only
                assert np.count_nonzero(have[1:]) == 0 and np.count_nonzero(have[0]) > 0
            if (side, k) == ("left", 4):
                assert not have.any()
    assert worst == 0, f"{worst} cells differ in bits"
    assert "1 empty left" in r.stderr, r.stderr
    # The TES representation of the same folder differs (window bounds, floor corners).
    out2 = tmp_path / "vox-tes.npy"
    tes("voxelize", "--events", seq, "--bins", 15, "--out", out2, check=True)
    tes_grids = np.load(out2)
    assert tes_grids.shape == (6, 2, 15, H, W)
    assert not np.array_equal(tes_grids[:, 0], got["voxel_left"])
    ev = cams["left"]
    xr, yr = official_voxel.rectify(ev["x"], ev["y"], maps["left"])
    t_abs = ev["t"].astype(np.int64) + T_OFFSET
    e0 = int(got["t_us"][0])
    np.testing.assert_allclose(tes_grids[0, 0], voxel.voxel_grid(xr, yr, t_abs, ev["p"], e0 - WIN, e0, 15, H, W),
                               atol=1e-6)
