"""Shared fixtures: exports are slow (~10-30 s), so each kind is made once per test session."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
import torch

torch.set_num_threads(2)

ROOT = Path(__file__).resolve().parents[1]
# The golden clip's size: small enough to commit, large enough for the 16x16 pooling of Table B1.
GOLDEN_SIZE = (72, 96)


@pytest.fixture(scope="session")
def mvsec_standard_export(tmp_path_factory) -> Path:
    """`python -m tes_export export --config mvsec --size 72x96 --ops standard` (8 frames)."""
    from tes_export.export import export_package_dir

    out = tmp_path_factory.mktemp("export") / "mvsec-standard"
    export_package_dir("mvsec", out, mode="standard", size=GOLDEN_SIZE, frames=8)
    return out


@pytest.fixture(scope="session")
def mvsec_tes_export(tmp_path_factory) -> Path:
    """`python -m tes_export export --config mvsec --size 72x96 --ops tes` (8 frames)."""
    from tes_export.export import export_package_dir

    out = tmp_path_factory.mktemp("export") / "mvsec-tes"
    export_package_dir("mvsec", out, mode="tes", size=GOLDEN_SIZE, frames=8)
    return out


def tes_binary() -> Path:
    """The `tes` CLI built by scripts/setup.sh (TES_BIN overrides)."""
    path = Path(os.environ.get("TES_BIN", ROOT / "target" / "debug" / "tes"))
    if not path.exists():
        pytest.fail(f"{path} not built: run `cargo build -p tes-cli` (scripts/setup.sh does)")
    return path


def cargo_example(name: str, package: str = "tes-events") -> Path:
    """Builds a crate's example (a test harness) and returns its executable."""
    cmd = ["cargo", "build", "-p", package, "--example", name, "--message-format=json"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, f"`{' '.join(cmd)}` failed:\n{r.stderr[-3000:]}"
    for line in r.stdout.splitlines():
        m = json.loads(line)
        if m.get("reason") == "compiler-artifact" and m["target"]["name"] == name and m.get("executable"):
            return Path(m["executable"])
    raise AssertionError(f"cargo did not report the {name} executable")


# The authors' released DSEC network (docs/official-model.md): its smallest valid size (the
# encoder's 64x64 pooling at 1/4 resolution), six frames so the refined path runs five times.
OFFICIAL_SIZE = (256, 256)
OFFICIAL_FRAMES = 6
# The runtime tests take 64 disparities (16 levels) instead of their 192 (48): the weights are
# the same (no layer depends on the number of levels), a frame costs half, and six frames
# through six runtimes stay within a few minutes on 2 cores. docs/official-model.md has the
# same check at 192 disparities.
OFFICIAL_TEST_MAX_DISP = 64


def official_test_config(directory: Path) -> Path:
    path = directory / "dsec-official-d64.json"
    path.write_text(json.dumps({"name": "dsec-official-d64", "family": "dsec-official",
                                "max_disp": OFFICIAL_TEST_MAX_DISP}))
    return path
# Seed of the checkpoint the tests write in the authors' layout (not the exporter's default 0,
# so an export that ignored the checkpoint would show).
OFFICIAL_SEED = 7


def write_official_checkpoint(path: Path, seed: int = OFFICIAL_SEED, layout: str = "theirs") -> dict:
    """A checkpoint of the dsec-official network with seeded random weights and random BatchNorm
    statistics, written as their training script writes it (``torch.save`` of a dict whose
    ``state_dict`` has DataParallel's ``module.`` names, beside an optimizer state); ``layout``
    ``"bare"``: the state dict alone, names without the prefix. Returns the state dict written."""
    from tes_export.official import OfficialNet, random_checkpoint_statistics

    torch.manual_seed(seed)
    net = OfficialNet()
    random_checkpoint_statistics(net, seed)
    state = {k: v.clone() for k, v in net.state_dict().items()}
    if layout == "bare":
        torch.save(state, path)
    else:
        opt = torch.optim.Adam(list(net.parameters())[:2], lr=1e-3)
        torch.save({"epoch": 41, "state_dict": {f"module.{k}": v for k, v in state.items()},
                    "optimizer": opt.state_dict()}, path)
    return state


@pytest.fixture(scope="session")
def official_checkpoint(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("official") / "dsec_best.tar"
    write_official_checkpoint(path)
    return path


@pytest.fixture(scope="session")
def official_tes_export(official_checkpoint, tmp_path_factory) -> Path:
    """`export --config dsec-official-d64.json --checkpoint dsec_best.tar --size 256x256 --ops tes`
    (6 frames; the config is dsec-official with 64 disparities)."""
    from tes_export.export import export_package_dir

    out = tmp_path_factory.mktemp("export") / "official-tes"
    export_package_dir(official_test_config(out.parent), out, mode="tes", size=OFFICIAL_SIZE,
                       frames=OFFICIAL_FRAMES, checkpoint=official_checkpoint)
    return out


@pytest.fixture(scope="session")
def official_standard_export(official_checkpoint, tmp_path_factory) -> Path:
    """The same with `--ops standard` (one light golden frame: the tes export's clip is the reference)."""
    from tes_export.export import export_package_dir

    out = tmp_path_factory.mktemp("export") / "official-standard"
    export_package_dir(official_test_config(out.parent), out, mode="standard", size=OFFICIAL_SIZE, frames=1,
                       golden="light", checkpoint=official_checkpoint)
    return out
