"""Smoke runs of the example scripts with tiny settings."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import timeout
from torchrl_coda import TrajectoryDiffusion

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("data", ["default", "random_rollouts"])
def test_torchrl_dropin_quick(tmp_path, data):
    """The drop-in example on its default data (the shared vault when present) and on its fallback
    (random rollouts of the real env, what a machine without ../shared gets)."""
    out = tmp_path / "dropin.json"
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    extra = ["--vault", str(tmp_path / "absent.vlt")] if data == "random_rollouts" else []
    proc = subprocess.run(
        [sys.executable, str(REPO / "examples" / "torchrl_dropin.py"), "--quick", "--out", str(out), *extra],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout(120),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["coda"] is True
    q, a = result["losses"]["qvalue"], result["losses"]["actor"]
    assert len(q) == len(a) == result["config"]["updates"]
    assert all(math.isfinite(v) for v in q + a)
    assert result["synthetic_fraction_mean"] == result["config"]["ratio"]  # round(ratio * B) windows
    assert result["timings_s"]["train"] > 0 and result["timings_s"]["updates_per_s"] > 0
    assert "eval_return_mean" not in result  # --quick skips the evaluation
    if data == "random_rollouts":
        assert result["dataset"].startswith("random rollouts")


def test_mamujoco_steering_quick(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    proc = subprocess.run(
        [sys.executable, str(REPO / "examples" / "mamujoco_steering.py"), "--quick", "--out", str(tmp_path)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout(180),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((tmp_path / "steering.json").read_text())
    assert result["scales"] == [0.0, 1.0]
    for name, r in result["log_likelihood"].items():
        assert len(r["mean"]) == 2 and all(math.isfinite(v) for v in r["mean"])
        # 16 trajectories x 20 steps x 6 action dims: at most the Gaussian's peak density
        assert max(r["mean"]) <= -0.5 * 20 * 6 * math.log(2 * math.pi) + 1e-6, name
    assert (tmp_path / "steering.png").stat().st_size > 10_000
    assert (tmp_path / "diffusion.pt").exists()


@pytest.mark.parametrize("autocast", [None, "bfloat16"])
def test_distributed_diffusion_two_processes(tmp_path, autocast):
    """examples/distributed_diffusion.py under torchrun (2 gloo processes), on random-rollout data
    (with ``--autocast bfloat16``: the DDP fit and the sharded generation under autocast)."""
    pytest.importorskip("gymnasium_robotics")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = tmp_path / "dd"
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         str(REPO / "examples" / "distributed_diffusion.py"), "--vault", str(tmp_path / "none.vlt"),
         "--steps", "3", "--batch-size", "8", "--num-windows", "6", "--out", str(out),
         *(["--autocast", autocast] if autocast else [])],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout(300),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.with_suffix(".json").read_text())
    assert result["world_size"] == 2 and result["generated"] == [6, 21]  # every rank holds all 6
    assert len(result["losses"]) == 3 and all(math.isfinite(v) for v in result["losses"])
    assert result["autocast"] == autocast
    assert out.with_suffix(".pt").exists()  # rank 0's checkpoint
    assert TrajectoryDiffusion.load(out.with_suffix(".pt")).config.autocast == autocast
