"""Parameters and multiply-adds of one inference frame, counted two ways.

- ``literal``: what the hardware does. A convolution costs ``Cin/groups * Cout * prod(k)`` MACs per
  output element; a transposed convolution the same per *input* element (each input scatters one
  kernel), which is the honest count for a stride-3 deconvolution.
- ``thop``: the convention of thop/ptflops, which the paper's 57.4 GFLOPs matches: a transposed
  convolution is counted like a plain convolution over its *output* (27x more for stride 3), and
  ``GFLOPs`` = 2 x GMACs.

Only convolutions are counted (everything else is < 1 %). Inference skips head 0 (training only).
"""

from __future__ import annotations

import argparse
import json

import torch
import torch.nn as nn

def count(cfg, height: int | None = None, width: int | None = None) -> dict:
    from .export import build_network

    net = build_network(cfg).eval()
    h, w = (height, width) if height else cfg.padded_size
    macs = {"literal": 0, "thop": 0}

    def hook(mod, inp, out):
        k = 1
        for s in mod.kernel_size:
            k *= s
        per = mod.in_channels // mod.groups * mod.out_channels * k
        if isinstance(mod, nn.ConvTranspose3d):
            macs["literal"] += per * inp[0][0, 0].numel()
            macs["thop"] += per * out[0, 0].numel()
        else:
            macs["literal"] += per * out[0, 0].numel()
            macs["thop"] += per * out[0, 0].numel()

    handles = [
        m.register_forward_hook(hook)
        for name, m in net.named_modules()
        if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d)) and not name.startswith("head0")
    ]
    x = torch.zeros(1, cfg.bins, h, w)
    with torch.no_grad():
        _, state, _ = net.step(x, x)
        macs = {"literal": 0, "thop": 0}  # count a temporal (second) frame
        net.step(x, x, state)
    for hd in handles:
        hd.remove()
    params = sum(p.numel() for n, p in net.named_parameters() if not n.startswith("head0"))
    return {
        "config": cfg.name,
        "height": h,
        "width": w,
        "parameters": params,
        "parameters_with_training_heads": sum(p.numel() for p in net.parameters()),
        "gmacs_literal": macs["literal"] / 1e9,
        "gmacs_thop": macs["thop"] / 1e9,
        "gflops_thop": 2 * macs["thop"] / 1e9,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m tes_export flops", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="mvsec", help="mvsec, dsec, dsec-official, or a config JSON file")
    ap.add_argument("--size", help="HxW (default: the config's padded size)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from .export import load_any_config

    cfg = load_any_config(args.config)
    h = w = None
    if args.size:
        h, w = (int(v) for v in args.size.lower().split("x"))
    r = count(cfg, h, w)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        print(
            f"{r['config']} {r['height']}x{r['width']}: {r['parameters'] / 1e6:.3f} M parameters "
            f"({r['parameters_with_training_heads'] / 1e6:.3f} M with head 0), "
            f"{r['gmacs_literal']:.2f} GMACs literal, {r['gmacs_thop']:.2f} GMACs thop-style "
            f"= {r['gflops_thop']:.1f} GFLOPs"
        )


if __name__ == "__main__":
    main()
