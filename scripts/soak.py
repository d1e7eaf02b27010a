#!/usr/bin/env python3
"""Long-stream soak of `tes run`: peak memory must not grow with the number of frames.

Writes a voxel sequence `[T, 2, B, H, W]` of T frames as a sparse `.npy` (the header, then a
hole of zeros: a 10,000-frame MVSEC-size file declares 36 GB and takes no disk), runs
`tes run` over it, and samples the process's resident memory (VmRSS) and peak (VmHWM) from
/proc while it runs, against the number of frames written so far. Prints one line per sample
and a summary; exit status 1 when the peak RSS late in the run exceeds the peak after the
first tenth by more than `--tolerance-mib`.

Models:
  --package PKG        an existing package (its input size and bins are taken from the manifest)
  --light H W B        builds a small step package of that sensor size: the TES step graph's
                       interface (voxel_left / voxel_right, one carried state, disparity) with
                       elementwise ops only, so a 10,000-frame run at the MVSEC size takes minutes
                       and what is measured is the reading and writing around the model.

  python scripts/soak.py --light 260 346 5 --frames 10000 --work /tmp/soak
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def padded(n: int, k: int = 4) -> int:
    return (n + k - 1) // k * k


def light_package(work: Path, h: int, w: int, b: int, tes: str) -> Path:
    import onnx
    from onnx import TensorProto, helper

    ph, pw = padded(h), padded(w)
    vox = [1, b, ph, pw]
    nodes = [
        helper.make_node("Sub", ["voxel_left", "voxel_right"], ["d"]),
        # The carried state decays towards the newest difference (a recurrence, so state flows).
        helper.make_node("Mul", ["prev_f", "half"], ["kept"]),
        helper.make_node("Add", ["d", "kept"], ["next_f"]),
        helper.make_node("ReduceMean", ["next_f"], ["m"], axes=[1], keepdims=0),
        helper.make_node("Abs", ["m"], ["disparity"]),
    ]
    graph = helper.make_graph(
        nodes,
        "soak_step",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, vox) for n in ("voxel_left", "voxel_right", "prev_f")],
        [
            helper.make_tensor_value_info("disparity", TensorProto.FLOAT, [1, ph, pw]),
            helper.make_tensor_value_info("next_f", TensorProto.FLOAT, vox),
        ],
        [helper.make_tensor("half", TensorProto.FLOAT, [], [0.5])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 9
    for k, v in {
        "tes.config": json.dumps({"max_disp": 48, "bins": b}),
        "tes.input": json.dumps({"height": h, "width": w, "padded_height": ph, "padded_width": pw}),
        "tes.states": json.dumps([{"input": "prev_f", "output": "next_f"}]),
    }.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(model)
    src = work / "light.onnx"
    onnx.save(model, src)
    pkg = work / "light-pkg"
    subprocess.run([tes, "convert", str(src), "--out", str(pkg)], check=True)
    return pkg


def sparse_npy(path: Path, shape: list) -> int:
    """An .npy header for float32 `shape` (C order), then a hole up to the declared length."""
    dims = "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"
    header = "{'descr': '<f4', 'fortran_order': False, 'shape': %s, }" % dims
    header += " " * ((64 - (10 + len(header) + 1) % 64) % 64) + "\n"
    data = 4
    for d in shape:
        data *= d
    with open(path, "wb") as f:
        f.write(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode())
        f.truncate(10 + len(header) + data)
    return data


def status(pid: int) -> dict:
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                out[k] = int(v.split()[0]) / 1024.0  # MiB
    except (FileNotFoundError, ProcessLookupError):
        pass
    return out


def frames_written(staging: Path) -> int:
    try:
        return sum(1 for _ in os.scandir(staging / "disparity"))
    except FileNotFoundError:
        return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--package", type=Path)
    ap.add_argument("--light", type=int, nargs=3, metavar=("H", "W", "B"))
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--tes", default=os.environ.get("TES_BIN", "target/debug/tes"))
    ap.add_argument("--backend", default="ort")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--interval", type=float, default=1.0, help="seconds between samples")
    ap.add_argument("--tolerance-mib", type=float, default=16.0)
    a = ap.parse_args()
    if (a.package is None) == (a.light is None):
        ap.error("give exactly one of --package and --light")
    a.work.mkdir(parents=True, exist_ok=True)
    pkg = a.package or light_package(a.work, *a.light, a.tes)
    manifest = json.loads((pkg / "manifest.json").read_text())
    size = manifest["input"]
    bins = next(t["shape"][1] for t in manifest["inputs"] if t["name"] == "voxel_left")
    shape = [a.frames, 2, bins, size["height"], size["width"]]
    voxels = a.work / "voxels.npy"
    data = sparse_npy(voxels, shape)
    out = a.work / "out"
    if out.exists():
        sys.exit(f"{out} exists; remove it first")
    cmd = [a.tes, "run", str(pkg), "--events", str(voxels), "--out", str(out), "--backend", a.backend,
           "--threads", str(a.threads)]
    print(f"input {voxels}: shape {shape}, {data / 2**30:.1f} GiB declared (sparse)", flush=True)
    print(" ".join(cmd), flush=True)
    t0 = time.time()
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    staging = a.work / f".out.partial-{p.pid}"
    samples = []
    while p.poll() is None:
        s = status(p.pid)
        n = frames_written(staging)
        if "VmRSS" in s:
            samples.append((time.time() - t0, n, s["VmRSS"], s["VmHWM"]))
            print(f"{samples[-1][0]:8.1f} s  {n:6d} frames  RSS {s['VmRSS']:7.1f} MiB  peak {s['VmHWM']:7.1f} MiB",
                  flush=True)
        time.sleep(a.interval)
    err = p.stderr.read()
    wall = time.time() - t0
    if p.returncode != 0:
        print(err, file=sys.stderr)
        return 1
    written = sum(1 for _ in os.scandir(out / "disparity"))
    early = [s for s in samples if s[1] >= max(1, a.frames // 10)]
    if written != a.frames or not early:
        print(f"wrote {written} frames of {a.frames}; {len(samples)} samples", file=sys.stderr)
        return 1
    first_tenth = early[0][3]
    final = samples[-1]
    growth = final[3] - first_tenth
    print(err.strip())
    print(json.dumps({
        "frames": a.frames, "shape": shape, "declared_gib": round(data / 2**30, 2), "wall_s": round(wall, 1),
        "fps": round(a.frames / wall, 1), "peak_mib_after_first_tenth": round(first_tenth, 1),
        "peak_mib_at_end": round(final[3], 1), "rss_mib_at_end": round(final[2], 1),
        "peak_growth_mib": round(growth, 1), "samples": len(samples),
    }))
    return 0 if growth <= a.tolerance_mib else 1


if __name__ == "__main__":
    sys.exit(main())
