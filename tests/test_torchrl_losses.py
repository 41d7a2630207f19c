"""TorchRL's own offline losses on the multi-agent layout ([B, T], group "agent", state-based critics).

Passthrough: ``TD3BCLoss`` and ``IQLLoss`` build the critic input from ``tensordict.select(*actor.in_keys)``
(and ``step_mdp(...).select(*actor.in_keys)`` for targets), which drops critic-only keys such as ``"state"``.
We wrap the actor in :class:`torchrl_coda.objectives.PassThrough`, which declares ``"state"`` as an extra
(unused) ``in_key``; :class:`GRUActor` also accepts ``passthrough_keys=("state",)`` directly.
"""

import torch
from helpers import mamujoco_batch, tanh_normal_actor
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import IQLLoss, SoftUpdate, TD3BCLoss

from torchrl_coda.modules import (
    CentralisedCritic,
    CentralisedCriticConfig,
    CentralisedStateValue,
    GRUActor,
    GRUActorConfig,
)
from torchrl_coda.objectives import PassThrough

B, T, S, N, O, A = 8, 20, 17, 2, 12, 3


KEYS = dict(
    action=("agent", "action"),
    state_action_value=("agent", "state_action_value"),
    reward=("agent", "reward"),
    done=("agent", "done"),
    terminated=("agent", "terminated"),
)


def run(loss, data, loss_keys, steps=15):
    opt = torch.optim.Adam(loss.parameters(), 3e-4)
    updater = SoftUpdate(loss, tau=0.005)
    first = last = None
    for _ in range(steps):
        with set_recurrent_mode(True):  # GRUActor unrolls [B, T] windows (TorchRL's recurrent contract)
            out = loss(data.clone())
        total = sum(out[k] for k in loss_keys)
        opt.zero_grad()
        total.backward()
        opt.step()
        updater.step()
        first = out if first is None else first
        last = out
    return first, last


def test_td3bc_multi_agent():
    torch.manual_seed(0)
    actor = GRUActor(GRUActorConfig(N, O, A), passthrough_keys=("state",))
    critic = CentralisedCritic(CentralisedCriticConfig(S, N, A))
    loss = TD3BCLoss(actor, critic, bounds=(-1.0, 1.0), loss_function="l2")
    loss.set_keys(**KEYS)
    loss.make_value_estimator(gamma=0.99)
    first, last = run(loss, mamujoco_batch(), ["loss_actor", "loss_qvalue"])
    assert last["loss_qvalue"] < first["loss_qvalue"]
    assert torch.isfinite(last["loss_actor"])


def test_iql_multi_agent_tanh_normal():
    torch.manual_seed(0)
    actor = tanh_normal_actor(N, O, A)
    critic = CentralisedCritic(CentralisedCriticConfig(S, N, A))
    value = CentralisedStateValue(S, N)
    loss = IQLLoss(PassThrough(actor, ["state"]), critic, value, loss_function="l2")
    loss.set_keys(value=("agent", "state_value"), **KEYS)
    loss.make_value_estimator(gamma=0.99)
    data = mamujoco_batch()
    data["agent", "action"] = data["agent", "action"].clamp(-0.999, 0.999)  # inside TanhNormal's support
    first, last = run(loss, data, ["loss_actor", "loss_qvalue", "loss_value"])
    assert last["loss_qvalue"] < first["loss_qvalue"]
    assert all(torch.isfinite(last[k]) for k in ["loss_actor", "loss_qvalue", "loss_value"])
