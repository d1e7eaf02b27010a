"""The event voxel grid E_t (Zhu et al. 2019, as the paper uses it; docs/spec.md section 4).

Each event (x, y, t, p) of the window [t0, t1) adds p (-1/+1) with trilinear weights over
(bin, y, x) at t* = (B-1)(t - t0)/(t1 - t0); neighbours outside the grid receive nothing. The
non-zero cells are then normalised, (v - mean) / std, with the unbiased std (ddof = 1, torch's
``Tensor.std``, as the DSEC reference code uses); with one non-zero cell or std 0 only the mean
is subtracted. ``tes_events::voxel`` (Rust) computes the same grid to 1e-6.
"""

from __future__ import annotations

import numpy as np


def event_arrays(x, y, t, p, t0: int, t1: int, bins: int, height: int, width: int, min_bins: int):
    """The checks every grid makes first (both representations): at least ``min_bins`` bins, a
    non-empty frame and window, and x, y, t, p as 1-D arrays of one length (float32 coordinates,
    int64 times); returns them."""
    if bins < min_bins or height <= 0 or width <= 0:
        raise ValueError(f"voxel grid needs bins >= {min_bins} and a non-empty frame, got {bins}x{height}x{width}")
    if t1 <= t0:
        raise ValueError(f"empty window [{t0}, {t1})")
    x = np.asarray(x, dtype=np.float32)
    y = np.asarray(y, dtype=np.float32)
    t = np.asarray(t, dtype=np.int64)
    p = np.asarray(p)
    if not (x.shape == y.shape == t.shape == p.shape) or x.ndim != 1:
        raise ValueError(f"events x, y, t, p of different shapes: {x.shape}, {y.shape}, {t.shape}, {p.shape}")
    return x, y, t, p


def accumulate(x, y, t, p, t0: int, t1: int, bins: int, height: int, width: int) -> np.ndarray:
    """Un-normalised voxel grid, float32 [bins, height, width].

    ``p`` may be -1/+1 or 0/1 (> 0 is ON). Events with t outside [t0, t1) and events with no
    neighbour inside the frame (or non-finite coordinates) are ignored.
    """
    x, y, t, p = event_arrays(x, y, t, p, t0, t1, bins, height, width, min_bins=2)
    keep = (t >= t0) & (t < t1) & (x > -1) & (x < width) & (y > -1) & (y < height)
    x, y, t = x[keep], y[keep], t[keep]
    pol = np.where(p[keep] > 0, 1.0, -1.0).astype(np.float32)
    # Same arithmetic as the Rust kernel: t* in float64, then float32 like the coordinates.
    tn = ((t - t0).astype(np.float64) * ((bins - 1) / (t1 - t0))).astype(np.float32)
    b0 = np.minimum(tn.astype(np.int64), bins - 2)
    ft = tn - b0.astype(np.float32)
    xf, yf = np.floor(x), np.floor(y)
    fx, fy = x - xf, y - yf
    x0, y0 = xf.astype(np.int64), yf.astype(np.int64)
    one = np.float32(1.0)
    wt = (pol * (one - ft), pol * ft)
    n = bins * height * width
    # Per event its 8 corners (distinct cells), events in order, out-of-frame corners sent to a
    # spare cell, so each cell receives its float32 weights in the Rust kernel's event order.
    idx = np.empty((len(x), 8), dtype=np.int64)
    wts = np.empty((len(x), 8), dtype=np.float32)
    k = 0
    for dy, wy in ((0, one - fy), (1, fy)):
        yy = y0 + dy
        for dx, wx in ((0, one - fx), (1, fx)):
            xx = x0 + dx
            inside = (yy >= 0) & (yy < height) & (xx >= 0) & (xx < width)
            ww = wy * wx
            for db in (0, 1):
                idx[:, k] = np.where(inside, ((b0 + db) * height + yy) * width + xx, n)
                wts[:, k] = ww * wt[db]
                k += 1
    # np.add.at is unbuffered and adds in index order: the Rust kernel's float32 sequence.
    acc = np.zeros(n + 1, dtype=np.float32)
    np.add.at(acc, idx.ravel(), wts.ravel())
    acc = acc[:n]
    return acc.reshape(bins, height, width)


def normalise(grid: np.ndarray) -> np.ndarray:
    """(v - mean) / std over the non-zero cells (unbiased std), float32.

    Computed as the Rust kernel does, for identical bits: sequential sums (np.cumsum) over the
    cells in [bins, height, width] order, std = sqrt((ss - s * mean) / (n - 1)), then
    (v - mean) * (1 / std)."""
    g = np.asarray(grid, dtype=np.float64)
    nz = g != 0
    vals = g[nz]
    k = len(vals)
    out = np.zeros_like(g)
    if k > 0:
        s = float(np.cumsum(vals)[-1])
        ss = float(np.cumsum(vals * vals)[-1])
        mean = s / k
        var = max((ss - s * mean) / (k - 1), 0.0) if k > 1 else 0.0
        std = var ** 0.5
        inv = 1.0 / std if std > 0 else 1.0
        out[nz] = (vals - mean) * inv
    return out.astype(np.float32)


def voxel_grid(x, y, t, p, t0: int, t1: int, bins: int, height: int, width: int) -> np.ndarray:
    """The normalised voxel grid E_t, float32 [bins, height, width]."""
    return normalise(accumulate(x, y, t, p, t0, t1, bins, height, width))


def pad(grid: np.ndarray, padded_height: int, padded_width: int) -> np.ndarray:
    """Zeros at the bottom and right up to the network's padded size (docs/spec.md section 5)."""
    b, h, w = grid.shape
    if padded_height < h or padded_width < w:
        raise ValueError(f"padded size {padded_height}x{padded_width} smaller than {h}x{w}")
    out = np.zeros((b, padded_height, padded_width), dtype=grid.dtype)
    out[:, :h, :w] = grid
    return out
