"""BRUD MADDPG on top of TorchRL's ``DDPGLoss`` (DESIGN §6; paper eq. brud / brud_poly_update_x).

The stock ``DDPGLoss`` actor loss substitutes *all* agents' actions from the policy, ``-Q(s, μ(o))``: a
*joint* update. Offline BRUD MADDPG updates agent *i* against teammates' actions **from the batch**:

    L_actor = Σ_i mean_B[ -Q(s, (μ_i(o_i), a_{-i}^D)) ]

implemented by expanding the batch over agents (copy *i* holds the spliced joint action with only agent
*i*'s entry from the policy), so agent *i*'s parameters receive gradient only from copy *i*. The sum over
copies makes each agent's gradient its own MADDPG gradient, independent of N (for the polynomial games:
``∇_θx L = -mean_B ∂R/∂a_x(θx, a_y^D)``). Critic outputs per agent ``[*, N, 1]`` are averaged inside a copy.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import DDPGLoss

from torchrl_coda.data.keys import GROUP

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


class MADDPGLoss(DDPGLoss):
    """MADDPG actor/critic losses with a BRUD (``update="brud"``) or joint (``update="joint"``) actor update.

    Subclass of :class:`torchrl.objectives.DDPGLoss`: same ``_AcceptedKeys``/``set_keys``, value estimators
    and ``loss_value``; only ``loss_actor`` changes in BRUD mode. Defaults are the multi-agent keys of
    :mod:`torchrl_coda.data.keys` (``("agent", "action"|"reward"|"done"|"terminated"|"state_action_value")``).

    Known-reward critics (polynomial games): when ``value_network`` has no trainable parameters (or
    ``learn_value=False``) there is no value loss — ``forward`` returns ``loss_actor`` only, and
    ``loss_value`` returns a zero tensor with empty metadata.

    Args:
        actor_network: deterministic actor writing ``("agent", "action")`` ``[*B, N, A]``.
        value_network: critic writing ``("agent", "state_action_value")`` ``[*B, N, 1]`` (or ``[*B, 1]``).
        update: ``"brud"`` (default, offline MADDPG) or ``"joint"`` (stock ``DDPGLoss``).
        learn_value: train the critic; ``None``: iff it has trainable parameters.
        group: agent group of the default keys.
        **kwargs: forwarded to ``DDPGLoss`` (``loss_function``, ``delay_actor``, ``delay_value``, ...).
    """

    @dataclass
    class _AcceptedKeys(DDPGLoss._AcceptedKeys):
        """DDPGLoss keys plus ``action`` (the dataset joint action used by the BRUD splice)."""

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
        value_network: TensorDictModule,
        *,
        update: str = "brud",
        learn_value: bool | None = None,
        **kwargs,
    ) -> None:
        if update not in UPDATES:
            raise ValueError(f"update must be one of {UPDATES}, got {update!r}")
        if learn_value is None:
            learn_value = any(p.requires_grad for p in value_network.parameters())
        kwargs.setdefault("delay_value", learn_value)
        super().__init__(actor_network, value_network, **kwargs)
        self.update = update
        self.learn_value = learn_value
        if not learn_value:
            self.out_keys = ["loss_actor"]

    def _set_in_keys(self):
        super()._set_in_keys()
        self._in_keys = sorted({*self._in_keys, self.tensor_keys.action}, key=str)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Actor (and, if learnt, value) losses; see :class:`torchrl.objectives.DDPGLoss`."""
        metadata = {}
        out = {}
        if self.learn_value:
            out["loss_value"], metadata = self.loss_value(tensordict)
        out["loss_actor"], meta_actor = self.loss_actor(tensordict)
        metadata.update(meta_actor)
        return TensorDict({**out, **metadata}, batch_size=[])

    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        if not self.learn_value:
            return torch.zeros((), device=tensordict.device), {}
        return super().loss_value(tensordict)

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``Σ_i mean[-Q(s, (μ_i(o_i), a_{-i}^D))]`` (BRUD) or ``mean[-Q(s, μ(o))]`` (joint)."""
        if self.update == "joint":
            return super().loss_actor(tensordict)
        weights = self._maybe_get_priority_weight(tensordict)
        akey = self.tensor_keys.action
        td = tensordict.select(*self.actor_in_keys, *self.value_exclusive_keys, akey, strict=False).detach()
        data_action = td.get(akey)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            td = self.actor_network(td)
        spliced = brud_splice(td.get(akey), data_action)
        n = spliced.shape[0]
        td_copies = td.expand(n, *td.batch_size).clone(False)
        td_copies.set(akey, spliced)
        with self._cached_detached_value_params.to_module(self.value_network, preserve_module_state=False):
            td_copies = self.value_network(td_copies)
        q = td_copies.get(self.tensor_keys.state_action_value)
        loss = -reduce_copies(q, td.batch_dims)
        loss = self._reduce_loss(loss, tensordict=tensordict, weights=weights)
        self._clear_weakrefs(
            tensordict, loss, "value_network_params", "target_value_network_params",
            "target_actor_network_params", "actor_network_params",
        )
        return loss, {}
