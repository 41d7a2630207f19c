"""Env steps per second of ``make_mamujoco_env`` (2HalfCheetah, 4Ant) with uniform-random actions.

Usage: ``python benchmarks/env_steps.py [--steps 5000] [--repeats 3] [--out benchmarks/results/env_steps.json]``

Measures ``env.rollout(steps, break_when_any_done=False)`` (TorchRL's loop: random action from the spec,
step, auto-reset at the 1000-step time limit or on termination), best and median of ``repeats`` runs,
one torch thread; and, for reference, the bare PettingZoo env stepped from numpy (no TorchRL).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np
import torch

from torchrl_coda.envs.mamujoco import SCENARIOS, make_mamujoco_env


def bench_raw(name: str, steps: int) -> float:
    """Steps/s of the bare PettingZoo ``mamujoco_v1.parallel_env`` (numpy actions), for reference."""
    from gymnasium_robotics import mamujoco_v1

    penv = mamujoco_v1.parallel_env(*SCENARIOS[name])
    penv.reset(seed=0)
    rng = np.random.default_rng(0)
    shapes = {a: penv.action_space(a).shape for a in penv.possible_agents}
    t0 = time.perf_counter()
    for _ in range(steps):
        act = {a: rng.uniform(-1, 1, shapes[a]).astype(np.float32) for a in penv.possible_agents}
        _, _, term, trunc, _ = penv.step(act)
        if any(term.values()) or any(trunc.values()):
            penv.reset()
    return steps / (time.perf_counter() - t0)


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
            "steps_per_s_all": rates, "raw_pettingzoo_steps_per_s": bench_raw(name, steps)}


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
        print(f"{name}: {r['steps_per_s_median']:.0f} steps/s (median), {r['steps_per_s_best']:.0f} best; "
              f"bare PettingZoo env {r['raw_pettingzoo_steps_per_s']:.0f} steps/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
