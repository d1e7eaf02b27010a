"""``python -m tes_export evalflow``: a trained model on held-out synthetic sequences.

The paper has no ground truth for the stereoscopic flow, so it never measured it; the synthetic
generator has it (``synthetic/ground_truth.h5`` ``stereo_flow``). For each 4-frame clip (state
reset at the clip's start, as in training and the paper's test protocol) the last frame gives:

- disparity metrics (docs/spec.md section 7, MVSEC style): mean disparity error (px) and 1PA
  (% of pixels with |error| <= 1 px), over pixels with ground truth below the max disparity;
- stereoscopic-flow end-point errors, in 1/4-resolution pixels (the flow's own unit, x4 for
  full-resolution pixels), over every 1/4-resolution cell of the image (the synthetic scenes have
  no holes): EPE of (dxL, dyL), of (dxR, dyR), and the absolute error of dxL - dxR, the part of
  the flow that moves the disparity axis of the cost volume (Eq. 2). The same errors of an
  all-zero flow (the untrained network's, i.e. plain copying of the past) are reported beside
  them as the reference.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from .config import load_config
from .datasets import CLIP_LEN, ClipDataset, DatasetError, collate, open_sources
from .losses import valid_mask
from .network import TESNet, load_weights
from .train import ABLATIONS, TrainError, parse_size, variant_config


class EvalError(Exception):
    """The model or the evaluation data is unusable."""


def flow_errors(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> dict:
    """Sums over ``mask`` cells of [N,4,h,w] flows [dxL, dxR, dyL, dyR]: EPE left, right, |d(dxL-dxR)|."""
    el = torch.hypot(pred[:, 0] - gt[:, 0], pred[:, 2] - gt[:, 2])
    er = torch.hypot(pred[:, 1] - gt[:, 1], pred[:, 3] - gt[:, 3])
    ed = ((pred[:, 0] - pred[:, 1]) - (gt[:, 0] - gt[:, 1])).abs()
    return {"epe_left": el[mask].sum().item(), "epe_right": er[mask].sum().item(),
            "err_dxl_minus_dxr": ed[mask].sum().item(), "cells": int(mask.sum().item())}


@torch.no_grad()
def evaluate(net: TESNet, dataset: ClipDataset, batch_size: int = 2, progress: bool = False) -> dict:
    """Metrics of ``net`` (eval mode) on the last frame of every clip of ``dataset``."""
    net.eval()
    cfg = net.cfg
    err_sum, n_px, n_1pa, n_clips = 0.0, 0, 0, 0
    flow_sum = {"epe_left": 0.0, "epe_right": 0.0, "err_dxl_minus_dxr": 0.0, "cells": 0}
    zero_sum = dict(flow_sum)
    order = range(0, len(dataset), batch_size)
    if progress:
        from tqdm import tqdm

        order = tqdm(order, desc="eval", unit="batch", file=sys.stderr)
    for start in order:
        batch = collate([dataset[i] for i in range(start, min(start + batch_size, len(dataset)))])
        vl, vr, gt = batch["voxel_left"], batch["voxel_right"], batch["disparity"]
        state = None
        for k in range(vl.shape[1]):
            disp, state, aux = net.step(vl[:, k], vr[:, k], state)
        target = gt[:, -1]
        mask = valid_mask(target, cfg.max_disp)
        err = (disp - target).abs()[mask]
        err_sum += err.sum().item()
        n_px += int(mask.sum().item())
        n_1pa += int((err <= 1.0).sum().item())
        n_clips += vl.shape[0]
        if "stereo_flow" in batch:
            sf_gt, fmask = batch["stereo_flow"], batch["flow_valid"]
            for acc, pred in ((flow_sum, aux["flow"]), (zero_sum, torch.zeros_like(aux["flow"]))):
                for k, v in flow_errors(pred, sf_gt, fmask).items():
                    acc[k] += v
    if n_px == 0:
        raise EvalError("no pixel with ground truth in the evaluation clips")
    out = {"clips": n_clips, "pixels": n_px, "mean_disp_error_px": err_sum / n_px, "one_pa_percent": 100.0 * n_1pa / n_px}
    if flow_sum["cells"]:
        c = flow_sum["cells"]
        out["flow"] = {k: flow_sum[k] / c for k in ("epe_left", "epe_right", "err_dxl_minus_dxr")}
        out["flow_zero"] = {k: zero_sum[k] / c for k in ("epe_left", "epe_right", "err_dxl_minus_dxr")}
        out["flow_unit"] = "1/4-resolution px"
    return out


def load_model(weights: Path, config: str | None = None, ablation: str | None = None) -> tuple[TESNet, dict]:
    """A network from ``weights``; config/ablation from ``train.json`` beside it unless given."""
    weights = Path(weights)
    info = {}
    tj = weights.parent / "train.json"
    if tj.is_file():
        info = json.loads(tj.read_text())
    if config is not None:
        try:
            cfg = load_config(config)
        except (ValueError, OSError) as e:
            raise EvalError(str(e)) from e
        cfg = variant_config(cfg, ablation or "full")
    elif info:
        raw = dict(info["config"])
        for k in ("stage_channels", "pool_sizes"):
            raw[k] = tuple(raw[k])
        from .config import TESConfig

        cfg = TESConfig(**raw)
        if ablation is not None:
            cfg = variant_config(cfg, ablation)
    else:
        raise EvalError(f"{weights}: no train.json beside it; pass --config (and --ablation)")
    net = TESNet(cfg)
    try:
        load_weights(net, weights)
    except (ValueError, OSError) as e:
        raise EvalError(str(e)) from e
    return net.eval(), info


def format_metrics(m: dict) -> str:
    lines = [f"clips {m['clips']}, pixels {m['pixels']}",
             f"mean disparity error {m['mean_disp_error_px']:.3f} px, 1PA {m['one_pa_percent']:.2f} %"]
    if "flow" in m:
        f, z = m["flow"], m["flow_zero"]
        lines.append(f"stereoscopic flow ({m['flow_unit']}): EPE left {f['epe_left']:.4f} (zero flow {z['epe_left']:.4f}), "
                     f"EPE right {f['epe_right']:.4f} ({z['epe_right']:.4f}), "
                     f"|d(dxL-dxR)| {f['err_dxl_minus_dxr']:.4f} ({z['err_dxl_minus_dxr']:.4f})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tes_export evalflow", description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", type=Path, required=True, help="weights.safetensors (train.json beside it is read)")
    p.add_argument("--data", type=Path, required=True, help="folder of held-out synthetic sequences")
    p.add_argument("--config", help="network config (default: from train.json)")
    p.add_argument("--ablation", choices=sorted(ABLATIONS), help="variant (default: from train.json)")
    p.add_argument("--size", type=parse_size, help="network input HxW (default: train.json's size)")
    p.add_argument("--stride", type=int, default=CLIP_LEN, help="frames between clip starts (default 4)")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--threads", type=int)
    p.add_argument("--json", type=Path, help="also write the metrics here (JSON)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        net, info = load_model(args.weights, args.config, args.ablation)
        size = args.size or (tuple(info["size"][k] for k in ("height", "width")) if info else net.cfg.padded_size)
        sources = open_sources("synthetic", args.data, net.cfg.bins)
        ds = ClipDataset(sources, size, CLIP_LEN, stride=max(1, args.stride), train=False)
        m = evaluate(net, ds, args.batch_size, progress=True)
    except (EvalError, DatasetError, TrainError) as e:
        print(f"tes_export evalflow: error: {e}", file=sys.stderr)
        return 2
    print(format_metrics(m))
    if args.json:
        tmp = args.json.with_name(f".{args.json.name}.tmp")
        tmp.write_text(json.dumps(m, indent=2) + "\n")
        tmp.replace(args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
