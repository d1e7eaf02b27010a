"""``python -m tes_export ablation``: the paper's Table 3 on synthetic data.

Trains the four variants (single frame; + feature warping; + cost volume warping with a fixed
0.5/0.5 fusion; full = + entropy fusion) on the same synthetic training clips with the same
budget (steps, batch, seed, so the same clips in the same order and the same initial weights
where the variants share layers), evaluates each on held-out synthetic sequences
(:func:`tes_export.evalflow.evaluate`) and writes ``OUT/ablation.md`` and ``OUT/ablation.json``.

Each variant lives in ``OUT/<variant>/`` (the ``train`` command's outputs plus ``metrics.json``).
A variant whose ``train.json`` already records the same settings is not trained again, and an
interrupted one resumes from its checkpoint, so the command can be re-run, and variants can be
trained in parallel by separate ``train`` (or ``ablation --variants``) processes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import torch

from .config import load_config
from .datasets import CLIP_LEN, ClipDataset, DatasetError, open_sources
from .evalflow import EvalError, evaluate, load_model
from .losses import FLOW_WEIGHTS
from .train import ABLATIONS, TrainError, TrainSettings, parse_size, run_training, variant_config

LABELS = {
    "single": "single frame",
    "feature": "+ feature warping",
    "cost": "+ cost volume warping (0.5/0.5)",
    "full": "+ entropy fusion (full)",
}
# Settings that must agree for a finished variant to be reused.
_SAME = ("steps", "batch_size", "seed", "lr", "lambda_t", "lambda_c", "size", "ablation")


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _finished(out: Path, settings: TrainSettings, ablation: str) -> bool:
    tj = out / "train.json"
    if not (tj.is_file() and (out / "weights.safetensors").is_file()):
        return False
    info = json.loads(tj.read_text())
    want = {"steps": settings.steps, "batch_size": settings.batch_size, "seed": settings.seed, "lr": settings.lr,
            "lambda_t": settings.lambda_t, "lambda_c": settings.lambda_c,
            "size": {"height": settings.size[0], "width": settings.size[1]}, "ablation": ablation}
    return all(info.get(k) == want[k] for k in _SAME) and info.get("config") == json.loads(json.dumps(settings.config.to_json()))


def markdown_table(results: dict) -> str:
    head = ("| variant | feature warp | cost warp | entropy fusion | mean disp. error (px) | 1PA (%) "
            "| flow EPE L | flow EPE R | err. dxL-dxR |")
    rows = [head, "|" + "---|" * 9]
    for v in ABLATIONS:
        if v not in results:
            continue
        m, sw = results[v], ABLATIONS[v]
        f = m.get("flow")
        flow = (f"{f['epe_left']:.4f} | {f['epe_right']:.4f} | {f['err_dxl_minus_dxr']:.4f}" if f and v != "single"
                else "- | - | -")
        mark = lambda b: "x" if b else ""  # noqa: E731
        rows.append(f"| {LABELS[v]} | {mark(sw['feature_warp'])} | {mark(sw['cost_warp'])} | "
                    f"{mark(sw['entropy_fusion'])} | {m['mean_disp_error_px']:.3f} | {m['one_pa_percent']:.2f} | {flow} |")
    lines = ["\n".join(rows)]
    zero = next((results[v]["flow_zero"] for v in ABLATIONS if v in results and "flow_zero" in results[v]), None)
    if zero:
        lines.append(f"\nFlow errors in 1/4-resolution px; an all-zero flow scores EPE L {zero['epe_left']:.4f}, "
                     f"EPE R {zero['epe_right']:.4f}, err. dxL-dxR {zero['err_dxl_minus_dxr']:.4f}.")
    if "single" in results and "full" in results:
        s, f = results["single"], results["full"]
        d1pa = f["one_pa_percent"] - s["one_pa_percent"]
        rel = 100.0 * (s["mean_disp_error_px"] - f["mean_disp_error_px"]) / s["mean_disp_error_px"]
        ok = d1pa >= 2.0 and rel >= 10.0
        lines.append(f"\nFull vs single: 1PA {d1pa:+.2f} points, mean disparity error {rel:+.1f} % lower "
                     f"(goal: +2 points and 10 %: {'met' if ok else 'not met'}).")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tes_export ablation", description=__doc__.split("\n\n")[0])
    p.add_argument("--train", type=Path, required=True, help="synthetic training sequences")
    p.add_argument("--test", type=Path, required=True, help="held-out synthetic sequences")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--config", default="mvsec", help="network config (default mvsec)")
    p.add_argument("--size", type=parse_size, required=True, help="network input HxW, e.g. 72x96")
    p.add_argument("--steps", type=int, required=True, help="optimizer steps per variant")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--lr", type=float, default=8e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", default="single,feature,cost,full", help="comma-separated subset")
    p.add_argument("--eval-stride", type=int, default=CLIP_LEN, help="frames between test clip starts (default 4)")
    p.add_argument("--threads", type=int)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    try:
        unknown = [v for v in variants if v not in ABLATIONS]
        if unknown:
            raise TrainError(f"unknown variants {unknown}: expected {sorted(ABLATIONS)}")
        try:
            base = load_config(args.config)
        except (ValueError, OSError) as e:
            raise TrainError(str(e)) from e
        lam_t, lam_c = FLOW_WEIGHTS.get(base.name, FLOW_WEIGHTS["mvsec"])
        train_sources = open_sources("synthetic", args.train, base.bins)
        test_sources = open_sources("synthetic", args.test, base.bins)
        train_ds = ClipDataset(train_sources, args.size, CLIP_LEN, stride=1, train=True, seed=args.seed)
        test_ds = ClipDataset(test_sources, args.size, CLIP_LEN, stride=max(1, args.eval_stride), train=False)
        args.out.mkdir(parents=True, exist_ok=True)
        for v in variants:
            cfg = variant_config(base, v).with_(input_height=args.size[0], input_width=args.size[1])
            out = args.out / v
            settings = TrainSettings(config=cfg, size=args.size, out=out, steps=args.steps,
                                     batch_size=args.batch_size, lr=args.lr, lambda_t=lam_t, lambda_c=lam_c,
                                     seed=args.seed, checkpoint_every=50, progress=not args.no_progress)
            if _finished(out, settings, v):
                print(f"{v}: already trained ({out}/train.json), evaluating", file=sys.stderr)
            else:
                ckpt = out / "checkpoint.safetensors"
                settings.resume = ckpt if ckpt.is_file() else None
                run_training(settings, train_ds, log=lambda m: print(m, file=sys.stderr))
            net, _ = load_model(out / "weights.safetensors")
            m = evaluate(net, test_ds, args.batch_size, progress=not args.no_progress)
            _atomic_write(out / "metrics.json", json.dumps(m, indent=2) + "\n")
            print(f"{v}: mean disparity error {m['mean_disp_error_px']:.3f} px, 1PA {m['one_pa_percent']:.2f} %",
                  file=sys.stderr)
        results = {}
        for v in ABLATIONS:
            mj = args.out / v / "metrics.json"
            if mj.is_file():
                results[v] = json.loads(mj.read_text())
        table = markdown_table(results)
        header = (f"Synthetic ablation: config {base.name} at {args.size[0]}x{args.size[1]}, {args.steps} steps "
                  f"of batch {args.batch_size} per variant, seed {args.seed}; train {args.train}, "
                  f"test {args.test} ({len(test_ds)} clips of {CLIP_LEN} frames, stride {args.eval_stride}).\n\n")
        _atomic_write(args.out / "ablation.md", header + table)
        _atomic_write(args.out / "ablation.json", json.dumps(results, indent=2) + "\n")
        print(header + table)
    except (TrainError, DatasetError, EvalError) as e:
        print(f"tes_export ablation: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
