"""MVSEC hdf5 (docs/spec.md section 6), numpy + h5py. Mirrors ``tes_events::mvsec`` (Rust).

``davis/{left,right}/events`` Nx4 float64 [x, y, t (s), p]; depth ``davis/left/depth_image_rect``
(m, NaN invalid) with ``depth_image_rect_ts`` (s); disparity = 19.941772 / depth. Windows are
[t1 - 50 ms, t1) at each depth timestamp, times in integer microseconds round(t * 1e6).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .voxel import voxel_grid

HEIGHT, WIDTH = 260, 346
FOCAL_BASELINE = 19.941772

# (first, end) depth frames used, docs/spec.md section 6: indoor_flying 1-3, test / train ranges (end exclusive).
FRAMES = {
    1: {"test": (140, 1201), "train": (80, 1260)},
    2: {"test": (120, 1421), "train": (160, 1580)},
    3: {"test": (73, 1616), "train": (125, 1815)},
}
# Split 1: train 2, 3, test 1; split 3: train 1, 2, test 3.
SPLITS = {1: {"train": (2, 3), "test": (1,)}, 3: {"train": (1, 2), "test": (3,)}}


def seconds_to_us(t) -> np.ndarray:
    return np.round(np.asarray(t, dtype=np.float64) * 1e6).astype(np.int64)


def depth_to_disparity(depth) -> np.ndarray:
    """float32 disparity; NaN where depth is NaN or not > 0 (no ground truth)."""
    z = np.asarray(depth, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = FOCAL_BASELINE / z
    return np.where(np.isfinite(z) & (z > 0) & np.isfinite(d), d, np.nan).astype(np.float32)


class MvsecSequence:
    """Events of ``data`` (``*_data.hdf5``) with the depth of ``gt`` (``*_gt.hdf5``, may be the
    same file); ``frames=(start, end)`` restricts the depth frames."""

    def __init__(self, data, gt=None, window_us: int = 50_000, frames=None):
        import h5py

        self.data_path = Path(data)
        self.gt_path = Path(gt) if gt is not None else self.data_path
        self.window_us = int(window_us)
        self.f = h5py.File(self.data_path, "r")
        self.g = self.f if self.gt_path == self.data_path else h5py.File(self.gt_path, "r")
        self.events = {}
        for side in ("left", "right"):
            k = f"davis/{side}/events"
            if k not in self.f:
                raise KeyError(f"{self.data_path}: missing dataset `{k}`")
            ds = self.f[k]
            if ds.ndim != 2 or ds.shape[1] != 4:
                raise ValueError(f"{self.data_path}: `{k}` has shape {ds.shape}, expected (N, 4)")
            self.events[side] = ds
        for k in ("davis/left/depth_image_rect", "davis/left/depth_image_rect_ts"):
            if k not in self.g:
                raise KeyError(f"{self.gt_path}: missing dataset `{k}`")
        self.depth = self.g["davis/left/depth_image_rect"]
        ts = np.asarray(self.g["davis/left/depth_image_rect_ts"][()], dtype=np.float64)
        if self.depth.shape != (len(ts), HEIGHT, WIDTH):
            raise ValueError(f"{self.gt_path}: depth_image_rect has shape {self.depth.shape}")
        start, end = frames if frames is not None else (0, len(ts))
        if not 0 <= start <= end <= len(ts):
            raise ValueError(f"frames {start}..{end} outside the {len(ts)} depth frames")
        self.frames = np.arange(start, end)
        self.t_end = seconds_to_us(ts[start:end])
        if np.any(np.diff(self.t_end) <= 0):
            raise ValueError(f"{self.gt_path}: depth timestamps must increase")
        # Event times in us, read once (8 bytes per event) for the window search.
        self._t = {s: seconds_to_us(ds[:, 2]) for s, ds in self.events.items()}
        for s, t in self._t.items():
            back = np.nonzero(np.diff(t) < 0)[0]
            if len(back):
                raise ValueError(f"{self.data_path}: {s} timestamps go backwards at event {int(back[0]) + 1}")

    def __len__(self) -> int:
        return len(self.t_end)

    def _window(self, side: str, t0: int, t1: int) -> dict:
        t = self._t[side]
        a, b = np.searchsorted(t, t0, "left"), np.searchsorted(t, t1, "left")
        rows = np.asarray(self.events[side][a:b], dtype=np.float64).reshape(-1, 4)
        x, y = rows[:, 0], rows[:, 1]
        inside = (x >= 0) & (y >= 0) & (x < WIDTH) & (y < HEIGHT)
        r = rows[inside]
        return dict(x=r[:, 0].astype(np.float32), y=r[:, 1].astype(np.float32), t=t[a:b][inside],
                    p=np.where(r[:, 3] > 0, 1, -1).astype(np.int8), dropped=int((~inside).sum()))

    def __getitem__(self, i: int) -> dict:
        t1 = int(self.t_end[i])
        t0 = t1 - self.window_us
        gt = depth_to_disparity(self.depth[int(self.frames[i])])
        return dict(t0=t0, t1=t1, left=self._window("left", t0, t1), right=self._window("right", t0, t1), gt=gt,
                    frame=int(self.frames[i]))

    def voxel(self, i: int, bins: int = 5):
        w = self[i]
        return tuple(voxel_grid(e["x"], e["y"], e["t"], e["p"], w["t0"], w["t1"], bins, HEIGHT, WIDTH)
                     for e in (w["left"], w["right"]))
