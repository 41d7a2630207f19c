"""MADDPG+BC in the TD3+BC form (DESIGN §6; paper Table "MaMuJoCo experiments: MADDPG + BC").

Built on TorchRL's :class:`~torchrl.objectives.TD3BCLoss` (twin critics with ``vmap``, clipped double-Q
targets ``r + γ (1 - terminated) min_k Q'_k(s', μ'(o'))``, TD0 value estimator). Differences:

- **BRUD actor update** (``update="brud"``, default): per agent *i* the TD3+BC loss
  ``L_i = -λ_i Q_1(s, (μ_i(o_i), a_{-i}^D)) + mean_d (μ_i(o_i) - a_i^D)²`` with ``λ_i = α / mean_B|Q_1|``
  of agent *i*'s own spliced copy (detached), so agent *i*'s loss depends on no teammate's policy;
  ``L = Σ_i mean_B L_i``. ``update="joint"`` keeps TD3BCLoss's own
  actor loss (all actions from the policy).
- **Critic-only inputs**: ``TD3BCLoss`` selects ``actor.in_keys`` before calling the critic, which drops
  e.g. ``"state"`` (and ``("next", "state")`` for the target). The actor is wrapped in
  :class:`PassThrough`, which declares the critic-only keys as extra ``in_keys`` (ignored by the actor).
- No target-policy smoothing by default (``policy_noise=0``: MADDPG, not TD3), and an ``l2`` critic loss.
- Multi-agent keys by default (``("agent", ...)``); only ``terminated`` stops bootstrapping, so time-limit
  truncations bootstrap.

Sequences ``[B, T]`` work as they are: the actor sees ``[B, T, N, O]``; the target actor sees the window of
next observations ``[B, T, N, O]`` from a zero hidden state at its first step (an approximation of the true
next-step hidden state for recurrent actors).

Target networks: update them outside the loss with ``torchrl.objectives.SoftUpdate(loss, tau=0.005)``
(:func:`make_target_updater`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import SoftUpdate, TD3BCLoss

from torchrl_coda.data.keys import GROUP
from torchrl_coda.objectives.maddpg import UPDATES, brud_splice, reduce_copies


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
