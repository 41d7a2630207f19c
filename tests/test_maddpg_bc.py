import pytest
import torch
from helpers import mamujoco_batch

from torchrl_coda.modules import (
    CentralisedCritic,
    CentralisedCriticConfig,
    GRUActor,
    GRUActorConfig,
)
from torchrl_coda.objectives import MADDPGBCConfig, MADDPGBCLoss, make_target_updater

B, T, S, N, O, A = 8, 20, 17, 2, 12, 3


def make(update="brud", seed=0):
    torch.manual_seed(seed)
    actor = GRUActor(GRUActorConfig(N, O, A))
    critic = CentralisedCritic(CentralisedCriticConfig(S, N, A))
    return actor, critic, MADDPGBCLoss(actor, critic, MADDPGBCConfig(update=update))


def critic_params(loss):
    return list(loss.qvalue_network_params.values(True, True))


@pytest.mark.parametrize("update", ["brud", "joint"])
def test_losses_decrease_on_fixed_batch(update):
    actor, _, loss = make(update)
    data = mamujoco_batch()
    opt_c = torch.optim.Adam(critic_params(loss), 3e-4)
    opt_a = torch.optim.Adam(actor.parameters(), 3e-4)
    updater = make_target_updater(loss)
    q_losses, a_losses = [], []
    for _ in range(25):
        out = loss(data.clone())
        q_losses.append(out["loss_qvalue"].item())
        opt_c.zero_grad()
        out["loss_qvalue"].backward()
        opt_c.step()
        updater.step()
    for _ in range(25):  # actor against the (now fixed) critics
        out = loss(data.clone())
        a_losses.append(out["loss_actor"].item())
        opt_a.zero_grad()
        out["loss_actor"].backward()
        opt_a.step()
    assert q_losses[-1] < 0.9 * q_losses[0]
    assert a_losses[-1] < a_losses[0]
    assert all(torch.isfinite(torch.tensor(q_losses + a_losses)))


@pytest.mark.parametrize("update", ["brud", "joint"])
def test_gradient_isolation(update):
    actor, _, loss = make(update)
    data = mamujoco_batch()
    out = loss(data)
    out["loss_actor"].backward(retain_graph=True)
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in critic_params(loss))
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    actor.zero_grad(set_to_none=True)
    out["loss_qvalue"].backward()
    assert all(p.grad is None for p in actor.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in critic_params(loss))


def test_brud_actor_gradient_only_through_own_copy():
    # per-agent params: agent 0's parameters only see Q(s, (μ_0, a_1^D)), so changing agent 1's
    # *policy* (not its data action) leaves agent 0's gradient unchanged
    actor, _, loss = make("brud")
    data = mamujoco_batch()

    def grad0():
        actor.zero_grad(set_to_none=True)
        loss(data.clone())["loss_actor"].backward()
        return actor.fc_in.weight.grad[0].clone()

    g_before = grad0()
    with torch.no_grad():
        actor.fc_out.bias[1].add_(0.3)
    torch.testing.assert_close(grad0(), g_before)


def test_truncation_bootstraps_termination_does_not():
    _, _, loss = make()
    gamma = loss.config.gamma
    for terminated, truncated in [(False, True), (True, False)]:
        data = mamujoco_batch(terminated=terminated, truncated=truncated)
        out = loss(data.clone())
        r = data["next", "agent", "reward"].squeeze(-1)
        expected = r + (0.0 if terminated else gamma) * out["next_state_value"]
        torch.testing.assert_close(out["target_value"], expected)


def test_in_keys_include_critic_only_state():
    _, _, loss = make()
    assert "state" in loss.actor_network.in_keys  # the passthrough keeps critic-only inputs
    assert loss.tensor_keys.reward == ("agent", "reward")
