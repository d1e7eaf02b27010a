"""Helpers of the runtime and conformance tests: the `tes` binary with ONNX Runtime found,
packages converted from the session's exports, golden clips as voxel sequences, and a torch
stream of the same network."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

from conftest import tes_binary

ROOT = Path(__file__).resolve().parents[1]
STATES = ("feat_left", "feat_right", "cost", "entropy", "valid")


def ort_library() -> str:
    """$ORT_DYLIB_PATH, else the onnxruntime wheel's library (what scripts/setup.sh exports)."""
    if os.environ.get("ORT_DYLIB_PATH"):
        return os.environ["ORT_DYLIB_PATH"]
    import onnxruntime

    return str(Path(onnxruntime.__file__).parent / "capi" / "libonnxruntime.so.1.31.1")


def tes(*args, env_drop=(), check=False, timeout=900) -> subprocess.CompletedProcess:
    env = dict(os.environ, ORT_DYLIB_PATH=ort_library())
    for k in env_drop:
        env.pop(k, None)
    r = subprocess.run([str(tes_binary()), *map(str, args)], capture_output=True, text=True, env=env,
                       timeout=timeout)
    if check:
        assert r.returncode == 0, f"tes {' '.join(map(str, args))} failed ({r.returncode}):\n{r.stderr[-4000:]}"
    return r


def convert(export_dir: Path, out: Path, weights: Path | None = None) -> Path:
    args = ["convert", export_dir / "model.onnx", "--out", out, "--golden", export_dir / "golden.safetensors"]
    if weights is not None:
        args += ["--weights", weights]
    tes(*args, check=True)
    return out


def golden_voxels(golden: dict) -> tuple[np.ndarray, np.ndarray]:
    frames = sorted({k.split("/")[0] for k in golden})
    left = np.stack([golden[f"{f}/voxel_left"][0] for f in frames])
    right = np.stack([golden[f"{f}/voxel_right"][0] for f in frames])
    return left, right


def write_voxel_safetensors(path: Path, left: np.ndarray, right: np.ndarray, t_us=None) -> Path:
    tensors = {"voxel_left": np.ascontiguousarray(left, np.float32),
               "voxel_right": np.ascontiguousarray(right, np.float32)}
    if t_us is not None:
        tensors["t_us"] = np.asarray(t_us, np.int64)
    save_file(tensors, str(path))
    return path


def read_npy_frames(out: Path) -> np.ndarray:
    files = sorted((out / "npy").glob("*.npy"))
    return np.stack([np.load(f) for f in files])


def torch_net(export_dir: Path):
    """The exported network in torch eager: rebuilt as the exporter builds it (seed 0, the
    golden statistics of `golden_weights`), checked against the export's golden clip."""
    import torch
    from safetensors import safe_open

    from tes_export.config import load_config
    from tes_export.export import golden_weights
    from tes_export.network import TESNet

    with safe_open(str(export_dir / "golden.safetensors"), "np") as f:
        meta = f.metadata()
    torch.manual_seed(0)
    net = TESNet(load_config(meta["config"])).eval()
    golden_weights(net, 0)
    golden = load_file(str(export_dir / "golden.safetensors"))
    left, right = golden_voxels(golden)
    want = np.stack([golden[f"f{i:03d}/disparity"][0] for i in range(len(left))])
    assert np.max(np.abs(torch_stream(net, left, right) - want)) <= 1e-5, "torch net differs from the export"
    return net


def torch_stream(net, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Disparity of every frame of a [T,B,H,W] pair, state carried, torch eager."""
    import torch

    out, state = [], None
    with torch.no_grad():
        for vl, vr in zip(left, right):
            d, state, _ = net.step(torch.from_numpy(vl[None].copy()), torch.from_numpy(vr[None].copy()), state)
            out.append(d[0].numpy())
    return np.stack(out)


def copy_package(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


__all__ = ["tes", "convert", "golden_voxels", "write_voxel_safetensors", "read_npy_frames", "torch_net",
           "torch_stream", "copy_package", "load_file", "ort_library", "ROOT", "STATES"]


def conformance(*args, timeout=900):
    """`tes conformance ARGS --json`: the process and its parsed report (a test failure, with
    the output's tail, when it printed no JSON)."""
    import pytest

    r = tes("conformance", *args, "--json", timeout=timeout)
    try:
        report = json.loads(r.stdout)
    except json.JSONDecodeError:
        pytest.fail(f"tes conformance printed no JSON (rc {r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}")
    return r, report


def assert_conforms(r, report, frames: int, runs: list[str], named: list[str], disp_tol: float) -> None:
    """Every run (backend x mode) matched the golden clip over `frames` frames: every named
    tensor compared on every frame, disparity within `disp_tol` px, no divergence; the runs
    agree pairwise within the same tolerance."""
    assert r.returncode == 0 and report["ok"], report["failures"]
    assert report["frames"] == frames
    assert [run["label"] for run in report["runs"]] == runs
    for run in report["runs"]:
        c = run["vs_golden"]
        names = {t["name"]: t for t in c["tensors"]}
        missing = [n for n in named if n not in names]
        assert not missing, f"{run['label']}: not compared: {missing}"
        assert all(names[n]["frames"] == frames for n in named), run["label"]
        assert names["disparity"]["max_abs"] <= disp_tol, (run["label"], names["disparity"])
        assert c["first_divergence"] is None and not c["missing"]
    assert len(report["pairwise"]) == len(runs) * (len(runs) - 1) // 2
    for p in report["pairwise"]:
        assert p["disparity_max_abs"] <= disp_tol, p
