"""The recurrent MaMuJoCo actor of MADDPG+BC (DESIGN §6), on TorchRL's recurrent-module contract.

OG-MARL's policy (``baselines/torch_systems/networks.py``, ``DeepRNNPolicy``), which the paper uses::

    a_t^i = tanh(W_o relu(GRU(relu(W_in [o_t^i, onehot(i)]), h_{t-1}^i)))

with **one network shared by all agents** (agents folded into the batch; the one-hot agent id tells
them apart) by default, or one network per agent (``share_params=False``).

Recurrent contract (as :class:`torchrl.modules.GRUModule`):

- **window mode** (``recurrent_mode`` True, e.g. inside ``with torchrl.modules.set_recurrent_mode(True)``):
  the TensorDict is ``[*B, T]`` with time last; reads ``("agent", "observation")`` ``[*B, T, N, O]``
  and optionally ``"is_init"`` ``[*B, T, 1]``; starts every window from a zero hidden state and resets
  it to zero where ``is_init`` is True inside the window. Writes ``("agent", "action")``
  ``[*B, T, N, A]``. Windows without resets after ``t = 0`` run through the fused ``torch.nn.GRU``
  kernel in one call; a window with a reset inside falls back to one fused call per step.
- **step mode** (the default, as in TorchRL): the TensorDict is ``[*B]``; reads the observation
  ``[*B, N, O]``, the hidden state ``("agent", "rhs")`` ``[*B, N, H]`` and ``"is_init"`` ``[*B, 1]``
  (TorchRL's ``InitTracker``, which ``make_mamujoco_env`` adds); zeroes the hidden state where
  ``is_init`` is True; writes the action and ``("next", "agent", "rhs")``. With
  ``env.append_transform(actor.make_tensordict_primer())`` an ``env.rollout(...)`` carries the hidden
  state through the episode (the primer declares ``("agent", "rhs")`` so ``step_mdp`` keeps it, and
  zeroes it at every reset).

  A step-mode call **without** ``("agent", "rhs")`` starts from a zero hidden state, which is only right
  on an episode's first step: it is allowed when ``"is_init"`` is present and True for every row, and
  raises a ``RuntimeError`` naming the fix otherwise (``is_init`` absent, or False for some row), since
  the GRU would otherwise silently restart at every step of a rollout whose env lacks the primer. Window
  mode and the plain-tensor ``forward_step`` / ``forward_sequence`` are not checked (``h=None`` there
  means "from a zero state" by definition).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Unbounded
from torchrl.modules import recurrent_mode as _global_recurrent_mode

from torchrl_coda.data.keys import GROUP

OBS_KEY: NestedKey = (GROUP, "observation")
ACTION_KEY: NestedKey = (GROUP, "action")
HIDDEN_KEY: NestedKey = (GROUP, "rhs")

__all__ = ["GRUActor", "GRUActorConfig", "GRUPolicyNet"]


@dataclass(frozen=True)
class GRUActorConfig:
    """Recurrent MaMuJoCo actor (paper Table "MADDPG + BC"; OG-MARL ``DeepRNNPolicy``).

    Args:
        n_agents: number of agents N.
        obs_dim: per-agent observation size O.
        action_dim: per-agent action size A.
        linear_width: width of the input layer (paper / OG-MARL: 64).
        hidden_size: GRU hidden size (paper / OG-MARL: 64).
        agent_id: append the one-hot agent id to the observation (OG-MARL: True).
        share_params: one network for all agents (OG-MARL: True); ``False``: one per agent.
    """

    n_agents: int
    obs_dim: int
    action_dim: int
    linear_width: int = 64
    hidden_size: int = 64
    agent_id: bool = True
    share_params: bool = True

    def __post_init__(self):
        for name in ("n_agents", "obs_dim", "action_dim", "linear_width", "hidden_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"GRUActorConfig.{name} must be >= 1, got {getattr(self, name)}")


class GRUPolicyNet(nn.Module):
    """``Linear -> ReLU -> GRU -> ReLU -> Linear -> tanh`` over ``[M, T, F]`` sequences (batch first)."""

    def __init__(self, in_dim: int, linear_width: int, hidden_size: int, action_dim: int):
        super().__init__()
        self.fc_in = nn.Linear(in_dim, linear_width)
        self.gru = nn.GRU(linear_width, hidden_size, batch_first=True)
        self.fc_out = nn.Linear(hidden_size, action_dim)

    def forward(self, x: torch.Tensor, h0: torch.Tensor, reset: torch.Tensor | None = None):
        """Unroll over time.

        Args:
            x: ``[M, T, F]`` inputs.
            h0: ``[M, H]`` hidden state before step 0.
            reset: optional ``[M, T]`` bool, True where the hidden state is zeroed *before* step t.

        Returns:
            ``(actions [M, T, A], hidden states after every step [M, T, H])``.
        """
        z = torch.relu(self.fc_in(x))
        if reset is not None:
            h0 = h0 * (~reset[:, 0]).unsqueeze(-1).to(h0.dtype)
        if reset is None or not bool(reset[:, 1:].any()):
            hs, _ = self.gru(z, h0.unsqueeze(0).contiguous())  # one fused call over the window
        else:
            steps, h = [], h0
            keep = (~reset).unsqueeze(-1).to(h0.dtype)
            for t in range(z.shape[1]):
                if t:
                    h = h * keep[:, t]
                out, _ = self.gru(z[:, t : t + 1], h.unsqueeze(0).contiguous())
                h = out[:, 0]
                steps.append(out)
            hs = torch.cat(steps, 1)
        return torch.tanh(self.fc_out(torch.relu(hs))), hs


class GRUActor(TensorDictModuleBase):
    """Deterministic recurrent actor for N agents (see the module docstring for the two modes).

    Args:
        config: :class:`GRUActorConfig`.
        obs_key: observation key.
        action_key: action key.
        hidden_key: hidden-state key (step mode); the actor writes ``("next", *hidden_key)``.
        default_recurrent_mode: mode used outside a ``torchrl.modules.set_recurrent_mode`` context
            (TorchRL's default: ``False``, step mode).
        passthrough_keys: extra keys declared as ``in_keys`` and ignored, so that losses which select
            ``actor.in_keys`` (TorchRL ``TD3BCLoss``/``IQLLoss``) keep critic-only inputs such as ``"state"``.
    """

    def __init__(
        self,
        config: GRUActorConfig,
        obs_key: NestedKey = OBS_KEY,
        action_key: NestedKey = ACTION_KEY,
        hidden_key: NestedKey = HIDDEN_KEY,
        default_recurrent_mode: bool = False,
        passthrough_keys: Sequence[NestedKey] = (),
    ):
        super().__init__()
        self.config = c = config
        in_dim = c.obs_dim + (c.n_agents if c.agent_id else 0)
        n_nets = 1 if c.share_params else c.n_agents
        self.nets = nn.ModuleList(
            GRUPolicyNet(in_dim, c.linear_width, c.hidden_size, c.action_dim) for _ in range(n_nets)
        )
        self.obs_key, self.action_key = obs_key, action_key
        self.hidden_key = _as_tuple(hidden_key)
        self.default_recurrent_mode = bool(default_recurrent_mode)
        self.passthrough_keys = list(passthrough_keys)
        self.in_keys = [obs_key, self.hidden_key, "is_init", *self.passthrough_keys]
        self.out_keys = [action_key, ("next", *self.hidden_key)]

    @property
    def recurrent_mode(self) -> bool:
        """``torchrl.modules.recurrent_mode()`` when set, else ``default_recurrent_mode``."""
        mode = _global_recurrent_mode()
        return self.default_recurrent_mode if mode is None else bool(mode)

    # ------------------------------------------------------------------ tensors in the core
    def _inputs(self, obs: torch.Tensor) -> torch.Tensor:
        if not self.config.agent_id:
            return obs
        n = self.config.n_agents
        eye = torch.eye(n, dtype=obs.dtype, device=obs.device).expand(*obs.shape[:-1], n)
        return torch.cat([obs, eye], -1)

    def forward_sequence(
        self, obs: torch.Tensor, is_init: torch.Tensor | None = None, h0: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Window forward on plain tensors.

        Args:
            obs: ``[*B, T, N, O]``.
            is_init: optional ``[*B, T, 1]`` (or ``[*B, T]``) reset flags.
            h0: optional ``[*B, N, H]`` hidden state before step 0 (zeros by default).

        Returns:
            ``(actions [*B, T, N, A], hidden state after the last step [*B, N, H])``.
        """
        c = self.config
        *lead, t, n, _ = obs.shape
        if n != c.n_agents or obs.shape[-1] != c.obs_dim:
            raise ValueError(
                f"GRUActor: observation has [N, O] = {[n, obs.shape[-1]]}, the actor was built for "
                f"n_agents={c.n_agents}, obs_dim={c.obs_dim}"
            )
        x = self._inputs(obs).reshape(-1, t, n, obs.shape[-1] + (n if c.agent_id else 0))
        m = x.shape[0]
        reset = None
        if is_init is not None:
            reset = is_init.reshape(m, t).bool()
        h0 = obs.new_zeros(m, n, c.hidden_size) if h0 is None else h0.reshape(m, n, c.hidden_size)
        if c.share_params:
            # agents folded into the batch: [m, T, N, F] -> [m * N, T, F]
            xs = x.transpose(1, 2).reshape(m * n, t, -1)
            rs = None if reset is None else reset.repeat_interleave(n, 0)
            a, hs = self.nets[0](xs, h0.reshape(m * n, -1), rs)
            a = a.reshape(m, n, t, -1).transpose(1, 2)
            h_last = hs[:, -1].reshape(m, n, -1)
        else:
            outs = [self.nets[i](x[:, :, i], h0[:, i], reset) for i in range(n)]
            a = torch.stack([o[0] for o in outs], 2)
            h_last = torch.stack([o[1][:, -1] for o in outs], 1)
        return a.reshape(*lead, t, n, c.action_dim), h_last.reshape(*lead, n, c.hidden_size)

    def forward_step(
        self, obs: torch.Tensor, h: torch.Tensor | None = None, is_init: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step on plain tensors: ``obs [*B, N, O]``, ``h [*B, N, H]`` -> ``(action [*B, N, A], h')``."""
        lead = obs.shape[:-2]
        init = None if is_init is None else is_init.reshape(*lead, 1, 1)
        a, h_next = self.forward_sequence(obs.unsqueeze(-3), init, h)
        return a.squeeze(-3), h_next

    # ------------------------------------------------------------------ TensorDict edge
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.obs_key)
        is_init = tensordict.get("is_init", None)
        if self.recurrent_mode:
            if tensordict.batch_dims < 1:
                raise ValueError("GRUActor in recurrent mode needs a [*B, T] TensorDict (time last)")
            action, _ = self.forward_sequence(obs, is_init)
        else:
            h = tensordict.get(self.hidden_key, None)
            if h is None:
                self._check_episode_start(is_init)
            action, h = self.forward_step(obs, h, is_init)
            tensordict.set(("next", *self.hidden_key), h)
        tensordict.set(self.action_key, action)
        return tensordict

    def _check_episode_start(self, is_init: torch.Tensor | None) -> None:
        """Step mode without a hidden state: only an episode's first step (``is_init`` all True) starts from zero."""
        if is_init is not None and bool(is_init.all()):
            return
        key = self.hidden_key[0] if len(self.hidden_key) == 1 else self.hidden_key
        if is_init is None:
            why = 'the TensorDict has no "is_init" (TorchRL InitTracker) to say it is an episode start'
        else:
            n_rows = is_init.reshape(-1).numel()
            n_false = int((~is_init.bool()).sum())
            why = f'"is_init" is False for {n_false} of {n_rows} row(s) (not an episode start)'
        next_key = ("next", *self.hidden_key)
        raise RuntimeError(
            f"GRUActor (step mode) got no hidden state {key!r} and {why}: starting from a zero hidden "
            "state here would silently restart the GRU at every step. In an env rollout carry the hidden "
            "state with env.append_transform(actor.make_tensordict_primer()); otherwise pass the hidden "
            f"state {key!r} (the previous step's {next_key!r}), set \"is_init\" True on an episode's "
            "first step, or unroll [*B, T] windows in window mode (torchrl.modules.set_recurrent_mode(True))."
        )

    def make_tensordict_primer(self):
        """A ``TensorDictPrimer`` declaring ``("agent", "rhs")`` ``[N, H]`` (zeros at every reset)."""
        from torchrl.envs import TensorDictPrimer

        c = self.config
        return TensorDictPrimer(
            {self.hidden_key: Unbounded(shape=(c.n_agents, c.hidden_size))}, reset_key="_reset", expand_specs=True
        )


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
