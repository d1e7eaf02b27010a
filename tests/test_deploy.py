"""A deployment user's path: the demo without Python, `tes run` then `tes eval` on a dataset
sequence (pairing by time), Prophesee RAW recordings as a `tes run` source, ONNX Runtime found
without ORT_DYLIB_PATH (or tract when there is none), `tes bench` without the Python side, a
closed pipe, and help text on every option.

Needs the `tes` binary (`cargo build -p tes-cli`; TES_BIN overrides)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import hdf5plugin  # noqa: F401  registers Blosc (32001) with h5py
import numpy as np
import pytest
from PIL import Image

from conftest import ROOT, tes_binary
from runtime_helpers import convert, ort_library, read_npy_frames

SHIPPED = ROOT / "models" / "demo-sequence"


def run(*args, env=None, check=True, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run([str(tes_binary()), *map(str, args)], capture_output=True, text=True,
                       env=env if env is not None else dict(os.environ, ORT_DYLIB_PATH=ort_library()), **kw)
    if check:
        assert r.returncode == 0, f"tes {' '.join(map(str, args))}: {r.stderr[-3000:]}"
    assert "panicked" not in r.stderr, r.stderr
    return r


def bare_env(tmp_path: Path, **extra) -> dict:
    """No ONNX Runtime to find and no Python: no ORT_DYLIB_PATH, TES_ROOT a folder without .venv,
    TES_PYTHON missing, PATH without python3."""
    env = {k: v for k, v in os.environ.items() if k not in ("ORT_DYLIB_PATH", "LD_LIBRARY_PATH", "VIRTUAL_ENV")}
    empty = tmp_path / "nothing"
    empty.mkdir(exist_ok=True)
    env.update(TES_ROOT=str(empty), TES_PYTHON=str(empty / "no-python"), PATH=str(empty))
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def shipped_pkg(tmp_path_factory) -> Path:
    """The shipped model (models/mvsec-synthetic, 72 x 96) as a package."""
    src = ROOT / "models" / "mvsec-synthetic"
    return convert(src, tmp_path_factory.mktemp("shipped") / "pkg")


# ---------------------------------------------------------------- the demo

def test_shipped_demo_sequence_is_the_generators(tmp_path):
    """models/demo-sequence is what `python -m tes_export synth` writes with the demo's seed
    (models/demo-sequence/README.md says how to regenerate it)."""
    subprocess.run([sys.executable, "-m", "tes_export", "synth", "--sequences", "1", "--seed", "20240924",
                    "--duration-s", "2.0", "--size", "72x96", "--out", tmp_path], check=True, capture_output=True)
    gen = tmp_path / "seq_000"
    for side in ("left", "right"):
        for name in ("events.h5", "rectify_map.h5"):
            with h5py.File(gen / "events" / side / name) as a, h5py.File(SHIPPED / "events" / side / name) as b:
                keys = []
                a.visit(lambda k: keys.append(k) if isinstance(a[k], h5py.Dataset) else None)
                assert keys, name
                for k in keys:
                    np.testing.assert_array_equal(a[k][()], b[k][()], err_msg=f"{side}/{name}:{k}")
    assert (gen / "disparity" / "timestamps.txt").read_text() == (SHIPPED / "disparity" / "timestamps.txt").read_text()
    pngs = sorted(p.name for p in (gen / "disparity" / "event").glob("*.png"))
    assert pngs == sorted(p.name for p in (SHIPPED / "disparity" / "event").glob("*.png")) and len(pngs) == 40
    for n in pngs:
        np.testing.assert_array_equal(np.asarray(Image.open(gen / "disparity" / "event" / n)),
                                      np.asarray(Image.open(SHIPPED / "disparity" / "event" / n)))


def test_demo_needs_no_python(tmp_path, shipped_pkg):
    """The built-in sequence is the shipped one: no Python is run (none can be found here)."""
    out = tmp_path / "demo"
    env = bare_env(tmp_path, TES_ROOT=str(ROOT), ORT_DYLIB_PATH=ort_library())
    r = run("demo", "--package", shipped_pkg, "--out", out, env=env)
    assert "built-in sequence" in r.stderr and "demo-sequence" in r.stderr, r.stderr
    assert re.search(r"\(ort split\), 40 windows of 50 ms, 72x96", r.stdout), r.stdout
    assert len(list(out.glob("*.png"))) == 40


def test_without_onnx_runtime_run_falls_back_to_tract(tmp_path, shipped_pkg):
    """Nothing to find (no ORT_DYLIB_PATH, no .venv, no python3): tract, said on stderr."""
    r = run("run", shipped_pkg, "--events", SHIPPED, "--out", tmp_path / "out", env=bare_env(tmp_path))
    assert "running on tract" in r.stderr and "pip install onnxruntime==1.31.1" in r.stderr, r.stderr
    assert "(tract split" in r.stderr and len(list((tmp_path / "out" / "disparity").glob("*.png"))) == 40


# ---------------------------------------------------------------- finding ONNX Runtime

def test_ort_found_in_the_repositorys_venv(tmp_path, shipped_pkg):
    """No ORT_DYLIB_PATH: the library of an onnxruntime wheel in TES_ROOT/.venv is used."""
    repo = tmp_path / "repo"
    capi = repo / ".venv" / "lib" / "python3.11" / "site-packages" / "onnxruntime" / "capi"
    capi.mkdir(parents=True)
    (capi / "libonnxruntime.so.1.31.1").symlink_to(ort_library())
    (repo / "export").mkdir()
    (repo / "export" / "pyproject.toml").write_text("")
    (repo / "models").mkdir()
    env = bare_env(tmp_path, TES_ROOT=str(repo))
    out = tmp_path / "out"
    r = run("run", shipped_pkg, "--events", SHIPPED, "--out", out, env=env)
    assert "running on tract" not in r.stderr and "(ort split" in r.stderr, r.stderr
    # --backend ort with nothing to find: the error says how to get the library.
    r = run("run", shipped_pkg, "--events", SHIPPED, "--out", tmp_path / "o2", "--backend", "ort",
            env=bare_env(tmp_path), check=False)
    assert r.returncode == 1 and "no ONNX Runtime library found" in r.stderr and "--ort-lib" in r.stderr, r.stderr


# ---------------------------------------------------------------- run and eval together

def test_run_then_eval_pairs_a_dsec_sequence_by_time(tmp_path, shipped_pkg):
    out = tmp_path / "out"
    run("run", shipped_pkg, "--events", SHIPPED, "--out", out, "--npy")
    # Named as DSEC names the ground truth.
    gt_names = sorted(p.name for p in (SHIPPED / "disparity" / "event").glob("*.png"))
    assert sorted(p.name for p in (out / "disparity").glob("*.png")) == gt_names
    r = run("eval", out, SHIPPED, "--json")
    rep = json.loads(r.stdout)
    assert rep["dataset"] == "dsec" and rep["paired_by"] == "time"
    assert rep["summary"]["frames"] == 40 and rep["unused_predictions"] == 0
    # The metrics by hand from the .npy predictions (the PNGs hold them to 1/256 px).
    pred = read_npy_frames(out)
    gt = np.stack([np.asarray(Image.open(SHIPPED / "disparity" / "event" / n), np.float64) / 256 for n in gt_names])
    valid = gt > 0
    err = np.abs(np.round(pred.astype(np.float64) * 256) / 256 - gt)
    mae = np.mean([err[i][valid[i]].mean() for i in range(len(gt))])
    assert abs(rep["summary"]["mean_over_frames"]["MAE"] - mae) < 2e-3, (rep["summary"], mae)

    # Ground truth for half the frames: the rest are skipped and counted, not an error.
    half = tmp_path / "half"
    shutil.copytree(SHIPPED, half)
    ts = (half / "disparity" / "timestamps.txt").read_text().split()
    for n in gt_names[1::2]:
        (half / "disparity" / "event" / n).unlink()
    (half / "disparity" / "timestamps.txt").write_text("".join(f"{t}\n" for t in ts[0::2]))
    rep = json.loads(run("eval", out, half, "--json").stdout)
    assert rep["summary"]["frames"] == 20 and rep["unused_predictions"] == 20

    # No common timestamps: a clear error.
    (half / "disparity" / "timestamps.txt").write_text("".join(f"{int(t) + 7}\n" for t in ts[0::2]))
    r = run("eval", out, half, check=False)
    assert r.returncode == 1 and "no prediction has the timestamp of a ground-truth frame" in r.stderr, r.stderr
    # A sequence against plain PNGs (no times): says what to pass.
    r = run("eval", out / "disparity", SHIPPED, check=False)
    assert r.returncode == 1 and "tes run` output folder" in r.stderr, r.stderr


def test_eval_pairs_a_run_output_with_mvsec_ground_truth_by_time(tmp_path):
    """A run output written here (frames.txt + PNGs) against an MVSEC _gt.hdf5: frames meet at
    the depth timestamps; disparity = 19.941772 / depth."""
    h, w = 260, 346
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.5, 5.0, (4, h, w))
    depth[:, :10] = np.nan
    ts = np.array([10.05, 10.10, 10.15, 10.20])
    gt = tmp_path / "seq_gt.hdf5"
    with h5py.File(gt, "w") as f:
        f["davis/left/depth_image_rect"] = depth
        f["davis/left/depth_image_rect_ts"] = ts
    out = tmp_path / "out"
    (out / "disparity").mkdir(parents=True)
    lines = []
    # Predictions at frames 1 and 3 (exact) and at a time with no depth frame.
    for i, (t_us, k) in enumerate([(10_100_000, 1), (10_125_000, None), (10_200_000, 3)]):
        disp = 19.941772 / depth[k] if k is not None else np.ones((h, w))
        disp = np.nan_to_num(disp, nan=0.0) + (0.5 if k == 3 else 0.0)
        Image.fromarray(np.round(disp * 256).astype(np.uint16)).save(out / "disparity" / f"{i:06d}.png")
        lines.append(f"{i} {t_us} {i:06d}\n")
    (out / "frames.txt").write_text("".join(lines))
    rep = json.loads(run("eval", out, gt, "--json", "--per-frame").stdout)
    assert rep["dataset"] == "mvsec" and rep["paired_by"] == "time"
    assert rep["summary"]["frames"] == 2 and rep["unused_predictions"] == 1
    assert rep["ground_truth_without_prediction"] == 2
    errs = [f["metrics"]["mean_disparity_error_px"] for f in rep["per_frame"]]
    assert errs[0] < 2e-3 and abs(errs[1] - 0.5) < 2e-3, errs


# ---------------------------------------------------------------- Prophesee RAW

def evt2_words(ev):
    """EVT 2.0 (docs.prophesee.ai): TIME_HIGH (0x8, t >> 6) when it changes, then CD_ON (0x1) /
    CD_OFF (0x0) with t & 63, x, y."""
    out, high = [], None
    for x, y, t, p in ev:
        if t >> 6 != high:
            high = t >> 6
            out.append(0x8 << 28 | (high & 0x0FFFFFFF))
        out.append((0x1 if p > 0 else 0x0) << 28 | (t & 63) << 22 | x << 11 | y)
    return np.array(out, "<u4").tobytes()


def evt3_words(ev):
    """EVT 3.0: TIME_HIGH (0x8) / TIME_LOW (0x6) when they change, EVT_ADDR_Y (0x0) when y changes,
    EVT_ADDR_X (0x2) with polarity bit 11."""
    out, high, low, row = [], None, None, None
    for x, y, t, p in ev:
        if (t >> 12) & 0xFFF != high:
            high, low = (t >> 12) & 0xFFF, None
            out.append(0x8 << 12 | high)
        if t & 0xFFF != low:
            low = t & 0xFFF
            out.append(0x6 << 12 | low)
        if y != row:
            row = y
            out.append(y)
        out.append(0x2 << 12 | (0x800 if p > 0 else 0) | x)
    return np.array(out, "<u2").tobytes()


def test_prophesee_raw_pair_runs_like_the_same_events_in_npz(tmp_path, shipped_pkg):
    h, w = 72, 96
    rng = np.random.default_rng(8)
    cams = {}
    for side, n in (("left", 6000), ("right", 5000)):
        t = np.sort(rng.integers(2_000_000, 2_180_000, n))
        cams[side] = [(int(rng.integers(0, w)), int(rng.integers(0, h)), int(ti), int(rng.choice([-1, 1]))) for ti in t]
    (tmp_path / "l.raw").write_bytes(f"% format EVT2;height={h};width={w}\n% end\n".encode() + evt2_words(cams["left"]))
    (tmp_path / "r.raw").write_bytes(f"% evt 3.0\n% geometry {w}x{h}\n% end\n".encode() + evt3_words(cams["right"]))
    arrays = {}
    for side, ev in cams.items():
        a = np.array(ev)
        arrays.update({f"{side}_x": a[:, 0].astype(np.float32), f"{side}_y": a[:, 1].astype(np.float32),
                       f"{side}_t": a[:, 2].astype(np.int64), f"{side}_p": a[:, 3].astype(np.int8)})
    np.savez(tmp_path / "pair.npz", height=np.array(h), width=np.array(w), **arrays)
    a, b = tmp_path / "a", tmp_path / "b"
    ra = run("run", shipped_pkg, "--events", f"{tmp_path / 'l.raw'},{tmp_path / 'r.raw'}", "--out", a, "--npy")
    run("run", shipped_pkg, "--events", tmp_path / "pair.npz", "--out", b, "--npy")
    assert (a / "frames.txt").read_text() == (b / "frames.txt").read_text()
    np.testing.assert_array_equal(read_npy_frames(a), read_npy_frames(b))
    assert len(read_npy_frames(a)) >= 3


# ---------------------------------------------------------------- CLI polish

def test_inspect_shows_the_real_input_size_and_survives_a_closed_pipe(shipped_pkg):
    r = run("inspect", shipped_pkg)
    assert "input: 72x96" in r.stdout and "260" not in r.stdout.split("graph inputs:")[0], r.stdout
    p = subprocess.run(f"'{tes_binary()}' inspect --json '{shipped_pkg}' | head -c 20", shell=True,
                       capture_output=True, text=True)
    assert p.returncode == 0 and "panicked" not in p.stderr and len(p.stdout) == 20, p.stderr


def test_bench_writes_the_rust_figures_when_python_cannot_run(tmp_path, shipped_pkg):
    env = dict(os.environ, ORT_DYLIB_PATH=ort_library(), TES_PYTHON=str(tmp_path / "no-python"))
    r = run("bench", shipped_pkg, "--backend", "tract", "--mode", "split", "--frames", "1", "--first-frames", "1",
            "--json", env=env)
    rep = json.loads(r.stdout)
    assert rep["runtime"][0]["backend"] == "tract" and rep["runtime"][0]["fps"] > 0
    assert rep["python"] is None and "no-python" in rep["python_error"], rep["python_error"]
    assert "no PyTorch / onnxruntime-Python comparison" in r.stderr


def test_every_option_has_help_text():
    subs = ["convert", "inspect", "eval", "run", "bench", "conformance", "demo"]
    for sub in subs:
        text = run(sub, "--help").stdout
        lines = text.split("\n")
        for i, line in enumerate(lines):
            m = re.match(r"^\s+(-\w, )?--([\w-]+)( <[^>]+>)?(.*)$", line)
            if not m or m.group(2) in ("help", "version"):
                continue
            described = m.group(4).strip() or (i + 1 < len(lines) and re.match(r"^\s{8,}\S", lines[i + 1]))
            assert described, f"tes {sub} --{m.group(2)} has no help text:\n{text}"
        if sub in ("run", "demo", "bench", "conformance"):
            assert "possible values: ort, tract" in text and "possible values: split, fused" in text, text
