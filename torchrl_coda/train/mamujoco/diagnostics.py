"""Learner diagnostics: does the recurrent state explain an evaluation's failures?

The learner trains its GRU on windows of ``L = 20`` steps that start from a zero hidden state, but an
evaluation carries the hidden state through a whole 1000-step episode, so late in an episode the
actor sees hidden states it was never trained on. :class:`ContextLimitedPolicy` acts with the GRU's
context cut to the last ``k`` steps instead: at step ``t`` it runs the window
``o_{max(0, t-k+1)} .. o_t`` from a zero hidden state and takes the last action, which is exactly the
situation of a training window (``k = L``). ``k = 1`` gives a memoryless policy. Comparing the returns
of the carried and the context-limited policy on the same episodes separates "the recurrent state
drifts out of distribution" from "the policy itself fails in some states".

    python examples/mamujoco_eval_context.py --run runs/mamujoco/2halfcheetah/Replay/maddpg_bc-none/seed0
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_coda.modules.gru_actor import GRUActor

__all__ = ["ContextLimitedPolicy", "rollout_returns"]


class ContextLimitedPolicy:
    """A policy for ``env.rollout``: ``actor``'s action from a zero hidden state over the last ``context`` steps.

    Call :meth:`reset` before each episode (:func:`rollout_returns` does). Unbatched envs only (one
    episode at a time), as the project's evaluation.

    Args:
        actor: a :class:`~torchrl_coda.modules.GRUActor`.
        context: number of most recent steps the GRU sees (``>= 1``).
    """

    def __init__(self, actor: GRUActor, context: int):
        if context < 1:
            raise ValueError(f"context must be >= 1 step, got {context}")
        self.actor, self.context = actor, context
        self._obs: list[torch.Tensor] = []

    def reset(self) -> None:
        self._obs = []

    @torch.no_grad()
    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.actor.obs_key)
        if tensordict.batch_dims:
            raise ValueError("ContextLimitedPolicy runs one unbatched episode at a time")
        self._obs = (self._obs + [obs])[-self.context:]
        actions, _ = self.actor.forward_sequence(torch.stack(self._obs, 0))  # [k, N, A] from a zero state
        tensordict.set(self.actor.action_key, actions[-1])
        return tensordict


@torch.no_grad()
def rollout_returns(env, policy, episodes: int, max_steps: int = 10_000) -> tuple[list[float], list]:
    """Team return of ``episodes`` episodes of ``policy`` on ``env`` (and each episode's rollout)."""
    returns, rollouts = [], []
    for _ in range(episodes):
        if hasattr(policy, "reset"):
            policy.reset()
        ro = env.rollout(max_steps, policy, break_when_any_done=True)
        returns.append(float(ro["next", "agent", "reward"][..., 0, 0].sum()))
        rollouts.append(ro)
    return returns, rollouts
