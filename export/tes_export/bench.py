"""The PyTorch-eager and onnxruntime-Python side of ``tes bench``.

``python -m tes_export.bench --package PKG [--frames N] [--threads 2]`` builds the network of the
package's ``manifest.json`` config, loads the package's ``weights.safetensors`` (initializer
names are the torch parameter names, docs/contract.md), exports the ``--ops standard`` graph at
the package's padded size into a temporary directory, and times one stream (state carried) in
torch eager and in onnxruntime-Python, both with ``threads`` intra-op threads. Prints one JSON
object on stdout (milliseconds); ``tes bench`` reads it and prints the ratios.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path


def _load_net(package: Path):
    import torch
    from safetensors.torch import load_file

    from .export import build_network, load_any_config

    manifest = json.loads((package / "manifest.json").read_text())
    with tempfile.TemporaryDirectory() as tmp:
        cfg_path = Path(tmp) / "config.json"
        cfg_path.write_text(json.dumps(manifest["config"]))
        cfg = load_any_config(cfg_path)
    net = build_network(cfg).eval()
    weights = load_file(str(package / manifest.get("weights", "weights.safetensors")))
    own = net.state_dict()
    usable = {k: v for k, v in weights.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    net.load_state_dict(usable, strict=False)
    size = manifest["input"]
    return net, cfg, size, len(usable), len(own)


def _clip(cfg, h: int, w: int, frames: int):
    from .export import golden_inputs

    return golden_inputs(cfg, h, w, frames, seed=0)


def _stats(times_s: list[float]) -> dict:
    ms = sorted(t * 1e3 for t in times_s)
    return {
        "mean_ms": sum(ms) / len(ms),
        "median_ms": ms[len(ms) // 2],
        "min_ms": ms[0],
        "frames": len(ms),
    }


def bench_torch(net, clip, first_repeats: int) -> dict:
    import torch

    _, _, h, w = clip[0][0].shape
    with torch.no_grad():
        net.step(*clip[0], None)  # warm-up
        first = []
        for i in range(first_repeats):
            t0 = time.perf_counter()
            net.step(*clip[i % len(clip)], net.initial_state(1, h, w))
            first.append(time.perf_counter() - t0)
        state = net.initial_state(1, h, w)
        _, state, _ = net.step(*clip[0], state)
        temporal = []
        for vl, vr in clip[1:]:
            t0 = time.perf_counter()
            _, state, _ = net.step(vl, vr, state)
            temporal.append(time.perf_counter() - t0)
    return {"first": _stats(first), "temporal": _stats(temporal)}


def bench_onnxruntime(net, cfg, size: dict, clip, threads: int, first_repeats: int) -> dict:
    import numpy as np
    import onnxruntime as ort

    from .export import export_onnx

    h, w = size["padded_height"], size["padded_width"]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.onnx"
        export_onnx(net, path, h, w, "standard", (size["height"], size["width"]))
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    state_names = [i.name for i in sess.get_inputs() if i.name.startswith("prev_")]
    zeros = {i.name: np.zeros(i.shape, np.float32) for i in sess.get_inputs() if i.name.startswith("prev_")}
    outs = [o.name for o in sess.get_outputs()]

    def step(vl, vr, state):
        feed = {"voxel_left": vl.numpy(), "voxel_right": vr.numpy(), **state}
        res = dict(zip(outs, sess.run(None, feed)))
        return {n: res["next_" + n[len("prev_"):]] for n in state_names}

    step(*clip[0], zeros)  # warm-up
    first = []
    for i in range(first_repeats):
        t0 = time.perf_counter()
        step(*clip[i % len(clip)], zeros)
        first.append(time.perf_counter() - t0)
    state = step(*clip[0], zeros)
    temporal = []
    for vl, vr in clip[1:]:
        t0 = time.perf_counter()
        state = step(vl, vr, state)
        temporal.append(time.perf_counter() - t0)
    return {"first": _stats(first), "temporal": _stats(temporal)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tes_export.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--package", type=Path, required=True, help="model package directory (manifest.json)")
    ap.add_argument("--frames", type=int, default=5, help="temporal frames timed (after one warm-up)")
    ap.add_argument("--first", type=int, default=3, help="first (stateless) frames timed")
    ap.add_argument("--threads", type=int, default=2, help="intra-op threads (torch and onnxruntime)")
    ap.add_argument("--skip", choices=("torch", "onnxruntime"), action="append", default=[])
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    try:
        net, cfg, size, loaded, total = _load_net(args.package)
    except (OSError, KeyError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    clip = _clip(cfg, size["padded_height"], size["padded_width"], args.frames + 1)
    result = {
        "threads": args.threads,
        "torch_version": torch.__version__,
        "size": size,
        "weights_loaded": loaded,
        "parameters_in_network": total,
    }
    if "torch" not in args.skip:
        result["torch"] = bench_torch(net, clip, args.first)
    if "onnxruntime" not in args.skip:
        import onnxruntime

        result["onnxruntime_python"] = bench_onnxruntime(net, cfg, size, clip, args.threads, args.first)
        result["onnxruntime_version"] = onnxruntime.__version__
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
