"""Offline losses under CODA augmentation: batches from a replay buffer with ``CODATransform`` appended.

MaMuJoCo-shaped data (state 17, 2 agents, obs 12, act 3), a tiny H = 6 diffusion model (50 steps).
MADDPG+BC trains a GRU actor on windows of L = 5 (<= H - 1); TorchRL's TD3BCLoss and IQLLoss train
MLP actors on flat transitions. Each: critic loss finite and decreasing on a fixed augmented batch,
then a few updates on fresh augmented batches stay finite.
"""

import torch
from helpers import tanh_normal_actor
from tensordict.nn import TensorDictModule
from tiny_models import mamujoco_model
from torch import nn
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.modules import MultiAgentMLP
from torchrl.objectives import IQLLoss, SoftUpdate, TD3BCLoss

from torchrl_coda import CODATransform
from torchrl_coda.modules import (
    CentralisedCritic,
    CentralisedCriticConfig,
    CentralisedStateValue,
    GRUActor,
    GRUActorConfig,
    TwinCritic,
    TwinCriticConfig,
)
from torchrl_coda.objectives import MADDPGBCLoss, PassThrough, make_target_updater

S, N, O, A = 17, 2, 12, 3
L = 5
KEYS = dict(
    action=("agent", "action"),
    state_action_value=("agent", "state_action_value"),
    reward=("agent", "reward"),
    done=("agent", "done"),
    terminated=("agent", "terminated"),
)


def augmented_buffer(policy, windows: bool, batch=32):
    model, data = mamujoco_model(6)
    data = data.clone()
    if windows:
        data.set("episode", data["episode"].squeeze(-1))
        sampler = SliceSampler(slice_len=L, traj_key="episode", strict_length=True, output_layout="batch_time")
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]), sampler=sampler, batch_size=batch * L)
    else:
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]), batch_size=batch)
    rb.extend(data)
    # --- CODA: the drop-in line ---
    rb.append_transform(CODATransform(model, policy, ratio=0.5, refresh_every=4, num_trajectories=64,
                                      guidance_scale=0.5, generator=torch.Generator().manual_seed(0)))
    return rb


def check_synthetic(batch, expected_rows):
    assert "synthetic" in batch.keys()
    flag = batch["synthetic"].reshape(batch.shape[0], -1).any(-1)
    assert int(flag.sum()) == expected_rows


def train(loss, params_groups, rb, loss_keys, clamp=None, steps=25):
    """Critic (and all) updates on one fixed augmented batch, then a few on fresh batches."""
    opts = [torch.optim.Adam(p, 3e-4) for p in params_groups]
    updater = SoftUpdate(loss, tau=0.005)
    fixed = rb.sample()
    check_synthetic(fixed, fixed.shape[0] // 2)
    if clamp is not None:
        fixed = clamp(fixed)
    q = []
    for _ in range(steps):
        out = loss(fixed.clone())
        q.append(out["loss_qvalue"].item())
        total = sum(out[k] for k in loss_keys)
        for o in opts:
            o.zero_grad()
        total.backward()
        for o in opts:
            o.step()
        updater.step()
    assert all(torch.isfinite(torch.tensor(q)))
    assert q[-1] < q[0], q
    for _ in range(5):  # fresh batches, pool refreshed every 4 samples for the updated policy
        batch = rb.sample()
        if clamp is not None:
            batch = clamp(batch)
        out = loss(batch)
        assert all(torch.isfinite(out[k]) for k in loss_keys)
    return q


def test_maddpg_bc_gru_on_augmented_windows():
    torch.manual_seed(0)
    actor = GRUActor(GRUActorConfig(N, O, A))
    critic = TwinCritic(TwinCriticConfig(S, N, A))
    loss = MADDPGBCLoss(actor, critic)
    rb = augmented_buffer(actor, windows=True)
    batch = rb.sample()
    assert batch.shape == (32, L)
    critic_params = list(loss.qvalue_network_params.values(True, True))
    train(loss, [critic_params, list(actor.parameters())], rb, ["loss_qvalue", "loss_actor"])
    assert make_target_updater(loss) is not None


def test_td3bc_on_augmented_transitions():
    torch.manual_seed(0)
    net = nn.Sequential(MultiAgentMLP(O, A, n_agents=N, centralised=False, share_params=False, depth=2, num_cells=64),
                        nn.Tanh())
    actor = TensorDictModule(net, in_keys=[("agent", "observation")], out_keys=[("agent", "action")])
    critic = CentralisedCritic(CentralisedCriticConfig(S, N, A))
    loss = TD3BCLoss(PassThrough(actor, ["state"]), critic, bounds=(-1.0, 1.0), loss_function="l2")
    loss.set_keys(**KEYS)
    loss.make_value_estimator(gamma=0.99)
    rb = augmented_buffer(actor, windows=False)
    assert rb.sample().shape == (32,)
    train(loss, [list(loss.parameters())], rb, ["loss_actor", "loss_qvalue"])


def test_iql_tanh_normal_on_augmented_transitions():
    torch.manual_seed(0)
    actor = tanh_normal_actor(N, O, A)
    critic = CentralisedCritic(CentralisedCriticConfig(S, N, A))
    value = CentralisedStateValue(S, N)
    loss = IQLLoss(PassThrough(actor, ["state"]), critic, value, loss_function="l2")
    loss.set_keys(value=("agent", "state_value"), **KEYS)
    loss.make_value_estimator(gamma=0.99)
    rb = augmented_buffer(actor, windows=False)  # guidance uses the TanhNormal log-prob

    def inside_support(td):  # synthetic actions may sit on the bounds, TanhNormal's support is open
        td["agent", "action"] = td["agent", "action"].clamp(-0.999, 0.999)
        return td

    train(loss, [list(loss.parameters())], rb, ["loss_actor", "loss_qvalue", "loss_value"], clamp=inside_support)

