"""Generate OG-MARL-style MaMuJoCo datasets: train MATD3 online, then record Poor/Medium/Good/Replay vaults.

Run ``python -m torchrl_coda.data.collect --scenario HalfCheetah --agent-conf 2x3 --out DIR``.

Recipe (as in ``shared/datasets/README.md``, scaled by the config):

1. **Training.** A TorchRL ``Collector`` steps the env with the MATD3 actors plus Gaussian exploration
   noise (uniform-random actions for the first ``random_steps``); every transition goes to a TorchRL
   replay buffer holding the whole run; ``updates_per_step`` MATD3 updates per env step. Every
   ``eval_every`` steps the deterministic policy is evaluated on ``eval_episodes`` fixed-seed episodes
   and the actors are kept as a snapshot with that return.
2. **Snapshots.** Good = the best snapshot; Poor / Medium = the snapshot whose eval return is closest to
   a target, either absolute (``poor_target`` / ``medium_target``) or the fraction ``poor_fraction`` /
   ``medium_fraction`` of the way from the untrained actors' (step 0) to the best eval return.
3. **Datasets.** Poor/Medium/Good: ``episodes`` full episodes of the snapshot with noise
   ``N(0, noise_sigma²)`` clipped to [-1, 1] (the stored actions are the executed ones); Replay: every
   ``replay_every``-th episode of the training buffer. Each is written with ``write_vault`` as
   ``<out>/<vault_name>/<uid>`` with a JSON card ``<uid>.json`` and the actors in ``policies/``.

**Resumable and deterministic.** Training runs in segments of ``checkpoint_every`` env steps; each
segment builds a fresh env + collector whose resets are seeded from an episode counter
(``EpisodeSeedWrapper``), and ends with a checkpoint (learner, optimisers, buffer, snapshots, RNG states,
counters) written atomically (temp file + ``os.replace``). An episode still running at a segment end is
cut there and marked ``truncated`` (choose ``checkpoint_every`` as a multiple of the episode length to
avoid cuts). A run resumed from a checkpoint therefore produces exactly the data of an uninterrupted run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from torchrl_coda.checkpoint import atomic_save
from torchrl_coda.data.behaviour import MATD3, MATD3Config
from torchrl_coda.data.keys import GROUP
from torchrl_coda.data.vault import EPISODE, episode_returns, transitions_to_leaves, write_vault
from torchrl_coda.envs.mamujoco import make_mamujoco_env

__all__ = ["CollectConfig", "collect", "main"]

DATASETS = ("Poor", "Medium", "Good", "Replay")
_DROP = ("collector", (GROUP, "info"), ("next", GROUP, "info"), (GROUP, "episode_reward"),
         ("next", GROUP, "episode_reward"))


@dataclass
class CollectConfig:
    """Settings of a dataset-generation run.

    Args:
        out: output folder (vaults under ``<out>/<vault_name>``, checkpoint at ``<out>/checkpoint.pt``).
        scenario: MaMuJoCo task.
        agent_conf: agent partition.
        agent_obsk: observation depth.
        max_steps: episode time limit (``None``: 1000).
        vault_name: vault folder name (``None``: e.g. ``"2halfcheetah.vlt"``).
        seed: training seed (env resets, networks, noise, sampling).
        total_steps: env steps of training.
        random_steps: initial uniform-random env steps.
        frames_per_batch: env steps per collector batch.
        updates_per_step: MATD3 updates per env step (after ``random_steps``).
        eval_every: env steps between snapshot evaluations (multiple of ``frames_per_batch``).
        eval_episodes: episodes per evaluation.
        checkpoint_every: env steps per training segment / checkpoint (multiple of ``frames_per_batch``).
        episodes: episodes per snapshot dataset (Poor/Medium/Good).
        noise_sigma: dataset action noise σ.
        replay_every: keep every k-th training episode (the last of each block of k) in Replay.
        poor_target, medium_target: absolute eval-return targets (override the fractions).
        poor_fraction, medium_fraction: targets as a fraction of the way from the step-0 (untrained) to the
            best eval return.
        stop_after: stop after the checkpoint at this step (simulates an interruption; ``None``: no).
        progress: show a tqdm bar.
        learner: MATD3 hyper-parameters.
    """

    out: str = "datasets"
    scenario: str = "HalfCheetah"
    agent_conf: str = "2x3"
    agent_obsk: int = 1
    max_steps: int | None = None
    vault_name: str | None = None
    seed: int = 0
    total_steps: int = 25_000
    random_steps: int = 5_000
    frames_per_batch: int = 50
    updates_per_step: float = 1.0
    eval_every: int = 2_500
    eval_episodes: int = 3
    checkpoint_every: int = 5_000
    episodes: int = 10
    noise_sigma: float = 0.2
    replay_every: int = 1
    poor_target: float | None = None
    medium_target: float | None = None
    poor_fraction: float = 0.1
    medium_fraction: float = 0.3
    stop_after: int | None = None
    progress: bool = True
    learner: MATD3Config = field(default_factory=MATD3Config)

    def __post_init__(self):
        for name in ("total_steps", "eval_every", "checkpoint_every"):
            if getattr(self, name) % self.frames_per_batch:
                raise ValueError(f"{name}={getattr(self, name)} must be a multiple of "
                                 f"frames_per_batch={self.frames_per_batch}")
        if self.vault_name is None:
            n_agents = int(self.agent_conf.split("x")[0]) if "x" in self.agent_conf else ""
            self.vault_name = f"{n_agents}{self.scenario.lower()}.vlt"

    def signature(self) -> dict:
        """The settings that determine the data (all but ``stop_after`` / ``progress``)."""
        d = dataclasses.asdict(self)
        d.pop("stop_after"), d.pop("progress")
        return d


# --- helpers -------------------------------------------------------------------------------------------
def _env(cfg: CollectConfig, seed: int, episode: int = 0):
    env = make_mamujoco_env(cfg.scenario, cfg.agent_conf, agent_obsk=cfg.agent_obsk, seed=seed,
                            max_steps=cfg.max_steps, episode_seeds=True)
    env.base_env._env.episode = episode  # the next reset uses seed + episode
    return env


def _seed_counter(env) -> int:
    return int(env.base_env._env.episode)


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def _rollout_episodes(env, policy, n_episodes: int) -> TensorDict:
    """``n_episodes`` complete episodes, concatenated: ``[T]`` transitions."""
    limit = env.base_env._env.unwrapped.single_agent_env.spec.max_episode_steps or 1000
    eps = []  # each rollout resets the env and stops at the episode's end (termination or time limit)
    for _ in range(n_episodes):
        eps.append(env.rollout(limit, policy, break_when_any_done=True).exclude(*_DROP))
    return torch.cat(eps)


def _evaluate(cfg: CollectConfig, learner: MATD3) -> list[float]:
    env = _env(cfg, seed=cfg.seed + 10_000)  # the same eval episodes every time
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = _rollout_episodes(env, learner.actor, cfg.eval_episodes)
    env.close()
    done = td.get(("next", "done")).reshape(-1).long()
    td.set(EPISODE, torch.cumsum(done, 0) - done)
    return episode_returns(td).tolist()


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


def _pick(snapshots: list[dict], target: float) -> dict:
    return min(snapshots, key=lambda s: (abs(s["eval_return"] - target), s["step"]))


def select_snapshots(cfg: CollectConfig, snapshots: list[dict]) -> dict[str, dict]:
    """Poor/Medium/Good snapshots from the evaluated ones (rules in the module docstring)."""
    best = max(snapshots, key=lambda s: (s["eval_return"], s["step"]))
    lo = snapshots[0]["eval_return"]  # the untrained actors (step 0)
    span = best["eval_return"] - lo
    poor = cfg.poor_target if cfg.poor_target is not None else lo + cfg.poor_fraction * span
    medium = cfg.medium_target if cfg.medium_target is not None else lo + cfg.medium_fraction * span
    return {"Poor": dict(_pick(snapshots, poor), target=poor),
            "Medium": dict(_pick(snapshots, medium), target=medium),
            "Good": dict(best, target="best")}


# --- phases --------------------------------------------------------------------------------------------
def _train(cfg: CollectConfig, state: dict | None, ckpt: Path, log) -> dict | None:
    """Trains to ``total_steps`` from ``state``; returns the final state (``None`` if stopped early)."""
    probe = _env(cfg, seed=cfg.seed)
    spec = probe.full_action_spec[GROUP, "action"]
    n_obs = probe.full_observation_spec[GROUP, "observation"].shape[-1]
    n_state = probe.full_observation_spec["state"].shape[-1]
    probe.close()
    if state is None:
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)
    learner = MATD3(spec, n_obs, n_state, cfg.learner)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.total_steps), batch_size=cfg.learner.batch_size)
    if state is None:
        state = {"step": 0, "episode_seed": 0, "snapshots": [], "wall_s": 0.0}
        state["snapshots"].append(dict(step=0, **_eval_snapshot(cfg, learner)))
    else:
        learner.load_state_dict(state["learner"])
        rb.load_state_dict(state["buffer"])
        _set_rng_state(state["rng"])

    bar = tqdm(total=cfg.total_steps, initial=state["step"], disable=not cfg.progress, desc="train",
               unit="step", dynamic_ncols=True)
    debt = state.get("debt", 0.0)
    while state["step"] < cfg.total_steps:
        t0 = time.perf_counter()
        seg = min(cfg.checkpoint_every, cfg.total_steps - state["step"])
        env = _env(cfg, seed=cfg.seed, episode=state["episode_seed"])
        collector = Collector(env, learner.policy(), frames_per_batch=cfg.frames_per_batch, total_frames=seg,
                              init_random_frames=max(0, cfg.random_steps - state["step"]),
                              auto_register_policy_transforms=False)  # feed-forward policy: no InitTracker
        last = None
        for batch in collector:
            last = batch = MATD3.prepare(batch.exclude(*_DROP))
            rb.extend(batch)
            state["step"] += batch.numel()
            bar.update(batch.numel())
            if state["step"] > cfg.random_steps:
                debt += cfg.updates_per_step * batch.numel()
                while debt >= 1:
                    learner.update(rb.sample())
                    debt -= 1
            if state["step"] % cfg.eval_every == 0:
                snap = dict(step=state["step"], **_eval_snapshot(cfg, learner))
                state["snapshots"].append(snap)
                bar.set_postfix(eval_return=f"{snap['eval_return']:.1f}")
                log(f"step {state['step']}: eval return {snap['eval_return']:.1f}")
        state["episode_seed"] = _seed_counter(env)
        collector.shutdown()
        if last is not None and not bool(last.get(("next", "done"))[-1]):
            _cut_last_episode(rb)
        state["wall_s"] += time.perf_counter() - t0
        state.update(learner=learner.state_dict(), buffer=rb.state_dict(), rng=_rng_state(),
                     debt=debt, config=cfg.signature(), phase="train")
        atomic_save(state, ckpt)
        if cfg.stop_after is not None and state["step"] >= cfg.stop_after and state["step"] < cfg.total_steps:
            bar.close()
            return None
    bar.close()
    state["phase"] = "datasets"
    atomic_save(state, ckpt)
    return state


def _eval_snapshot(cfg: CollectConfig, learner: MATD3) -> dict:
    returns = _evaluate(cfg, learner)
    return {"eval_return": float(np.mean(returns)), "eval_returns": returns, "actor": learner.actor_state_dict()}


def _cut_last_episode(rb) -> None:
    """Marks the last stored row as a truncation (the segment ended mid-episode)."""
    storage = rb._storage
    i = len(storage) - 1
    for key in [("next", "truncated"), ("next", "done"), ("next", GROUP, "truncated"), ("next", GROUP, "done")]:
        storage._storage.get(key)[i] = True


def _write_datasets(cfg: CollectConfig, state: dict, log) -> dict[str, dict]:
    out = Path(cfg.out) / cfg.vault_name
    (out / "policies").mkdir(parents=True, exist_ok=True)
    probe = _env(cfg, seed=cfg.seed)
    spec = probe.full_action_spec[GROUP, "action"]
    learner = MATD3(spec, probe.full_observation_spec[GROUP, "observation"].shape[-1],
                    probe.full_observation_spec["state"].shape[-1], cfg.learner)
    probe.close()
    cards = {}
    chosen = select_snapshots(cfg, state["snapshots"])
    for k, (uid, snap) in enumerate(chosen.items()):
        seed = cfg.seed * 1000 + 1001 + k
        learner.actor.load_state_dict(snap["actor"])
        env = _env(cfg, seed=seed)
        torch.manual_seed(seed)
        with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
            td = _rollout_episodes(env, learner.policy(cfg.noise_sigma), cfg.episodes)
        env.close()
        _save(cfg, out, uid, td, cards, log, source="snapshot rollout",
              behaviour=f"deterministic snapshot actors + Gaussian noise N(0, {cfg.noise_sigma}^2) per action "
                        "dimension, clipped to [-1, 1]",
              snapshot={"train_step": snap["step"], "eval_return": snap["eval_return"],
                        "eval_returns": snap["eval_returns"], "target": snap["target"],
                        "policy_file": f"policies/{uid}_actor.pt"},
              noise_sigma=cfg.noise_sigma, seed=seed)
        torch.save(snap["actor"], out / "policies" / f"{uid}_actor.pt")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.total_steps))
    rb.load_state_dict(state["buffer"])
    data = rb._storage._storage[: len(rb._storage)]
    done = data.get(("next", "done")).reshape(-1)
    ep = torch.cumsum(done.long(), 0) - done.long()
    n_complete = int(done.sum())
    keep_eps = torch.arange(cfg.replay_every - 1, n_complete, cfg.replay_every)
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


def collect(cfg: CollectConfig, *, resume: bool = True, log=None) -> dict[str, dict] | None:
    """Runs (or resumes) a generation run.

    Args:
        cfg: settings.
        resume: continue from ``<out>/checkpoint.pt`` if it exists (its config must match).
        log: optional ``callable(str)`` for progress messages (the CLI passes ``tqdm.write``).

    Returns:
        ``{uid: card}`` for the four datasets, or ``None`` if stopped by ``stop_after``.
    """
    log = log or (lambda msg: None)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.pt"
    state = None
    if resume and ckpt.exists():
        state = torch.load(ckpt, weights_only=False)
        if state.get("config") != cfg.signature():
            raise ValueError(f"{ckpt} was written with a different configuration; use another --out "
                             "or --no-resume")
        log(f"resuming from step {state['step']}")
    if state is None or state.get("phase") == "train":
        state = _train(cfg, state, ckpt, log)
        if state is None:
            return None
    t0 = time.perf_counter()
    cards = _write_datasets(cfg, state, log)
    summary = {
        "train_steps": state["step"], "train_wall_s": state["wall_s"],
        "datasets_wall_s": time.perf_counter() - t0,
        "snapshots": [{k: v for k, v in s.items() if k != "actor"} for s in state["snapshots"]],
        "datasets": {uid: {k: c[k] for k in ("episodes", "transitions", "return_mean", "return_std",
                                             "return_min", "return_max")} for uid, c in cards.items()},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return cards


def _parse(argv=None) -> tuple[CollectConfig, bool, int]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    d = CollectConfig()
    for f in dataclasses.fields(CollectConfig):
        if f.name in ("learner", "progress"):
            continue
        default = None if f.name == "vault_name" else getattr(d, f.name)  # derived from the scenario
        typ = {int: int, float: float, str: str}.get(type(default), float if "target" in f.name else int)
        if f.name == "vault_name":
            typ = str
        p.add_argument("--" + f.name.replace("_", "-"), type=typ, default=default)
    for f in dataclasses.fields(MATD3Config):
        p.add_argument("--" + f.name.replace("_", "-"), type=type(getattr(MATD3Config(), f.name)),
                       default=getattr(MATD3Config(), f.name))
    p.add_argument("--no-resume", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--threads", type=int, default=1)
    a = vars(p.parse_args(argv))
    learner = MATD3Config(**{f.name: a.pop(f.name) for f in dataclasses.fields(MATD3Config)})
    resume, threads = not a.pop("no_resume"), a.pop("threads")
    progress = not a.pop("no_progress")
    return CollectConfig(**a, learner=learner, progress=progress), resume, threads


def main(argv=None) -> int:
    cfg, resume, threads = _parse(argv)
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    cards = collect(cfg, resume=resume, log=tqdm.write)
    if cards is None:
        print(f"stopped after step {cfg.stop_after}; rerun to resume")
        return 0
    print(json.dumps({"wall_s": round(time.perf_counter() - t0, 1),
                      **json.loads((Path(cfg.out) / "summary.json").read_text())}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
