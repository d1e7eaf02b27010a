"""Event recordings written in their real formats, shared by the tests of tes-events and `tes run`:

- DSEC sequence folders: `events/{left,right}/events.h5` with h5py + hdf5plugin Blosc-ZSTD (filter
  32001, as DSEC ships them; `ms_to_idx`, `t_offset`), `rectify_map.h5`, disparity PNGs with
  `disparity/timestamps.txt`, the test csv;
- MVSEC hdf5: `davis/{left,right}/events` Nx4 float64 `[x, y, t (s), p]`, depth
  `davis/left/depth_image_rect` with `_ts`, in one file or a `*_data` / `*_gt` pair;
- AEDAT4, hand-written per the format (magic, size-prefixed IOHeader flatbuffer with the DV XML
  description, then packets of size-prefixed `EVTS` EventPacket flatbuffers) with `flatbuffers`.
"""

from __future__ import annotations

import struct
from pathlib import Path

import flatbuffers
import h5py
import hdf5plugin
import numpy as np
from PIL import Image

BLOSC_ZSTD = hdf5plugin.Blosc(cname="zstd", clevel=5, shuffle=hdf5plugin.Blosc.SHUFFLE)


# ---------------------------------------------------------------- DSEC

def ms_to_idx(t, duration_us):
    """DSEC `ms_to_idx[m]`: index of the first event with t >= m ms."""
    return np.searchsorted(t.astype(np.int64), np.arange(0, duration_us // 1000 + 2) * 1000, "left").astype(np.uint64)


def write_events_h5(path, ev, duration_us, t_offset, drop=()):
    """One camera's events.h5: `ev` holds x, y, t (relative to t_offset), p; `drop` leaves
    datasets out (`ms_to_idx`, `t_offset`)."""
    with h5py.File(path, "w") as f:
        g = f.create_group("events")
        for k in "xytp":
            g.create_dataset(k, data=ev[k], chunks=True, **BLOSC_ZSTD)
        if "ms_to_idx" not in drop:
            f.create_dataset("ms_to_idx", data=ms_to_idx(ev["t"], duration_us), **BLOSC_ZSTD)
        if "t_offset" not in drop:
            f.create_dataset("t_offset", data=np.int64(t_offset))


def write_rectify_map(path, m):
    """`rectify_map.h5` with `rectify_map` [H, W, 2] float32 (rectified x, y of each raw pixel)."""
    with h5py.File(path, "w") as f:
        f.create_dataset("rectify_map", data=np.asarray(m, np.float32))


def write_dsec_folder(root: Path, cams: dict, maps: dict, duration_us: int, t_offset: int,
                      gt: list | None = None, test_rows: list | None = None) -> Path:
    """A DSEC sequence folder. `cams` / `maps` by side; `gt` a list of (timestamp_us, uint16
    [H, W] PNG values) for `disparity/`; `test_rows` (timestamp_us, file_index) for
    `test_timestamps.csv`."""
    for side in ("left", "right"):
        d = root / "events" / side
        d.mkdir(parents=True)
        write_events_h5(d / "events.h5", cams[side], duration_us, t_offset)
        write_rectify_map(d / "rectify_map.h5", maps[side])
    if gt is not None:
        disp_dir = root / "disparity" / "event"
        disp_dir.mkdir(parents=True)
        for i, (_, v) in enumerate(gt):
            Image.fromarray(np.asarray(v, np.uint16)).save(disp_dir / f"{2 * i:06d}.png")  # DSEC numbers by frame, step 2
        (root / "disparity" / "timestamps.txt").write_text("".join(f"{t}\n" for t, _ in gt))
    if test_rows is not None:
        write_test_csv(root / "test_timestamps.csv", test_rows)
    return root


def write_test_csv(path: Path, rows) -> Path:
    path.write_text("# timestamp_us, file_index\n" + "".join(f"{t}, {i}\n" for t, i in rows))
    return path


# ---------------------------------------------------------------- MVSEC

def write_mvsec(data_path, left, right, depth, ts, gt_path=None, drop=()):
    """MVSEC events (`left`, `right` [N, 4] float64 x, y, t (s), p) in `data_path`, depth [T, H, W]
    (m, NaN invalid) and `ts` [T] (s) in `gt_path` (default: the same file); `drop` leaves
    datasets out by name."""
    gt_path = data_path if gt_path is None else gt_path
    with h5py.File(data_path, "w") as f:
        f.create_dataset("davis/left/events", data=left)
        f.create_dataset("davis/right/events", data=right)
    with h5py.File(gt_path, "a") as f:
        if "davis/left/depth_image_rect" not in drop:
            f.create_dataset("davis/left/depth_image_rect", data=depth)
        if "davis/left/depth_image_rect_ts" not in drop:
            f.create_dataset("davis/left/depth_image_rect_ts", data=ts)


# ---------------------------------------------------------------- AEDAT4

DV_XML = ('<dv version="2.0"><node name="outInfo" path="/mainloop/Recorder/outInfo/">'
          '<node name="0" path="/mainloop/Recorder/outInfo/0/">'
          '<attr key="compression" type="string">NONE</attr>'
          '<attr key="typeIdentifier" type="string">EVTS</attr>'
          '<node name="info" path="/mainloop/Recorder/outInfo/0/info/">'
          '<attr key="sizeX" type="int">{w}</attr><attr key="sizeY" type="int">{h}</attr>'
          '<attr key="source" type="string">DVXplorer</attr></node></node></node></dv>')


def aedat4_bytes(events, w, h, per_packet=500):
    """AEDAT4 file bytes: events is a list of (t, x, y, on)."""
    b = flatbuffers.Builder(1024)
    desc = b.CreateString(DV_XML.format(w=w, h=h))
    b.StartObject(3)
    b.PrependInt32Slot(0, 0, 0)  # compression: NONE
    b.PrependInt64Slot(1, -1, -1)  # file_data_position: none (read to the end)
    b.PrependUOffsetTRelativeSlot(2, desc, 0)
    b.FinishSizePrefixed(b.EndObject())
    out = bytearray(b"#!AER-DAT4.0\r\n") + b.Output()
    for s in range(0, len(events), per_packet):
        chunk = events[s:s + per_packet]
        pb = flatbuffers.Builder(16 * len(chunk) + 64)
        pb.StartVector(16, len(chunk), 8)
        for t, x, y, on in reversed(chunk):  # struct Event { t: i64, x: i16, y: i16, on: bool }
            pb.Prep(8, 16)
            pb.Pad(3)
            pb.PrependBool(bool(on))
            pb.PrependInt16(int(y))
            pb.PrependInt16(int(x))
            pb.PrependInt64(int(t))
        vec = pb.EndVector()
        pb.StartObject(1)
        pb.PrependUOffsetTRelativeSlot(0, vec, 0)
        pb.FinishSizePrefixed(pb.EndObject(), file_identifier=b"EVTS")
        body = pb.Output()
        out += struct.pack("<II", 0, len(body)) + body
    return bytes(out)


def aedat_events(rng, n, t0, dur, w, h):
    """n random events (t, x, y, on) in [t0, t0 + dur), time-ordered."""
    t = np.sort(rng.integers(t0, t0 + dur, n))
    x, y = rng.integers(0, w, n), rng.integers(0, h, n)
    on = rng.random(n) < 0.5
    return list(zip(t.tolist(), x.tolist(), y.tolist(), on.tolist()))
