"""MADDPG+BC on recurrent windows, as OG-MARL writes it (DESIGN §6; paper Table "MADDPG + BC").

The paper's MaMuJoCo learner follows OG-MARL (``baselines/torch_systems/offline/iddpg_bc.py`` with
``maddpg_cql.py``'s joint-action critic). On a window of ``T`` consecutive steps ``[B, T]``:

**Critic.** Twin centralised critics ``Q_k(s, a)`` on the dataset joint action; the *target* actor is
unrolled over the **same** window (zero initial hidden state, reset where an episode ends inside it),
and the Bellman target of step ``t`` bootstraps from step ``t + 1`` of the window::

    y_t = r_t + γ (1 - terminated_t) min_k Q'_k(s_{t+1}, μ'(o_{≤t+1})),     t = 0 .. T-2
    L_Q = mean_{t valid} mean_k (Q_k(s_t, a_t^D) - y_t)²

so a window of 20 steps gives 19 targets. A step whose episode was *truncated* (time limit) inside the
window has no successor in it and is left out; a terminated step does not bootstrap.

**Actor (BRUD).** Agent ``i``'s action from the current policy, teammates' actions **from the batch**
(detached), on ``min(Q_1, Q_2)`` with critic parameters detached, in the TD3+BC form::

    Q^π_{i,t} = min_k Q_k(s_t, (μ_i(o^i_{≤t}), a^D_{-i,t}))
    L_π = -mean_i (α / mean_t|Q^π_i|) mean_t Q^π_{i,t} + mean (μ - a^D)² + 1e-3 mean μ²

(OG-MARL normalises by one ``mean|Q^π|`` over all agents; one ``λ_i`` per agent keeps agent ``i``'s
loss independent of its teammates' policies, as BRUD requires.)

``update="joint"`` substitutes all agents' actions from the policy (TorchRL's stock DDPG/TD3+BC
update, kept for comparison). One pass computes both losses (TorchRL's ``LossModule`` contract: sum
them, one backward); OG-MARL instead updates the critic first and recomputes the actor term with the
new critic, an ordering difference we do not reproduce. Nothing computed is thrown away: the target
critics see only steps ``1..T-1``, the online critics on data only steps ``0..T-2``.

**Flat transitions** ``[B]`` (feed-forward actors, ``CODATransform`` on transitions) are treated as
windows of two steps ``(o_t, o_{t+1})`` from the ``("next", ...)`` keys, with the actor term on step 0;
rows with ``"next_missing"`` (an episode end whose successor the vault does not store) are left out.

**Masked steps.** A window batch with TorchRL's validity mask ``("collector", "mask")`` (False on
padding, and on the synthetic steps after a terminal that ``CODATransform`` cuts) leaves the masked
steps out of both terms: no Bellman target for them (nor bootstrapping into them), no actor term.

Target networks: ``convert_to_functional(..., create_target_params=True)``; update them with
``torchrl.objectives.SoftUpdate(loss, tau=0.005)`` (:func:`make_target_updater`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import LossModule, SoftUpdate

from torchrl_coda.data.keys import GROUP, STATE
from torchrl_coda.data.vault import NEXT_MISSING

LOSS_MASK = ("collector", "mask")
from torchrl_coda.objectives.maddpg import UPDATES, brud_splice

__all__ = ["MADDPGBCConfig", "MADDPGBCLoss", "BCLoss", "make_target_updater"]


@dataclass(frozen=True)
class MADDPGBCConfig:
    """MADDPG+BC hyper-parameters (paper Table "MADDPG + BC", OG-MARL's defaults).

    Args:
        alpha: TD3+BC coefficient α of the policy term (2.5).
        gamma: discount γ (0.99).
        tau: target update rate τ for :func:`make_target_updater` (0.005).
        action_l2: weight of ``mean μ²`` in the actor loss (1e-3).
        update: ``"brud"`` (teammates from the batch) or ``"joint"`` (all agents from the policy).
    """

    alpha: float = 2.5
    gamma: float = 0.99
    tau: float = 0.005
    action_l2: float = 1e-3
    update: str = "brud"

    def __post_init__(self):
        if self.update not in UPDATES:
            raise ValueError(f"MADDPGBCConfig.update must be one of {UPDATES}, got {self.update!r}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"MADDPGBCConfig.gamma must be in [0, 1], got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"MADDPGBCConfig.tau must be in (0, 1], got {self.tau}")


@dataclass
class _Window:
    """The tensors of one batch as windows ``[B, T]`` (a flat batch becomes ``T = 2``)."""

    state: torch.Tensor  # [B, T, S]
    obs: torch.Tensor  # [B, T, N, O]
    action: torch.Tensor  # [B, T', N, A]   (T' = T, or 1 for flat batches)
    reward: torch.Tensor  # [B, T-1]
    terminated: torch.Tensor  # [B, T-1] bool
    valid: torch.Tensor  # [B, T-1] bool: step t has a Bellman target
    reset: torch.Tensor  # [B, T] bool: hidden state zeroed before step t
    step_mask: torch.Tensor | None = None  # [B, T] bool: steps in the actor term (None: all)


def _as_window(td: TensorDictBase, keys) -> _Window:
    def get(key):
        value = td.get(key, None)
        if value is None:
            raise KeyError(f"MADDPG+BC needs {key!r} in the batch (keys: {sorted(map(str, td.keys(True, True)))})")
        return value

    team = lambda r: r.reshape(*r.shape[: td.batch_dims], -1).mean(-1)  # [*B, N, 1] -> [*B]
    flag = lambda f: f.reshape(*f.shape[: td.batch_dims], -1).any(-1)
    if td.batch_dims == 2:
        term = flag(get(keys.terminated))
        done = flag(get(keys.done)) | term  # a terminal ends the episode even where "done" was not set
        reset = torch.zeros_like(done)
        reset[:, 1:] = done[:, :-1]  # a new episode starts after a done inside the window
        is_init = td.get(keys.is_init, None)
        if is_init is not None:
            reset = reset | is_init.reshape(reset.shape).bool()
        valid = ~(done & ~term)[:, :-1]  # a truncated step's successor is another episode
        step_mask = None
        loss_mask = td.get(LOSS_MASK, None)  # TorchRL's validity mask (e.g. steps cut after a synthetic terminal)
        if loss_mask is not None:
            m = loss_mask.reshape(done.shape).bool()
            if not bool(m.all()):
                valid = valid & m[:, :-1] & (m[:, 1:] | term[:, :-1])
                step_mask = m
        return _Window(get(keys.state), get(keys.observation), get(keys.action), team(get(keys.reward))[:, :-1],
                       term[:, :-1], valid, reset, step_mask)
    if td.batch_dims == 1:
        nxt = lambda k: ("next", *((k,) if isinstance(k, str) else k))
        state = torch.stack([get(keys.state), get(nxt(keys.state))], 1)
        obs = torch.stack([get(keys.observation), get(nxt(keys.observation))], 1)
        term = flag(get(keys.terminated)).unsqueeze(1)
        missing = td.get(NEXT_MISSING, None)
        valid = torch.ones_like(term) if missing is None else ~missing.reshape(term.shape).bool() | term
        reset = torch.zeros(term.shape[0], 2, dtype=torch.bool, device=term.device)
        return _Window(state, obs, get(keys.action).unsqueeze(1), team(get(keys.reward)).unsqueeze(1), term, valid,
                       reset)
    raise ValueError(f"MADDPG+BC expects batches [B, T] (windows) or [B] (transitions), got {list(td.batch_size)}")


class _SequenceActor:
    """Calls an actor on window tensors: ``forward_sequence`` when it has one, else as a TensorDict module."""

    def __init__(self, actor: TensorDictModuleBase, keys):
        self.actor, self.keys = actor, keys

    def __call__(self, obs: torch.Tensor, reset: torch.Tensor) -> torch.Tensor:
        if hasattr(self.actor, "forward_sequence"):
            return self.actor.forward_sequence(obs, reset.unsqueeze(-1))[0]
        td = TensorDict({self.keys.observation: obs, self.keys.is_init: reset.unsqueeze(-1)}, obs.shape[:2])
        with set_recurrent_mode(True):
            return self.actor(td).get(self.keys.action)


class MADDPGBCLoss(LossModule):
    """BRUD MADDPG+BC on windows (see the module docstring for the equations).

    ``forward(batch)`` returns ``loss_actor``, ``loss_qvalue`` and detached metadata: ``q_data`` (mean
    ``Q_1`` on dataset actions, over valid steps), ``q_policy`` (mean ``min_k Q_k`` at the actor's
    actions, BRUD-spliced), ``q_data_rows`` ``[B]`` (per-window mean of ``Q_1`` on dataset actions, e.g.
    to compare real and synthetic rows), ``lmbd`` (mean of the ``λ_i = α / mean|Q^π_i|``), ``bc_loss``, ``target_value``
    (mean ``y``) and ``valid_fraction``.

    Args:
        actor_network: the actor; :class:`~torchrl_coda.modules.GRUActor` (its ``forward_sequence``
            is used), or any module writing ``("agent", "action")`` from windows under
            ``torchrl.modules.set_recurrent_mode(True)``.
        qvalue_network: a :class:`~torchrl_coda.modules.TwinCritic` (anything with
            ``q(state [*B, S], joint_action [*B, N, A]) -> [K, *B]``).
        config: :class:`MADDPGBCConfig`.
    """

    @dataclass
    class _AcceptedKeys:
        """Batch keys (DESIGN §3 layout); change them with ``set_keys``.

        Attributes:
            state: global state ``[*B, S]``.
            observation: per-agent observation ``[*B, N, O]``.
            action: dataset joint action ``[*B, N, A]``.
            reward: ``("next", "agent", "reward")`` ``[*B, N, 1]`` (team reward).
            done: ``("next", "done")`` ``[*B, 1]`` (episode ends; resets the hidden state).
            terminated: ``("next", "terminated")`` ``[*B, 1]`` (no bootstrap).
            is_init: optional reset flags ``[*B, 1]``.
        """

        state: NestedKey = STATE
        observation: NestedKey = (GROUP, "observation")
        action: NestedKey = (GROUP, "action")
        reward: NestedKey = ("next", GROUP, "reward")
        done: NestedKey = ("next", "done")
        terminated: NestedKey = ("next", "terminated")
        is_init: NestedKey = "is_init"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_actor", "loss_qvalue"]
    actor_network: TensorDictModuleBase
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    qvalue_network: TensorDictModuleBase
    qvalue_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.state, k.observation, k.action, k.reward, k.done, k.terminated]

    def __init__(self, actor_network: TensorDictModuleBase, qvalue_network, config: MADDPGBCConfig = MADDPGBCConfig()):
        super().__init__()
        if not hasattr(qvalue_network, "q"):
            raise TypeError("MADDPGBCLoss needs a critic with q(state, joint_action) -> [K, *B] (e.g. TwinCritic)")
        self.config = config
        self.convert_to_functional(actor_network, "actor_network", create_target_params=True)
        self.convert_to_functional(qvalue_network, "qvalue_network", create_target_params=True)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _actor(self, params, obs, reset):
        with params.to_module(self.actor_network):
            return _SequenceActor(self.actor_network, self.tensor_keys)(obs, reset)

    def _q(self, params, state, action):
        with params.to_module(self.qvalue_network):
            return self.qvalue_network.q(state, action)

    @torch.no_grad()
    def _targets(self, w: _Window) -> torch.Tensor:
        a_next = self._actor(self.target_actor_network_params, w.obs, w.reset)[:, 1:]
        q_next = self._q(self.target_qvalue_network_params, w.state[:, 1:], a_next).amin(0)  # [B, T-1]
        return w.reward + self.config.gamma * (~w.terminated).to(q_next.dtype) * q_next

    def bellman_targets(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(y [B, T-1], valid [B, T-1])``: the targets of steps ``0..T-2`` and which of them are used.

        For a flat batch ``[B]`` both are ``[B, 1]``.
        """
        w = _as_window(tensordict, self.tensor_keys)
        return self._targets(w), w.valid

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Both losses and the metadata for one batch ``[B, T]`` or ``[B]``."""
        w = _as_window(tensordict, self.tensor_keys)
        cfg = self.config
        # ---- critic: targets from step t + 1 of the same window
        y = self._targets(w)
        q_data = self._q(self.qvalue_network_params, w.state[:, : y.shape[1]], w.action[:, : y.shape[1]])  # [K, B, T-1]
        valid = w.valid.to(q_data.dtype)
        n_valid = valid.sum().clamp_min(1.0)
        loss_q = ((q_data - y).pow(2).mean(0) * valid).sum() / n_valid
        # ---- actor: BRUD splice on min(Q_1, Q_2), TD3+BC weighting, BC and action penalty
        steps = w.action.shape[1]
        mu = self._actor(self.actor_network_params, w.obs, w.reset)[:, :steps]  # [B, T', N, A]
        data_action = w.action.detach()
        critic = self.qvalue_network_params.detach()
        if cfg.update == "brud":
            spliced = brud_splice(mu, data_action)  # [N, B, T', N, A]
            state = w.state[:, :steps].expand(spliced.shape[0], *w.state[:, :steps].shape)
            q_pi = self._q(critic, state, spliced).amin(0)  # [N, B, T']
        else:
            q_pi = self._q(critic, w.state[:, :steps], mu).amin(0)  # [B, T']
        # λ = α / mean|Q|, detached; under BRUD one λ_i per agent copy, so that agent i's loss depends on
        # no teammate's policy (OG-MARL's single λ over all copies would couple them through its scale)
        q_flat = q_pi.flatten(1) if cfg.update == "brud" else q_pi.reshape(1, -1)
        if w.step_mask is None:
            lmbd = cfg.alpha / q_flat.abs().mean(1).detach().clamp_min(1e-8)  # [N] or [1]
            bc = (mu - data_action).pow(2).mean()
            loss_actor = -(lmbd * q_flat.mean(1)).mean() + bc + cfg.action_l2 * mu.pow(2).mean()
        else:  # masked means over the kept steps
            m = w.step_mask[:, :steps].to(mu.dtype)  # [B, T']
            mq, n_m = m.reshape(1, -1), m.sum().clamp_min(1.0)
            per_step = lambda x: x.flatten(2).mean(-1)  # [B, T', N, A] -> [B, T']
            lmbd = cfg.alpha / ((q_flat.abs() * mq).sum(1) / n_m).detach().clamp_min(1e-8)
            bc = (per_step((mu - data_action).pow(2)) * m).sum() / n_m
            loss_actor = (-(lmbd * (q_flat * mq).sum(1) / n_m).mean() + bc
                          + cfg.action_l2 * (per_step(mu.pow(2)) * m).sum() / n_m)
        q1 = q_data[0].detach()
        return TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_qvalue": loss_q,
                "q_data": (q1 * valid).sum() / n_valid,
                "q_policy": q_pi.detach().mean(),
                "q_data_rows": q1.mean(-1),
                "lmbd": lmbd.detach().mean(),
                "bc_loss": bc.detach(),
                "target_value": (y * valid).sum() / n_valid,
                "valid_fraction": valid.mean(),
            },
            batch_size=[],
        )


class BCLoss(LossModule):
    """Behaviour cloning alone: ``mean (μ(o) - a^D)²`` on windows or transitions (the BC-only arm).

    The same actor and data handling as :class:`MADDPGBCLoss` (resets at episode ends inside a window),
    without critics. Returns ``loss_actor`` (= ``bc_loss``).

    Args:
        actor_network: as for :class:`MADDPGBCLoss`.
    """

    _AcceptedKeys = MADDPGBCLoss._AcceptedKeys
    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_actor"]
    actor_network: TensorDictModuleBase
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.observation, self.tensor_keys.action, self.tensor_keys.done]

    def __init__(self, actor_network: TensorDictModuleBase):
        super().__init__()
        self.convert_to_functional(actor_network, "actor_network")

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if tensordict.batch_dims == 2:
            keys = self.tensor_keys
            done = tensordict.get(keys.done).reshape(*tensordict.batch_size, -1).any(-1)
            reset = torch.zeros_like(done)
            reset[:, 1:] = done[:, :-1]
            obs, action = tensordict.get(keys.observation), tensordict.get(keys.action)
        elif tensordict.batch_dims == 1:
            obs = tensordict.get(self.tensor_keys.observation).unsqueeze(1)
            action = tensordict.get(self.tensor_keys.action).unsqueeze(1)
            reset = torch.zeros(obs.shape[:2], dtype=torch.bool, device=obs.device)
        else:
            raise ValueError(f"BCLoss expects batches [B, T] or [B], got {list(tensordict.batch_size)}")
        with self.actor_network_params.to_module(self.actor_network):
            mu = _SequenceActor(self.actor_network, self.tensor_keys)(obs, reset)
        bc = (mu - action.detach()).pow(2).mean()
        return TensorDict({"loss_actor": bc, "bc_loss": bc.detach()}, batch_size=[])


def make_target_updater(loss: MADDPGBCLoss, tau: float | None = None) -> SoftUpdate:
    """``SoftUpdate(loss, tau)`` for the target actor and critics (τ defaults to ``loss.config.tau``)."""
    return SoftUpdate(loss, tau=loss.config.tau if tau is None else tau)
