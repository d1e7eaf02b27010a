"""``torchrun --nproc_per_node 2 -m tes_export train``: DDP on CPU (gloo) runs, and both ranks end
with bit-identical weights (gradients all-reduced, BatchNorm buffers broadcast from rank 0) that
differ from the initial ones. Reference: each rank's own weights file (``--rank-weights``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import torch
from safetensors.torch import load_file

from tes_export import synth
from tes_export.network import TESNet
from tes_export.train import variant_config
from tes_export.config import load_config

from test_train_loop import TINY


def test_ddp_two_cpu_processes_keep_identical_weights(tmp_path):
    cfg_path = tmp_path / "tiny.json"
    cfg_path.write_text(json.dumps(TINY))
    data = tmp_path / "synthetic"
    synth.generate(data, synth.SynthConfig(height=36, width=48, duration_s=0.6, max_disp=24), sequences=1, seed=5)
    out, ranks = tmp_path / "run", tmp_path / "ranks"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "tes_export", "train", "--config", str(cfg_path), "--data", str(data), "--out", str(out),
           "--steps", "3", "--no-progress", "--threads", "1", "--rank-weights", str(ranks)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr[-4000:]
    w0 = load_file(str(ranks / "rank0.safetensors"))
    w1 = load_file(str(ranks / "rank1.safetensors"))
    assert set(w0) == set(w1)
    for k in w0:
        assert torch.equal(w0[k], w1[k]), k
    info = json.loads((out / "train.json").read_text())
    assert info["world_size"] == 2 and info["steps"] == 3
    # The same seed's initial weights: training moved them.
    torch.manual_seed(0)
    init = TESNet(variant_config(load_config(cfg_path), "full")).state_dict()
    moved = [k for k in w0 if k.endswith("weight") and not torch.equal(w0[k], init[k])]
    assert len(moved) > 10
    log = (out / "log.csv").read_text().splitlines()
    assert len(log) == 4  # header + 3 steps, written by rank 0 only
