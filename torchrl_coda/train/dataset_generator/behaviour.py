"""MATD3 behaviour learner used to generate offline datasets (``torchrl_coda.train.dataset_generator.collect``).

Per-agent deterministic actors on their own observation (no parameter sharing, tanh output), all
agents in one batched forward/backward (:class:`~torchrl_coda.modules.AgentMLP`), and one pair of
twin centralised critics ``Q_k(state, joint action)`` shared by all agents (the reward is shared),
batched the same way (:class:`~torchrl_coda.modules.TwinCritic`). One update (TD3, as in the shared
datasets' recipe):

- critics: ``y = r + γ (1 − terminated) min_k Q̄_k(s', clip(μ̄(o') + ε, −1, 1))`` with target policy
  smoothing ``ε = clip(N(0, 0.2²), ±0.5)``; loss ``mean_B Σ_k (Q_k(s, a) − y)²``;
- every ``policy_delay`` critic updates: the actors by ``−mean_B Q₁(s, μ(o))``, every agent's action
  from its current policy (the joint update), then the soft target update ``θ̄ ← (1 − τ) θ̄ + τ θ``
  of actors and critics.

Only ``terminated`` stops bootstrapping: time-limit truncations bootstrap. The update is written on
tensors (no ``vmap``, no per-agent loop): it was TorchRL's ``TD3Loss`` over a ``MultiAgentMLP``
before, the same FLOPs per update with more per-call overhead (``benchmarks/collect_steps.py``
times both).

Shapes: ``("agent", "observation") [*B, N, O]``, ``state [*B, S]``, ``("agent", "action") [*B, N, A]``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torch.optim.adam import adam
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_coda.data.keys import GROUP, STATE
from torchrl_coda.modules.critics import TwinCritic, TwinCriticConfig
from torchrl_coda.modules.ensemble import AgentMLP

__all__ = ["MATD3Config", "MATD3", "TEAM_REWARD", "STATE_FORMAT", "UPDATE_KEYS", "adam_step"]

TEAM_REWARD = "team_reward"  # ("next", TEAM_REWARD) [*B, 1]: agent 0's copy of the team reward
UPDATE_KEYS = ((GROUP, "observation"), STATE, (GROUP, "action"), ("next", TEAM_REWARD), ("next", "terminated"),
               ("next", GROUP, "observation"), ("next", STATE))  # what one update reads, in update_tensors' order
STATE_FORMAT = 2  # 2: the batched tensor learner (1, TD3Loss over a MultiAgentMLP, is refused)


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


def adam_step(opt: torch.optim.Adam) -> None:
    """``opt.step()`` for a fused, single-group Adam, through ``torch.optim.adam.adam`` (the functional
    form ``Adam.step`` itself calls) on the optimiser's own state, so its ``state_dict`` stays the record.

    The same update as ``opt.step()`` (tested to match it exactly); it skips the ``Optimizer`` wrapper's
    per-call work (step hooks, a profiler range, grad-mode switching, regrouping the tensors). The first
    step (which creates the state) and any other optimiser configuration go through ``opt.step()``.
    """
    group = opt.param_groups[0]
    params = [p for p in group["params"] if p.grad is not None]
    states = [opt.state.get(p) for p in params]
    if (len(opt.param_groups) != 1 or not group["fused"] or group["amsgrad"] or group["capturable"]
            or group["differentiable"] or group.get("decoupled_weight_decay", False) or not all(states)):
        opt.step()
        return
    beta1, beta2 = group["betas"]
    adam(params, [p.grad for p in params], [st["exp_avg"] for st in states], [st["exp_avg_sq"] for st in states],
         [], [st["step"] for st in states], fused=True, amsgrad=False, beta1=beta1, beta2=beta2, lr=group["lr"],
         weight_decay=group["weight_decay"], eps=group["eps"], maximize=group["maximize"])


class _NoisyActor(nn.Module):
    """``clip(actor(o) + N(0, sigma²), low, high)`` under ``ExplorationType.RANDOM``, ``actor(o)`` otherwise."""

    def __init__(self, actor: nn.Module, sigma: float, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.actor, self.sigma, self.low, self.high = actor, sigma, low, high

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        action = self.actor(obs)
        if exploration_type() in (ExplorationType.RANDOM, None):
            action = torch.maximum(torch.minimum(action + self.sigma * torch.randn_like(action), self.high), self.low)
        return action


class MATD3:
    """MATD3 with per-agent actors and twin centralised critics, each batched (see the module docstring).

    Args:
        action_spec: the env's ``full_action_spec[GROUP, "action"]`` (bounded, ``[N, A]``).
        n_obs: per-agent observation size ``O``.
        n_state: global state size ``S``.
        config: hyper-parameters.
    """

    def __init__(self, action_spec, n_obs: int, n_state: int, config: MATD3Config | None = None):
        self.config = config = config or MATD3Config()
        n_agents, n_act = action_spec.shape
        width = (config.width, config.width)
        self.actor_net = AgentMLP(n_agents, n_obs, n_act, width)
        self.actor = TensorDictModule(self.actor_net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "action")])
        self.critic = TwinCritic(TwinCriticConfig(n_state, n_agents, n_act, width, num_critics=2))
        self.target_actor = copy.deepcopy(self.actor_net).requires_grad_(False)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        # fused: one kernel per step for all parameters (the same Adam, without its per-tensor Python loop),
        # stepped through adam_step
        self.opt_actor = torch.optim.Adam(self.actor_net.parameters(), lr=config.lr_actor, fused=True)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=config.lr_critic, fused=True)
        self._actor_params = list(self.actor_net.parameters())
        self._online_params = self._actor_params + list(self.critic.parameters())
        self._target_params = list(self.target_actor.parameters()) + list(self.target_critic.parameters())
        self.action_spec = action_spec
        self.low, self.high = action_spec.space.low, action_spec.space.high
        self.updates = 0

    def policy(self, sigma: float | None = None) -> TensorDictModule:
        """The actors with clipped Gaussian exploration noise ``clip(μ(o) + N(0, sigma²), low, high)``
        (``None``: the exploration σ).

        The noise is drawn under ``ExplorationType.RANDOM`` (a collector's default) and off under
        ``DETERMINISTIC``, as TorchRL's ``AdditiveGaussianModule`` does; here it is one module with the
        actors, because the collector calls the policy on every env step.
        """
        sigma = self.config.exploration_sigma if sigma is None else sigma
        return TensorDictModule(_NoisyActor(self.actor_net, sigma, self.low, self.high),
                                in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "action")])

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
        return self.update_tensors(*(batch.get(k) for k in UPDATE_KEYS))

    def update_batches(self, batches: TensorDictBase) -> None:
        """``n`` updates, one per row of ``batches [n, B]`` (the tensors are read out once)."""
        fields = [batches.get(k) for k in UPDATE_KEYS]
        for i in range(batches.shape[0]):
            self.update_tensors(*(f[i] for f in fields))

    def update_tensors(self, obs, state, action, reward, terminated, next_obs, next_state) -> dict[str, float]:
        """:meth:`update` on the tensors of ``UPDATE_KEYS``: ``obs [B, N, O]``, ``state [B, S]``,
        ``action [B, N, A]``, ``reward [B, 1]``, ``terminated [B, 1]``, ``next_obs``, ``next_state``."""
        c = self.config
        reward, terminated = reward.reshape(-1), terminated.reshape(-1)
        noise = (torch.randn_like(action) * c.policy_noise).clamp(-c.noise_clip, c.noise_clip)  # target smoothing
        with torch.no_grad():
            next_action = torch.maximum(torch.minimum(self.target_actor(next_obs) + noise, self.high), self.low)
            next_q = self.target_critic.q(next_state, next_action).min(0).values  # clipped double-Q
            target = reward + c.gamma * (~terminated).to(reward.dtype) * next_q
        loss_q = (self.critic.q(state, action) - target).pow(2).sum(0).mean()
        self.opt_critic.zero_grad(set_to_none=True)
        loss_q.backward()
        adam_step(self.opt_critic)
        out = {"loss_qvalue": float(loss_q.detach())}
        self.updates += 1
        if self.updates % c.policy_delay == 0:
            loss_a = -self.critic.q(state, self.actor_net(obs), first=1).mean()  # -Q_1(s, mu(o))
            self.opt_actor.zero_grad(set_to_none=True)
            loss_a.backward(inputs=self._actor_params)  # the actor loss moves the actors only
            adam_step(self.opt_actor)
            with torch.no_grad():  # soft target update of actors and critics
                torch._foreach_lerp_(self._target_params, self._online_params, c.tau)
            out["loss_actor"] = float(loss_a.detach())
        return out

    def actor_state_dict(self) -> dict[str, torch.Tensor]:
        """A detached copy of the actors' weights (a policy snapshot)."""
        return {k: v.detach().clone() for k, v in self.actor_net.state_dict().items()}

    def agent_state_dicts(self) -> list[dict[str, torch.Tensor]]:
        """Each agent's actor as an ``nn.Sequential`` MLP state dict (the ``<uid>_actor_<i>.pt`` format)."""
        return [self.actor_net.agent_state_dict(i) for i in range(self.actor_net.n_agents)]

    def state_dict(self) -> dict:
        return {"format": STATE_FORMAT, "actor": self.actor_net.state_dict(), "critic": self.critic.state_dict(),
                "target_actor": self.target_actor.state_dict(), "target_critic": self.target_critic.state_dict(),
                "opt_actor": self.opt_actor.state_dict(), "opt_critic": self.opt_critic.state_dict(),
                "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        if state.get("format") != STATE_FORMAT:
            raise ValueError("this checkpoint holds the MATD3 learner of an older version (TD3Loss over a "
                             "MultiAgentMLP); it cannot be resumed: start the run afresh (--no-resume)")
        self.actor_net.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target_actor.load_state_dict(state["target_actor"])
        self.target_critic.load_state_dict(state["target_critic"])
        self.opt_actor.load_state_dict(state["opt_actor"])
        self.opt_critic.load_state_dict(state["opt_critic"])
        self.updates = int(state["updates"])
