"""`tes run` and `tes bench` on the small MVSEC package: outputs (16-bit PNG x256, colour PNG,
.npy) against torch, voxel-sequence and event inputs, a 200-frame stream against torch, atomic
output, and refused inputs (typed errors with readable messages, nothing written).

Needs the `tes` binary (`cargo build -p tes-cli`; TES_BIN overrides) and the ONNX Runtime
library (ORT_DYLIB_PATH, else the onnxruntime wheel's)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from runtime_helpers import (convert, copy_package, golden_voxels, load_file, read_npy_frames, tes, torch_net,
                             torch_stream, write_voxel_safetensors)


@pytest.fixture(scope="module")
def pkg(mvsec_tes_export, tmp_path_factory):
    return convert(mvsec_tes_export, tmp_path_factory.mktemp("run") / "pkg")


@pytest.fixture(scope="module")
def clip(pkg):
    golden = load_file(str(pkg / "golden.safetensors"))
    left, right = golden_voxels(golden)
    disp = np.stack([golden[f"f{i:03d}/disparity"][0] for i in range(len(left))])
    return left, right, disp


def no_partial(parent):
    return not [p for p in parent.iterdir() if ".partial-" in p.name]


def test_run_writes_png_color_npy(pkg, clip, tmp_path):
    left, right, want = clip
    src = write_voxel_safetensors(tmp_path / "v.safetensors", left, right, t_us=50_000 * np.arange(1, len(left) + 1))
    out = tmp_path / "out"
    r = tes("run", pkg, "--events", src, "--out", out, "--color", "--npy", check=True)
    assert "wrote 8 frames" in r.stderr
    npy = read_npy_frames(out)
    assert npy.shape == want.shape and np.max(np.abs(npy - want)) <= 1e-4
    for i in range(len(want)):
        png = np.asarray(Image.open(out / "disparity" / f"{i:06d}.png"))
        assert png.dtype == np.uint16 and png.shape == want.shape[1:]
        expect = np.where(npy[i] > 0, np.floor(npy[i].astype(np.float64) * 256 + 0.5), 0)  # half away from zero
        assert np.array_equal(png, np.clip(expect, 0, 65535).astype(np.uint16))
        color = Image.open(out / "color" / f"{i:06d}.png")
        assert color.mode == "RGB" and color.size == (want.shape[2], want.shape[1])
    lines = (out / "frames.txt").read_text().split("\n")
    assert lines[0] == "0 50000" and lines[7] == "7 400000"
    assert no_partial(tmp_path)


def test_run_npy_sequence_equals_safetensors(pkg, clip, tmp_path):
    left, right, _ = clip
    np.save(tmp_path / "v.npy", np.stack([left, right], axis=1).astype(np.float32))
    a = tes("run", pkg, "--events", tmp_path / "v.npy", "--out", tmp_path / "a", "--npy")
    assert a.returncode == 0, a.stderr
    write_voxel_safetensors(tmp_path / "v.safetensors", left, right)
    tes("run", pkg, "--events", tmp_path / "v.safetensors", "--out", tmp_path / "b", "--npy",
        check=True)
    assert np.array_equal(read_npy_frames(tmp_path / "a"), read_npy_frames(tmp_path / "b"))


def test_run_events_npz_voxelised_with_model_bins(pkg, mvsec_tes_export, tmp_path):
    # Events moving right, the right view shifted by 5 px; voxelised by tes-events with the
    # model's 5 bins. torch on Python's voxel grids (tes_export.data.voxel) is the reference.
    from tes_export.data import voxel

    rng = np.random.default_rng(3)
    h, w, n = 72, 96, 6000
    cams = {}
    for side, shift in (("left", 0.0), ("right", -5.0)):
        t = np.sort(rng.integers(0, 200_000, n)).astype(np.int64)
        x = (rng.uniform(0, w, n) + shift + t * 2e-5) % w
        y = rng.uniform(0, h - 1, n)
        p = rng.choice(np.array([-1, 1], np.int8), n)
        cams[side] = (x.astype(np.float32), y.astype(np.float32), t, p)
    arrays = {f"{s}_{k}": v for s, c in cams.items() for k, v in zip("xytp", c)}
    np.savez(tmp_path / "ev.npz", height=np.array(h), width=np.array(w), **arrays)
    out = tmp_path / "out"
    tes("run", pkg, "--events", tmp_path / "ev.npz", "--out", out, "--npy", check=True)
    got = read_npy_frames(out)
    ends = [int(line.split()[1]) for line in (out / "frames.txt").read_text().split("\n") if line]
    assert len(ends) == len(got) >= 3
    grids = {s: np.stack([voxel.voxel_grid(*cams[s], te - 50_000, te, 5, h, w) for te in ends]).astype(np.float32)
             for s in cams}
    want = torch_stream(torch_net(mvsec_tes_export), grids["left"], grids["right"])
    assert np.max(np.abs(got - want)) <= 1e-3


def moving_clip(frames, h=72, w=96, bins=5, seed=7):
    """A sparse texture drifting right 1 px a frame (wrapping), right view 8 px to the left."""
    rng = np.random.default_rng(seed)
    base = rng.standard_normal((bins, h, w)) * (rng.random((bins, h, w)) < 0.15)
    left, right = [], []
    for i in range(frames):
        for out, s in ((left, i), (right, i + 8)):
            v = np.roll(base, s, axis=2)
            nz = v != 0
            v = np.where(nz, (v - v[nz].mean()) / v[nz].std(), 0)
            out.append(v.astype(np.float32))
    return np.stack(left), np.stack(right)


def test_200_frame_stream_finite_and_close_to_torch(pkg, mvsec_tes_export, tmp_path):
    left, right = moving_clip(200)
    src = write_voxel_safetensors(tmp_path / "long.safetensors", left, right)
    tes("run", pkg, "--events", src, "--out", tmp_path / "out", "--npy", check=True)
    got = read_npy_frames(tmp_path / "out")
    assert got.shape == (200, 72, 96) and np.isfinite(got).all()
    want = torch_stream(torch_net(mvsec_tes_export), left, right)
    err = np.abs(got - want).max(axis=(1, 2))
    assert err.max() <= 1e-3, f"max error {err.max()} px at frame {int(err.argmax())}"


@pytest.mark.parametrize("case,message", [
    ("bins", "time bins"),
    ("size", "expected shape"),
    ("nan", "NaN"),
])
def test_run_refuses_bad_voxel_grids(pkg, clip, tmp_path, case, message):
    left, right, _ = clip
    if case == "bins":
        left, right = left[:, :4], right[:, :4]
    elif case == "size":
        left, right = left[:, :, :60], right[:, :, :60]
    else:
        left = left.copy()
        left[3, 1, 5, 5] = np.nan
    src = write_voxel_safetensors(tmp_path / "v.safetensors", left, right)
    r = tes("run", pkg, "--events", src, "--out", tmp_path / "out")
    assert r.returncode != 0 and message in r.stderr, r.stderr
    assert "panicked" not in r.stderr
    assert not (tmp_path / "out").exists() and no_partial(tmp_path)


def test_run_refuses_existing_out_other_version_and_missing_ort(pkg, clip, tmp_path):
    left, right, _ = clip
    src = write_voxel_safetensors(tmp_path / "v.safetensors", left, right)
    (tmp_path / "exists").mkdir()
    r = tes("run", pkg, "--events", src, "--out", tmp_path / "exists")
    assert r.returncode != 0 and "already exists" in r.stderr
    other = copy_package(pkg, tmp_path / "v2")
    m = json.loads((other / "manifest.json").read_text())
    m["format_version"] = 2
    (other / "manifest.json").write_text(json.dumps(m))
    r = tes("run", other, "--events", src, "--out", tmp_path / "o2")
    assert r.returncode != 0 and "format version 2" in r.stderr, r.stderr
    r = tes("run", pkg, "--events", src, "--out", tmp_path / "o3", env_drop=("ORT_DYLIB_PATH",))
    # tes() always sets ORT_DYLIB_PATH; dropped here, tes finds the library itself (the repository's
    # .venv or python3's onnxruntime wheel) and says where; with none to find it runs on tract or
    # says how to get one (tests/test_deploy.py).
    assert r.returncode == 0 and "ONNX Runtime: " in r.stderr and "(ort split" in r.stderr, r.stderr
    assert not (tmp_path / "o2").exists() and no_partial(tmp_path)


def test_bench_reports_every_step_and_memory(pkg):
    r = tes("bench", pkg, "--frames", "2", "--first-frames", "1", "--no-python", "--json", check=True)
    report = json.loads(r.stdout)
    runs = {(x["backend"], x["mode"]): x for x in report["runtime"]}
    assert set(runs) == {("ort", "split"), ("ort", "fused"), ("tract", "split"), ("tract", "fused")}
    manifest = json.loads((pkg / "manifest.json").read_text())
    subgraphs = [s["file"] for s in manifest["plan"] if s["kind"] == "subgraph"]
    for (backend, mode), x in runs.items():
        labels = [s["step"] for s in x["steps"]]
        if mode == "split":
            assert [lab for lab in labels if lab.endswith(".onnx")] == subgraphs
            assert set(x["custom_ops_ms"]) == {"SpatialWarp", "CostVolumeWarp", "Entropy", "EntropyFusion",
                                               "DisparityRegression"}
        else:
            assert labels == [manifest["fused_graph"]]
        assert x["temporal_frame"]["mean_ms"] > 0 and x["fps"] > 0 and x["vm_hwm_mib"] > 10
        steps_total = sum(s["mean_ms"] for s in x["steps"])
        assert steps_total <= x["temporal_frame"]["mean_ms"] * 1.05
    assert "ort_split_over_fused" in report["ratios"]
