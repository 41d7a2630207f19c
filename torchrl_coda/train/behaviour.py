"""MATD3 behaviour learner used to generate offline datasets (``torchrl_coda.train.collect``).

Per-agent deterministic actors on their own observation (``MultiAgentMLP``, no parameter sharing, tanh
output) and one pair of twin centralised critics ``Q(state, joint action)`` shared by all agents (the
reward is shared), trained with TorchRL's ``TD3Loss``: target policy smoothing (noise 0.2 clipped to
±0.5), clipped double-Q, delayed actor updates (every ``policy_delay`` critic updates), soft target
updates (``SoftUpdate``, τ). The actor loss is ``-Q₁(s, μ(o))`` with every agent's action from its
current policy (the joint update, as in the shared datasets' recipe). Only ``terminated`` stops
bootstrapping: time-limit truncations bootstrap.

Shapes: ``("agent", "observation") [*B, N, O]``, ``state [*B, S]``, ``("agent", "action") [*B, N, A]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import AdditiveGaussianModule, MultiAgentMLP
from torchrl.objectives import SoftUpdate, TD3Loss

from torchrl_coda.data.keys import GROUP, STATE

__all__ = ["MATD3Config", "MATD3", "TEAM_REWARD"]

TEAM_REWARD = "team_reward"  # ("next", TEAM_REWARD) [*B, 1]: agent 0's copy of the team reward


@dataclass
class MATD3Config:
    """MATD3 hyper-parameters (defaults: the shared datasets' recipe, TD3 paper values).

    Args:
        width: hidden width of actors and critics (2 hidden layers, ReLU).
        gamma: discount γ.
        tau: soft target update rate τ.
        lr_actor: Adam learning rate of the actors.
        lr_critic: Adam learning rate of the critics.
        policy_noise: target policy smoothing noise std.
        noise_clip: target policy smoothing clip.
        policy_delay: critic updates per actor (and target) update.
        exploration_sigma: Gaussian exploration noise std during training.
        batch_size: transitions per update.
    """

    width: int = 128
    gamma: float = 0.99
    tau: float = 0.005
    lr_actor: float = 1e-3
    lr_critic: float = 1e-3
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_delay: int = 2
    exploration_sigma: float = 0.1
    batch_size: int = 256


class _Actor(nn.Module):
    """Per-agent MLP ``[*B, N, O] -> [*B, N, A]`` in ``[-1, 1]``.

    ``state`` is accepted and ignored: ``TD3Loss`` builds the next-step critic input from the actor's
    in_keys, so the actor module must list the critic's ``state`` input too.
    """

    def __init__(self, n_obs: int, n_act: int, n_agents: int, width: int):
        super().__init__()
        self.net = nn.Sequential(
            MultiAgentMLP(n_obs, n_act, n_agents, centralized=False, share_params=False, depth=2,
                          num_cells=width, activation_class=nn.ReLU),
            nn.Tanh(),
        )

    def forward(self, observation: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        return self.net(observation)


class _CentralCritic(nn.Module):
    """``Q(state [*B, S], joint action [*B, N, A]) -> [*B, 1]``."""

    def __init__(self, n_state: int, n_joint_act: int, width: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(n_state + n_joint_act, width), nn.ReLU(),
                                 nn.Linear(width, width), nn.ReLU(), nn.Linear(width, 1))

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([state, action.flatten(-2)], -1))


class MATD3:
    """MATD3 over TorchRL's ``TD3Loss`` with a centralised twin critic.

    Args:
        action_spec: the env's ``full_action_spec[GROUP, "action"]`` (bounded, ``[N, A]``).
        n_obs: per-agent observation size ``O``.
        n_state: global state size ``S``.
        config: hyper-parameters.
    """

    def __init__(self, action_spec, n_obs: int, n_state: int, config: MATD3Config | None = None):
        self.config = config = config or MATD3Config()
        n_agents, n_act = action_spec.shape
        self.actor = TensorDictModule(
            _Actor(n_obs, n_act, n_agents, config.width),
            in_keys=[(GROUP, "observation"), STATE], out_keys=[(GROUP, "action")],
        )
        critic = TensorDictModule(
            _CentralCritic(n_state, n_agents * n_act, config.width),
            in_keys=[STATE, (GROUP, "action")], out_keys=["state_action_value"],
        )
        self.loss = TD3Loss(
            self.actor, critic, action_spec=action_spec, num_qvalue_nets=2, loss_function="l2",
            policy_noise=config.policy_noise, noise_clip=config.noise_clip,
        )
        self.loss.set_keys(reward=TEAM_REWARD, action=(GROUP, "action"))
        self.loss.make_value_estimator(gamma=config.gamma)
        self.target_updater = SoftUpdate(self.loss, tau=config.tau)
        self.opt_actor = torch.optim.Adam(self.loss.actor_network_params.flatten_keys().values(),
                                          lr=config.lr_actor)
        self.opt_critic = torch.optim.Adam(self.loss.qvalue_network_params.flatten_keys().values(),
                                           lr=config.lr_critic)
        self.action_spec = action_spec
        self.updates = 0

    def policy(self, sigma: float | None = None) -> TensorDictSequential:
        """The actors followed by clipped Gaussian noise ``N(0, sigma²)`` (``None``: exploration σ).

        The noise is active under ``ExplorationType.RANDOM`` (the default) and off under
        ``DETERMINISTIC``.
        """
        sigma = self.config.exploration_sigma if sigma is None else sigma
        noise = AdditiveGaussianModule(spec=self.action_spec, sigma_init=sigma, sigma_end=sigma,
                                       annealing_num_steps=1, action_key=(GROUP, "action"), safe=True)
        return TensorDictSequential(self.actor, noise)

    @staticmethod
    def prepare(batch: TensorDictBase) -> TensorDictBase:
        """Adds ``("next", "team_reward") [*B, 1]`` (agent 0's reward) to a transition batch."""
        batch.set(("next", TEAM_REWARD), batch.get(("next", GROUP, "reward"))[..., 0, :])
        return batch

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One critic update, and an actor + target update every ``policy_delay`` calls.

        Args:
            batch: transitions ``[B]`` with ``("next", "team_reward")`` (see ``prepare``).

        Returns:
            ``{"loss_qvalue": ..., "loss_actor": ... (when updated)}``.
        """
        out = {}
        loss_q, _ = self.loss.value_loss(batch)
        self.opt_critic.zero_grad(set_to_none=True)
        loss_q.backward()
        self.opt_critic.step()
        out["loss_qvalue"] = float(loss_q.detach())
        self.updates += 1
        if self.updates % self.config.policy_delay == 0:
            loss_a, _ = self.loss.actor_loss(batch)
            self.opt_actor.zero_grad(set_to_none=True)
            self.opt_critic.zero_grad(set_to_none=True)
            loss_a.backward()
            self.opt_actor.step()
            self.target_updater.step()
            out["loss_actor"] = float(loss_a.detach())
        return out

    def actor_state_dict(self) -> dict[str, torch.Tensor]:
        """A detached copy of the actors' weights (a policy snapshot)."""
        return {k: v.detach().clone() for k, v in self.actor.state_dict().items()}

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "opt_actor": self.opt_actor.state_dict(),
                "opt_critic": self.opt_critic.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.opt_actor.load_state_dict(state["opt_actor"])
        self.opt_critic.load_state_dict(state["opt_critic"])
        self.updates = int(state["updates"])
