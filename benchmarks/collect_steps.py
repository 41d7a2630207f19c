"""Env steps/s of the dataset generator while it trains (2HalfCheetah, 4Ant), against a baseline commit.

    OMP_NUM_THREADS=1 python benchmarks/collect_steps.py --out benchmarks/results/collect_steps.json
    python benchmarks/collect_steps.py --quick --out /tmp/collect_steps.json      # smoke test

One training step is what ``torchrl_coda.train.dataset_generator.collect`` does after its random phase, per env step:
the ``Collector`` steps the env with the MATD3 actors plus exploration noise (batches of 50 steps),
the batch goes to the replay buffer, and one MATD3 update (batch 256, width 128) runs per env step.
Two learners run the same loop, in the same process, one torch thread, on today's env (its
wrapper builds each step's output one tensor per field, ``torchrl_coda.envs.mamujoco``):

* ``current``  - :class:`torchrl_coda.train.dataset_generator.behaviour.MATD3` (agents and critics batched, tensor update,
  fused Adam stepped through its functional form, ``Q_1`` alone in the actor loss, actors and exploration
  noise in one policy module);
* ``baseline`` - the MATD3 of commit ``--baseline`` (default e011078: TorchRL's ``TD3Loss`` over a
  ``MultiAgentMLP``), read from git (``git show``); skipped with a note outside a git checkout.

Each learner first fills its buffer with ``--random`` uniform-random steps, then the timed repeats
of ``--steps`` training steps alternate between the learners (the order flips every repeat), with a
float32 matmul loop measuring the machine's rate between them. The JSON keeps every repeat, the
FLOPs of one update (``FlopCounterMode``) and its floor at the measured rate, the env alone
(random actions, no update), the split of a training step (``collect_ms_per_step``: the collector
with the learner's exploration policy and the buffer writes, no update; ``update_ms``: one update, as
the generator runs it) and
the targets (>= 150 steps/s for 4Ant, >= 250 for 2HalfCheetah).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_coda.data.keys import GROUP
from torchrl_coda.envs.mamujoco import SCENARIOS
from torchrl_coda.train.dataset_generator.behaviour import MATD3, MATD3Config
from torchrl_coda.train.dataset_generator.collect import train_on_buffer
from torchrl_coda.train.dataset_generator.config import CollectConfig
from torchrl_coda.train.dataset_generator.env import DROP, make_env

REPO = Path(__file__).resolve().parents[1]
TARGETS = {"4ant": 150.0, "2halfcheetah": 250.0}
MATMUL = 512


def baseline_class(commit: str):
    """The ``MATD3`` class of ``torchrl_coda/train/dataset_generator/behaviour.py`` at ``commit`` (``None`` without git)."""
    for path in ("torchrl_coda/train/dataset_generator/behaviour.py", "torchrl_coda/train/behaviour.py",
                 "torchrl_coda/data/behaviour.py"):
        try:
            src = subprocess.run(["git", "show", f"{commit}:{path}"], cwd=REPO, capture_output=True, text=True,
                                 check=True).stdout
        except (OSError, subprocess.CalledProcessError):
            continue
        if "class MATD3" in src and "TD3Loss" in src:
            tmp = Path(tempfile.mkdtemp()) / "baseline_behaviour.py"
            tmp.write_text(src)
            spec = importlib.util.spec_from_file_location("baseline_behaviour", tmp)
            mod = importlib.util.module_from_spec(spec)
            sys.modules[spec.name] = mod  # (its dataclass looks its module up)
            spec.loader.exec_module(mod)
            return mod.MATD3
    return None


def matmul_rate(iters: int = 20) -> float:
    a, b = torch.randn(MATMUL, MATMUL), torch.randn(MATMUL, MATMUL)
    a @ b
    t = time.perf_counter()
    for _ in range(iters):
        a @ b
    return 2 * MATMUL**3 * iters / (time.perf_counter() - t)


class _GlobalOnly:
    """Stands in for ``FlopCounterMode``'s per-module tracker (only its per-module table needs one)."""

    parents = {"Global"}

    def __enter__(self):
        return self

    def __exit__(self, *args):
        return None


class Loop:
    """One learner's generator loop on one scenario: env + collector + buffer + updates."""

    def __init__(self, cls, name: str, learner_cfg: MATD3Config, random_steps: int, seed: int = 0):
        scenario, conf = SCENARIOS[name]
        self.cfg = CollectConfig(scenario=scenario, agent_conf=conf, progress=False, learner=learner_cfg)
        torch.manual_seed(seed)
        self.env = make_env(self.cfg, seed=seed)
        spec = self.env.full_action_spec[GROUP, "action"]
        n_obs = self.env.full_observation_spec[GROUP, "observation"].shape[-1]
        n_state = self.env.full_observation_spec["state"].shape[-1]
        self.learner = cls(spec, n_obs, n_state, learner_cfg)
        self.rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200_000))
        self.collector = Collector(self.env, self.learner.policy(), frames_per_batch=50, total_frames=-1,
                                   init_random_frames=random_steps, auto_register_policy_transforms=False)
        self.it = iter(self.collector)
        self.steps = 0
        while self.steps < random_steps:  # the random phase: no updates
            self._extend(next(self.it))

    def _extend(self, batch) -> int:
        batch = MATD3.prepare(batch.exclude(*DROP))
        self.rb.extend(batch)
        self.steps += batch.numel()
        return batch.numel()

    def train(self, steps: int) -> float:
        """Env steps/s over ``steps`` training steps (collect, store, one update per env step)."""
        t0, done = time.perf_counter(), 0
        while done < steps:
            n = self._extend(next(self.it))
            if hasattr(self.learner, "update_batches"):
                train_on_buffer(self.learner, self.rb, n)  # the generator's own step (one update per env step)
            else:  # the baseline commit's train_on_buffer: one sample, then update() per batch
                self._update_each(n)
            done += n
        return done / (time.perf_counter() - t0)

    def split(self, steps: int) -> dict:
        """Where a training step's time goes: the collector with the policy alone (no update), and one update."""
        t0, done = time.perf_counter(), 0
        while done < steps:
            done += self._extend(next(self.it))
        collect_ms = 1e3 * (time.perf_counter() - t0) / done
        return {"collect_ms_per_step": collect_ms, "update_ms": 1e3 * self._update_each(steps) / steps}

    def _update_each(self, n: int) -> float:
        """``n`` updates on one ``n``-batch sample, as the learner's generator runs them (``update_batches``
        where the learner has it, else ``update`` per batch); the seconds they took."""
        size = self.learner.config.batch_size
        batches = self.rb.sample(n * size).reshape(n, size)
        t0 = time.perf_counter()
        if hasattr(self.learner, "update_batches"):
            self.learner.update_batches(batches)
        else:
            for i in range(n):
                self.learner.update(batches[i])
        return time.perf_counter() - t0

    def update_flops(self) -> int:
        """FLOPs of one update, averaged over a ``policy_delay`` cycle (critic updates and one actor update)."""
        delay = self.learner.config.policy_delay
        counter = FlopCounterMode(display=False)
        counter.mod_tracker = _GlobalOnly()  # (TorchRL losses hold TensorDictParams, which its tracker refuses)
        with counter:
            for _ in range(delay):
                self.learner.update(self.rb.sample(self.learner.config.batch_size))
        return int(counter.get_total_flops()) // delay

    def close(self):
        self.collector.shutdown()


def env_only(name: str, steps: int) -> float:
    """Env steps/s of the same collector with uniform-random actions and no update (the ceiling)."""
    scenario, conf = SCENARIOS[name]
    env = make_env(CollectConfig(scenario=scenario, agent_conf=conf, progress=False), seed=0)
    col = Collector(env, None, frames_per_batch=50, total_frames=steps + 50)
    it = iter(col)
    next(it)
    t0, done = time.perf_counter(), 0
    for batch in it:
        done += batch.numel()
    col.shutdown()
    return done / (time.perf_counter() - t0)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenarios", nargs="+", default=["2halfcheetah", "4ant"], choices=sorted(SCENARIOS),
                   help="scenarios to time (default: %(default)s)")
    p.add_argument("--steps", type=int, default=1000, help="training steps per timed repeat (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats per learner (default: %(default)s)")
    p.add_argument("--random", type=int, default=1000, help="random steps before training (default: %(default)s)")
    p.add_argument("--baseline", default="e011078", help="commit of the baseline learner (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a smoke test")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "collect_steps.json"),
                   help="the JSON (default: %(default)s)")
    a = p.parse_args(argv)
    if a.quick:
        a.steps, a.repeats, a.random = 100, 1, 300
    torch.set_num_threads(1)
    learner_cfg = MATD3Config()  # the recipe's: width 128, batch 256
    learners = {"current": MATD3}
    old = baseline_class(a.baseline)
    if old is not None:
        learners["baseline"] = old
    results, t_start = {}, time.perf_counter()
    for name in a.scenarios:
        loops = {k: Loop(cls, name, learner_cfg, a.random) for k, cls in learners.items()}
        rates = {k: [] for k in loops}
        matmul = []
        order = list(loops)
        for r in range(a.repeats):
            for k in (order if r % 2 == 0 else order[::-1]):
                matmul.append(matmul_rate())
                rates[k].append(loops[k].train(a.steps))
                print(f"{name} {k}: {rates[k][-1]:.0f} steps/s", flush=True)
        flops = {k: loop.update_flops() for k, loop in loops.items()}
        splits = {k: loop.split(a.steps // 2) for k, loop in loops.items()}
        rate = statistics.median(matmul)
        entry = {"steps_per_repeat": a.steps, "matmul_rates": matmul, "median_matmul_rate": rate,
                 "env_only_steps_per_s": env_only(name, a.steps)}
        for k in loops:
            med = statistics.median(rates[k])
            entry[k] = {"steps_per_s": rates[k], "median_steps_per_s": med, "update_flops": flops[k],
                        "update_floor_ms": 1e3 * flops[k] / rate, "ms_per_step": 1e3 / med, **splits[k]}
            loops[k].close()
        if "baseline" in entry:
            entry["speedup_current_over_baseline"] = entry["current"]["median_steps_per_s"] / entry["baseline"]["median_steps_per_s"]
        entry["target_steps_per_s"] = TARGETS.get(name)
        entry["target_met"] = entry["current"]["median_steps_per_s"] >= TARGETS.get(name, 0.0)
        results[name] = entry
    out = {"benchmark": "dataset generator: env steps/s while training (collector + buffer + 1 MATD3 update per step)",
           "command": " ".join(["benchmarks/collect_steps.py", *(sys.argv[1:] if argv is None else argv)]),
           "quick": a.quick, "baseline_commit": a.baseline if old is not None else None,
           "baseline_note": None if old is not None else "no git checkout: baseline skipped",
           "learner": {"width": learner_cfg.width, "batch_size": learner_cfg.batch_size, "updates_per_step": 1},
           "torch_threads": 1, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
           "load_after": list(os.getloadavg()), "wall_s": time.perf_counter() - t_start,
           "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "torch": torch.__version__},
           "results": results}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    for name, e in results.items():
        base = f", baseline {e['baseline']['median_steps_per_s']:.0f} ({e['speedup_current_over_baseline']:.1f}x)" \
            if "baseline" in e else ""
        print(f"{name}: current {e['current']['median_steps_per_s']:.0f} steps/s{base}; env alone "
              f"{e['env_only_steps_per_s']:.0f}; target {e['target_steps_per_s']} met: {e['target_met']}")
    return out


if __name__ == "__main__":
    main()
