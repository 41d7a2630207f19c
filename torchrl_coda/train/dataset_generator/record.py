"""Recording the datasets of a finished MATD3 run: Poor/Medium/Good snapshot selection, Replay, vaults.

:func:`select_snapshots` picks the Poor / Medium / Good snapshots from the evaluated ones;
:func:`write_datasets` rolls each out with action noise, keeps every ``replay_every``-th training
episode as Replay, and writes each as a vault with its JSON card (rules in
:mod:`torchrl_coda.train.dataset_generator.collect`).
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_coda.checkpoint import atomic_write_json
from torchrl_coda.data.keys import GROUP
from torchrl_coda.data.vault import EPISODE, episode_returns, transitions_to_leaves, write_vault
from torchrl_coda.train.dataset_generator.behaviour import MATD3
from torchrl_coda.train.dataset_generator.config import CollectConfig
from torchrl_coda.train.dataset_generator.env import make_env, rollout_episodes

__all__ = ["DATASETS", "select_snapshots", "replay_episodes", "write_datasets"]

DATASETS = ("Poor", "Medium", "Good", "Replay")
NEVER_TERMINATES = ("HalfCheetah", "Swimmer")  # MuJoCo tasks with no unhealthy states: time limits only


def _pick(snapshots: list[dict], target: float) -> dict:
    return min(snapshots, key=lambda s: (abs(s["eval_return"] - target), s["step"]))


def select_snapshots(cfg: CollectConfig, snapshots: list[dict]) -> dict[str, dict]:
    """Poor/Medium/Good snapshots from the evaluated ones (rules in :mod:`torchrl_coda.train.dataset_generator.collect`)."""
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
    """The dataset card: the fields of the shared vaults' cards (``shared/datasets``), and the run's config.

    ``episode_length`` is the length of every episode when they are all one length (None otherwise:
    ``episode_lengths`` holds their min / mean / max and ``terminated_episodes`` how many ended early).
    """
    returns = episode_returns(td).numpy()
    lengths = torch.bincount(td.get(EPISODE).reshape(-1))
    ended = td.get(("next", "terminated")).reshape(-1)
    single = cfg.scenario + "-v5"  # the Gymnasium task behind mamujoco_v1 (its defaults)
    return {
        "vault_name": cfg.vault_name, "vault_uid": uid,
        "env": f"gymnasium_robotics.mamujoco_v1.parallel_env({cfg.scenario!r}, {cfg.agent_conf!r})",
        "env_settings": {"scenario": cfg.scenario, "agent_conf": cfg.agent_conf,
                         "agent_obsk": cfg.agent_obsk, "underlying": f"Gymnasium {single} (defaults)",
                         "time_limit": cfg.max_steps or 1000, "terminates": cfg.scenario not in NEVER_TERMINATES},
        "transitions": int(td.shape[0]), "episodes": int(returns.size),
        "episode_length": int(lengths[0]) if bool((lengths == lengths[0]).all()) else None,
        "episode_lengths": {"min": int(lengths.min()), "mean": float(lengths.float().mean()), "max": int(lengths.max())},
        "terminated_episodes": int(ended.sum()),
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
        selection = ("best eval return" if snap["target"] == "best"
                     else f"eval return closest to {snap['target']:.1f}")
        _save(cfg, out, uid, td, cards, log, source="snapshot rollout",
              behaviour=f"deterministic snapshot actors + Gaussian noise N(0, {cfg.noise_sigma}^2) per action "
                        "dimension, clipped to [-1, 1]",
              snapshot_train_step=snap["step"], snapshot_eval_return=snap["eval_return"],
              snapshot={"train_step": snap["step"], "eval_return": snap["eval_return"],
                        "eval_returns": snap["eval_returns"], "selection": selection, "target": snap["target"],
                        "width": cfg.learner.width,
                        "policy_files": [f"policies/{uid}_actor_{i}.pt" for i in range(learner.actor_net.n_agents)]},
              noise_sigma=cfg.noise_sigma, seed=seed)
        for i, agent in enumerate(learner.agent_state_dicts()):  # the format load_behaviour_actors reads
            torch.save(agent, out / "policies" / f"{uid}_actor_{i}.pt")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.total_steps))
    rb.load_state_dict(state["buffer"])
    data = rb._storage._storage[: len(rb._storage)]
    done = data.get(("next", "done")).reshape(-1)
    ep = torch.cumsum(done.long(), 0) - done.long()
    keep_eps = replay_episodes(int(done.sum()), cfg)
    ep_start = torch.cat([torch.zeros(1, dtype=torch.long), torch.nonzero(done).reshape(-1) + 1])  # first row of each
    td = data[torch.isin(ep, keep_eps)]
    sigma = cfg.learner.exploration_sigma
    _save(cfg, out, "Replay", td, cards, log, source="training replay buffer",
          behaviour=f"MATD3 training run: uniform-random actions for {cfg.random_steps} steps, then actors + "
                    f"N(0, {sigma}^2) exploration noise, clipped to [-1, 1]",
          snapshot_train_step=None, snapshot_eval_return=None, snapshot=None, noise_sigma=sigma, seed=cfg.seed,
          training_run={"env_steps": state["step"], "episodes": int(done.sum()),
                        "k": cfg.replay_every if cfg.replay_episodes is None else None,
                        "replay_episodes": cfg.replay_episodes, "episode_indices": keep_eps.tolist(),
                        "random_phase_episodes_included": int((ep_start[keep_eps] < cfg.random_steps).sum()),
                        "exploration_noise_sigma": sigma, "initial_random_steps": cfg.random_steps, "seed": cfg.seed},
          episode_indices=keep_eps.tolist(), train_steps=state["step"],
          snapshots=[{k: v for k, v in s.items() if k != "actor"} for s in state["snapshots"]])
    return cards


def _save(cfg, out: Path, uid: str, td: TensorDict, cards: dict, log, **extra) -> None:
    done = td.get(("next", "done")).reshape(-1).long()
    td.set(EPISODE, torch.cumsum(done, 0) - done)
    leaves = transitions_to_leaves(td)
    write_vault(out, uid, leaves, overwrite=True)
    card = _card(cfg, uid, td, leaves, **extra)
    atomic_write_json(out / f"{uid}.json", card)
    cards[uid] = card
    log(f"{uid}: {card['episodes']} episodes, return {card['return_mean']:.1f} ± {card['return_std']:.1f}")
