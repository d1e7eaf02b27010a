"""DSEC sequence folders (docs/contract.md "Sequence folders"), numpy + h5py + hdf5plugin.

Mirrors ``tes_events::dsec`` (Rust): same windows, same rectification, same drops and errors.

    seq = DsecSequence(root)              # windows end at disparity/timestamps.txt (or test csv)
    w = seq[i]                            # dict: t0, t1, left, right (dicts x, y, t, p), gt, file_index
    e = seq.voxel(i, bins=15)             # (left, right) normalised voxel grids [15, H, W]

The frame size is the rectify map's (``rectify_map.h5`` ``[H, W, 2]``; DSEC: 480 x 640); without
rectification it is ``height`` x ``width`` (default 480 x 640).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import REPRESENTATIONS

HEIGHT, WIDTH = 480, 640  # DSEC's frame


def _h5():
    import h5py
    import hdf5plugin  # noqa: F401  registers the Blosc filter (32001) with h5py

    return h5py


def read_test_csv(path) -> np.ndarray:
    """Rows (timestamp_us, file_index) int64 [N, 2] of a DSEC test csv (``#`` lines skipped)."""
    rows = []
    for i, line in enumerate(Path(path).read_text().splitlines()):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = [s.strip() for s in line.split(",")]
        if len(parts) != 2:
            raise ValueError(f"{path}: line {i + 1}: expected `timestamp_us, file_index`")
        rows.append((int(parts[0]), int(parts[1])))
    return np.asarray(rows, dtype=np.int64).reshape(-1, 2)


def read_disparity_png(path) -> np.ndarray:
    """float32 disparity (px) of a DSEC uint16 PNG; 0 (invalid) becomes NaN."""
    from PIL import Image

    with Image.open(path) as im:
        a = np.array(im)
    if a.dtype != np.uint16 and a.dtype != np.int32:
        raise ValueError(f"{path}: expected a 16-bit PNG, got {a.dtype}")
    a = a.astype(np.float32)
    return np.where(a == 0, np.nan, a / 256.0).astype(np.float32)


def write_disparity_png(path, disparity: np.ndarray) -> None:
    """Write round(d * 256) as uint16 (NaN and d <= 0 become 0), atomically."""
    from PIL import Image

    d = np.asarray(disparity, dtype=np.float64)
    v = np.where(np.isfinite(d) & (d > 0), np.minimum(np.round(d * 256.0), 65535), 0).astype(np.uint16)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    Image.fromarray(v).save(tmp, format="PNG")
    tmp.replace(path)


def rectify_map_size(path) -> tuple[int, int]:
    """(H, W) of a ``rectify_map.h5`` (``rectify_map`` ``[H, W, 2]``), without reading the map."""
    h5py = _h5()
    with h5py.File(path, "r") as f:
        if "rectify_map" not in f:
            raise KeyError(f"{path}: missing dataset `rectify_map`")
        shape = f["rectify_map"].shape
    if len(shape) != 3 or shape[2] != 2 or shape[0] < 1 or shape[1] < 1:
        raise ValueError(f"{path}: rectify_map has shape {shape}, expected (H, W, 2)")
    return int(shape[0]), int(shape[1])


class DsecCamera:
    """One camera's events.h5 (and rectify map), sliced by ms_to_idx. The frame is the rectify
    map's size; ``height`` / ``width``, when given, must match it (without a map they are the
    frame, default 480 x 640)."""

    def __init__(self, events_h5, rectify_map_h5=None, height: int | None = None, width: int | None = None):
        h5py = _h5()
        self.path = Path(events_h5)
        if rectify_map_h5 is not None:
            mh, mw = rectify_map_size(rectify_map_h5)
            if (height is not None and height != mh) or (width is not None and width != mw):
                raise ValueError(f"{rectify_map_h5}: rectify_map has shape ({mh}, {mw}, 2), expected ({height}, {width}, 2)")
            height, width = mh, mw
        self.height = HEIGHT if height is None else int(height)
        self.width = WIDTH if width is None else int(width)
        self.file = h5py.File(self.path, "r")
        for k in ("events/x", "events/y", "events/t", "events/p", "ms_to_idx", "t_offset"):
            if k not in self.file:
                raise KeyError(f"{self.path}: missing dataset `{k}`")
        ev = self.file["events"]
        lens = [ev[k].shape[0] for k in "xytp"]
        if len(set(lens)) != 1:
            raise ValueError(f"{self.path}: events/x, y, t, p of different lengths {lens}")
        self.n = lens[0]
        self.ms_to_idx = np.asarray(self.file["ms_to_idx"][()], dtype=np.int64)
        if np.any(np.diff(self.ms_to_idx) < 0) or np.any(self.ms_to_idx > self.n):
            raise ValueError(f"{self.path}: ms_to_idx is not a non-decreasing index into the events")
        self.t_offset = int(np.asarray(self.file["t_offset"][()]).reshape(-1)[0])
        self.rectify_map = None
        if rectify_map_h5 is not None:
            with h5py.File(rectify_map_h5, "r") as f:
                self.rectify_map = np.asarray(f["rectify_map"][()], dtype=np.float32)

    def time_range(self):
        if self.n == 0:
            return None
        t = self.file["events/t"]
        return int(t[0]) + self.t_offset, int(t[self.n - 1]) + self.t_offset

    def window(self, t0: int, t1: int):
        """Events with t + t_offset in [t0, t1): dict x, y (float32, rectified), t (int64 us),
        p (int8 -1/+1), and ``dropped`` (raw coordinates outside the sensor)."""
        empty = dict(x=np.zeros(0, np.float32), y=np.zeros(0, np.float32), t=np.zeros(0, np.int64),
                     p=np.zeros(0, np.int8), dropped=0)
        r0, r1 = t0 - self.t_offset, t1 - self.t_offset
        if r1 <= 0 or self.n == 0 or t1 <= t0:
            return empty
        lo_ms, hi_ms = max(r0, 0) // 1000, -((-r1) // 1000)
        lo = int(self.ms_to_idx[lo_ms]) if lo_ms < len(self.ms_to_idx) else self.n
        hi = int(self.ms_to_idx[hi_ms]) if hi_ms < len(self.ms_to_idx) else self.n
        if hi <= lo:
            return empty
        ev = self.file["events"]
        t = np.asarray(ev["t"][lo:hi], dtype=np.int64)
        back = np.nonzero(np.diff(t) < 0)[0]
        if len(back):
            i = int(back[0])
            raise ValueError(f"{self.path}: timestamps go backwards at event {lo + i + 1}")
        a, b = np.searchsorted(t, r0, "left"), np.searchsorted(t, r1, "left")
        if a == b:
            return empty
        x = np.asarray(ev["x"][lo + a:lo + b], dtype=np.int64)
        y = np.asarray(ev["y"][lo + a:lo + b], dtype=np.int64)
        p = np.asarray(ev["p"][lo + a:lo + b])
        if np.any((p != 0) & (p != 1)):
            raise ValueError(f"{self.path}: events/p must be 0 or 1")
        t = t[a:b] + self.t_offset
        inside = (x < self.width) & (y < self.height) & (x >= 0) & (y >= 0)
        x, y, t, p = x[inside], y[inside], t[inside], p[inside]
        if self.rectify_map is not None:
            xy = self.rectify_map[y, x]
            xr, yr = xy[:, 0], xy[:, 1]
        else:
            xr, yr = x.astype(np.float32), y.astype(np.float32)
        fin = np.isfinite(xr) & np.isfinite(yr)
        dropped = int((~inside).sum() + (~fin).sum())
        return dict(x=xr[fin].astype(np.float32), y=yr[fin].astype(np.float32), t=t[fin],
                    p=np.where(p[fin] > 0, 1, -1).astype(np.int8), dropped=dropped)


class DsecSequence:
    """A DSEC sequence folder: windows [t1 - window_us, t1) at each disparity timestamp, or at
    each test csv row (``test_csv``, default ``SEQ/test_timestamps.csv`` if present), or, with
    neither, back-to-back windows over the time both cameras have events. The frame is the
    left rectify map's size (both maps must agree); ``height`` / ``width`` as in DsecCamera."""

    def __init__(self, root, window_us: int = 50_000, test_csv=None, rectify: bool = True,
                 height: int | None = None, width: int | None = None):
        self.root = Path(root)
        self.window_us = int(window_us)
        cams = []
        for side in ("left", "right"):
            d = self.root / "events" / side
            if not (d / "events.h5").is_file():
                raise FileNotFoundError(f"{self.root}: missing events/{side}/events.h5")
            rect = d / "rectify_map.h5"
            if rectify and not rect.is_file():
                raise FileNotFoundError(f"{self.root}: missing events/{side}/rectify_map.h5")
            cams.append(DsecCamera(d / "events.h5", rect if rectify else None, height, width))
        self.left, self.right = cams
        self.height, self.width = self.left.height, self.left.width
        if (self.right.height, self.right.width) != (self.height, self.width):
            raise ValueError(f"{self.root}: the left rectify map is {self.height}x{self.width}, "
                             f"the right one {self.right.height}x{self.right.width}")
        if test_csv is None and (self.root / "test_timestamps.csv").is_file():
            test_csv = self.root / "test_timestamps.csv"
        self.gt_pngs = []
        self.file_index = None
        ts_path = self.root / "disparity" / "timestamps.txt"
        if test_csv is not None:
            rows = read_test_csv(test_csv)
            self.t_end = rows[:, 0]
            self.file_index = rows[:, 1]
        elif ts_path.is_file():
            self.t_end = np.loadtxt(ts_path, dtype=np.int64, comments="#", ndmin=1)
            self.gt_pngs = sorted((self.root / "disparity" / "event").glob("*.png"))
            if len(self.gt_pngs) != len(self.t_end):
                raise ValueError(f"{ts_path}: {len(self.t_end)} timestamps but {len(self.gt_pngs)} PNGs")
        else:
            rl, rr = self.left.time_range(), self.right.time_range()
            if rl is None or rr is None or max(rl[0], rr[0]) > min(rl[1], rr[1]):
                self.t_end = np.zeros(0, np.int64)
            else:
                first, last = max(rl[0], rr[0]), min(rl[1], rr[1])
                k = (last - first) // self.window_us + 1
                self.t_end = first + self.window_us * np.arange(1, k + 1, dtype=np.int64)
        if np.any(np.diff(self.t_end) <= 0):
            raise ValueError(f"{self.root}: target timestamps must increase")

    def __len__(self) -> int:
        return len(self.t_end)

    def __getitem__(self, i: int) -> dict:
        t1 = int(self.t_end[i])
        t0 = t1 - self.window_us
        gt = read_disparity_png(self.gt_pngs[i]) if self.gt_pngs else None
        return dict(t0=t0, t1=t1, left=self.left.window(t0, t1), right=self.right.window(t0, t1), gt=gt,
                    file_index=None if self.file_index is None else int(self.file_index[i]))

    def voxel(self, i: int, bins: int = 15, representation: str = "tes"):
        """(left, right) grids of window i in ``representation`` (``tes`` or ``dsec-official``)."""
        grid = REPRESENTATIONS[representation]
        w = self[i]
        return tuple(grid(e["x"], e["y"], e["t"], e["p"], w["t0"], w["t1"], bins, self.height, self.width)
                     for e in (w["left"], w["right"]))
