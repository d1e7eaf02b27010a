"""``python -m tes_export train``: joint training of stereo and stereoscopic flow (paper Sec. 3.4).

Each sample is a clip of 4 consecutive frames. The first three run without gradients and only
build the temporal state (features, final cost, entropy); the loss is taken on the last stereo
pair only ("only the last stereo pair is used for loss calculation"):

    L = L_stereo(D^0, D^1, D; D_gt) + lambda_t L_tdc(SF; D_gt, D_{t-1,gt}) + lambda_c L_c(SF; e_t)

The single-frame variant (``--ablation single``) has no temporal path, so it has no flow loss.
With ``--teacher W.safetensors`` (a single-frame model of the same config) the ground truth used
by the TDC loss is densified: pixels without GT take the teacher's disparity (supplement B); the
stereo loss keeps the sparse GT.

Adam, lr 8e-4. Checkpoints are safetensors (weights, Adam state, epoch/step, written atomically).
Under ``torchrun --nproc_per_node N`` the same command trains with DDP (gloo on CPU), each rank
reading its share of the clips (DistributedSampler).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import torch
import torch.distributed as dist

from . import losses
from . import config
from .config import SIZE_MULTIPLE, TESConfig, load_config, pad_to_multiple
from .datasets import CLIP_LEN, ClipDataset, DatasetError, collate, open_sources
from .network import TESNet, load_weights

CHECKPOINT_FORMAT = "tes-train-checkpoint/1"
# Table 3's variants, as TESConfig switches.
ABLATIONS = {
    "single": dict(feature_warp=False, cost_warp=False, entropy_fusion=False),
    "feature": dict(feature_warp=True, cost_warp=False, entropy_fusion=False),
    "cost": dict(feature_warp=True, cost_warp=True, entropy_fusion=False),
    "full": dict(feature_warp=True, cost_warp=True, entropy_fusion=True),
}


class TrainError(Exception):
    """A training setting, dataset or checkpoint is unusable."""


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class TrainSettings:
    config: TESConfig
    size: tuple[int, int]
    out: Path
    steps: int | None = None  # total optimizer steps (takes precedence over epochs)
    epochs: int | None = None
    batch_size: int = 2
    lr: float = 8e-4
    lambda_t: float = 0.1
    lambda_c: float = 1e-5
    clip_len: int = CLIP_LEN
    seed: int = 0
    checkpoint_every: int = 200
    teacher: Path | None = None
    resume: Path | None = None
    num_workers: int = 0
    progress: bool = True
    rank_weights: Path | None = None  # every rank writes its final weights here (DDP checks)
    lr_schedule: str = "constant"  # or "cosine": warmup, then cosine decay to lr_floor * lr
    warmup_steps: int = 0
    lr_floor: float = 0.02
    time_budget_s: float | None = None  # stop after this much training time; the schedule follows it
    init_weights: Path | None = None  # start from these weights (fine-tuning), not from the seed's init

    def total_steps(self, batches_per_epoch: int) -> int:
        if self.steps is not None:
            return self.steps
        return (self.epochs or 1) * batches_per_epoch


def parse_size(text: str) -> tuple[int, int]:
    return config.parse_size(text, SIZE_MULTIPLE)


def variant_config(cfg: TESConfig, ablation: str) -> TESConfig:
    if ablation not in ABLATIONS:
        raise TrainError(f"unknown ablation {ablation!r}: expected one of {sorted(ABLATIONS)}")
    return cfg.with_(**ABLATIONS[ablation])


def config_ablation(cfg: TESConfig) -> str:
    for name, sw in ABLATIONS.items():
        if all(getattr(cfg, k) == v for k, v in sw.items()):
            return name
    raise TrainError(f"config {cfg.name}: switches {cfg.feature_warp}/{cfg.cost_warp}/{cfg.entropy_fusion} are no ablation")


# --------------------------------------------------------------------------------------------
# Distributed helpers (world of 1 without torchrun)
# --------------------------------------------------------------------------------------------


def _world() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed() -> bool:
    """Join the torchrun group (gloo) when WORLD_SIZE > 1; returns whether this is DDP."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return dist.is_initialized()
    dist.init_process_group("gloo")
    return True


# --------------------------------------------------------------------------------------------
# Checkpoints (safetensors: model.*, optim.*, metadata)
# --------------------------------------------------------------------------------------------


def _atomic_save(tensors: dict, path: Path, metadata: dict) -> None:
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp), metadata=metadata)
        os.chmod(tmp, 0o644)  # safetensors creates 0600; weights are meant to be shared
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_weights_atomic(net: TESNet, path: Path) -> None:
    """``weights.safetensors`` of docs/contract.md: the state_dict, torch names."""
    _atomic_save(dict(net.state_dict()), path, {"config": json.dumps(net.cfg.to_json())})


def save_checkpoint(path: Path, net: TESNet, opt: torch.optim.Optimizer, epoch: int, step: int,
                    batch_in_epoch: int, settings: TrainSettings, elapsed_s: float = 0.0) -> None:
    tensors = {f"model.{k}": v for k, v in net.state_dict().items()}
    sd = opt.state_dict()
    for pid, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"optim.{pid}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "epoch": str(epoch),
        "step": str(step),
        "batch_in_epoch": str(batch_in_epoch),
        "config": json.dumps(net.cfg.to_json()),
        "size": json.dumps(list(settings.size)),
        "param_groups": json.dumps(sd["param_groups"]),
        "seed": str(settings.seed),
        "elapsed_s": str(round(elapsed_s, 3)),
    }
    _atomic_save(tensors, path, meta)


def load_checkpoint(path: Path, net: TESNet, opt: torch.optim.Optimizer | None) -> dict:
    """Restore weights (and Adam state); returns the metadata (epoch, step, ...)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise TrainError(f"checkpoint {path}: no such file")
    try:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises its own error types for corrupt files
        raise TrainError(f"checkpoint {path}: unreadable ({e})") from e
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise TrainError(f"checkpoint {path}: not a training checkpoint (format {meta.get('format')!r})")
    saved_cfg = json.loads(meta["config"])
    if saved_cfg != json.loads(json.dumps(net.cfg.to_json())):  # tuples -> lists, as saved
        raise TrainError(f"checkpoint {path}: network config differs from this run's: {saved_cfg}")
    model = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    own = net.state_dict()
    if set(model) != set(own):
        raise TrainError(f"checkpoint {path}: weights do not match the network")
    net.load_state_dict(model)
    if opt is not None:
        state: dict[int, dict] = {}
        for k, v in tensors.items():
            if k.startswith("optim."):
                _, pid, name = k.split(".", 2)
                state.setdefault(int(pid), {})[name] = v
        opt.load_state_dict({"state": state, "param_groups": json.loads(meta["param_groups"])})
    return {"epoch": int(meta["epoch"]), "step": int(meta["step"]), "batch_in_epoch": int(meta["batch_in_epoch"]),
            "elapsed_s": float(meta.get("elapsed_s", 0.0))}


# --------------------------------------------------------------------------------------------
# One training step
# --------------------------------------------------------------------------------------------


def densify(gt: torch.Tensor, teacher_disp: torch.Tensor | None, max_disp: int) -> torch.Tensor:
    """Supplement B: keep GT where it exists, the teacher's disparity elsewhere."""
    if teacher_disp is None:
        return gt
    return torch.where(losses.valid_mask(gt, max_disp), gt, teacher_disp.clamp(0, max_disp - 1e-3))


def clip_losses(model, net: TESNet, batch: dict, settings: TrainSettings, teacher: TESNet | None = None) -> dict:
    """Run a clip (state built without gradients) and return the losses of its last frame.

    ``model`` is what is called for the last frame (the DDP wrapper, or ``net`` itself).
    """
    cfg = net.cfg
    vl, vr, gt = batch["voxel_left"], batch["voxel_right"], batch["disparity"]
    t_len = vl.shape[1]
    state = None
    if cfg.temporal and t_len > 1:
        with torch.no_grad():
            for k in range(t_len - 1):
                _, state, _ = net.step(vl[:, k], vr[:, k], state)
        state = state.detach()
    disp, _, aux = model(vl[:, -1], vr[:, -1], state)
    out = {"stereo": losses.stereo_loss(aux["disp0"], aux["disp1"], disp, gt[:, -1], cfg.max_disp)}
    zero = disp.sum() * 0.0
    out["tdc"], out["contrast"] = zero, zero
    if cfg.temporal and t_len > 1:
        d_t, d_prev = gt[:, -1], gt[:, -2]
        if teacher is not None:
            with torch.no_grad():
                d_t = densify(d_t, teacher.step(vl[:, -1], vr[:, -1], None)[0], cfg.max_disp)
                d_prev = densify(d_prev, teacher.step(vl[:, -2], vr[:, -2], None)[0], cfg.max_disp)
        sf = aux["flow"]
        h, w = disp.shape[-2:]
        if settings.lambda_t:
            out["tdc"] = losses.tdc_loss(sf, d_t, d_prev, cfg.max_disp)
        if settings.lambda_c:
            out["contrast"] = losses.stereo_contrast_loss(sf, batch["events_left"], batch["events_right"], h, w)
    out["flow"] = losses.flow_loss(out["tdc"], out["contrast"], settings.lambda_t, settings.lambda_c)
    out["loss"] = out["stereo"] + out["flow"]
    return out


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


LR_SCHEDULES = ("constant", "cosine")


def learning_rate(settings: TrainSettings, step: int, total: int, elapsed_s: float = 0.0) -> float:
    """Learning rate of optimizer step ``step`` (0-based) of ``total``: constant, or a linear
    warmup over ``warmup_steps`` followed by a cosine decay from ``lr`` to ``lr_floor * lr``.

    With a time budget the decay's progress is the larger of the step and the time fractions, so
    a run on a busy machine still ends at the low learning rate when its time is up."""
    if settings.lr_schedule == "constant":
        return settings.lr
    if settings.lr_schedule != "cosine":
        raise TrainError(f"unknown lr schedule {settings.lr_schedule!r}: expected one of {list(LR_SCHEDULES)}")
    if step < settings.warmup_steps:
        return settings.lr * (step + 1) / settings.warmup_steps
    span = max(1, total - settings.warmup_steps)
    progress = min(1.0, (step - settings.warmup_steps) / span)
    if settings.time_budget_s:
        progress = max(progress, min(1.0, elapsed_s / settings.time_budget_s))
    floor = settings.lr_floor * settings.lr
    return floor + (settings.lr - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int, rank: int, world: int) -> list[list[int]]:
    """This rank's batches of one epoch: DistributedSampler's shuffled order (drop_last, so every
    rank makes the same number of steps), cut into batches."""
    from torch.utils.data import DistributedSampler

    sampler = DistributedSampler(range(n), num_replicas=world, rank=rank, shuffle=True, seed=seed, drop_last=world > 1)
    sampler.set_epoch(epoch)
    idx = list(sampler)
    usable = len(idx) // batch_size * batch_size
    if usable == 0:
        raise TrainError(f"{n} clips give this rank fewer than one batch of {batch_size}")
    return [idx[i:i + batch_size] for i in range(0, usable, batch_size)]


def load_teacher(path: Path, cfg: TESConfig) -> TESNet:
    teacher = TESNet(variant_config(cfg, "single"))
    try:
        load_weights(teacher, path)
    except (ValueError, OSError) as e:
        raise TrainError(f"teacher {path}: {e}") from e
    teacher.eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    return teacher


def run_training(settings: TrainSettings, dataset: ClipDataset, log=print) -> TESNet:
    """Train (or resume) and write OUT/checkpoint.safetensors, OUT/weights.safetensors,
    OUT/train.json and OUT/log.csv (rank 0). Returns the trained network."""
    from torch.nn.parallel import DistributedDataParallel

    rank, world = _world()
    cfg = settings.config
    torch.manual_seed(settings.seed)  # identical initial weights on every rank
    net = TESNet(cfg)
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=settings.lr)
    teacher = load_teacher(settings.teacher, cfg) if settings.teacher else None
    out = Path(settings.out)
    ckpt_path = out / "checkpoint.safetensors"
    start = {"epoch": 0, "step": 0, "batch_in_epoch": 0, "elapsed_s": 0.0}
    if settings.init_weights is not None and settings.resume is None:
        try:
            load_weights(net, settings.init_weights)
        except (ValueError, OSError) as e:
            raise TrainError(f"initial weights {settings.init_weights}: {e}") from e
        log(f"initialised from {settings.init_weights}")
    if settings.resume is not None:
        start = load_checkpoint(settings.resume, net, opt)
        log(f"resumed {settings.resume} at epoch {start['epoch']}, step {start['step']}")
    model = net
    if world > 1:
        # The single-frame variant computes a flow no loss uses: its parameters get no gradient.
        model = DistributedDataParallel(net, find_unused_parameters=not cfg.temporal)

    per_epoch = len(epoch_batches(len(dataset), settings.batch_size, settings.seed, 0, rank, world))
    total = settings.total_steps(per_epoch)
    step, epoch, skip = start["step"], start["epoch"], start["batch_in_epoch"]
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    log_path = out / "log.csv"
    fields = ["step", "epoch", "loss", "stereo", "tdc", "contrast", "flow", "lr", "seconds"]
    csv_file = None
    if rank == 0:
        new = not log_path.exists() or settings.resume is None
        csv_file = open(log_path, "w" if new else "a", newline="")
        writer = csv.DictWriter(csv_file, fieldnames=fields)
        if new:
            writer.writeheader()
    bar = None
    if rank == 0 and settings.progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=step, desc=f"train {config_ablation(cfg)}", unit="step", file=sys.stderr)
    t_start = time.time() - start.get("elapsed_s", 0.0)  # a resumed run keeps its time budget

    def out_of_time() -> bool:
        return settings.time_budget_s is not None and time.time() - t_start >= settings.time_budget_s

    try:
        while step < total and not out_of_time():
            dataset.set_epoch(epoch)
            batches = epoch_batches(len(dataset), settings.batch_size, settings.seed, epoch, rank, world)
            for b, indices in enumerate(batches):
                if b < skip:
                    continue
                if step >= total or out_of_time():
                    break
                batch = collate([dataset[i] for i in indices])
                parts = clip_losses(model, net, batch, settings, teacher)
                lr = learning_rate(settings, step, total, time.time() - t_start)
                for group in opt.param_groups:
                    group["lr"] = lr
                opt.zero_grad(set_to_none=True)
                parts["loss"].backward()
                opt.step()
                step += 1
                values = torch.stack([parts[k].detach() for k in ("loss", "stereo", "tdc", "contrast", "flow")])
                if world > 1:
                    dist.all_reduce(values)
                    values /= world
                if not all(math.isfinite(v) for v in values.tolist()):
                    raise TrainError(f"step {step}: loss is not finite ({values.tolist()})")
                if rank == 0:
                    row = dict(zip(("loss", "stereo", "tdc", "contrast", "flow"), values.tolist()))
                    row.update(step=step, epoch=epoch, lr=lr, seconds=round(time.time() - t_start, 3))
                    writer.writerow(row)
                    csv_file.flush()
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f"{row['loss']:.3f}", stereo=f"{row['stereo']:.3f}")
                next_b = b + 1
                done_epoch = next_b >= len(batches)
                if rank == 0 and (step % settings.checkpoint_every == 0 or step >= total or out_of_time()):
                    save_checkpoint(ckpt_path, net, opt, epoch + done_epoch, step, 0 if done_epoch else next_b, settings,
                                    time.time() - t_start)
            else:
                skip = 0
                epoch += 1
                continue
            break
    finally:
        if bar is not None:
            bar.close()
        if csv_file is not None:
            csv_file.close()
    if world > 1:
        # DDP syncs BatchNorm statistics from rank 0 at the start of each forward, so after the
        # last step every rank still holds its own; take rank 0's (the saved ones) everywhere.
        for buf in net.buffers():
            dist.broadcast(buf, 0)
    if rank == 0:
        save_weights_atomic(net, out / "weights.safetensors")
        info = {
            "config": cfg.to_json(),
            "ablation": config_ablation(cfg),
            "size": {"height": settings.size[0], "width": settings.size[1]},
            "steps": step,
            "batch_size": settings.batch_size,
            "world_size": world,
            "lr": settings.lr,
            "lr_schedule": settings.lr_schedule,
            "warmup_steps": settings.warmup_steps,
            "lr_floor": settings.lr_floor,
            "polarity_flip": getattr(dataset, "polarity_flip", False),
            "time_budget_s": settings.time_budget_s,
            "init_weights": str(settings.init_weights) if settings.init_weights else None,
            "lambda_t": settings.lambda_t,
            "lambda_c": settings.lambda_c,
            "clip_len": settings.clip_len,
            "seed": settings.seed,
            "teacher": str(settings.teacher) if settings.teacher else None,
            "seconds": round(time.time() - t_start, 1),
        }
        tmp = out / ".train.json.tmp"
        tmp.write_text(json.dumps(info, indent=2) + "\n")
        os.replace(tmp, out / "train.json")
    if settings.rank_weights is not None:
        save_weights_atomic(net, Path(settings.rank_weights) / f"rank{rank}.safetensors")
    return net


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tes_export train", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="mvsec", help="mvsec, dsec or a config JSON (default mvsec)")
    p.add_argument("--data", type=Path, required=True, help="dataset folder")
    p.add_argument("--dataset", choices=("synthetic", "dsec", "mvsec"), default="synthetic")
    p.add_argument("--mvsec-split", type=int, default=1, help="MVSEC split 1 or 3 (default 1)")
    p.add_argument("--out", type=Path, default=Path("runs/train"), help="output folder (default runs/train)")
    p.add_argument("--size", type=parse_size, default=None,
                   help="network input HxW (multiples of 12); clips are cropped/padded to it "
                        "(default: the data's size padded to multiples of 12)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--steps", type=int, help="optimizer steps")
    g.add_argument("--epochs", type=int, help="epochs (default 1 when --steps is not given)")
    p.add_argument("--batch-size", type=int, default=2, help="clips per step per process (default 2)")
    p.add_argument("--lr", type=float, default=8e-4, help="Adam learning rate (default 8e-4)")
    p.add_argument("--lr-schedule", choices=LR_SCHEDULES, default="constant",
                   help="constant (default) or cosine (warmup, then decay to --lr-floor x lr at the last step)")
    p.add_argument("--warmup-steps", type=int, default=0, help="linear warmup steps of the cosine schedule")
    p.add_argument("--lr-floor", type=float, default=0.02, help="last lr of the cosine schedule, times --lr")
    p.add_argument("--time-budget-s", type=float, default=None,
                   help="stop after this many seconds of training (the cosine schedule decays over it)")
    p.add_argument("--init", type=Path, default=None, help="initial weights (safetensors) to fine-tune from")
    p.add_argument("--polarity-flip", action="store_true",
                   help="augmentation: negate a clip's polarities (voxels and events) with probability 1/2")
    p.add_argument("--lambda-t", type=float, default=None, help="TDC weight (default: config's, 0.1 MVSEC / 0.01 DSEC)")
    p.add_argument("--lambda-c", type=float, default=None, help="contrast weight (default 1e-5 MVSEC / 1e-8 DSEC)")
    p.add_argument("--ablation", choices=sorted(ABLATIONS), default="full", help="Table 3 variant (default full)")
    p.add_argument("--teacher", type=Path, help="single-frame weights densifying the TDC ground truth")
    p.add_argument("--resume", type=Path, nargs="?", const=Path("__out__"),
                   help="resume from a checkpoint (default OUT/checkpoint.safetensors)")
    p.add_argument("--checkpoint-every", type=int, default=200, help="steps between checkpoints (default 200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads per process")
    p.add_argument("--max-events", type=int, default=100_000, help="events per window for the contrast loss")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--rank-weights", type=Path, help="every rank writes its final weights to DIR/rankN.safetensors")
    return p


def settings_from_args(args) -> tuple[TrainSettings, ClipDataset]:
    try:
        base = load_config(args.config)
    except (ValueError, OSError) as e:
        raise TrainError(str(e)) from e
    cfg = variant_config(base, args.ablation)
    lam_t, lam_c = losses.FLOW_WEIGHTS.get(base.name, losses.FLOW_WEIGHTS["mvsec"])
    lam_t = lam_t if args.lambda_t is None else args.lambda_t
    lam_c = lam_c if args.lambda_c is None else args.lambda_c
    sources = open_sources(args.dataset, args.data, cfg.bins, "train", args.mvsec_split)
    size = args.size or (pad_to_multiple(max(s.height for s in sources)), pad_to_multiple(max(s.width for s in sources)))
    cfg = cfg.with_(input_height=size[0], input_width=size[1])
    if args.steps is not None and args.steps < 1:
        raise TrainError("--steps must be at least 1")
    if args.batch_size < 1:
        raise TrainError("--batch-size must be at least 1")
    dataset = ClipDataset(sources, size, CLIP_LEN, stride=1, train=True, seed=args.seed, max_events=args.max_events,
                          polarity_flip=args.polarity_flip)
    resume = args.resume
    if resume is not None and str(resume) == "__out__":
        resume = args.out / "checkpoint.safetensors"
    settings = TrainSettings(config=cfg, size=size, out=args.out, steps=args.steps, epochs=args.epochs,
                             batch_size=args.batch_size, lr=args.lr, lambda_t=lam_t, lambda_c=lam_c,
                             seed=args.seed, checkpoint_every=max(1, args.checkpoint_every),
                             teacher=args.teacher, resume=resume, progress=not args.no_progress,
                             rank_weights=args.rank_weights, lr_schedule=args.lr_schedule,
                             warmup_steps=max(0, args.warmup_steps), lr_floor=args.lr_floor,
                             time_budget_s=args.time_budget_s, init_weights=args.init)
    return settings, dataset


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    ddp = False
    try:
        ddp = init_distributed()
        settings, dataset = settings_from_args(args)
        rank, world = _world()
        log = (lambda m: print(m, file=sys.stderr)) if rank == 0 else (lambda m: None)
        log(f"training {settings.config.name} ({args.ablation}) at {settings.size[0]}x{settings.size[1]} on "
            f"{len(dataset)} clips, {world} process(es), batch {settings.batch_size} each")
        run_training(settings, dataset, log)
        log(f"wrote {settings.out}/weights.safetensors, checkpoint.safetensors, log.csv, train.json")
    except (TrainError, DatasetError) as e:
        print(f"tes_export train: error: {e}", file=sys.stderr)
        return 2
    finally:
        if ddp and dist.is_initialized():
            dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
