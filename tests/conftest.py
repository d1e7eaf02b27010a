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
