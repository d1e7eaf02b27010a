"""Network configurations: a config file describes a network (Table B1 with its channels)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

CONFIG_DIR = Path(__file__).parent / "configs"
# The hourglasses downsample the 1/4-resolution cost volume by 3: sizes are multiples of 12.
SIZE_MULTIPLE = 12


@dataclasses.dataclass(frozen=True)
class TESConfig:
    name: str
    bins: int  # voxel-grid time bins B
    max_disp: int  # D, full resolution; the cost volume has D/4 levels
    stage_channels: tuple[int, int, int]  # encoder stages (Conv0-1, Conv2, Conv3-4)
    feature_channels: int  # F_t and F'_t
    cost_channels: int  # 3D-Conv and hourglass outputs
    hourglass_channels: int  # inside the hourglasses (1/12 resolution)
    flow_channels: int  # stereoscopic-flow network width
    flow_layers: int  # 3x3 convs in Flow0
    weight_channels: int  # fusion-weight network width
    pool_sizes: tuple[int, int]  # Avg1, Avg2
    input_height: int  # sensor size
    input_width: int
    # Ablation switches (Table 3 of the paper); all on is the full model.
    feature_warp: bool = True
    cost_warp: bool = True
    entropy_fusion: bool = True
    # The voxel grid the network is trained on and fed (docs/events.md): "tes" (the TES grid) or
    # "dsec-official" (the authors' DSEC preprocessing). tes run reads it from the package.
    representation: str = "tes"

    @property
    def disp_levels(self) -> int:
        return self.max_disp // 4

    @property
    def padded_size(self) -> tuple[int, int]:
        return pad_to_multiple(self.input_height), pad_to_multiple(self.input_width)

    @property
    def temporal(self) -> bool:
        return self.feature_warp or self.cost_warp

    def with_(self, **changes) -> "TESConfig":
        return dataclasses.replace(self, **changes)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        if d["representation"] == "tes":
            del d["representation"]  # absent means "tes": configs written before the key stay equal
        return d

    def validate(self) -> None:
        if self.max_disp % SIZE_MULTIPLE:
            raise ValueError(f"config {self.name}: max_disp {self.max_disp} must be a multiple of {SIZE_MULTIPLE}")
        if self.bins < 1:
            raise ValueError(f"config {self.name}: bins must be >= 1")
        from .data import REPRESENTATIONS

        if self.representation not in REPRESENTATIONS:
            raise ValueError(f"config {self.name}: unknown representation {self.representation!r}, "
                             f"expected one of {sorted(REPRESENTATIONS)}")
        if self.entropy_fusion and not self.cost_warp:
            raise ValueError(f"config {self.name}: entropy_fusion needs cost_warp")


class SizeError(argparse.ArgumentTypeError, ValueError):
    """A `--size` that is not HxW (argparse reports it as a usage error, callers as ValueError)."""


def parse_size(text: str, multiple: int | None = None, example: str = "72x96") -> tuple[int, int]:
    """`HxW` as (H, W): positive integers, multiples of `multiple` where given (every CLI's --size)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SizeError(f"size {text!r}: expected HxW, e.g. {example}") from None
    if h <= 0 or w <= 0 or (multiple and (h % multiple or w % multiple)):
        rule = f"positive multiples of {multiple}" if multiple else "positive"
        raise SizeError(f"size {text!r}: both sides must be {rule}")
    return h, w


def pad_to_multiple(n: int, m: int = SIZE_MULTIPLE) -> int:
    return (n + m - 1) // m * m


def available_configs() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json"))


def load_config(name_or_path: str | Path) -> TESConfig:
    """Load ``mvsec``/``dsec`` (shipped) or a JSON file describing a network."""
    path = Path(name_or_path)
    if not path.suffix:
        path = CONFIG_DIR / f"{name_or_path}.json"
        if not path.exists():
            raise ValueError(
                f"unknown config {str(name_or_path)!r}: expected one of {available_configs()} or a JSON file"
            )
    with open(path) as f:
        raw = json.load(f)
    fields = {f.name for f in dataclasses.fields(TESConfig)}
    unknown = sorted(set(raw) - fields)
    if unknown:
        raise ValueError(f"config {path}: unknown keys {unknown}")
    missing = sorted(f.name for f in dataclasses.fields(TESConfig) if f.default is dataclasses.MISSING and f.name not in raw)
    if missing:
        raise ValueError(f"config {path}: missing keys {missing}")
    for key in ("stage_channels", "pool_sizes"):
        raw[key] = tuple(raw[key])
    cfg = TESConfig(**raw)
    cfg.validate()
    return cfg
