"""`tes run PKG --events SOURCE` on event recordings written in their real formats
(tests/event_files.py): a DSEC sequence folder (Blosc-ZSTD events.h5, rectify maps), an MVSEC
`*_data.hdf5` + `*_gt.hdf5` pair, a left and a right AEDAT4 file, an npz pair and per-camera npy
files; `--dsec-submission` on a DSEC test sequence with its test csv.

The package is the MVSEC configuration exported for MVSEC's 260 x 346 sensor, so the runtime pads
every voxel grid to the graph's 264 x 348 and crops the disparity back. Checked against references
computed here: one 16-bit PNG per expected window (DSEC timestamps / test csv rows, MVSEC depth
frames, back-to-back windows over the time both cameras have events), at the sensor size, value =
round(disparity * 256); the disparity against torch on voxel grids built here from the raw arrays
(tes_export.data.voxel, padded by hand); the drop counts; the submission's layout (tes's checker
and Python reading the files); and bad input: a non-zero exit with the reason, no panic, nothing
written (neither the output nor its staging folder).

Needs the `tes` binary (`cargo build -p tes-cli`; TES_BIN overrides) and the ONNX Runtime library
(ORT_DYLIB_PATH, else the onnxruntime wheel's)."""

from __future__ import annotations

import json
import re
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "export"))
from tes_export.data import voxel  # noqa: E402

from event_files import (aedat4_bytes, aedat_events, write_dsec_folder, write_events_h5,  # noqa: E402
                         write_mvsec, write_rectify_map, write_test_csv)
from runtime_helpers import convert, read_npy_frames, tes, torch_net, torch_stream  # noqa: E402

H, W = 260, 346  # the package's sensor
PH, PW = 264, 348  # its padded graph input
BINS = 5
WIN = 50_000
T_OFFSET = 7_000_000_000


# ---------------------------------------------------------------- packages

@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    """`python -m tes_export export --config mvsec --ops tes --frames 2 --golden light`: the
    config's own sensor size, 260 x 346, padded to 264 x 348."""
    from tes_export.export import export_package_dir

    out = tmp_path_factory.mktemp("export") / "mvsec-260x346"
    export_package_dir("mvsec", out, mode="tes", frames=2, golden="light")
    return out


@pytest.fixture(scope="module")
def pkg(export_dir, tmp_path_factory):
    p = convert(export_dir, tmp_path_factory.mktemp("pkg") / "pkg")
    assert json.loads((p / "manifest.json").read_text())["input"] == {
        "height": H, "width": W, "padded_height": PH, "padded_width": PW}
    return p


@pytest.fixture(scope="module")
def net(export_dir):
    return torch_net(export_dir)


@pytest.fixture(scope="module")
def dsec_pkg(tmp_path_factory):
    """A tiny network (2 bins, 4 channels, max disparity 12) for DSEC's 480 x 640 frame: the
    benchmark's size, fast enough on a CPU."""
    from tes_export.export import export_package_dir

    d = tmp_path_factory.mktemp("dsec-export")
    cfg = dict(name="tiny-dsec", bins=2, max_disp=12, stage_channels=[4, 4, 4], feature_channels=4,
               cost_channels=4, hourglass_channels=4, flow_channels=4, flow_layers=1, weight_channels=4,
               pool_sizes=[16, 8], input_height=480, input_width=640)
    (d / "tiny-dsec.json").write_text(json.dumps(cfg))
    export_package_dir(str(d / "tiny-dsec.json"), d / "export", mode="tes", frames=1, golden="light")
    return convert(d / "export", d / "pkg")


# ---------------------------------------------------------------- helpers

def staging_left(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if ".partial-" in p.name]


def png_header(path: Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from the PNG's IHDR chunk, read by hand."""
    b = path.read_bytes()
    assert b[:8] == b"\x89PNG\r\n\x1a\n" and b[12:16] == b"IHDR", path
    w, h, depth, colour = struct.unpack(">IIBB", b[16:26])
    return w, h, depth, colour


def read_png16(path: Path, size) -> np.ndarray:
    assert png_header(path) == (size[1], size[0], 16, 0), path  # 16-bit grayscale
    with Image.open(path) as im:
        a = np.asarray(im)
    assert a.dtype == np.uint16 and a.shape == tuple(size)
    return a


def png_of(disp: np.ndarray) -> np.ndarray:
    """DSEC encoding: round(d * 256) (half away from zero), clamped; d <= 0 -> 0 (invalid)."""
    v = np.where(disp > 0, np.floor(disp.astype(np.float64) * 256 + 0.5), 0)
    return np.clip(v, 0, 65535).astype(np.uint16)


def frame_ends(out: Path, stems=None) -> list[int]:
    """frames.txt: `index t_end_us [name]`, the name where it is not the %06d index."""
    lines = [s.split() for s in (out / "frames.txt").read_text().splitlines() if s]
    assert [int(f[0]) for f in lines] == list(range(len(lines)))
    stems = stems or [f"{i:06d}" for i in range(len(lines))]
    assert [f[2] if len(f) == 3 else f"{int(f[0]):06d}" for f in lines] == stems
    return [int(f[1]) for f in lines]


def check_outputs(out: Path, ends: list[int], size=(H, W), npy=True, stems=None) -> np.ndarray | None:
    """One PNG per window, 16-bit at the sensor size, = the .npy disparity * 256, named by
    `stems` (default %06d by window; DSEC frames: the dataset's names); the window ends in
    frames.txt; nothing staged left beside `out`. Returns the .npy disparities, in window order."""
    stems = stems or [f"{i:06d}" for i in range(len(ends))]
    names = sorted(p.name for p in (out / "disparity").iterdir())
    assert names == sorted(f"{s}.png" for s in stems)
    assert frame_ends(out, stems) == ends
    disp = read_npy_frames(out) if npy else None
    for i, stem in enumerate(stems):
        png = read_png16(out / "disparity" / f"{stem}.png", size)
        if disp is not None:
            assert disp[i].shape == tuple(size) and np.isfinite(disp[i]).all()
            np.testing.assert_array_equal(png, png_of(disp[i]))
            assert (png > 0).mean() > 0.5  # a real disparity map, not an all-invalid one
    assert staging_left(out.parent) == []
    return disp


def torch_reference(net, windows) -> np.ndarray:
    """torch on the voxel grids of windows ({side: (x, y, t, p)}, t0, t1), padded to the graph's input
    and cropped back (what the runtime does)."""
    grids = {s: np.stack([voxel.pad(voxel.voxel_grid(*ev[s], t0, t1, BINS, H, W), PH, PW)
                          for ev, t0, t1 in windows]) for s in ("left", "right")}
    return torch_stream(net, grids["left"], grids["right"])[:, :H, :W]


def drops(stderr: str) -> tuple[int, int, int]:
    m = re.search(r"dropped (\d+) event\(s\) outside the sensor and \d+ outside the voxel grid; "
                  r"(\d+) empty left, (\d+) empty right window", stderr)
    assert m, stderr
    return tuple(int(v) for v in m.groups())


def refused(r, out: Path, message):
    """A non-zero exit with `message` (or each of a tuple of parts), no panic, and nothing
    written beside `out`."""
    assert r.returncode != 0, r.stderr
    assert all(m in r.stderr for m in ((message,) if isinstance(message, str) else message)), r.stderr
    assert "panicked" not in r.stderr and "RUST_BACKTRACE" not in r.stderr, r.stderr
    assert not out.exists() and staging_left(out.parent) == []


# ---------------------------------------------------------------- DSEC

def dsec_cameras(rng, h, w, n=(4000, 3500), spans=((0, 330_000), (20_000, 300_000)), outside=5):
    cams = {}
    for side, count, (a, b) in zip(("left", "right"), n, spans):
        t = np.sort(rng.integers(a, b, count))
        x = rng.integers(0, w, count).astype(np.uint16)
        x[rng.choice(count, outside, replace=False)] = w + 3  # raw x outside the sensor: dropped
        cams[side] = dict(x=x, y=rng.integers(0, h, count).astype(np.uint16),
                          t=t.astype(np.uint32), p=rng.integers(0, 2, count).astype(np.uint8))
    return cams


def dsec_maps(h, w):
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    return {"left": np.stack([xs + 0.4 * np.sin(ys / 9.0) - 0.3, ys * 0.99 + 0.2], -1),
            "right": np.stack([xs - 0.7, ys + 0.25 * np.cos(xs / 13.0)], -1)}


def dsec_window(cam, m, t0, t1):
    """The rectified events of [t0, t1) from the raw arrays, and how many were outside."""
    t = cam["t"].astype(np.int64) + T_OFFSET
    x, y = cam["x"].astype(np.int64), cam["y"].astype(np.int64)
    k = (t >= t0) & (t < t1)
    inside = k & (x < m.shape[1]) & (y < m.shape[0])
    xy = m[y[inside], x[inside]]
    ev = (xy[:, 0], xy[:, 1], t[inside], np.where(cam["p"][inside] == 1, 1, -1).astype(np.int8))
    return ev, int(k.sum() - inside.sum())


def test_dsec_folder_one_png_per_ground_truth_time(pkg, net, tmp_path):
    rng = np.random.default_rng(0)
    cams, maps = dsec_cameras(rng, H, W), dsec_maps(H, W)
    gt_times = [60_000, 140_000, 220_000, 300_000]
    gt = [(T_OFFSET + t, rng.integers(1, 30 * 256, (H, W)).astype(np.uint16)) for t in gt_times]
    seq = write_dsec_folder(tmp_path / "interlaken_00_c", cams, maps, 330_000, T_OFFSET, gt=gt)
    out = tmp_path / "out"
    r = tes("run", pkg, "--events", seq, "--out", out, "--npy", check=True)
    ends = [T_OFFSET + t for t in gt_times]
    # Named as DSEC names the ground truth (write_dsec_folder: 000000, 000002, ...).
    got = check_outputs(out, ends, stems=[f"{2 * i:06d}" for i in range(len(gt_times))])
    windows, outside = [], 0
    for t1 in ends:
        ev, n_out = {}, 0
        for side in ("left", "right"):
            ev[side], o = dsec_window(cams[side], maps[side], t1 - WIN, t1)
            n_out += o
        windows.append((ev, t1 - WIN, t1))
        outside += n_out
    assert drops(r.stderr) == (outside, 0, 0) and outside > 0
    assert np.max(np.abs(got - torch_reference(net, windows))) <= 1e-3


def test_dsec_folder_without_targets_runs_back_to_back(pkg, tmp_path):
    # No disparity/ and no test csv: 50 ms windows from the later first event while both
    # cameras have events (left 0-330 ms, right 20-300 ms: different lengths and spans).
    rng = np.random.default_rng(1)
    cams = dsec_cameras(rng, H, W, n=(3000, 2000))
    seq = write_dsec_folder(tmp_path / "seq", cams, dsec_maps(H, W), 330_000, T_OFFSET)
    out = tmp_path / "out"
    tes("run", pkg, "--events", seq, "--out", out, check=True)
    first = T_OFFSET + max(int(cams[s]["t"][0]) for s in cams)
    last = T_OFFSET + min(int(cams[s]["t"][-1]) for s in cams)
    k = (last - first) // WIN + 1
    assert k == 6
    check_outputs(out, [first + WIN * (i + 1) for i in range(k)], npy=False)


def test_dsec_folder_of_another_size_is_refused(pkg, tmp_path):
    # The sensor size comes from rectify_map.h5 (here 48 x 64), not from DSEC's 480 x 640.
    rng = np.random.default_rng(2)
    seq = write_dsec_folder(tmp_path / "seq", dsec_cameras(rng, 48, 64, n=(300, 300)), dsec_maps(48, 64),
                            330_000, T_OFFSET)
    out = tmp_path / "out"
    refused(tes("run", pkg, "--events", seq, "--out", out), out,
            "the events are 48x64, the model takes 260x346")


# ---------------------------------------------------------------- MVSEC

T0_S = 1506117000.0


def mvsec_events(rng, n, span_s, w=W, h=H):
    t = T0_S + np.sort(rng.uniform(*span_s, n))
    return np.stack([rng.integers(0, w, n).astype(np.float64), rng.integers(0, h, n).astype(np.float64), t,
                     np.where(rng.random(n) < 0.5, 1.0, -1.0)], 1)


def mvsec_window(ev, t0, t1):
    t = np.round(ev[:, 2] * 1e6).astype(np.int64)
    k = (t >= t0) & (t < t1)
    inside = k & (ev[:, 0] < W) & (ev[:, 1] < H)
    return ((ev[inside, 0].astype(np.float32), ev[inside, 1].astype(np.float32), t[inside],
             np.where(ev[inside, 3] > 0, 1, -1).astype(np.int8)), int(k.sum() - inside.sum()))


def mvsec_files(tmp_path, rng, frames=4, left=None):
    left = mvsec_events(rng, 5000, (0.0, 0.3)) if left is None else left
    right = mvsec_events(rng, 4000, (0.01, 0.28))
    depth = rng.uniform(0.8, 6.0, (frames, H, W))
    depth[rng.random(depth.shape) < 0.4] = np.nan
    ts = T0_S + 0.07 + 0.06 * np.arange(frames)
    data, gt = tmp_path / "indoor_flying1_data.hdf5", tmp_path / "indoor_flying1_gt.hdf5"
    return data, gt, left, right, depth, ts


def test_mvsec_data_and_gt_files(pkg, net, tmp_path):
    rng = np.random.default_rng(3)
    data, gt, left, right, depth, ts = mvsec_files(tmp_path, rng)
    left[np.searchsorted(left[:, 2], T0_S + 0.05), 0] = 400.0  # outside the 346-wide sensor, in window 0
    write_mvsec(data, left, right, depth, ts, gt_path=gt)  # depth only in *_gt.hdf5, found beside
    out = tmp_path / "out"
    r = tes("run", pkg, "--events", data, "--out", out, "--npy", check=True)
    ends = [int(v) for v in np.round(ts * 1e6).astype(np.int64)]
    got = check_outputs(out, ends)
    windows, outside = [], 0
    for t1 in ends:
        (el, ol), (er, orr) = mvsec_window(left, t1 - WIN, t1), mvsec_window(right, t1 - WIN, t1)
        windows.append(({"left": el, "right": er}, t1 - WIN, t1))
        outside += ol + orr
    assert drops(r.stderr) == (outside, 0, 0) and outside == 1
    assert np.max(np.abs(got - torch_reference(net, windows))) <= 1e-3


# ---------------------------------------------------------------- AEDAT4

def test_aedat4_left_and_right_files(pkg, net, tmp_path):
    rng = np.random.default_rng(4)
    left = aedat_events(rng, 4000, 1_000_000, 230_000, W, H)
    right = aedat_events(rng, 2500, 1_030_000, 170_000, W, H)
    (tmp_path / "l.aedat4").write_bytes(aedat4_bytes(left, W, H))
    (tmp_path / "r.aedat4").write_bytes(aedat4_bytes(right, W, H, per_packet=333))
    a, b = tmp_path / "a", tmp_path / "b"
    tes("run", pkg, "--events", f"{tmp_path / 'l.aedat4'},{tmp_path / 'r.aedat4'}", "--out", a, "--npy",
        check=True)
    r = tes("run", pkg, "--events", tmp_path / "l.aedat4", "--events-right", tmp_path / "r.aedat4", "--out", b,
            "--npy", check=True)
    start, last = max(left[0][0], right[0][0]), min(left[-1][0], right[-1][0])
    k = (last - start) // WIN + 1
    assert k == 4
    ends = [start + WIN * (i + 1) for i in range(k)]
    got = check_outputs(b, ends)
    np.testing.assert_array_equal(check_outputs(a, ends), got)
    windows = []
    for t1 in ends:
        ev = {}
        for side, e in (("left", left), ("right", right)):
            arr = np.array(e)
            m = (arr[:, 0] >= t1 - WIN) & (arr[:, 0] < t1)
            ev[side] = (arr[m, 1].astype(np.float32), arr[m, 2].astype(np.float32), arr[m, 0],
                        np.where(arr[m, 3] > 0, 1, -1).astype(np.int8))
        windows.append((ev, t1 - WIN, t1))
    assert drops(r.stderr) == (0, 0, 0)
    assert np.max(np.abs(got - torch_reference(net, windows))) <= 1e-3


# ---------------------------------------------------------------- npz / npy

def npz_cameras(rng):
    cams = {}
    for side, n, (a, b) in (("left", 3000, (0, 240_000)), ("right", 2200, (30_000, 260_000))):
        t = np.sort(rng.integers(a, b, n))
        cams[side] = (rng.uniform(0, W - 1, n).astype(np.float32), rng.uniform(0, H - 1, n).astype(np.float32),
                      t.astype(np.int64), rng.choice(np.array([-1, 1], np.int8), n))
    return cams


def save_npz(path, cams, **extra):
    arrays = {f"{s}_{k}": v for s, c in cams.items() for k, v in zip("xytp", c)}
    np.savez(path, **{**arrays, **extra})
    return path


def test_npz_pair_and_per_camera_npy_files(pkg, tmp_path):
    rng = np.random.default_rng(5)
    cams = npz_cameras(rng)
    npz = save_npz(tmp_path / "ev.npz", cams, height=np.array(H), width=np.array(W))
    for side, c in cams.items():  # [N, 4] x, y, t, p per camera, no size inside: the model's
        np.save(tmp_path / f"{side}.npy", np.stack([c[0], c[1], c[2], c[3]], 1).astype(np.float64))
    a, b = tmp_path / "a", tmp_path / "b"
    tes("run", pkg, "--events", npz, "--out", a, "--npy", check=True)
    r = tes("run", pkg, "--events", f"{tmp_path / 'left.npy'},{tmp_path / 'right.npy'}", "--out", b, "--npy",
            check=True)
    first = max(int(c[2][0]) for c in cams.values())
    last = min(int(c[2][-1]) for c in cams.values())
    k = (last - first) // WIN + 1
    assert k == 5
    ends = [first + WIN * (i + 1) for i in range(k)]
    np.testing.assert_array_equal(check_outputs(a, ends), check_outputs(b, ends))
    assert drops(r.stderr) == (0, 0, 0)


# ---------------------------------------------------------------- DSEC submission

SEQ = "zurich_city_13_a"
TEST_ROWS = [(T_OFFSET + 100_000, 4), (T_OFFSET + 200_000, 6), (T_OFFSET + 310_000, 10)]


def dsec_test_sequence(root: Path, rows=None, in_folder=True) -> Path:
    rng = np.random.default_rng(6)
    cams = dsec_cameras(rng, 480, 640, n=(6000, 6000), spans=((0, 330_000), (0, 330_000)))
    return write_dsec_folder(root / SEQ, cams, dsec_maps(480, 640), 330_000, T_OFFSET,
                             test_rows=(rows or TEST_ROWS) if in_folder else None)


def test_dsec_submission_layout(dsec_pkg, tmp_path):
    # The official layout: the test csv in a folder of <sequence>.csv (--test-csv).
    seq = dsec_test_sequence(tmp_path / "test", in_folder=False)
    csv_dir = tmp_path / "test_disparity_timestamps"
    csv_dir.mkdir()
    write_test_csv(csv_dir / f"{SEQ}.csv", TEST_ROWS)
    out, sub = tmp_path / "out", tmp_path / "submission"
    r = tes("run", dsec_pkg, "--events", seq, "--test-csv", csv_dir, "--out", out, "--dsec-submission", sub,
            "--npy", check=True)
    assert f"DSEC submission {sub}: 1 sequence(s), 3 files, checker passed" in r.stderr
    # Test rows name their frames by file_index, as the benchmark does.
    stems = [f"{fi:06d}" for _, fi in TEST_ROWS]
    check_outputs(out, [t for t, _ in TEST_ROWS], size=(480, 640), stems=stems)
    # tes's checker on the result
    c = tes("eval", "--check-submission", sub, "--test-csv", csv_dir)
    assert c.returncode == 0, c.stderr + c.stdout
    # and by hand: one folder per sequence, one %06d.png per csv row, 16-bit 480 x 640
    assert sorted(p.name for p in sub.iterdir()) == [SEQ]
    assert sorted(p.name for p in (sub / SEQ).iterdir()) == ["000004.png", "000006.png", "000010.png"]
    for _, fi in TEST_ROWS:
        png = read_png16(sub / SEQ / f"{fi:06d}.png", (480, 640))
        np.testing.assert_array_equal(png, read_png16(out / "disparity" / f"{fi:06d}.png", (480, 640)))
    assert staging_left(tmp_path) == []

    # The csv inside the sequence folder (test_timestamps.csv) gives the same submission.
    seq2 = dsec_test_sequence(tmp_path / "test2")
    sub2 = tmp_path / "submission2"
    tes("run", dsec_pkg, "--events", seq2, "--out", tmp_path / "out2", "--dsec-submission", sub2, check=True)
    for _, fi in TEST_ROWS:
        name = f"{SEQ}/{fi:06d}.png"
        np.testing.assert_array_equal(read_png16(sub2 / name, (480, 640)), read_png16(sub / name, (480, 640)))
    # --test-csv FILE without a submission: the windows end at its rows
    out3 = tmp_path / "out3"
    tes("run", dsec_pkg, "--events", seq, "--test-csv", csv_dir / f"{SEQ}.csv", "--out", out3, check=True)
    check_outputs(out3, [t for t, _ in TEST_ROWS], size=(480, 640), npy=False, stems=stems)


def test_dsec_submission_refusals_write_nothing(dsec_pkg, pkg, tmp_path):
    out, sub = tmp_path / "out", tmp_path / "submission"
    # a file_index twice: found while writing the second one; neither folder appears
    dup = dsec_test_sequence(tmp_path / "dup", rows=[(T_OFFSET + 100_000, 4), (T_OFFSET + 200_000, 4)])
    r = tes("run", dsec_pkg, "--events", dup, "--out", out, "--dsec-submission", sub)
    refused(r, out, f"{SEQ}/000004.png written twice")
    assert not sub.exists()
    # no test csv at all
    plain = write_dsec_folder(tmp_path / "plain" / SEQ, dsec_cameras(np.random.default_rng(7), 480, 640, n=(500, 500)),
                              dsec_maps(480, 640), 330_000, T_OFFSET)
    refused(tes("run", dsec_pkg, "--events", plain, "--out", out, "--dsec-submission", sub), out,
            "--dsec-submission needs the sequence's test csv")
    # a sequence of another size than the benchmark's (the model matches it)
    small = write_dsec_folder(tmp_path / "small" / SEQ, dsec_cameras(np.random.default_rng(8), H, W, n=(500, 500)),
                              dsec_maps(H, W), 330_000, T_OFFSET, test_rows=TEST_ROWS)
    refused(tes("run", pkg, "--events", small, "--out", out, "--dsec-submission", sub), out,
            "the benchmark takes 480x640 disparity, this sequence is 260x346")
    # not a DSEC folder
    npz = save_npz(tmp_path / "ev.npz", npz_cameras(np.random.default_rng(9)), height=np.array(H), width=np.array(W))
    refused(tes("run", pkg, "--events", npz, "--out", out, "--dsec-submission", sub), out,
            "--dsec-submission needs a DSEC sequence folder")
    # the submission folder exists already: refused before anything runs, left as it was
    sub.mkdir()
    (sub / "keep.txt").write_text("x")
    refused(tes("run", dsec_pkg, "--events", dup, "--out", out, "--dsec-submission", sub), out, "already exists")
    assert [p.name for p in sub.iterdir()] == ["keep.txt"]
    # one folder for both outputs; --test-csv without a DSEC folder
    refused(tes("run", dsec_pkg, "--events", dup, "--out", out, "--dsec-submission", out), out,
            "--dsec-submission and --out must be different folders")
    refused(tes("run", pkg, "--events", npz, "--out", out, "--test-csv", tmp_path), out,
            "--test-csv needs a DSEC sequence folder")
    # a DSEC frame given to the 260 x 346 model
    refused(tes("run", pkg, "--events", dup, "--out", out), out, "the events are 480x640, the model takes 260x346")
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


# ---------------------------------------------------------------- bad input

def bad_dsec(tmp_path, how):
    rng = np.random.default_rng(10)
    cams, maps = dsec_cameras(rng, H, W, n=(3000, 3000)), dsec_maps(H, W)
    gt = [(T_OFFSET + t, np.full((H, W), 256, np.uint16)) for t in (60_000, 140_000, 220_000, 300_000)]
    seq = write_dsec_folder(tmp_path / "seq", cams, maps, 330_000, T_OFFSET, gt=gt)
    p = seq / "events" / "right" / "events.h5"
    ev = dict(cams["right"])
    if how == "truncated":
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    elif how == "backwards":
        # inside the last window (250-300 ms): three frames are written before it is found
        t = ev["t"].copy()
        i = int(np.searchsorted(t, 280_000))
        t[i], t[i + 1] = t[i + 1] + 10, t[i]
        ev["t"] = t
        write_events_h5(p, ev, 330_000, T_OFFSET)
    elif how == "missing_key":
        write_events_h5(p, ev, 330_000, T_OFFSET, drop=("t_offset",))
    elif how == "lengths":
        ev["y"] = ev["y"][:-3]
        write_events_h5(p, ev, 330_000, T_OFFSET)
    elif how == "map_size":
        write_rectify_map(seq / "events" / "right" / "rectify_map.h5", dsec_maps(H, W - 1)["right"])
    elif how == "png_count":
        (seq / "disparity" / "event" / "000006.png").unlink()
    elif how == "not_dsec":
        (seq / "events" / "left" / "rectify_map.h5").unlink()
    return seq


def bad_mvsec(tmp_path, how):
    rng = np.random.default_rng(11)
    left = mvsec_events(rng, 5000, (0.0, 0.3))
    if how == "backwards":  # inside the last window
        i = int(np.searchsorted(left[:, 2], T0_S + 0.22))
        left[[i, i + 1], 2] = left[[i + 1, i], 2]
    data, gt, left, right, depth, ts = mvsec_files(tmp_path, rng, left=left)
    write_mvsec(data, left, right, depth, ts, gt_path=gt,
                drop=("davis/left/depth_image_rect_ts",) if how == "missing_key" else ())
    if how == "truncated":
        data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    return data


def bad_aedat4(tmp_path, how):
    rng = np.random.default_rng(12)
    lw, lh = (64, 48) if how == "sensor" else (W, H)
    rw, rh = (lw, lh - 20) if how == "size" else (lw, lh)
    lb = aedat4_bytes(aedat_events(rng, 4000, 0, 230_000, lw, lh), lw, lh)
    rb = aedat4_bytes(aedat_events(rng, 3000, 0, 230_000, rw, rh), rw, rh)
    if how == "cut":
        rb = rb[: len(rb) - 700]  # inside the last packet: an error once reading reaches it
    (tmp_path / "l.aedat4").write_bytes(lb)
    (tmp_path / "r.aedat4").write_bytes(rb)
    return f"{tmp_path / 'l.aedat4'},{tmp_path / 'r.aedat4'}"


def bad_npz(tmp_path, how):
    cams = npz_cameras(np.random.default_rng(13))
    extra = dict(height=np.array(H), width=np.array(W))
    if how == "lengths":
        x, y, t, p = cams["left"]
        cams["left"] = (x, y[:-1], t, p)
    elif how == "backwards":
        x, y, t, p = cams["right"]
        t = t.copy()
        t[100], t[101] = t[101] + 1, t[100]
        cams["right"] = (x, y, t, p)
    elif how == "sensor":
        extra = dict(height=np.array(H), width=np.array(W + 2))
    elif how == "no_overlap":
        x, y, t, p = cams["right"]
        cams["right"] = (x, y, t + 1_000_000, p)
    path = save_npz(tmp_path / "ev.npz", cams, **extra)
    if how == "missing_key":
        arrays = dict(np.load(path))
        del arrays["right_p"]
        np.savez(path, **arrays)
    elif how == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return path


BAD = [
    (bad_dsec, "truncated", "HDF5"),
    # found at window 3: the three frames staged before are removed
    (bad_dsec, "backwards", "reading frame 3: right events: timestamps go backwards at event"),
    (bad_dsec, "missing_key", "missing dataset `t_offset`"),
    (bad_dsec, "lengths", "different lengths"),
    (bad_dsec, "map_size", "rectify_map has shape [260, 345, 2], expected [260, 346, 2]"),
    (bad_dsec, "png_count", "4 timestamps but 3 PNGs"),
    (bad_dsec, "not_dsec", "seq: missing events/left/rectify_map.h5"),
    (bad_mvsec, "truncated", "HDF5"),
    (bad_mvsec, "backwards", "reading frame 3: left events: timestamps go backwards at event"),
    (bad_mvsec, "missing_key", "missing dataset `davis/left/depth_image_rect_ts`"),
    (bad_aedat4, "cut", ("reading frame 3: ", "r.aedat4: AEDAT4: ", "truncated or corrupt file")),
    (bad_aedat4, "size", "left is 260x346, right is 240x346"),
    (bad_aedat4, "sensor", "the events are 48x64, the model takes 260x346"),
    (bad_npz, "lengths", "different lengths"),
    (bad_npz, "backwards", "right events: timestamps go backwards at event 101"),
    (bad_npz, "missing_key", "missing array `right_p`"),
    (bad_npz, "sensor", "the events are 260x348, the model takes 260x346"),
    (bad_npz, "no_overlap", "the input has no frames"),
    (bad_npz, "truncated", "ev.npz"),
]


@pytest.mark.parametrize("make,how,message", BAD, ids=[f"{m.__name__[4:]}-{h}" for m, h, _ in BAD])
def test_bad_input_is_refused_and_writes_nothing(pkg, tmp_path, make, how, message):
    src = make(tmp_path, how)
    out = tmp_path / "out"
    refused(tes("run", pkg, "--events", src, "--out", out, "--npy"), out, message)
