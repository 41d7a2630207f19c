"""The vault and the environment of a MaMuJoCo run: its windows, their check against the env, evaluation.

:func:`load_windows` opens the vault as a TorchRL replay buffer of ``[batch_size, seq_len]`` windows,
:func:`check_data_against_env` refuses a vault that does not fit the learner or the env's specs,
:func:`make_env` builds the run's (seeded) env and :func:`evaluate_actor` plays deterministic episodes
with the GRU actor.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from torchrl_coda.data.datasets import VaultDataset, open_vault
from torchrl_coda.data.vault import check_vault_specs
from torchrl_coda.envs.mamujoco import SCENARIOS, make_mamujoco_env
from torchrl_coda.modules.gru_actor import GRUActor
from torchrl_coda.train.mamujoco.config import MaMuJoCoTrainConfig

__all__ = ["load_windows", "check_data_against_env", "make_env", "evaluate_actor", "evaluate_episodes"]


def load_windows(cfg: MaMuJoCoTrainConfig) -> VaultDataset:
    """The vault as a buffer of ``[batch_size, seq_len]`` windows (never crossing an episode end)."""
    return open_vault(cfg.vault, cfg.dataset, batch_size=cfg.batch_size, slice_len=cfg.seq_len)


def check_data_against_env(batch: TensorDictBase, env) -> dict:
    """Raise a ``ValueError`` naming the field when the vault does not fit the learner or the env.

    Returns:
        The per-step sizes ``{"state", "observation", "action"}``.
    """
    need = ["state", ("agent", "observation"), ("agent", "action"), ("next", "agent", "reward"),
            ("next", "done"), ("next", "terminated")]
    have = set(batch.keys(True, True))
    missing = [k for k in need if k not in have]
    if missing:
        raise ValueError(f"the vault has no field(s) {missing}, which MADDPG+BC needs "
                         f"(fields: {sorted(map(str, have))})")
    check_vault_specs(batch, env)
    nb = batch.batch_dims
    return {"state": list(batch["state"].shape[nb:]), "observation": list(batch["agent", "observation"].shape[nb:]),
            "action": list(batch["agent", "action"].shape[nb:])}


def make_env(cfg: MaMuJoCoTrainConfig, seed: int | None = None):
    scenario, conf = SCENARIOS[cfg.scenario]
    return make_mamujoco_env(scenario, conf, seed=seed, episode_seeds=seed is not None, max_steps=cfg.env_max_steps)


@torch.no_grad()
def evaluate_episodes(actor: GRUActor, env, episodes: int, gamma: float = 0.99) -> list[dict]:
    """``episodes`` deterministic episodes (GRU state carried by the env's primer), one dict each.

    Returns:
        ``{"return", "discounted_return", "length", "terminated", "state0", "action0"}``: the team
        return, its discounted sum ``Σ_t γ^t r_t`` (the Monte-Carlo value of the episode's first state
        under the actor), the number of steps played, whether the task ended the episode (``terminated``
        on the last step, e.g. an unhealthy Ant, as opposed to the time limit), and the first step's
        global state ``[S]`` and joint action ``[N, A]`` (what a critic scores as ``Q(s_0, π(s_0))``).
    """
    out = []
    with set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(False):
        for _ in range(episodes):
            ro = env.rollout(10_000, actor, break_when_any_done=True)
            reward = ro["next", "agent", "reward"][..., 0, 0].double()
            discount = gamma ** torch.arange(reward.shape[0], dtype=torch.float64)
            out.append({"return": float(reward.sum()), "discounted_return": float((discount * reward).sum()),
                        "length": int(reward.shape[0]), "terminated": bool(ro["next", "terminated"][-1].any()),
                        "state0": ro["state"][0].float(), "action0": ro["agent", "action"][0].float()})
    return out


def evaluate_actor(actor: GRUActor, env, episodes: int) -> list[float]:
    """Team return of ``episodes`` deterministic episodes (:func:`evaluate_episodes`)."""
    return [e["return"] for e in evaluate_episodes(actor, env, episodes)]
