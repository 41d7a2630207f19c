"""Env steps per second of ``make_mamujoco_env`` (2HalfCheetah, 4Ant) with uniform-random actions.

Usage: ``python benchmarks/env_steps.py [--steps 5000] [--repeats 3] [--out benchmarks/results/env_steps.json]``

Measures ``env.rollout(steps, break_when_any_done=False)`` (TorchRL's loop: random action from the spec,
step, auto-reset at the 1000-step time limit or on termination), best and median of ``repeats`` runs,
one torch thread.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from importlib.metadata import version
from pathlib import Path

import torch

from torchrl_coda.envs.mamujoco import SCENARIOS, make_mamujoco_env


def bench(name: str, steps: int, repeats: int) -> dict:
    scenario, conf = SCENARIOS[name]
    env = make_mamujoco_env(scenario, conf, seed=0)
    env.rollout(100, break_when_any_done=False)  # warm-up
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        env.rollout(steps, break_when_any_done=False)
        rates.append(steps / (time.perf_counter() - t0))
    env.close()
    return {"scenario": scenario, "agent_conf": conf, "steps": steps, "repeats": repeats,
            "steps_per_s_best": max(rates), "steps_per_s_median": statistics.median(rates),
            "steps_per_s_all": rates}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "env_steps.json"))
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    results = {name: bench(name, a.steps, a.repeats) for name in SCENARIOS}
    meta = {"torch_threads": 1, "machine": platform.machine(), "python": platform.python_version(),
            "versions": {k: version(k) for k in ("torch", "torchrl", "mujoco", "gymnasium-robotics")}}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"results": results, **meta}, indent=1))
    for name, r in results.items():
        print(f"{name}: {r['steps_per_s_median']:.0f} steps/s (median), {r['steps_per_s_best']:.0f} best")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
