"""Voxel-grid benchmark: Rust (tes-events, one core) against numpy (export/tes_export/data/voxel.py)
on the same events in the same run, at DSEC size (480 x 640, 15 bins, 50 ms window).

    python tests/bench_voxel.py [--events 3000000] [--reps 5] [--uniform]

Builds and runs ``cargo run --release -p tes-events --example voxel_bench`` (the Rust timing),
times voxel.py on the same events, checks the two grids agree, prints one JSON line.
Events are "realistic" by default: clustered on moving edges (DSEC windows are), with rectified
(fractional) coordinates; ``--uniform`` spreads them uniformly (cache worst case).
Not a test (pytest does not collect it: its name does not start with test_).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "export"))
from tes_export.data.voxel import voxel_grid  # noqa: E402

H, W, B, T0, T1 = 480, 640, 15, 1_000_000, 1_050_000


def make_events(n: int, uniform: bool, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(T0, T1, n)).astype(np.int64)
    if uniform:
        x = rng.uniform(0, W - 1, n)
        y = rng.uniform(0, H - 1, n)
    else:
        # 400 edge segments translating over the window: events cluster along lines, as in DSEC.
        k = 400
        seg = rng.integers(0, k, n)
        cx, cy = rng.uniform(0, W, k), rng.uniform(0, H, k)
        ang = rng.uniform(0, np.pi, k)
        vx, vy = rng.normal(0, 300, k), rng.normal(0, 150, k)  # px/s
        s = rng.uniform(-25, 25, n)
        dt = (t - T0) * 1e-6
        x = cx[seg] + s * np.cos(ang[seg]) + vx[seg] * dt + rng.normal(0, 0.7, n)
        y = cy[seg] + s * np.sin(ang[seg]) + vy[seg] * dt + rng.normal(0, 0.7, n)
        x, y = np.clip(x, -0.5, W - 0.5), np.clip(y, -0.5, H - 0.5)
    p = np.where(rng.random(n) < 0.5, 1, -1).astype(np.int8)
    return x.astype(np.float32), y.astype(np.float32), t, p


def build_bench() -> Path:
    cmd = ["cargo", "build", "--release", "-p", "tes-events", "--example", "voxel_bench", "--message-format=json"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"cargo build failed:\n{r.stderr}")
    for line in r.stdout.splitlines():
        m = json.loads(line)
        if m.get("reason") == "compiler-artifact" and m.get("target", {}).get("name") == "voxel_bench" and m.get("executable"):
            return Path(m["executable"])
    sys.exit("cargo did not report the voxel_bench executable")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--events", type=int, default=3_000_000)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--uniform", action="store_true")
    a = ap.parse_args()
    exe = build_bench()
    x, y, t, p = make_events(a.events, a.uniform)
    with tempfile.TemporaryDirectory() as d:
        pre = os.path.join(d, "ev")
        x.tofile(pre + "_x.f32"); y.tofile(pre + "_y.f32"); t.tofile(pre + "_t.i64"); p.tofile(pre + "_p.i8")
        out = os.path.join(d, "grid.f32")
        # One core for the Rust kernel (it is single-threaded; taskset makes that explicit).
        cmd = [str(exe), pre, str(T0), str(T1), str(B), str(H), str(W), str(a.reps), out]
        if subprocess.run(["which", "taskset"], capture_output=True).returncode == 0:
            cmd = ["taskset", "-c", "0"] + cmd
        r = subprocess.run(cmd, capture_output=True, text=True, check=True)
        rust = json.loads(r.stdout)
        g_rust = np.fromfile(out, dtype=np.float32).reshape(B, H, W)
    times, cpu = [], []
    for _ in range(max(1, min(a.reps, 3))):
        c, s = time.thread_time(), time.perf_counter()
        g_np = voxel_grid(x, y, t, p, T0, T1, B, H, W)
        times.append(time.perf_counter() - s)
        cpu.append(time.thread_time() - c)
    np_s = sorted(times)[len(times) // 2]
    np_cpu = sorted(cpu)[len(cpu) // 2]
    diff = float(np.abs(g_np - g_rust).max())
    res = dict(
        events=a.events, distribution="uniform" if a.uniform else "edges", size=[B, H, W],
        rust_events_per_s=rust["events_per_s"], rust_median_s=rust["median_s"],
        numpy_events_per_s=a.events / np_s, numpy_median_s=np_s,
        speedup=np_s / rust["median_s"],
        # thread CPU time: what the kernels cost when the machine is shared (wall time is not)
        rust_cpu_events_per_s=a.events / rust["cpu_median_s"] if rust.get("cpu_median_s") else None,
        numpy_cpu_events_per_s=a.events / np_cpu,
        cpu_speedup=np_cpu / rust["cpu_median_s"] if rust.get("cpu_median_s") else None,
        max_abs_diff=diff,
        nonzero_cells=int((g_np != 0).sum()),
    )
    print(json.dumps(res))


if __name__ == "__main__":
    main()
