"""The generator's environment: seeded MaMuJoCo envs, whole-episode rollouts, snapshot evaluation.

Every env's resets are seeded from an episode counter (``episode_seeds=True``): :func:`make_env` sets
it, :func:`next_episode_seed` reads it back, so a resumed run resets to the same episodes.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_coda.data.keys import GROUP
from torchrl_coda.data.vault import EPISODE, episode_returns
from torchrl_coda.envs.mamujoco import make_mamujoco_env
from torchrl_coda.train.dataset_generator.behaviour import MATD3
from torchrl_coda.train.dataset_generator.config import CollectConfig

__all__ = ["DROP", "make_env", "next_episode_seed", "rollout_episodes", "evaluate", "eval_snapshot"]

DROP = ("collector", (GROUP, "info"), ("next", GROUP, "info"), (GROUP, "episode_reward"),
        ("next", GROUP, "episode_reward"), "is_init", ("next", "is_init"))  # keys no dataset stores (is_init: the env's InitTracker)


def make_env(cfg: CollectConfig, seed: int, episode: int = 0):
    """The run's MaMuJoCo env; its next reset uses ``seed + episode``."""
    env = make_mamujoco_env(cfg.scenario, cfg.agent_conf, agent_obsk=cfg.agent_obsk, seed=seed,
                            max_steps=cfg.max_steps, episode_seeds=True)
    env.base_env._env.episode = episode  # the next reset uses seed + episode
    return env


def next_episode_seed(env) -> int:
    """The episode counter of :func:`make_env`'s env (where the next segment's env resumes)."""
    return int(env.base_env._env.episode)


def rollout_episodes(env, policy, n_episodes: int) -> TensorDict:
    """``n_episodes`` complete episodes, concatenated: ``[T]`` transitions."""
    limit = env.base_env._env.unwrapped.single_agent_env.spec.max_episode_steps or 1000
    eps = []  # each rollout resets the env and stops at the episode's end (termination or time limit)
    for _ in range(n_episodes):
        eps.append(env.rollout(limit, policy, break_when_any_done=True).exclude(*DROP))
    return torch.cat(eps)


def evaluate(cfg: CollectConfig, learner: MATD3) -> list[float]:
    """Returns of ``eval_episodes`` deterministic episodes (the same fixed-seed episodes every time)."""
    env = make_env(cfg, seed=cfg.seed + 10_000)  # the same eval episodes every time
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = rollout_episodes(env, learner.actor, cfg.eval_episodes)
    env.close()
    done = td.get(("next", "done")).reshape(-1).long()
    td.set(EPISODE, torch.cumsum(done, 0) - done)
    return episode_returns(td).tolist()


def eval_snapshot(cfg: CollectConfig, learner: MATD3) -> dict:
    """A snapshot: the actors' weights with their eval returns (:func:`evaluate`) and mean."""
    returns = evaluate(cfg, learner)
    return {"eval_return": float(np.mean(returns)), "eval_returns": returns, "actor": learner.actor_state_dict()}
