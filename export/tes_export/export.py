"""Export one time step of TES to ONNX, with its weights and a golden clip.

``python -m tes_export export --config mvsec --out DIR [--weights W] [--ops tes|standard]
[--size HxW] [--frames N]`` writes (``--config dsec-official --checkpoint FILE`` imports the
authors' released DSEC checkpoint, docs/official-model.md)

- ``DIR/model.onnx``: the step graph of docs/contract.md (state as explicit inputs/outputs);
- ``DIR/weights.safetensors``: the graph's initializers (torch state-dict names);
- ``DIR/golden.safetensors``: a deterministic clip through torch, every named tensor per frame.

Everything is written into a temporary directory first and renamed into place.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import onnx
import torch
import torch.nn as nn

from . import official, ops
from .config import TESConfig, load_config, pad_to_multiple, parse_size
from .network import STATE_NAMES, State, TESNet, load_weights

OPSET = 20
INPUTS = ("voxel_left", "voxel_right") + tuple(f"prev_{s}" for s in STATE_NAMES)
OUTPUTS = ("disparity",) + tuple(f"next_{s}" for s in STATE_NAMES) + ("flow",)


def graph_names(net) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The step graph's inputs and outputs for ``net``'s family (its ``STATE_NAMES``)."""
    states = net.STATE_NAMES
    inputs = ("voxel_left", "voxel_right") + tuple(f"prev_{s}" for s in states)
    outputs = ("disparity",) + tuple(f"next_{s}" for s in states) + ("flow",)
    return inputs, outputs


def build_network(cfg):
    """The network of a configuration of either family."""
    if isinstance(cfg, official.OfficialConfig):
        return official.OfficialNet(cfg)
    return TESNet(cfg)


def load_any_config(name_or_path):
    """``dsec-official`` (or a JSON file with ``"family": "dsec-official"``), else a TES config."""
    if str(name_or_path) == official.FAMILY:
        return official.OfficialConfig()
    path = Path(name_or_path)
    if path.suffix == ".json" and path.exists():
        raw = json.loads(path.read_text())
        if raw.get("family") == official.FAMILY:
            return official.load_official_config(raw)
    return load_config(name_or_path)


class StepGraph(nn.Module):
    """The step with the state flattened into named tensors (the ONNX signature)."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, voxel_left, voxel_right, *state):
        if isinstance(self.net, TESNet):
            prev = State(*state)
        else:
            prev = self.net.state_from_tuple(state)
        disp, s, aux = self.net.step(voxel_left, voxel_right, prev)
        return (disp, *s.as_tuple(), aux["flow"])


def golden_weights(net: TESNet, seed: int) -> None:
    """Give an untrained network statistics that exercise every path of the golden clip.

    Fresh BatchNorm statistics are the identity and the flow head is zero-initialised, which
    would make every warp a copy; random statistics and a random flow head make the flows
    fractional and partly out of range, as in a trained network.
    """
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) * 0.5 + 0.75)
        net.flow.flow1.weight.copy_(torch.randn(net.flow.flow1.weight.shape, generator=g) * 0.05)
        net.flow.flow1.bias.copy_(torch.tensor([1.3, 0.7, -0.4, 0.2]))
        # Peaky logits, so that disparity and entropy vary over the image as in a trained net.
        for head in (net.head1, net.head2):
            head.net[-1].weight.mul_(30.0)


def golden_inputs(cfg: TESConfig, h: int, w: int, frames: int, seed: int):
    """A deterministic clip: a sparse random texture moving right by ~1.5 px a frame, the right
    view shifted by a disparity that grows over time, normalised like a voxel grid."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(cfg.bins, h + 64, w + 64, generator=g)
    mask = torch.rand(cfg.bins, h + 64, w + 64, generator=g) < 0.15
    base = base * mask
    clip = []
    for i in range(frames):
        shift = int(1.5 * i)
        disp = 6 + i // 2
        left = base[:, 16:16 + h, 32 - shift:32 - shift + w]
        right = base[:, 16:16 + h, 32 - shift + disp:32 - shift + disp + w]
        clip.append((_normalise(left), _normalise(right)))
    return clip


def _normalise(v: torch.Tensor) -> torch.Tensor:
    nz = v != 0
    out = torch.zeros_like(v)
    if nz.sum() > 1:
        vals = v[nz]
        out[nz] = (vals - vals.mean()) / (vals.std() + 1e-8)
    return out.unsqueeze(0).contiguous()


def run_golden(net, clip, light: bool = False) -> dict[str, torch.Tensor]:
    """Run the clip through torch, state carried, recording every named tensor per frame.

    ``light`` leaves out the cost volumes (5-D tensors with more than one channel), which are
    nine tenths of the file: a shipped model's golden clip stays a few MB.
    """
    tensors: dict[str, torch.Tensor] = {}
    state = None
    net.eval()
    for i, (vl, vr) in enumerate(clip):
        _, _, h, w = vl.shape
        prev = state if state is not None else net.initial_state(1, h, w)
        with torch.no_grad(), ops.record() as rec:
            disp, state, aux = net.step(vl, vr, prev)
        frame = {"voxel_left": vl, "voxel_right": vr}
        if i == 0:  # later frames' prev_* are the previous frame's next_*
            frame.update({f"prev_{n}": t for n, t in zip(net.STATE_NAMES, prev.as_tuple())})
        frame.update(rec)
        frame.update({f"next_{n}": t for n, t in zip(net.STATE_NAMES, state.as_tuple())})
        frame["disparity"] = disp
        frame["flow"] = aux["flow"]
        for name, t in frame.items():
            if light and t.dim() == 5 and t.shape[1] > 1:
                continue
            tensors[f"f{i:03d}/{name}"] = t.detach().to(torch.float32).contiguous()
    return tensors


def torch_export(module: nn.Module, args, path: Path, mode: str, input_names, output_names) -> list[str]:
    """``torch.onnx.export`` as every TES graph is exported; returns the tags met, in order."""
    with ops.export_mode(mode) as tags, warnings.catch_warnings():
        # Shape checks are Python conditions, constant at a fixed size: the tracer's warnings are noise.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            tuple(args),
            str(path),
            dynamo=False,
            opset_version=OPSET,
            input_names=list(input_names),
            output_names=list(output_names),
            do_constant_folding=False,
            custom_opsets={ops.TES_DOMAIN: ops.TES_DOMAIN_VERSION} if mode == "tes" else None,
        )
        return list(tags)


def export_onnx(net, path: Path, h: int, w: int, mode: str, input_size: tuple[int, int]) -> onnx.ModelProto:
    cfg = net.cfg
    if isinstance(cfg, TESConfig) and not (cfg.feature_warp and cfg.cost_warp and cfg.entropy_fusion):
        raise ValueError("export needs the full temporal model (feature_warp, cost_warp, entropy_fusion)")
    net.eval()
    state = net.initial_state(1, h, w)
    args = (torch.zeros(1, cfg.bins, h, w), torch.zeros(1, cfg.bins, h, w), *state.as_tuple())
    inputs, outputs = graph_names(net)
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw.onnx"
        tags = torch_export(StepGraph(net), args, raw, mode, inputs, outputs)
        model = onnx.load(str(raw))
    _name_tagged_tensors(model, tags)
    _strip_module_prefix(model)
    meta = {
        "tes.config": json.dumps(cfg.to_json()),
        "tes.input": json.dumps(
            {"height": input_size[0], "width": input_size[1], "padded_height": h, "padded_width": w}
        ),
        "tes.states": json.dumps([{"input": f"prev_{s}", "output": f"next_{s}"} for s in net.STATE_NAMES]),
        "tes.ops": mode,
    }
    del model.metadata_props[:]
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=v)
    model.producer_name = "tes_export"
    if mode == "standard":
        onnx.checker.check_model(model, full_check=True)
    else:
        onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return model


def _name_tagged_tensors(model: onnx.ModelProto, tags: list[str]) -> None:
    """Rename the outputs of the exporter's marker ``Identity`` nodes to their tags."""
    graph = model.graph
    # The exporter also emits Identity copies of shared weights; markers read computed tensors.
    sources = {i.name for i in graph.input} | {i.name for i in graph.initializer}
    markers = [n for n in graph.node if n.op_type == "Identity" and n.input[0] not in sources]
    if len(markers) != len(tags):
        raise RuntimeError(f"export: {len(markers)} marker nodes for {len(tags)} tags")
    rename = {}
    for node, name in zip(markers, tags):
        rename[node.output[0]] = name
        node.name = f"tag/{name}"
    for node in graph.node:
        for i, n in enumerate(node.input):
            if n in rename:
                node.input[i] = rename[n]
        for i, n in enumerate(node.output):
            if n in rename:
                node.output[i] = rename[n]
    for vi in list(graph.value_info) + list(graph.output):
        if vi.name in rename:
            vi.name = rename[vi.name]


def save_graph_weights(model: onnx.ModelProto, path: Path) -> None:
    """The graph's initializers, by name: what `tes convert --weights` replaces.

    Their names are torch state-dict keys; the file is a subset of the state dict (head 0 is
    training-only, and the exporter merges tensors that are equal into one initializer).
    """
    from onnx import numpy_helper
    from safetensors.numpy import save_file

    save_file({i.name: numpy_helper.to_array(i).copy() for i in model.graph.initializer}, str(path))


def _strip_module_prefix(model: onnx.ModelProto) -> None:
    """Initializers are named ``net.<state_dict key>`` by the wrapper: drop the prefix."""
    rename = {i.name: i.name[len("net."):] for i in model.graph.initializer if i.name.startswith("net.")}
    for init in model.graph.initializer:
        init.name = rename.get(init.name, init.name)
    for node in model.graph.node:
        for i, n in enumerate(node.input):
            if n in rename:
                node.input[i] = rename[n]


def strip_initializers(model: onnx.ModelProto) -> None:
    """Drop the values of every initializer, keeping names, types and dims."""
    for t in model.graph.initializer:
        for field in ("raw_data", "float_data", "double_data", "int32_data", "int64_data", "uint64_data"):
            t.ClearField(field)


def export_package_dir(
    config: str,
    out: Path,
    weights: Path | None = None,
    mode: str = "tes",
    size: tuple[int, int] | None = None,
    frames: int = 8,
    seed: int = 0,
    golden: str = "full",
    graph_only: bool = False,
    checkpoint: Path | None = None,
) -> None:
    """Write OUT/model.onnx, weights.safetensors and golden.safetensors (``golden`` "none": no
    golden clip). ``graph_only``: model.onnx keeps every initializer's name, type and shape but
    no values; ``tes convert model.onnx --weights weights.safetensors`` fills them (a second
    sensor size of a shipped model costs a graph, not another copy of the weights).
    ``checkpoint``: the authors' checkpoint for ``dsec-official``. Everything is checked
    (config, size, weights or checkpoint) before anything is written."""
    cfg = load_any_config(config)
    is_official = isinstance(cfg, official.OfficialConfig)
    if checkpoint is not None and not is_official:
        raise ValueError(f"--checkpoint reads the authors' released network: use --config {official.FAMILY} "
                         "(for this project's networks, --weights)")
    if weights is not None and is_official:
        raise ValueError(f"--config {official.FAMILY} takes its weights with --checkpoint")
    if size is None:
        h, w = cfg.padded_size
        input_size = (cfg.input_height, cfg.input_width)
    else:
        h, w = size
        input_size = size
        if is_official:
            official.check_size(h, w)
        elif h != pad_to_multiple(h) or w != pad_to_multiple(w):
            raise ValueError(f"--size {h}x{w}: height and width must be multiples of 12")
    if frames < 1:
        raise ValueError("--frames must be at least 1")
    torch.manual_seed(seed)
    net = build_network(cfg).eval()
    if is_official:
        if checkpoint is not None:
            official.load_checkpoint(net, checkpoint)
        else:
            official.random_checkpoint_statistics(net, seed)
    elif weights is not None:
        load_weights(net, weights)
    else:
        golden_weights(net, seed)
    net.check_voxel(torch.zeros(1, cfg.bins, h, w), "left")

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    tmp.chmod(0o755)
    try:
        model = export_onnx(net, tmp / "model.onnx", h, w, mode, input_size)
        save_graph_weights(model, tmp / "weights.safetensors")
        if graph_only:
            strip_initializers(model)
            onnx.save(model, str(tmp / "model.onnx"))
        from safetensors.torch import save_file

        if golden != "none":
            tensors = run_golden(net, golden_inputs(cfg, h, w, frames, seed), light=golden == "light")
            meta = {
                "golden": golden,
                "config": cfg.name,
                "frames": str(frames),
                "height": str(h),
                "width": str(w),
                "bins": str(cfg.bins),
                "max_disp": str(cfg.max_disp),
            }
            save_file(tensors, str(tmp / "golden.safetensors"), metadata=meta)
        for f in tmp.iterdir():
            f.chmod(0o644)  # safetensors writes 0600
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tes_export export",
        description="Export one TES time step to ONNX with weights and a golden clip.",
    )
    ap.add_argument("--config", required=True, help="mvsec, dsec, dsec-official, or a config JSON file")
    ap.add_argument("--weights", type=Path, help="safetensors weights (default: deterministic random)")
    ap.add_argument("--checkpoint", type=Path,
                    help="dsec-official: the authors' torch checkpoint (checkpoints/dsec_best.tar)")
    ap.add_argument("--ops", choices=("tes", "standard"), default="tes",
                    help="tes: custom tes-domain nodes; standard: lowered to standard ONNX ops")
    ap.add_argument("--size", help="padded HxW: multiples of 12 (dsec-official: of 16, at least 256; "
                    "default: the config's padded size)")
    ap.add_argument("--frames", type=int, default=8, help="golden clip length (default 8)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--golden", choices=("full", "light", "none"), default="full",
                    help="light: leave the cost volumes out of the golden clip (for shipped models); none: no clip")
    ap.add_argument("--graph-only", action="store_true",
                    help="model.onnx without initializer values (filled by `tes convert --weights weights.safetensors`)")
    ap.add_argument("--out", type=Path, required=True, help="output directory (replaced atomically)")
    args = ap.parse_args(argv)
    try:
        size = parse_size(args.size) if args.size else None
        export_package_dir(args.config, args.out, args.weights, args.ops, size, args.frames, args.seed, args.golden,
                           args.graph_only, checkpoint=args.checkpoint)
    except (ValueError, FileNotFoundError, IsADirectoryError, PermissionError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}/model.onnx, weights.safetensors, golden.safetensors")
    return 0


if __name__ == "__main__":
    sys.exit(main())
