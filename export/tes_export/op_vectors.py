"""Conformance vectors and benchmark graphs for the Rust kernels of the five ``tes`` operators.

``python -m tes_export.op_vectors --out DIR [--bench]`` writes, into a temporary directory that is
then renamed to ``DIR``:

- ``spatial_warp.safetensors``, ``cost_volume_warp.safetensors``, ``entropy.safetensors``,
  ``entropy_fusion.safetensors``, ``disparity_regression.safetensors``: for each case ``K``, the inputs ``K/<input>`` and the torch
  reference output ``K/out`` (``ops.*_ref``), small shapes with flows that have fractional and
  out-of-range parts; the reference is evaluated in float64 (see ``_ref64``);
- ``gridsample.safetensors``: the ONNX backend node tests of ``GridSample`` with SpatialWarp's
  semantics (linear, zeros padding, align_corners=1, 2-D), converted to a pixel flow: case ``K``
  has ``K/x`` (the input, zero-padded to a canvas that holds the output grid), ``K/flow`` (the
  grid's pixel coordinates minus the pixel's own) and ``K/expected`` (the case's output, which is
  the top-left ``H_out x W_out`` crop of SpatialWarp's output);
- ``four_ops.onnx`` and ``four_ops.safetensors``: a graph with the four state ``tes`` nodes, exported
  through ``ops`` (``export_mode("tes")``), its inputs and its torch outputs;
- ``single_{op}.onnx``: one ``tes`` node with dynamic dimensions (the per-case vectors go through
  each runtime with it); ``bad_*.onnx``: graphs each runtime must refuse with an error (a double
  input, statically mismatched shapes, a ``tes`` op name in the default domain, ``tes`` version 0);
- with ``--bench``: ``bench/{config}_{op}_{mode}.onnx`` for ``config`` in mvsec/dsec at the state
  shapes of that config and ``mode`` in tes/standard: one operator per graph, for the Rust
  benchmark (``cargo bench -p tes-ops-ort``).

The committed copy in ``custom-ops/testdata`` (without ``bench/``) is what ``cargo test`` reads;
``tests/test_ops_vectors.py`` checks that it still matches this module.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from safetensors.numpy import save_file

from . import ops
from .config import load_config, pad_to_multiple

OPSET = 20
SEED = 20240917


def _uniform(gen: torch.Generator, shape, lo: float, hi: float) -> torch.Tensor:
    return torch.rand(shape, generator=gen, dtype=torch.float32) * (hi - lo) + lo


def _with_far_outliers(gen: torch.Generator, flow: torch.Tensor, scale: float) -> torch.Tensor:
    """Replace ~5 % of the entries by values far outside the image (both signs)."""
    mask = torch.rand(flow.shape, generator=gen) < 0.05
    far = (torch.rand(flow.shape, generator=gen) * 2 - 1) * scale
    return torch.where(mask, far, flow)


def _ref64(fn, *args: torch.Tensor) -> torch.Tensor:
    """The torch reference evaluated in float64 on the float32 inputs, rounded to float32.

    In float32, grid_sample's normalise/unnormalise round trip alone moves a sample coordinate
    by ~1e-6 relative, i.e. ~1e-5 in the output for W ~ 70; float64 leaves only the kernel's
    own rounding in the comparison.
    """
    return fn(*(a.double() for a in args)).float()


def kernel_vectors() -> dict[str, dict[str, np.ndarray]]:
    """Per operator file, the named arrays (inputs and torch output) of every case."""
    gen = torch.Generator().manual_seed(SEED)
    files: dict[str, dict[str, np.ndarray]] = {}

    sw: dict[str, torch.Tensor] = {}
    for name, (n, c, h, w), spread in [
        ("small", (1, 2, 5, 7), 3.0),
        ("batch", (2, 3, 6, 9), 6.0),
        ("wide", (1, 1, 4, 70), 20.0),
    ]:
        x = torch.randn((n, c, h, w), generator=gen)
        flow = _with_far_outliers(gen, _uniform(gen, (n, 2, h, w), -spread, spread), 1000.0)
        sw[f"{name}/x"], sw[f"{name}/flow"] = x, flow
        sw[f"{name}/out"] = _ref64(ops.spatial_warp_ref, x, flow)
    # Integer flows land exactly on pixel centres (and on the image border).
    x = torch.randn((1, 2, 4, 5), generator=gen)
    flow = torch.randint(-5, 6, (1, 2, 4, 5), generator=gen).float()
    sw["integer/x"], sw["integer/flow"], sw["integer/out"] = x, flow, _ref64(ops.spatial_warp_ref, x, flow)
    files["spatial_warp"] = sw

    cw: dict[str, torch.Tensor] = {}
    for name, (n, c, d, h, w), spread in [
        ("small", (1, 2, 4, 5, 7), 2.5),
        ("batch", (2, 3, 6, 5, 8), 4.0),
        ("deep", (1, 1, 12, 3, 70), 8.0),
    ]:
        cost = torch.randn((n, c, d, h, w), generator=gen)
        sf = _with_far_outliers(gen, _uniform(gen, (n, 4, h, w), -spread, spread), 500.0)
        cw[f"{name}/cost"], cw[f"{name}/sf"] = cost, sf
        cw[f"{name}/out"] = _ref64(ops.cost_volume_warp_ref, cost, sf)
    files["cost_volume_warp"] = cw

    en: dict[str, torch.Tensor] = {}
    for name, shape, scale in [
        ("small", (1, 1, 4, 5, 7), 1.0),
        ("batch", (2, 1, 12, 6, 9), 5.0),
        ("peaked", (1, 1, 48, 3, 70), 40.0),
    ]:
        logits = torch.randn(shape, generator=gen) * scale
        en[f"{name}/logits"], en[f"{name}/out"] = logits, _ref64(ops.entropy_ref, logits)
    files["entropy"] = en

    ef: dict[str, torch.Tensor] = {}
    for name, (n, c, d, h, w) in [("small", (1, 2, 3, 4, 5)), ("batch", (2, 3, 4, 5, 6))]:
        cost = torch.randn((n, c, d, h, w), generator=gen)
        warped = torch.randn((n, c, d, h, w), generator=gen)
        wts = torch.rand((n, 2, h, w), generator=gen)
        ef[f"{name}/cost"], ef[f"{name}/warped_cost"], ef[f"{name}/w"] = cost, warped, wts
        ef[f"{name}/out"] = _ref64(ops.entropy_fusion_ref, cost, warped, wts)
    files["entropy_fusion"] = ef

    # A generator of its own, so that adding this operator left the other files' vectors as they were.
    gen = torch.Generator().manual_seed(SEED + 2)
    dr: dict[str, torch.Tensor] = {}
    for name, shape, scale in [
        ("small", (1, 1, 3, 4, 5), 2.0),
        ("batch", (2, 1, 6, 3, 4), 5.0),
        ("peaked", (1, 1, 12, 2, 9), 30.0),
    ]:
        logits = torch.randn(shape, generator=gen) * scale
        dr[f"{name}/logits"], dr[f"{name}/out"] = logits, _ref64(ops.disparity_regression_ref, logits)
    files["disparity_regression"] = dr

    return {k: {n: t.contiguous().numpy() for n, t in v.items()} for k, v in files.items()}


def gridsample_cases() -> dict[str, np.ndarray]:
    """The ONNX backend GridSample cases with SpatialWarp's semantics, as pixel flows."""
    import onnx
    from onnx.backend.test.case.node import gridsample

    captured: list[tuple[onnx.NodeProto, list[np.ndarray], list[np.ndarray], str]] = []

    def capture(node, inputs, outputs, name, **kwargs):
        captured.append((node, list(inputs), list(outputs), name))

    saved = gridsample.expect
    gridsample.expect = capture
    try:
        for attr, fn in inspect.getmembers(gridsample.GridSample, predicate=inspect.isfunction):
            if attr.startswith("export"):
                fn()
    finally:
        gridsample.expect = saved

    out: dict[str, np.ndarray] = {}
    for node, (x, grid), (y,), name in captured:
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        mode = attrs.get("mode", b"linear")
        mode = mode.decode() if isinstance(mode, bytes) else mode
        padding = attrs.get("padding_mode", b"zeros")
        padding = padding.decode() if isinstance(padding, bytes) else padding
        if mode not in ("linear", "bilinear") or padding != "zeros" or attrs.get("align_corners", 0) != 1:
            continue
        if x.ndim != 4:
            continue  # volumetric: CostVolumeWarp derives its disparity coordinate, no free grid
        n, c, h_in, w_in = x.shape
        _, h_out, w_out, _ = grid.shape
        hc, wc = max(h_in, h_out), max(w_in, w_out)
        # Zero-padding the input to the canvas is exactly zeros padding of the original image.
        canvas = np.zeros((n, c, hc, wc), np.float32)
        canvas[:, :, :h_in, :w_in] = x
        g = grid.astype(np.float64)
        px = (g[..., 0] + 1) / 2 * (w_in - 1)
        py = (g[..., 1] + 1) / 2 * (h_in - 1)
        flow = np.zeros((n, 2, hc, wc), np.float64)
        flow[:, 0, :h_out, :w_out] = px - np.arange(w_out)[None, None, :]
        flow[:, 1, :h_out, :w_out] = py - np.arange(h_out)[None, :, None]
        out[f"{name}/x"] = canvas
        out[f"{name}/flow"] = flow.astype(np.float32)
        out[f"{name}/expected"] = y.astype(np.float32)
    if not out:
        raise RuntimeError("no GridSample backend case with linear/zeros/align_corners=1 found in the onnx package")
    return out


SINGLE_OPS = {
    # op type: (file stem, input names and ranks)
    "SpatialWarp": ("spatial_warp", [("x", 4), ("flow", 4)], 4),
    "CostVolumeWarp": ("cost_volume_warp", [("cost", 5), ("sf", 4)], 5),
    "Entropy": ("entropy", [("logits", 5)], 4),
    "EntropyFusion": ("entropy_fusion", [("cost", 5), ("warped_cost", 5), ("w", 4)], 5),
    "DisparityRegression": ("disparity_regression", [("logits", 5)], 3),
}
# Symbolic dimensions shared across inputs (tract unifies them); sizes the op fixes (2, 4, 1)
# stay symbols too, so that a wrong size reaches the kernel's own check in ONNX Runtime.
_DIMS = {4: ["N", "K", "H", "W"], 5: ["N", "C", "D", "H", "W"]}


def _node_graph(op_type, inputs, out_rank, *, domain="tes", version=1, elem=None, shapes=None):
    """One-node model; ``inputs`` are (name, rank); dimensions are symbolic unless ``shapes``."""
    import onnx
    from onnx import TensorProto, helper

    elem = TensorProto.FLOAT if elem is None else elem
    vi = []
    for i, (name, rank) in enumerate(inputs):
        dims = shapes[i] if shapes else [f"{name}_{d}" if d == "K" else d for d in _DIMS[rank]]
        vi.append(helper.make_tensor_value_info(name, elem, dims))
    out = helper.make_tensor_value_info("out", elem, None)
    node = helper.make_node(op_type, [n for n, _ in inputs], ["out"], domain=domain)
    graph = helper.make_graph([node], f"single_{op_type}", vi, [out])
    opsets = [helper.make_opsetid("", OPSET)]
    if domain:
        opsets.append(helper.make_opsetid(domain, version))
    model = helper.make_model(graph, opset_imports=opsets)
    model.ir_version = 10
    return model


def write_adapter_graphs(out: Path) -> None:
    import onnx
    from onnx import TensorProto

    for op_type, (stem, inputs, out_rank) in SINGLE_OPS.items():
        onnx.save(_node_graph(op_type, inputs, out_rank), str(out / f"single_{stem}.onnx"))
    sw = SINGLE_OPS["SpatialWarp"]
    onnx.save(_node_graph("SpatialWarp", sw[1], 4, elem=TensorProto.DOUBLE), str(out / "bad_dtype.onnx"))
    onnx.save(
        _node_graph("SpatialWarp", sw[1], 4, shapes=[[1, 3, 4, 5], [1, 2, 4, 6]]),
        str(out / "bad_static_shape.onnx"),
    )
    onnx.save(_node_graph("SpatialWarp", sw[1], 4, domain=""), str(out / "bad_domain.onnx"))
    # The ops exist since tes version 1 (ONNX since-version rule: later versions keep them).
    onnx.save(_node_graph("SpatialWarp", sw[1], 4, version=0), str(out / "bad_version.onnx"))


class FourOps(nn.Module):
    """All four tes operators in one graph, chained the way the step uses them."""

    def forward(self, feat, flow, prev_cost, sf, logits, cost, w):
        warped_feat = ops.spatial_warp(feat, flow, tag="warped_feat")
        entropy = ops.entropy(logits, tag="entropy")
        warped_entropy = ops.spatial_warp(entropy, flow, tag="warped_entropy")
        warped_cost = ops.cost_volume_warp(prev_cost, sf, tag="warped_cost")
        fused = ops.entropy_fusion(cost, warped_cost, w, tag="fused_cost")
        return warped_feat, warped_entropy, fused


FOUR_OPS_INPUTS = ("feat", "flow", "prev_cost", "sf", "logits", "cost", "w")
FOUR_OPS_OUTPUTS = ("warped_feat", "warped_entropy", "fused_cost")


def four_ops_inputs(gen: torch.Generator, c=3, cc=2, d=5, h=6, w=8) -> tuple[torch.Tensor, ...]:
    return (
        torch.randn((1, c, h, w), generator=gen),
        _uniform(gen, (1, 2, h, w), -3, 3),
        torch.randn((1, cc, d, h, w), generator=gen),
        _uniform(gen, (1, 4, h, w), -3, 3),
        torch.randn((1, 1, d, h, w), generator=gen) * 3,
        torch.randn((1, cc, d, h, w), generator=gen),
        torch.rand((1, 2, h, w), generator=gen),
    )


def export_graph(module: nn.Module, args, path: Path, mode: str, input_names, output_names) -> None:
    from .export import torch_export

    torch_export(module, args, path, mode, input_names, output_names)


class _One(nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, *args):
        return self.fn(*args)


def bench_shapes(config_name: str) -> dict[str, dict[str, tuple[int, ...]]]:
    """Input shapes of each operator at a config's state shapes (padded input, 1/4 resolution)."""
    cfg = load_config(config_name)
    ph, pw = pad_to_multiple(cfg.input_height), pad_to_multiple(cfg.input_width)
    h, w, d = ph // 4, pw // 4, cfg.disp_levels
    cf, cc = cfg.feature_channels, cfg.cost_channels
    return {
        "spatial_warp": {"x": (1, cf, h, w), "flow": (1, 2, h, w)},
        "cost_volume_warp": {"cost": (1, cc, d, h, w), "sf": (1, 4, h, w)},
        "entropy": {"logits": (1, 1, d, h, w)},
        "entropy_fusion": {"cost": (1, cc, d, h, w), "warped_cost": (1, cc, d, h, w), "w": (1, 2, h, w)},
        "disparity_regression": {"logits": (1, 1, d, h, w)},
    }


def write_bench_graphs(out: Path) -> None:
    fns = {
        "spatial_warp": ops.spatial_warp,
        "cost_volume_warp": ops.cost_volume_warp,
        "entropy": ops.entropy,
        "entropy_fusion": ops.entropy_fusion,
        "disparity_regression": ops.disparity_regression,
    }
    out.mkdir(parents=True, exist_ok=True)
    index = {}
    for config in ("mvsec", "dsec"):
        for op, shapes in bench_shapes(config).items():
            args = [torch.zeros(s) for s in shapes.values()]
            for mode in ("tes", "standard"):
                name = f"{config}_{op}_{mode}.onnx"
                export_graph(_One(fns[op]), args, out / name, mode, shapes.keys(), ["out"])
            index[f"{config}_{op}"] = {k: list(v) for k, v in shapes.items()}
    (out / "shapes.json").write_text(json.dumps(index, indent=1) + "\n")


def write_all(out: Path, bench: bool) -> None:
    for name, arrays in kernel_vectors().items():
        save_file(arrays, str(out / f"{name}.safetensors"))
    save_file(gridsample_cases(), str(out / "gridsample.safetensors"))
    write_adapter_graphs(out)
    gen = torch.Generator().manual_seed(SEED + 1)
    args = four_ops_inputs(gen)
    export_graph(FourOps(), args, out / "four_ops.onnx", "tes", FOUR_OPS_INPUTS, FOUR_OPS_OUTPUTS)
    with torch.no_grad():
        outs = [o.float() for o in FourOps()(*(a.double() for a in args))]
    tensors = {k: v.numpy() for k, v in zip(FOUR_OPS_INPUTS, args)}
    tensors.update({k: v.contiguous().numpy() for k, v in zip(FOUR_OPS_OUTPUTS, outs)})
    save_file(tensors, str(out / "four_ops.safetensors"))
    if bench:
        write_bench_graphs(out / "bench")
    # mkdtemp makes the directory private; these are ordinary build inputs.
    for path in [out, *out.rglob("*")]:
        path.chmod(0o755 if path.is_dir() else 0o644)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tes_export.op_vectors", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, type=Path, help="output directory (replaced atomically)")
    p.add_argument("--bench", action="store_true", help="also write the benchmark graphs (MVSEC and DSEC shapes)")
    a = p.parse_args(argv)
    out = a.out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        write_all(tmp, a.bench)
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
            os.rename(out, old / "d")
            os.rename(tmp, out)
            shutil.rmtree(old)
        else:
            os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
