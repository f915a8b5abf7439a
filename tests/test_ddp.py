"""Distributed training with torchsat ops: examples/ddp_train.py on 2 gloo CPU processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch.distributed as dist

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "ddp_train.py"


@pytest.mark.skipif(not (dist.is_available() and dist.is_gloo_available()), reason="needs the gloo backend")
def test_ddp_train_ranks_agree_and_loss_falls(tmp_path: Path) -> None:
    result_path = tmp_path / "ddp.json"
    steps = 8
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, str(SCRIPT), "--steps", str(steps), "--world-size", "2"]
    cmd += ["--json", str(result_path)]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    log = f"stdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert proc.returncode == 0, log
    assert "parameters across 2 ranks agree (bitwise)" in proc.stdout, log
    result = json.loads(result_path.read_text())

    # The script's own check, then ours on the gathered parameters of every rank.
    assert result["world_size"] == 2 and result["max_param_difference"] == 0
    per_rank = result["flat_params_per_rank"]
    assert len(per_rank) == 2 and len(per_rank[0]) == sum(len(v) for v in result["params"].values())
    assert per_rank[0] == per_rank[1]

    losses = result["losses"]
    assert len(losses) == steps and all(loss > 0 for loss in losses)
    assert losses[-1] < 0.5 * losses[0], losses
    # The learnable per-channel box radii took part in training (init 1.0 each).
    assert len(result["radius"]) == 3 and all(r > 0 for r in result["radius"])
    assert max(abs(r - 1.0) for r in result["radius"]) > 1e-3, result["radius"]
    assert f"step {steps:4d}/{steps}" in proc.stdout
