"""The pre-issue-9 MADDPG+BC learner, frozen as ``benchmarks/learner.py``'s baseline.

Copied from commit e1ad745 (``torchrl_coda/modules/actors.py``: the per-agent ``GRUActor`` with its
Python-loop ``AgentGRUCell``; ``torchrl_coda/modules/critics.py``: ``CentralisedCritic``, 256x256 by
default; ``torchrl_coda/objectives/maddpg_bc.py``: ``MADDPGBCLoss`` as a ``TD3BCLoss`` subclass, with
``brud_splice`` / ``reduce_copies`` from ``torchrl_coda/objectives/maddpg.py``). Only what the benchmark
needs is kept (the bias actor, the known-reward critic and the state-value critic are left out); the
code is otherwise unchanged, apart from the package-relative imports (``GROUP = "agent"`` and
``STATE = "state"`` of ``torchrl_coda/data/keys.py`` are inlined). It is not part of the package and is
not maintained: it exists so that the benchmark times today's learner against the one it replaced,
in the same run, on the same machine. Do not use it for training.

The old learner as ``benchmarks/training_step.py`` (e1ad745) built it::

    actor = GRUActor(GRUActorConfig(2, 12, 3))             # one network per agent, Python loop over T
    critic = CentralisedCritic(CentralisedCriticConfig(17, 2, 3))
    loss = MADDPGBCLoss(actor, critic)                     # twin critics through TD3BCLoss's vmap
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
from torchrl.modules import MLP
from torchrl.objectives import SoftUpdate, TD3BCLoss

GROUP = "agent"
STATE = "state"
OBS_KEY: NestedKey = (GROUP, "observation")
ACTION_KEY: NestedKey = (GROUP, "action")
HIDDEN_KEY: NestedKey = (GROUP, "rhs")
VALUE_KEY: NestedKey = (GROUP, "state_action_value")

__all__ = ["GRUActor", "GRUActorConfig", "CentralisedCritic", "CentralisedCriticConfig", "MADDPGBCConfig",
           "MADDPGBCLoss", "make_target_updater"]


# --------------------------------------------------------------------------- actor (modules/actors.py)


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


# --------------------------------------------------------------------------- critic (modules/critics.py)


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


# --------------------------------------------------------------------------- loss (objectives/maddpg.py, maddpg_bc.py)

UPDATES = ("brud", "joint")


def brud_splice(policy_action: torch.Tensor, data_action: torch.Tensor) -> torch.Tensor:
    """One joint action per agent: copy *i* takes agent *i*'s action from the policy, the rest from the data.

    Args:
        policy_action: ``[*B, N, A]`` actions of the current policy (differentiable).
        data_action: ``[*B, N, A]`` dataset actions.

    Returns:
        ``[N, *B, N, A]``; ``out[i, ..., j, :]`` is ``policy_action[..., j, :]`` if ``i == j`` else
        ``data_action[..., j, :]``.
    """
    n = policy_action.shape[-2]
    eye = torch.eye(n, dtype=torch.bool, device=policy_action.device)
    eye = eye.reshape(n, *([1] * (policy_action.dim() - 2)), n, 1)
    return torch.where(eye, policy_action.unsqueeze(0), data_action.detach().unsqueeze(0))


def reduce_copies(q: torch.Tensor, batch_dims: int) -> torch.Tensor:
    """``[N, *B, (N_out,) (1)]`` Q-values of the spliced copies → per-sample ``[*B]`` sum over copies.

    Per-agent critic outputs (``N_out``) are averaged inside each copy, then copies are summed.
    """
    if q.dim() > 1 + batch_dims and q.shape[-1] == 1:
        q = q.squeeze(-1)
    while q.dim() > 1 + batch_dims:
        q = q.mean(-1)
    return q.sum(0)


class PassThrough(TensorDictModuleBase):
    """Wrap a module so that it declares extra ``in_keys`` it does not use.

    TorchRL losses that build the critic input from ``tensordict.select(*actor.in_keys)`` (``TD3BCLoss``,
    ``IQLLoss``) then keep critic-only keys such as ``"state"``.

    Args:
        module: the wrapped TensorDict module (its parameters are this module's parameters).
        extra_in_keys: keys to add to ``in_keys``.
    """

    def __init__(self, module: TensorDictModuleBase, extra_in_keys: Sequence[NestedKey]):
        super().__init__()
        self.module = module
        extra = [k for k in extra_in_keys if k not in module.in_keys]
        self.in_keys = [*module.in_keys, *extra]
        self.out_keys = list(module.out_keys)

    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        return self.module(tensordict, *args, **kwargs)

    def get_dist(self, tensordict: TensorDictBase, *args, **kwargs):
        """Delegates to the wrapped ``ProbabilisticActor`` (used by ``IQLLoss``)."""
        return self.module.get_dist(tensordict, *args, **kwargs)


@dataclass(frozen=True)
class MADDPGBCConfig:
    """MADDPG+BC hyper-parameters (paper Table "MADDPG + BC"; Adam 3e-4 for both nets is set by the caller).

    Args:
        alpha: BC coefficient α (paper: 2.5).
        gamma: discount γ (paper: 0.99).
        tau: target update rate τ for :func:`make_target_updater` (paper: 0.005).
        num_qvalue_nets: number of critics (paper: 2).
        policy_noise: target-policy smoothing std (0: MADDPG; TD3+BC uses 0.2).
        noise_clip: smoothing noise clip.
        loss_function: critic regression loss.
        update: ``"brud"`` or ``"joint"`` actor update.
        bounds: action bounds (clamp of the target action).
    """

    alpha: float = 2.5
    gamma: float = 0.99
    tau: float = 0.005
    num_qvalue_nets: int = 2
    policy_noise: float = 0.0
    noise_clip: float = 0.5
    loss_function: str = "l2"
    update: str = "brud"
    bounds: tuple[float, float] = (-1.0, 1.0)


class MADDPGBCLoss(TD3BCLoss):
    """BRUD MADDPG+BC over :class:`torchrl.objectives.TD3BCLoss` (see the module docstring).

    Outputs (``forward``): ``loss_actor``, ``loss_qvalue`` and TD3BCLoss's metadata (``bc_loss``, ``lmbd``,
    ``state_action_value_actor``, ``pred_value``, ``next_state_value``, ``target_value``).

    Args:
        actor_network: deterministic actor writing ``("agent", "action")`` ``[*B, N, A]``.
        qvalue_network: one centralised critic writing ``("agent", "state_action_value")`` ``[*B, N, 1]``;
            ``config.num_qvalue_nets`` independently initialised copies are trained.
        config: :class:`MADDPGBCConfig`.
        **kwargs: forwarded to ``TD3BCLoss`` (``delay_actor``, ``delay_qvalue``, ``deactivate_vmap``, ...).
    """

    @dataclass
    class _AcceptedKeys(TD3BCLoss._AcceptedKeys):
        """TD3BCLoss keys with the multi-agent defaults of :mod:`torchrl_coda.data.keys`."""

        action: NestedKey = (GROUP, "action")
        state_action_value: NestedKey = (GROUP, "state_action_value")
        reward: NestedKey = (GROUP, "reward")
        done: NestedKey = (GROUP, "done")
        terminated: NestedKey = (GROUP, "terminated")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        config: MADDPGBCConfig = MADDPGBCConfig(),
        **kwargs,
    ) -> None:
        if config.update not in UPDATES:
            raise ValueError(f"update must be one of {UPDATES}, got {config.update!r}")
        critic_only = [k for k in qvalue_network.in_keys if k not in actor_network.in_keys and k not in actor_network.out_keys]
        if critic_only:
            actor_network = PassThrough(actor_network, critic_only)
        super().__init__(
            actor_network,
            qvalue_network,
            bounds=config.bounds,
            num_qvalue_nets=config.num_qvalue_nets,
            policy_noise=config.policy_noise,
            noise_clip=config.noise_clip,
            alpha=config.alpha,
            loss_function=config.loss_function,
            **kwargs,
        )
        self.config = config
        self.update = config.update
        self.make_value_estimator(gamma=config.gamma)

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """BRUD (or, with ``update="joint"``, TD3BCLoss's) actor loss and metadata."""
        if self.update == "joint":
            return super().actor_loss(tensordict)
        weights = self._maybe_get_priority_weight(tensordict)
        akey = self.tensor_keys.action
        td = tensordict.select(*self.actor_network.in_keys, *self.qvalue_network.in_keys, strict=False)
        data_action = td.get(akey).detach()
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            td = self.actor_network(td)
        policy_action = td.get(akey)
        spliced = brud_splice(policy_action, data_action)  # [N, *B, N, A]
        n = spliced.shape[0]
        td_q = td.select(*self.qvalue_network.in_keys, strict=False).expand(n, *td.batch_size).clone(False)
        td_q.set(akey, spliced)
        q_all = self._vmap_qvalue_network00(
            td_q.expand(self.num_qvalue_nets, *td_q.batch_size), self._cached_detach_qvalue_network_params
        ).get(self.tensor_keys.state_action_value)
        q1 = q_all[0]  # [N, *B, N_out, 1]
        qc = torch.stack([reduce_copies(q1[i : i + 1], td.batch_dims) for i in range(n)])  # [N, *B]
        lmbd = self.alpha / qc.abs().flatten(1).mean(1).detach()  # [N]: one λ_i per agent
        bc = (policy_action - data_action).pow(2).mean(-1).sum(-1)  # [*B]: Σ_i mean_d
        loss = -(lmbd.reshape(n, *([1] * td.batch_dims)) * qc).sum(0) + bc
        metadata = {
            "state_action_value_actor": q1.detach(),
            "bc_loss": bc.mean().detach(),
            "lmbd": lmbd,
        }
        loss = self._reduce_loss(loss, tensordict=tensordict, weights=weights)
        self._clear_weakrefs(
            tensordict, "actor_network_params", "qvalue_network_params",
            "target_actor_network_params", "target_qvalue_network_params",
        )
        return loss, metadata


def make_target_updater(loss: MADDPGBCLoss, tau: float | None = None) -> SoftUpdate:
    """``SoftUpdate(loss, tau)`` for the target actor and critics (τ defaults to ``loss.config.tau``)."""
    return SoftUpdate(loss, tau=loss.config.tau if tau is None else tau)
