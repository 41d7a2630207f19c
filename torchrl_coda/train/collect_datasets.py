"""Recording the datasets of a finished MATD3 run: Poor/Medium/Good snapshot selection, Replay, vaults.

:func:`select_snapshots` picks the Poor / Medium / Good snapshots from the evaluated ones;
:func:`write_datasets` rolls each out with action noise, keeps every ``replay_every``-th training
episode as Replay, and writes each as a vault with its JSON card (rules in
:mod:`torchrl_coda.train.collect`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_coda.data.keys import GROUP
from torchrl_coda.data.vault import EPISODE, episode_returns, transitions_to_leaves, write_vault
from torchrl_coda.train.behaviour import MATD3
from torchrl_coda.train.collect_config import CollectConfig
from torchrl_coda.train.collect_env import make_env, rollout_episodes

__all__ = ["DATASETS", "select_snapshots", "replay_episodes", "write_datasets"]

DATASETS = ("Poor", "Medium", "Good", "Replay")


def _pick(snapshots: list[dict], target: float) -> dict:
    return min(snapshots, key=lambda s: (abs(s["eval_return"] - target), s["step"]))


def select_snapshots(cfg: CollectConfig, snapshots: list[dict]) -> dict[str, dict]:
    """Poor/Medium/Good snapshots from the evaluated ones (rules in :mod:`torchrl_coda.train.collect`)."""
    best = max(snapshots, key=lambda s: (s["eval_return"], s["step"]))
    lo = snapshots[0]["eval_return"]  # the untrained actors (step 0)
    span = best["eval_return"] - lo
    poor = cfg.poor_target if cfg.poor_target is not None else lo + cfg.poor_fraction * span
    medium = cfg.medium_target if cfg.medium_target is not None else lo + cfg.medium_fraction * span
    return {"Poor": dict(_pick(snapshots, poor), target=poor),
            "Medium": dict(_pick(snapshots, medium), target=medium),
            "Good": dict(best, target="best")}


def replay_episodes(n_complete: int, cfg: CollectConfig) -> torch.Tensor:
    """Indices of the training episodes kept in Replay, out of the ``n_complete`` complete ones.

    ``replay_every = k``: the last of each block of k (``k-1, 2k-1, ...``). ``replay_episodes = m``:
    ``floor(j * n / m) - 1`` for ``j = 1..m``, evenly spaced and ending with the last episode (the same
    episodes as ``replay_every = n / m`` when m divides n).
    """
    if cfg.replay_episodes is None:
        return torch.arange(cfg.replay_every - 1, n_complete, cfg.replay_every)
    if cfg.replay_episodes > n_complete:
        raise ValueError(f"replay_episodes={cfg.replay_episodes}, but the run has only {n_complete} complete "
                         "training episodes: train longer or ask for fewer")
    return torch.arange(1, cfg.replay_episodes + 1) * n_complete // cfg.replay_episodes - 1


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("torchrl_coda", "torchrl", "tensordict", "torch", "gymnasium-robotics", "mujoco",
                "gymnasium", "pettingzoo", "numpy", "tensorstore"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def _card(cfg: CollectConfig, uid: str, td: TensorDict, leaves: dict, **extra) -> dict:
    returns = episode_returns(td).numpy()
    return {
        "vault_name": cfg.vault_name, "vault_uid": uid,
        "env": f"gymnasium_robotics.mamujoco_v1.parallel_env({cfg.scenario!r}, {cfg.agent_conf!r})",
        "env_settings": {"scenario": cfg.scenario, "agent_conf": cfg.agent_conf,
                         "agent_obsk": cfg.agent_obsk, "time_limit": cfg.max_steps or 1000},
        "transitions": int(td.shape[0]), "episodes": int(returns.size),
        "return_mean": float(returns.mean()), "return_std": float(returns.std()),
        "return_min": float(returns.min()), "return_max": float(returns.max()),
        **extra,
        "versions": _versions(),
        "fields": {k + ".": {"shape": list(v.shape), "dtype": v.dtype.name} for k, v in leaves.items()},
        "config": cfg.signature(),
        "episode_returns": returns.tolist(),
    }


def write_datasets(cfg: CollectConfig, state: dict, log) -> dict[str, dict]:
    """Writes Poor/Medium/Good/Replay from the final training ``state``; returns ``{uid: card}``."""
    out = Path(cfg.out) / cfg.vault_name
    (out / "policies").mkdir(parents=True, exist_ok=True)
    probe = make_env(cfg, seed=cfg.seed)
    spec = probe.full_action_spec[GROUP, "action"]
    learner = MATD3(spec, probe.full_observation_spec[GROUP, "observation"].shape[-1],
                    probe.full_observation_spec["state"].shape[-1], cfg.learner)
    probe.close()
    cards = {}
    chosen = select_snapshots(cfg, state["snapshots"])
    for k, (uid, snap) in enumerate(chosen.items()):
        seed = cfg.seed * 1000 + 1001 + k
        learner.actor_net.load_state_dict(snap["actor"])
        env = make_env(cfg, seed=seed)
        torch.manual_seed(seed)
        with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
            td = rollout_episodes(env, learner.policy(cfg.noise_sigma), cfg.episodes)
        env.close()
        _save(cfg, out, uid, td, cards, log, source="snapshot rollout",
              behaviour=f"deterministic snapshot actors + Gaussian noise N(0, {cfg.noise_sigma}^2) per action "
                        "dimension, clipped to [-1, 1]",
              snapshot={"train_step": snap["step"], "eval_return": snap["eval_return"],
                        "eval_returns": snap["eval_returns"], "target": snap["target"],
                        "policy_file": f"policies/{uid}_actor_<i>.pt (agent i)"},
              noise_sigma=cfg.noise_sigma, seed=seed)
        for i, agent in enumerate(learner.agent_state_dicts()):  # the format load_behaviour_actors reads
            torch.save(agent, out / "policies" / f"{uid}_actor_{i}.pt")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.total_steps))
    rb.load_state_dict(state["buffer"])
    data = rb._storage._storage[: len(rb._storage)]
    done = data.get(("next", "done")).reshape(-1)
    ep = torch.cumsum(done.long(), 0) - done.long()
    keep_eps = replay_episodes(int(done.sum()), cfg)
    td = data[torch.isin(ep, keep_eps)]
    _save(cfg, out, "Replay", td, cards, log, source="training replay buffer",
          behaviour=f"MATD3 training run: uniform-random actions for {cfg.random_steps} steps, then actors + "
                    f"N(0, {cfg.learner.exploration_sigma}^2) exploration noise",
          episode_indices=keep_eps.tolist(), train_steps=state["step"], seed=cfg.seed,
          snapshots=[{k: v for k, v in s.items() if k != "actor"} for s in state["snapshots"]])
    return cards


def _save(cfg, out: Path, uid: str, td: TensorDict, cards: dict, log, **extra) -> None:
    done = td.get(("next", "done")).reshape(-1).long()
    td.set(EPISODE, torch.cumsum(done, 0) - done)
    leaves = transitions_to_leaves(td)
    write_vault(out, uid, leaves, overwrite=True)
    card = _card(cfg, uid, td, leaves, **extra)
    tmp = out / f".{uid}.json.tmp"
    tmp.write_text(json.dumps(card, indent=1))
    os.replace(tmp, out / f"{uid}.json")
    cards[uid] = card
    log(f"{uid}: {card['episodes']} episodes, return {card['return_mean']:.1f} ± {card['return_std']:.1f}")
