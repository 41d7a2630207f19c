"""examples/mamujoco_stall_anatomy.py on a finished tiny run: it replays the run's own final evaluation."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("tensorstore")

from helpers import timeout, tiny_mamujoco_vault, tiny_train_config  # noqa: E402
from torchrl_coda.train.mamujoco import run_dir, train_mamujoco  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def test_stall_anatomy_replays_the_runs_final_evaluation(tmp_path):
    vault = tiny_mamujoco_vault(tmp_path / "vault")
    cfg = tiny_train_config(vault, tmp_path, method="coda", final_eval_episodes=3)
    summary = train_mamujoco(cfg, progress=False)
    out = tmp_path / "anatomy.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(REPO / "examples" / "mamujoco_stall_anatomy.py"),
                           "--runs", str(run_dir(cfg)), "--episodes", "3", "--out", str(out)],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout(300))
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())["runs"][0]
    eps = r["episodes_detail"]
    # the same deterministic episodes as the run's final evaluation (seeds eval_seed + k)
    assert [e["return"] for e in eps] == pytest.approx(summary["final_returns"], rel=1e-5, abs=1e-4)
    line = 0.1 * r["dataset_mean_return"]
    assert [e["failed"] for e in eps] == [e["return"] < line for e in eps]
    assert r["failed"] == sum(e["failed"] for e in eps)
    assert all(len(e["motion"]) == -(-(e["length"] - 1) // 5) for e in eps)  # one value per block of 5 steps
    assert r["method"] == "coda" and r["update"] == cfg.updates
    for e in eps:  # a static episode is measured against the data and the run's synthetic pool
        assert (e.get("nearest_data_row_std") is not None) == e["static"]
    assert r["start_nearest_data_row_std"] >= 0 and r["start_nearest_pool_row_std"] >= 0  # a coda run has a pool
    assert out.with_suffix(".png").stat().st_size > 5_000
    # a folder that is not a finished run is refused in one line
    bad = subprocess.run([sys.executable, str(REPO / "examples" / "mamujoco_stall_anatomy.py"),
                          "--runs", str(tmp_path), "--out", str(tmp_path / "x.json")],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout(120))
    assert bad.returncode != 0 and "is not a finished run" in bad.stderr
