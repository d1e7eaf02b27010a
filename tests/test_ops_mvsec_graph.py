"""The MVSEC `--ops tes` step graph (72x96) over its golden clip, state carried, in Python
onnxruntime with the tes custom-op library, in ONNX Runtime through ort and in tract, against
torch within 1e-4 px (issue: custom-ops).

Needs the artifacts scripts/setup.sh builds: the custom-op library (see test_ops_pylib.py) and
the examples `target/debug/examples/{ort,tract}_golden_clip` (`cargo build -p tes-ops-ort -p
tes-ops-tract --examples`; `TES_TARGET_DIR` overrides `target/`).
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from test_ops_pylib import session

ROOT = Path(__file__).resolve().parents[1]
TOL_PX = 1e-4


def example(name: str) -> Path:
    path = Path(os.environ.get("TES_TARGET_DIR", ROOT / "target")) / "debug" / "examples" / name
    if not path.exists():
        pytest.fail(f"{path} not built: run `cargo build -p tes-ops-ort -p tes-ops-tract --examples` (scripts/setup.sh does)")
    return path


def test_python_onnxruntime_with_tes_library_matches_torch(mvsec_tes_export):
    golden = load_file(str(mvsec_tes_export / "golden.safetensors"))
    s = session(mvsec_tes_export / "model.onnx")
    inputs = [i.name for i in s.get_inputs()]
    outputs = [o.name for o in s.get_outputs()]
    frames = len({k.split("/")[0] for k in golden if k.endswith("/disparity")})
    assert frames >= 4
    state: dict[str, np.ndarray] = {}
    worst: dict[str, float] = {}
    for i in range(frames):
        feeds = {n: state[n] if (i > 0 and n in state) else golden[f"f{i:03d}/{n}"] for n in inputs}
        got = dict(zip(outputs, s.run(outputs, feeds)))
        for name, value in got.items():
            want = golden[f"f{i:03d}/{name}"]
            worst[name] = max(worst.get(name, 0.0), float(np.abs(value - want).max()))
            if name.startswith("next_"):
                state["prev_" + name[5:]] = value
    assert worst["disparity"] <= TOL_PX, worst
    # the carried state stays on torch's too (it feeds every later frame)
    for name, err in worst.items():
        assert err <= 1e-3, (name, worst)


@pytest.mark.parametrize("runtime", ["ort", "tract"])
def test_rust_runtime_matches_torch(mvsec_tes_export, runtime):
    exe = example(f"{runtime}_golden_clip")
    r = subprocess.run([str(exe), str(mvsec_tes_export), str(TOL_PX)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "disparity" in r.stdout, r.stdout
