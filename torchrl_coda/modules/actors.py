"""The stateless bias actor of the polynomial games (DESIGN §6); the GRU actor is in ``gru_actor.py``.

It writes ``("agent", "action")`` ``[*B, N, A]`` from ``("agent", "observation")`` ``[*B, N, O]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from torchrl_coda.data.keys import GROUP

OBS_KEY: NestedKey = (GROUP, "observation")
ACTION_KEY: NestedKey = (GROUP, "action")


# --------------------------------------------------------------------------- bias actor


@dataclass(frozen=True)
class BiasActorConfig:
    """Stateless deterministic actor of the polynomial games (paper Table "MADDPG configuration").

    Args:
        n_agents: number of agents (2).
        action_dim: action dimension per agent (1).
        init: initial biases, flattened over ``(agent, action_dim)`` (paper: ``(-0.64, 0.65)``).
        low: lower action bound (-1).
        high: upper action bound (1).
    """

    n_agents: int = 2
    action_dim: int = 1
    init: tuple[float, ...] = (-0.64, 0.65)
    low: float = -1.0
    high: float = 1.0


class _Bias(nn.Module):
    def __init__(self, config: BiasActorConfig):
        super().__init__()
        self.config = config
        init = torch.tensor(config.init, dtype=torch.float32).reshape(config.n_agents, config.action_dim)
        self.bias = nn.Parameter(init)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        lead = observation.shape[:-2]
        b = self.bias
        # straight-through clamp: value in bounds, gradient of the identity
        a = b + (b.clamp(self.config.low, self.config.high) - b).detach()
        return a.expand(*lead, *a.shape)


class BiasActor(TensorDictModule):
    """One trainable bias per agent: ``μ_i(o) = θ_i`` (paper: ``μ_θx ≡ θx``), shape ``[*B, N, A]``.

    Bounds: the paper uses a raw bias with action bounds ``[-1, 1]``. Here the forward output is
    ``clamp(θ, low, high)`` with a **straight-through** gradient (``∂a/∂θ = 1`` everywhere), and
    :meth:`project_` clamps θ in place after each optimiser step (projected gradient ascent). Together the
    action is always in bounds, θ never drifts past a bound, and a policy on the bound still receives the
    gradient that pulls it back inside (a plain ``clamp`` would give zero gradient there and freeze it;
    ``tanh`` would rescale every gradient by ``1 - tanh²`` and change the BRUD dynamics of the appendix).

    Args:
        config: :class:`BiasActorConfig`.
        in_key: observation key (read only for its batch shape).
        out_key: action key.
    """

    def __init__(self, config: BiasActorConfig = BiasActorConfig(), in_key: NestedKey = OBS_KEY, out_key: NestedKey = ACTION_KEY):
        super().__init__(_Bias(config), in_keys=[in_key], out_keys=[out_key])
        self.config = config

    @property
    def theta(self) -> torch.Tensor:
        """``[N * A]`` current biases (detached copy)."""
        return self.module.bias.detach().reshape(-1).clone()

    @torch.no_grad()
    def project_(self) -> BiasActor:
        """Clamp θ into the action bounds in place (call after each optimiser step)."""
        self.module.bias.clamp_(self.config.low, self.config.high)
        return self
