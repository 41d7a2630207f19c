"""Actors (DESIGN §6): the stateless bias actor of the polynomial games and the per-agent GRU actor.

Both write ``("agent", "action")`` ``[*B, N, A]`` from ``("agent", "observation")`` ``[*B, N, O]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_coda.data.keys import GROUP

OBS_KEY: NestedKey = (GROUP, "observation")
ACTION_KEY: NestedKey = (GROUP, "action")
HIDDEN_KEY: NestedKey = (GROUP, "rhs")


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


# --------------------------------------------------------------------------- GRU actor


@dataclass(frozen=True)
class GRUActorConfig:
    """Recurrent MaMuJoCo actor (paper Table "MADDPG + BC"): Linear 64 → GRU 64 → Linear → tanh.

    Args:
        n_agents: number of agents N.
        obs_dim: per-agent observation size O.
        action_dim: per-agent action size A.
        linear_width: width of the input layer (paper: 64).
        hidden_size: GRU hidden size (paper: 64).
        agent_id: append the one-hot agent id to the observation (paper: True).
        share_params: one network for all agents (``False``: one per agent, as in the paper).
    """

    n_agents: int
    obs_dim: int
    action_dim: int
    linear_width: int = 64
    hidden_size: int = 64
    agent_id: bool = True
    share_params: bool = False


class AgentLinear(nn.Module):
    """Per-agent affine map ``[*, N, I] -> [*, N, O]`` (weights ``[N, I, O]``, or ``[1, I, O]`` shared)."""

    def __init__(self, n_agents: int, in_features: int, out_features: int, share_params: bool = False):
        super().__init__()
        k = 1 if share_params else n_agents
        self.n_agents = n_agents
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(k, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(k, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weight.expand(self.n_agents, *self.weight.shape[1:])
        return torch.einsum("...ni,nio->...no", x, w) + self.bias


class AgentGRUCell(nn.Module):
    """Per-agent GRU cell (``torch.nn.GRUCell`` equations) over ``[*, N, I]`` inputs and ``[*, N, H]`` states."""

    def __init__(self, n_agents: int, input_size: int, hidden_size: int, share_params: bool = False):
        super().__init__()
        self.hidden_size = hidden_size
        self.ih = AgentLinear(n_agents, input_size, 3 * hidden_size, share_params)
        self.hh = AgentLinear(n_agents, hidden_size, 3 * hidden_size, share_params)
        bound = 1.0 / math.sqrt(hidden_size)
        for p in self.parameters():
            nn.init.uniform_(p, -bound, bound)

    def step(self, gi: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """One step from precomputed input gates ``gi = ih(x)`` ``[*, N, 3H]`` and state ``h`` ``[*, N, H]``."""
        gh = self.hh(h)
        ir, iz, in_ = gi.chunk(3, -1)
        hr, hz, hn = gh.chunk(3, -1)
        r = torch.sigmoid(ir + hr)
        z = torch.sigmoid(iz + hz)
        n = torch.tanh(in_ + r * hn)
        return (1 - z) * n + z * h

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return self.step(self.ih(x), h)


class GRUActor(TensorDictModuleBase):
    """Per-agent recurrent deterministic actor: ``a_i = tanh(W_o GRU(relu(W_in [o_i, onehot(i)])))``.

    Two modes (``recurrent_mode``):

    - ``True`` (default, training on windows): reads ``("agent", "observation")`` ``[*B, T, N, O]`` (time is
      the last batch dim of the TensorDict), starts from a zero hidden state at ``t = 0`` and, when an
      ``"is_init"`` ``[*B, T, 1]`` entry is present, resets the hidden state where it is True. Writes
      ``("agent", "action")`` ``[*B, T, N, A]``.
    - ``False`` (acting step by step): reads ``("agent", "observation")`` ``[*B, N, O]`` and
      ``("agent", "rhs")`` ``[*B, N, H]`` (zeros when absent or where ``"is_init"`` is True); writes the
      action and ``("next", "agent", "rhs")``.

    Agents are handled by batched per-agent weights (no folding of agents into the batch is needed).

    Args:
        config: :class:`GRUActorConfig`.
        obs_key: observation key.
        action_key: action key.
        hidden_key: hidden-state key (step mode).
        recurrent_mode: see above.
        passthrough_keys: extra keys declared as ``in_keys`` and ignored, so that losses which select
            ``actor.in_keys`` (TorchRL ``TD3BCLoss``/``IQLLoss``) keep critic-only inputs such as ``"state"``.
    """

    def __init__(
        self,
        config: GRUActorConfig,
        obs_key: NestedKey = OBS_KEY,
        action_key: NestedKey = ACTION_KEY,
        hidden_key: NestedKey = HIDDEN_KEY,
        recurrent_mode: bool = True,
        passthrough_keys: Sequence[NestedKey] = (),
    ):
        super().__init__()
        self.config = config
        c = config
        in_dim = c.obs_dim + (c.n_agents if c.agent_id else 0)
        self.fc_in = AgentLinear(c.n_agents, in_dim, c.linear_width, c.share_params)
        self.gru = AgentGRUCell(c.n_agents, c.linear_width, c.hidden_size, c.share_params)
        self.fc_out = AgentLinear(c.n_agents, c.hidden_size, c.action_dim, c.share_params)
        self.obs_key, self.action_key, self.hidden_key = obs_key, action_key, hidden_key
        self.passthrough_keys = list(passthrough_keys)
        self.recurrent_mode = recurrent_mode

    @property
    def recurrent_mode(self) -> bool:
        return self._recurrent_mode

    @recurrent_mode.setter
    def recurrent_mode(self, value: bool) -> None:
        self._recurrent_mode = bool(value)
        extra = [] if value else [self.hidden_key]
        self.in_keys = [self.obs_key, *extra, "is_init", *self.passthrough_keys]
        self.out_keys = [self.action_key] + ([] if value else [("next", *_as_tuple(self.hidden_key))])

    def set_recurrent_mode(self, mode: bool = True) -> GRUActor:
        """Switch between window (``True``) and step (``False``) mode; returns ``self``."""
        self.recurrent_mode = mode
        return self

    def _embed(self, obs: torch.Tensor) -> torch.Tensor:
        if self.config.agent_id:
            n = self.config.n_agents
            eye = torch.eye(n, dtype=obs.dtype, device=obs.device).expand(*obs.shape[:-1], n)
            obs = torch.cat([obs, eye], -1)
        return self.gru.ih(torch.relu(self.fc_in(obs)))

    def _head(self, h: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.fc_out(h))

    def forward_sequence(self, obs: torch.Tensor, is_init: torch.Tensor | None = None, h0: torch.Tensor | None = None):
        """Plain-tensor window forward.

        Args:
            obs: ``[*B, T, N, O]``.
            is_init: optional ``[*B, T, 1]`` reset flags.
            h0: optional ``[*B, N, H]`` initial hidden state (zeros by default).

        Returns:
            ``(actions [*B, T, N, A], h_T [*B, N, H])``.
        """
        gi = self._embed(obs)
        T = obs.shape[-3]
        h = obs.new_zeros(*obs.shape[:-3], self.config.n_agents, self.config.hidden_size) if h0 is None else h0
        hs = []
        for t in range(T):
            if is_init is not None:
                h = h * (~is_init[..., t, :].bool()).unsqueeze(-1).to(h.dtype)
            h = self.gru.step(gi[..., t, :, :], h)
            hs.append(h)
        return self._head(torch.stack(hs, -3)), h

    def forward_step(self, obs: torch.Tensor, h: torch.Tensor | None = None, is_init: torch.Tensor | None = None):
        """Plain-tensor single step: ``obs [*B, N, O]``, ``h [*B, N, H]`` → ``(action [*B, N, A], h')``."""
        if h is None:
            h = obs.new_zeros(*obs.shape[:-1], self.config.hidden_size)
        if is_init is not None:
            h = h * (~is_init.bool()).unsqueeze(-1).to(h.dtype)
        h = self.gru.step(self._embed(obs), h)
        return self._head(h), h

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.obs_key)
        is_init = tensordict.get("is_init", None)
        if self.recurrent_mode:
            action, _ = self.forward_sequence(obs, is_init)
            tensordict.set(self.action_key, action)
        else:
            h = tensordict.get(self.hidden_key, None)
            action, h = self.forward_step(obs, h, is_init)
            tensordict.set(self.action_key, action)
            tensordict.set(("next", *_as_tuple(self.hidden_key)), h)
        return tensordict


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
