"""Critics (DESIGN §6): the known-reward critic of the polynomial games and centralised Q(s, a_joint).

Output convention (TorchRL's multi-agent DDPG, ``sota-implementations/multiagent/maddpg_iddpg.py``): the
value is written per agent under the group, ``("agent", "state_action_value")`` ``[*B, N, 1]``, so that
``DDPGLoss``/``TD3BCLoss`` value estimators can use the per-agent ``("agent", "reward"|"done"|"terminated")``
keys. A cooperative critic writes the same team value for every agent.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from torchrl_coda.data.keys import GROUP, STATE
from torchrl_coda.modules.ensemble import EnsembleLinear

ACTION_KEY: NestedKey = (GROUP, "action")
VALUE_KEY: NestedKey = (GROUP, "state_action_value")


class _KnownReward(nn.Module):
    def __init__(self, reward: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]):
        super().__init__()
        self.reward = reward

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        # action [*B, 2, A]: the polynomial games have A = 1
        r = self.reward(action[..., 0, 0], action[..., 1, 0])
        return r[..., None, None].expand(*r.shape, action.shape[-2], 1)


class KnownRewardCritic(TensorDictModule):
    """``Q(a) = R(a_x, a_y)`` of a polynomial game (paper appendix: the critic reduces to the reward).

    No parameters; differentiable in the actions. Reads ``("agent", "action")`` ``[*B, 2, 1]`` and writes
    ``("agent", "state_action_value")`` ``[*B, 2, 1]`` (the team value copied per agent).

    Args:
        reward: ``R(a_x, a_y)``, e.g. ``make_game("twin_peaks").reward``.
        action_key: joint action key.
        out_key: value key.
    """

    def __init__(self, reward, action_key: NestedKey = ACTION_KEY, out_key: NestedKey = VALUE_KEY):
        super().__init__(_KnownReward(reward), in_keys=[action_key], out_keys=[out_key])


@dataclass(frozen=True)
class CentralisedCriticConfig:
    """Centralised state–joint-action critic (paper Table "MADDPG + BC": "Critic inputs: state and joint action").

    Args:
        state_dim: global state size S.
        n_agents: number of agents N.
        action_dim: per-agent action size A.
        num_cells: MLP hidden widths (not given in the paper; our default).
        activation: MLP activation class.
    """

    state_dim: int
    n_agents: int
    action_dim: int
    num_cells: Sequence[int] = (256, 256)
    activation: type[nn.Module] = nn.ReLU


class _CentralisedQ(nn.Module):
    def __init__(self, config: CentralisedCriticConfig):
        super().__init__()
        self.n_agents = config.n_agents
        self.mlp = MLP(
            in_features=config.state_dim + config.n_agents * config.action_dim,
            out_features=1,
            num_cells=list(config.num_cells),
            activation_class=config.activation,
        )

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        q = self.mlp(torch.cat([state, action.flatten(-2)], -1))  # [*B, 1]
        return q.unsqueeze(-2).expand(*q.shape[:-1], self.n_agents, 1)


class CentralisedCritic(TensorDictModule):
    """``Q(s, a_1..a_N)``: MLP over ``state ⊕ flatten(joint action)``, written per agent ``[*B, N, 1]``.

    For twin critics pass ``num_qvalue_nets=2`` to the loss (``MADDPGBCLoss``, ``TD3BCLoss``), which keeps two
    independently initialised parameter sets of this module and evaluates them with ``vmap``.

    Args:
        config: :class:`CentralisedCriticConfig`.
        state_key: ``"state"`` ``[*B, S]``.
        action_key: ``("agent", "action")`` ``[*B, N, A]``.
        out_key: ``("agent", "state_action_value")`` ``[*B, N, 1]``.
    """

    def __init__(
        self,
        config: CentralisedCriticConfig,
        state_key: NestedKey = STATE,
        action_key: NestedKey = ACTION_KEY,
        out_key: NestedKey = VALUE_KEY,
    ):
        super().__init__(_CentralisedQ(config), in_keys=[state_key, action_key], out_keys=[out_key])
        self.config = config


class _StateValue(nn.Module):
    def __init__(self, state_dim: int, n_agents: int, num_cells: Sequence[int], activation):
        super().__init__()
        self.n_agents = n_agents
        self.mlp = MLP(in_features=state_dim, out_features=1, num_cells=list(num_cells), activation_class=activation)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        v = self.mlp(state)
        return v.unsqueeze(-2).expand(*v.shape[:-1], self.n_agents, 1)


class CentralisedStateValue(TensorDictModule):
    """``V(s)`` written per agent ``[*B, N, 1]`` (e.g. the value network of TorchRL's ``IQLLoss``).

    Args:
        state_dim: S.
        n_agents: N.
        num_cells: MLP widths.
        state_key: state key.
        out_key: value key (``("agent", "state_value")``).
    """

    def __init__(
        self,
        state_dim: int,
        n_agents: int,
        num_cells: Sequence[int] = (256, 256),
        activation: type[nn.Module] = nn.ReLU,
        state_key: NestedKey = STATE,
        out_key: NestedKey = (GROUP, "state_value"),
    ):
        super().__init__(_StateValue(state_dim, n_agents, num_cells, activation), in_keys=[state_key], out_keys=[out_key])


@dataclass(frozen=True)
class TwinCriticConfig:
    """Twin centralised critics of MADDPG+BC (OG-MARL ``StateAndJointActionCritic``, two copies).

    Args:
        state_dim: global state size S.
        n_agents: number of agents N.
        action_dim: per-agent action size A.
        num_cells: hidden widths (OG-MARL: 128, 128).
        num_critics: K independently initialised critics (2: clipped double-Q).
    """

    state_dim: int
    n_agents: int
    action_dim: int
    num_cells: Sequence[int] = (128, 128)
    num_critics: int = 2


class TwinCritic(TensorDictModuleBase):
    """``Q_k(s, a_1..a_N)`` for ``k = 1..K``: K MLPs over ``state ⊕ flatten(joint action)``, batched.

    The tensor method :meth:`q` is what :class:`~torchrl_coda.objectives.MADDPGBCLoss` calls; as a
    TensorDict module (``forward``) it reads ``"state"`` and ``("agent", "action")`` and writes
    ``("agent", "state_action_value")`` ``[*B, N, K]`` (the team value of each critic, copied per agent).

    Args:
        config: :class:`TwinCriticConfig`.
    """

    def __init__(self, config: TwinCriticConfig):
        super().__init__()
        self.config = c = config
        widths = [c.state_dim + c.n_agents * c.action_dim, *c.num_cells, 1]
        self.layers = nn.ModuleList(EnsembleLinear(c.num_critics, i, o) for i, o in zip(widths[:-1], widths[1:]))
        self.in_keys = [STATE, ACTION_KEY]
        self.out_keys = [VALUE_KEY]

    def q(self, state: torch.Tensor, action: torch.Tensor, first: int | None = None) -> torch.Tensor:
        """``[K, *B]`` values of ``state [*B, S]`` and joint ``action [*B, N, A]``.

        ``first=k`` evaluates only critics ``1..k`` (``[k, *B]``): TD3's actor loss needs ``Q_1`` alone.
        """
        lead = state.shape[:-1]
        x = torch.cat([state, action.flatten(-2)], -1).reshape(-1, self.layers[0].weight.shape[1])
        *hidden, last = self.layers  # (iterated, not sliced: a slice builds a new ModuleList every call)
        for layer in hidden:
            x = torch.relu_(layer(x, first))  # (in place: the layer output is not needed for its backward)
        return last(x, first).reshape(self.config.num_critics if first is None else first, *lead)

    def forward(self, tensordict):
        q = self.q(tensordict.get(STATE), tensordict.get(ACTION_KEY))  # [K, *B]
        q = q.movedim(0, -1).unsqueeze(-2).expand(*q.shape[1:], self.config.n_agents, q.shape[0])
        tensordict.set(VALUE_KEY, q)
        return tensordict
