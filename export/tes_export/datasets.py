"""Torch datasets of 4-frame clips (paper supplement: "4 sequential event voxel pairs into one
clip") on top of the ``data`` readers: DSEC, MVSEC and the synthetic generator's folders.

A *frame* is one window ``[t1 - 50 ms, t1)``: the left and right voxel grids, the left ground-truth
disparity (0 = none), the events of the window (for the contrast loss) and, for synthetic
sequences, the ground-truth stereoscopic flow. A clip is ``clip_len`` consecutive frames of one
sequence; the loss is taken on its last frame.

Every sample is cropped or zero-padded to the network's size (``size``): random crops in training
(offsets multiples of 4 so the 1/4-resolution flow stays aligned), the top-left corner otherwise.
Padding is zeros at the bottom and right, with no ground truth there.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .data import dsec as dsec_data
from .data import mvsec as mvsec_data
from .data.voxel import voxel_grid
from .losses import EventBatch

CLIP_LEN = 4


class DatasetError(Exception):
    """A dataset folder is missing or does not have the documented layout."""


# --------------------------------------------------------------------------------------------
# Frame sources: one sequence each, frame(i) -> dict of numpy arrays
# --------------------------------------------------------------------------------------------


def _events_array(ev: dict, t0: int, t1: int) -> np.ndarray:
    """[M, 4] float32 (x, y, t normalised to [0, 1) over the window, p -1/+1)."""
    t = (np.asarray(ev["t"], np.float64) - t0) / float(t1 - t0)
    return np.stack([ev["x"].astype(np.float32), ev["y"].astype(np.float32), t.astype(np.float32),
                     ev["p"].astype(np.float32)], axis=1).reshape(-1, 4)


class SyntheticSequence:
    """A folder written by ``python -m tes_export synth`` (DSEC layout + synthetic/ground_truth.h5).

    Disparity and stereoscopic flow come from ground_truth.h5 (exact, not the PNG's 1/256 steps).
    """

    def __init__(self, root, bins: int, cache: bool = True):
        import h5py

        self.root = Path(root)
        gt_path = self.root / "synthetic" / "ground_truth.h5"
        if not gt_path.is_file():
            raise DatasetError(f"{self.root}: missing synthetic/ground_truth.h5 (not a synthetic sequence)")
        with h5py.File(gt_path, "r") as f:
            self.disparity = np.asarray(f["disparity"][()], np.float32)
            self.stereo_flow = np.asarray(f["stereo_flow"][()], np.float32)
            self.height, self.width = int(f.attrs["height"]), int(f.attrs["width"])
            window_us = int(f.attrs["window_us"])
        # The synthetic pair is rendered rectified (identity map), so the raw events are used.
        self.seq = dsec_data.DsecSequence(self.root, window_us=window_us, rectify=False)
        if len(self.seq) != len(self.disparity):
            raise DatasetError(f"{self.root}: {len(self.seq)} timestamps but {len(self.disparity)} GT frames")
        self.bins = bins
        self._cache = {} if cache else None

    def __len__(self) -> int:
        return len(self.disparity)

    def frame(self, i: int) -> dict:
        if self._cache is not None and i in self._cache:
            return self._cache[i]
        w = self.seq[i]
        out = {
            "voxel_left": voxel_grid(*(w["left"][k] for k in "xytp"), w["t0"], w["t1"], self.bins, self.height, self.width),
            "voxel_right": voxel_grid(*(w["right"][k] for k in "xytp"), w["t0"], w["t1"], self.bins, self.height, self.width),
            "disparity": self.disparity[i],
            "events_left": _events_array(w["left"], w["t0"], w["t1"]),
            "events_right": _events_array(w["right"], w["t0"], w["t1"]),
            "stereo_flow": self.stereo_flow[i],
        }
        if self._cache is not None:
            self._cache[i] = out
        return out


class _RecordedFrames:
    """Frames of a recorded sequence (``self.seq[i]``: left/right events, window, ground truth)
    as training samples: voxel grids of ``self.bins`` bins at ``self.height x self.width``."""

    def __len__(self) -> int:
        return len(self.seq)

    def frame(self, i: int) -> dict:
        w = self.seq[i]
        vl, vr = (voxel_grid(*(w[s][k] for k in "xytp"), w["t0"], w["t1"], self.bins, self.height, self.width)
                  for s in ("left", "right"))
        return {"voxel_left": vl, "voxel_right": vr, "disparity": np.nan_to_num(w["gt"], nan=0.0),
                "events_left": _events_array(w["left"], w["t0"], w["t1"]),
                "events_right": _events_array(w["right"], w["t0"], w["t1"])}


class DsecFrames(_RecordedFrames):
    """A DSEC training sequence folder (disparity at 10 Hz; GT NaN -> 0)."""

    def __init__(self, root, bins: int):
        self.root = Path(root)
        try:
            self.seq = dsec_data.DsecSequence(self.root)
        except (FileNotFoundError, KeyError, ValueError) as e:
            raise DatasetError(str(e)) from e
        if not self.seq.gt_pngs:
            raise DatasetError(f"{self.root}: no disparity/event/*.png ground truth (test sequence?)")
        self.bins = bins
        self.height, self.width = self.seq.height, self.seq.width  # the rectify map's frame


class MvsecFrames(_RecordedFrames):
    """One MVSEC indoor_flying sequence (``*_data.hdf5`` + ``*_gt.hdf5``), frames of docs/spec.md section 6."""

    def __init__(self, data, gt, bins: int, frames):
        try:
            self.seq = mvsec_data.MvsecSequence(data, gt, frames=frames)
        except (KeyError, ValueError, OSError) as e:
            raise DatasetError(f"{data}: {e}") from e
        self.bins = bins
        self.height, self.width = mvsec_data.HEIGHT, mvsec_data.WIDTH


def _sequence_dirs(root: Path, marker: str) -> list[Path]:
    """``root`` itself if it holds ``marker``, else its sub-folders (one level, then two) that do."""
    if (root / marker).exists():
        return [root]
    for depth in ("*", "*/*"):
        found = sorted({q for q in root.glob(depth) if (q / marker).exists()})
        if found:
            return found
    return []


def open_sources(kind: str, root, bins: int, split: str = "train", mvsec_split: int = 1) -> list:
    """The frame sources of a dataset folder. ``kind``: synthetic, dsec or mvsec."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such folder")
    if kind == "synthetic":
        dirs = _sequence_dirs(root, "synthetic/ground_truth.h5")
        if not dirs:
            raise DatasetError(f"{root}: no synthetic sequences (SEQ/synthetic/ground_truth.h5)")
        return [SyntheticSequence(d, bins) for d in dirs]
    if kind == "dsec":
        dirs = _sequence_dirs(root, "events/left/events.h5")
        dirs = [d for d in dirs if (d / "disparity" / "timestamps.txt").is_file()]
        if not dirs:
            raise DatasetError(f"{root}: no DSEC sequences with disparity ground truth")
        return [DsecFrames(d, bins) for d in dirs]
    if kind == "mvsec":
        if mvsec_split not in mvsec_data.SPLITS:
            raise DatasetError(f"MVSEC split {mvsec_split}: expected one of {sorted(mvsec_data.SPLITS)}")
        out = []
        for k in mvsec_data.SPLITS[mvsec_split][split]:
            data = root / f"indoor_flying{k}_data.hdf5"
            gt = root / f"indoor_flying{k}_gt.hdf5"
            if not data.is_file():
                raise DatasetError(f"{root}: missing {data.name}")
            out.append(MvsecFrames(data, gt if gt.is_file() else data, bins, mvsec_data.FRAMES[k][split]))
        return out
    raise DatasetError(f"unknown dataset {kind!r}: expected synthetic, dsec or mvsec")


# --------------------------------------------------------------------------------------------
# Clips
# --------------------------------------------------------------------------------------------


class ClipDataset(torch.utils.data.Dataset):
    """Clips of ``clip_len`` consecutive frames, cropped/padded to ``size`` = (H, W).

    Item: ``voxel_left``/``voxel_right`` [T,B,H,W], ``disparity`` [T,H,W] (0 = none), ``events_left``/
    ``events_right`` [M,4] of the last frame (x, y shifted by the crop), ``stereo_flow`` [4,H/4,W/4]
    of the last frame and ``flow_valid`` [H/4,W/4] (synthetic only), ``index``.
    ``stride``: frames between the first frames of two clips. ``train``: random crops, seeded by
    ``(seed, epoch, index)`` so a resumed run sees the same crops. ``polarity_flip`` (training
    only): with probability 1/2, from the same seed, the clip's polarities are negated (voxel
    grids and event polarities; the normalised grid of negated events is the negated grid).
    """

    def __init__(self, sources: list, size: tuple[int, int], clip_len: int = CLIP_LEN, stride: int = 1,
                 train: bool = True, seed: int = 0, max_events: int = 100_000, polarity_flip: bool = False):
        if clip_len < 1:
            raise DatasetError("clip length must be at least 1")
        h, w = size
        if h % 4 or w % 4:
            raise DatasetError(f"size {h}x{w}: must be multiples of 4")
        self.sources, self.size, self.clip_len = sources, (h, w), clip_len
        self.train, self.seed, self.max_events, self.epoch = train, seed, max_events, 0
        self.polarity_flip = bool(polarity_flip and train)
        self.items = [(s, i) for s, src in enumerate(sources) for i in range(0, len(src) - clip_len + 1, stride)]
        if not self.items:
            raise DatasetError(f"no clip of {clip_len} frames in {len(sources)} sequence(s)")

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def _offset(self, idx: int, src_h: int, src_w: int) -> tuple[int, int]:
        h, w = self.size
        if not self.train:
            return 0, 0
        rng = np.random.default_rng([self.seed, self.epoch, idx])
        oy = int(rng.integers(0, (src_h - h) // 4 + 1)) * 4 if src_h > h else 0
        ox = int(rng.integers(0, (src_w - w) // 4 + 1)) * 4 if src_w > w else 0
        return oy, ox

    def _flipped(self, idx: int) -> bool:
        # Its own stream, so turning the flip on leaves the crops as they were.
        return self.polarity_flip and bool(np.random.default_rng([self.seed, self.epoch, idx, 1]).random() < 0.5)

    def _crop(self, a: np.ndarray, oy: int, ox: int, h: int, w: int) -> np.ndarray:
        """Crop the last two axes at (oy, ox) to h x w, zero-padding bottom/right."""
        out = np.zeros(a.shape[:-2] + (h, w), dtype=np.float32)
        part = a[..., oy:oy + h, ox:ox + w]
        out[..., : part.shape[-2], : part.shape[-1]] = part
        return out

    def _events(self, ev: np.ndarray, oy: int, ox: int, idx: int) -> np.ndarray:
        h, w = self.size
        ev = ev.copy()
        ev[:, 0] -= ox
        ev[:, 1] -= oy
        keep = (ev[:, 0] >= 0) & (ev[:, 0] <= w - 1) & (ev[:, 1] >= 0) & (ev[:, 1] <= h - 1)
        ev = ev[keep]
        if len(ev) > self.max_events:  # a fixed random subset keeps the contrast loss affordable
            rng = np.random.default_rng([self.seed, idx, len(ev)])
            ev = ev[np.sort(rng.choice(len(ev), self.max_events, replace=False))]
        return ev

    def __getitem__(self, idx: int) -> dict:
        s, first = self.items[idx]
        src = self.sources[s]
        frames = [src.frame(first + k) for k in range(self.clip_len)]
        h, w = self.size
        oy, ox = self._offset(idx, src.height, src.width)
        item = {
            "voxel_left": torch.from_numpy(np.stack([self._crop(f["voxel_left"], oy, ox, h, w) for f in frames])),
            "voxel_right": torch.from_numpy(np.stack([self._crop(f["voxel_right"], oy, ox, h, w) for f in frames])),
            "disparity": torch.from_numpy(np.stack([self._crop(f["disparity"], oy, ox, h, w) for f in frames])),
            "events_left": torch.from_numpy(self._events(frames[-1]["events_left"], oy, ox, idx)),
            "events_right": torch.from_numpy(self._events(frames[-1]["events_right"], oy, ox, idx)),
            "index": idx,
        }
        if self._flipped(idx):
            for k in ("voxel_left", "voxel_right"):
                item[k] = -item[k]
            for k in ("events_left", "events_right"):
                item[k][:, 3] = -item[k][:, 3]
        if "stereo_flow" in frames[-1]:
            sf = frames[-1]["stereo_flow"]
            item["stereo_flow"] = torch.from_numpy(self._crop(sf, oy // 4, ox // 4, h // 4, w // 4))
            valid = np.ones(sf.shape[-2:], np.float32)
            item["flow_valid"] = torch.from_numpy(self._crop(valid, oy // 4, ox // 4, h // 4, w // 4)) > 0
        return item


def _pad_events(evs: list[torch.Tensor]) -> EventBatch:
    m = max(1, max(len(e) for e in evs))
    xytp = torch.zeros(len(evs), m, 4)
    mask = torch.zeros(len(evs), m, dtype=torch.bool)
    for i, e in enumerate(evs):
        xytp[i, : len(e)] = e
        mask[i, : len(e)] = True
    return EventBatch(xytp, mask)


def collate(items: list[dict]) -> dict:
    """Stack clips; events become padded :class:`EventBatch` es."""
    out = {k: torch.stack([it[k] for it in items]) for k in ("voxel_left", "voxel_right", "disparity")}
    out["events_left"] = _pad_events([it["events_left"] for it in items])
    out["events_right"] = _pad_events([it["events_right"] for it in items])
    out["index"] = torch.tensor([it["index"] for it in items])
    if all("stereo_flow" in it for it in items):
        out["stereo_flow"] = torch.stack([it["stereo_flow"] for it in items])
        out["flow_valid"] = torch.stack([it["flow_valid"] for it in items])
    return out
