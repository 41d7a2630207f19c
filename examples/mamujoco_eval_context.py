"""Evaluate a trained MaMuJoCo run with its hidden state carried, and with its GRU context cut.

    python examples/mamujoco_eval_context.py --run runs/mamujoco/2halfcheetah/Replay/maddpg_bc-none/seed0
    python examples/mamujoco_eval_context.py --run ... --contexts 1 20 --episodes 10 --out eval_context.json

Loads ``<run>/checkpoint.pt`` (written by ``examples/mamujoco_train.py``) and plays the run's own
evaluation episodes (same seed, same count as its evaluations, unless ``--episodes``) with

* ``carried``: the actor as the run evaluates it (hidden state carried through the episode by the
  primer);
* ``context k``: :class:`torchrl_coda.train.mamujoco.diagnostics.ContextLimitedPolicy`, the GRU run from a
  zero state over the last ``k`` steps only (``k = 20``: exactly a training window; ``k = 1``: no memory).

Writes ``<run>/eval_context.json`` (every episode's return, its mean forward speed and torso height)
and prints one line per mode. If ``context 20`` fails on the same episodes as ``carried``, the
recurrent state is not what makes them fail.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from torchrl_coda.checkpoint import atomic_write_json, load_checkpoint
from torchrl_coda.cli import ArgumentParser, user_errors
from torchrl_coda.train.mamujoco.diagnostics import ContextLimitedPolicy, rollout_returns
from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, _Run, make_env


def _episode_stats(ro) -> dict:
    state = ro["state"]  # HalfCheetah: state[0] root height, state[8] forward velocity
    return {"return": float(ro["next", "agent", "reward"][..., 0, 0].sum()), "steps": int(state.shape[0]),
            "mean_root_height": float(state[:, 0].mean()), "mean_forward_velocity": float(state[:, 8].mean())}


def main(argv=None) -> dict:
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="a run folder of examples/mamujoco_train.py, with its "
                   "checkpoint.pt (required)")
    p.add_argument("--contexts", type=int, nargs="+", default=[20, 1], metavar="K",
                   help="GRU contexts k to evaluate besides the carried state, each >= 1 (default: 20 1)")
    p.add_argument("--episodes", type=int, default=None,
                   help="evaluation episodes per mode (default: the run's own eval_episodes)")
    p.add_argument("--out", default=None, help="JSON path (default: <run>/eval_context.json)")
    args = p.parse_args(argv)
    if any(k < 1 for k in args.contexts):
        p.error(f"--contexts must all be >= 1, got {args.contexts}")
    if args.episodes is not None and args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    torch.set_num_threads(1)
    run_path = Path(args.run)
    ckpt = run_path / "checkpoint.pt"
    if not ckpt.exists():
        p.error(f"no checkpoint at {ckpt}")
    state = load_checkpoint(ckpt, map_location="cpu")  # the final weights: a damaged file is an error, no fallback
    cfg = MaMuJoCoTrainConfig(**{**state["config"], "device": "cpu"})
    run = _Run(cfg)
    run.load_state_dict(state)
    actor = run.actor.eval()
    episodes = args.episodes or cfg.eval_episodes
    out = {"run": str(run_path), "update": run.step, "eval_seed": cfg.eval_seed, "modes": {}}
    modes = [("carried", None)] + [(f"context {k}", k) for k in args.contexts]
    for name, k in modes:
        t0 = time.perf_counter()
        env = make_env(cfg, seed=cfg.eval_seed)  # the run's own evaluation episodes
        if k is None:
            env.append_transform(actor.make_tensordict_primer())
            policy = actor
        else:
            policy = ContextLimitedPolicy(actor, k)
        with set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(False):
            returns, rollouts = rollout_returns(env, policy, episodes)
        env.close()
        out["modes"][name] = {"returns": returns, "mean": sum(returns) / len(returns),
                              "episodes": [_episode_stats(ro) for ro in rollouts],
                              "seconds": time.perf_counter() - t0}
        print(f"{name:>11}: mean {out['modes'][name]['mean']:8.1f}  returns {[round(r) for r in returns]}", flush=True)
    path = Path(args.out) if args.out else run_path / "eval_context.json"
    atomic_write_json(path, out)
    return out


if __name__ == "__main__":
    with user_errors():
        main()
