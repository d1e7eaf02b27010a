"""The voxel grid of the authors' released DSEC model (representation ``dsec-official``).

What their preprocessing computes for each 50 ms window ending at an image timestamp (events
rectified through ``rectify_map.h5`` to float coordinates), kept so their checkpoint sees the
input it was trained on:

- time normalised by the window's first and last *event* (not the window's bounds), in float32:
  ``t* = (B - 1) * f32(f32(t - t_first) / f32(t_last - t_first))``;
- corners by truncation toward zero (their integer cast), so a coordinate in (-2, 0) has the
  corners 0 and 1 (or -1 and 0) and may add a negative weight ``1 - |corner - x|``;
- each corner inside the grid adds ``((p * wx) * wy) * wt`` (float32, in that order);
- then the non-zero cells are normalised as for the TES grid (``voxel.normalise``).

A window with one event, or all its events at one timestamp, divides 0 by 0 in their code (every
event is lost); here every event gets ``t* = 0``. An empty window is all zeros. The Rust grid
(``tes_events::official_voxel``) adds the same float32 weights in the same order: the two agree
to the bit.
"""

from __future__ import annotations

import numpy as np

from .voxel import event_arrays, normalise

NAME = "dsec-official"
BINS = 15  # their configuration (in_ch)
WINDOW_US = 50_000  # their delta_t_ms


def accumulate(x, y, t, p, t0: int, t1: int, bins: int, height: int, width: int) -> np.ndarray:
    """Un-normalised grid, float32 [bins, height, width], of the events with t in [t0, t1).

    ``p`` may be -1/+1 or 0/1 (> 0 is ON). Events with no corner inside the grid (or non-finite
    coordinates) add nothing."""
    x, y, t, p = event_arrays(x, y, t, p, t0, t1, bins, height, width, min_bins=1)
    n_cells = bins * height * width
    grid = np.zeros(n_cells + 1, dtype=np.float32)  # the last cell takes the corners outside
    window = (t >= t0) & (t < t1)
    if not window.any():
        return grid[:n_cells].reshape(bins, height, width)
    tw = t[window]
    t_first, t_last = tw[0], tw[-1]  # of the window, in array order, as their code takes them
    keep = window & (x > -2) & (x < width) & (y > -2) & (y < height)
    x, y, t = x[keep], y[keep], t[keep]
    pol = np.where(p[keep] > 0, 1.0, -1.0).astype(np.float32)
    span = np.float32(t_last - t_first)
    if span > 0:
        tn = np.float32(bins - 1) * ((t - t_first).astype(np.float32) / span)
    else:
        tn = np.zeros(len(t), dtype=np.float32)  # their 0 / 0: bin 0 here
    x0, y0, b0 = np.trunc(x).astype(np.int64), np.trunc(y).astype(np.int64), np.trunc(tn).astype(np.int64)
    one = np.float32(1.0)
    idx = np.empty((len(x), 8), dtype=np.int64)
    wts = np.empty((len(x), 8), dtype=np.float32)
    k = 0
    # Corner order x, then y, then time (innermost), per event: the Rust grid's addition order.
    for dx in (0, 1):
        xc = x0 + dx
        wx = pol * (one - np.abs(xc.astype(np.float32) - x))
        for dy in (0, 1):
            yc = y0 + dy
            wxy = wx * (one - np.abs(yc.astype(np.float32) - y))
            for db in (0, 1):
                bc = b0 + db
                inside = (xc >= 0) & (xc < width) & (yc >= 0) & (yc < height) & (bc >= 0) & (bc < bins)
                idx[:, k] = np.where(inside, (bc * height + yc) * width + xc, n_cells)
                wts[:, k] = wxy * (one - np.abs(bc.astype(np.float32) - tn))
                k += 1
    np.add.at(grid, idx.ravel(), wts.ravel())  # unbuffered, in index order
    return grid[:n_cells].reshape(bins, height, width)


def voxel_grid(x, y, t, p, t0: int, t1: int, bins: int = BINS, height: int = 480, width: int = 640) -> np.ndarray:
    """The normalised ``dsec-official`` grid, float32 [bins, height, width]."""
    return normalise(accumulate(x, y, t, p, t0, t1, bins, height, width))


def rectify(x_raw, y_raw, rectify_map) -> tuple[np.ndarray, np.ndarray]:
    """Rectified float coordinates of raw integer pixels: ``rectify_map[y, x]`` ([H, W, 2])."""
    m = np.asarray(rectify_map, dtype=np.float32)
    xy = m[np.asarray(y_raw, dtype=np.int64), np.asarray(x_raw, dtype=np.int64)]
    return xy[:, 0], xy[:, 1]
