"""Measures what static int8 quantization (ONNX Runtime's QDQ tooling) does to a `--ops standard`
TES graph on onnxruntime's CPU provider: frame time fp32 vs int8 in one process, the time per
operator kind from onnxruntime's profiler (convolutions split 2-D / 3-D), and the disparity the
int8 graph adds against fp32 on an evaluation sequence. Calibration uses other sequences (never
the evaluation one). Voxel sequences are `tes voxelize` output (`.npy`, [T, 2, B, H, W]).

    python scripts/int8_probe.py --model STD/model.onnx --calibration A.npy,B.npy --eval E.npy \
        --frames 8 --out /tmp/int8

docs/runtime.md ("int8 on ONNX Runtime") has the figures and the commands that made the inputs.
"""

import argparse
import collections
import json
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process


def session(path, threads, profile_prefix=None):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    if profile_prefix:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def run_sequence(sess, model, voxels, frames):
    """Runs `frames` windows with the state carried; returns the feeds, disparities, times."""
    shapes = {i.name: [d.dim_value for d in i.type.tensor_type.shape.dim] for i in model.graph.input}
    outputs = [o.name for o in model.graph.output]
    height, width = shapes["voxel_left"][2:]
    state = {k: np.zeros(s, np.float32) for k, s in shapes.items() if k.startswith("prev_")}
    feeds, disparities, times = [], [], []
    for t in range(min(frames, voxels.shape[0])):
        feed = dict(state)
        for side, name in enumerate(["voxel_left", "voxel_right"]):
            x = np.zeros(shapes[name], np.float32)
            b, h, w = voxels[t, side].shape
            x[0, :, :h, :w] = voxels[t, side][:, :height, :width]
            feed[name] = x
        feeds.append({k: v.copy() for k, v in feed.items()})
        t0 = time.perf_counter()
        result = dict(zip(outputs, sess.run(outputs, feed)))
        times.append(time.perf_counter() - t0)
        disparities.append(result["disparity"])
        state = {k: result["next_" + k[len("prev_"):]] for k in state}
    return feeds, disparities, times


def op_times_ms(path, feeds, threads, prefix):
    """Mean ms per frame by operator kind (convolutions as OP/2D or OP/3D) over `feeds`."""
    sess = session(path, threads, prefix)
    for f in feeds:
        sess.run(None, f)
    agg = collections.Counter()
    for e in json.load(open(sess.end_profiling())):
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            op = e["args"]["op_name"]
            # The optimiser renames and fuses nodes: the kernel's first input gives the rank.
            shapes = [list(v.values())[0] for v in e["args"].get("input_type_shape", [])]
            if "Conv" in op and shapes:
                op = f"{op}/{len(shapes[0]) - 2}D"
            agg[op] += e["dur"] / 1000 / len(feeds)
    return dict(agg.most_common())


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, type=Path, help="a `--ops standard` model.onnx")
    ap.add_argument("--calibration", required=True, help="voxel .npy files, comma separated")
    ap.add_argument("--eval", required=True, type=Path, help="voxel .npy of the evaluation sequence")
    ap.add_argument("--frames", type=int, default=8, help="windows per sequence")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    ap.add_argument("--out", required=True, type=Path, help="folder for the fp32/int8 graphs and profiles")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    pre, int8 = a.out / "fp32.onnx", a.out / "int8.onnx"
    # BatchNorm folded into the convolutions first, so each quantizes as one QLinearConv.
    quant_pre_process(str(a.model), str(pre), skip_symbolic_shape=True)
    model = onnx.load(pre)
    fp32 = session(pre, a.threads)
    calib = [f for p in a.calibration.split(",") for f in run_sequence(fp32, model, np.load(p, mmap_mode="r"), a.frames)[0]]

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(calib)

        def get_next(self):
            return next(self.it, None)

    quantize_static(str(pre), str(int8), Reader(), quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8, op_types_to_quantize=["Conv"], per_channel=True,
                    calibrate_method=CalibrationMethod.MinMax)
    ev = np.load(a.eval, mmap_mode="r")
    feeds, d32, t32 = run_sequence(fp32, model, ev, a.frames)
    _, d8, t8 = run_sequence(session(int8, a.threads), onnx.load(int8), ev, a.frames)
    diff = [float(np.abs(x - y).mean()) for x, y in zip(d32, d8)]
    report = {
        "frames": len(diff),
        "fp32_frame_ms": 1000 * float(np.median(t32[1:])),
        "int8_frame_ms": 1000 * float(np.median(t8[1:])),
        "int8_added_mean_abs_px": float(np.mean(diff)),
        "int8_added_max_abs_px": float(max(np.abs(x - y).max() for x, y in zip(d32, d8))),
        "fp32_ms_by_op": op_times_ms(pre, feeds[1:4], a.threads, str(a.out / "prof32")),
        "int8_ms_by_op": op_times_ms(int8, feeds[1:4], a.threads, str(a.out / "prof8")),
    }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
