import pytest
import torch
from helpers import mamujoco_batch
from torchrl.objectives import SoftUpdate

from torchrl_coda.modules import GRUActor, GRUActorConfig, TwinCritic, TwinCriticConfig
from torchrl_coda.objectives import BCLoss, MADDPGBCConfig, MADDPGBCLoss, brud_splice, make_target_updater

B, T, S, N, O, A = 8, 20, 17, 2, 12, 3


def make(update="brud", seed=0, share_params=True):
    torch.manual_seed(seed)
    actor = GRUActor(GRUActorConfig(N, O, A, share_params=share_params))
    critic = TwinCritic(TwinCriticConfig(S, N, A))
    return actor, critic, MADDPGBCLoss(actor, critic, MADDPGBCConfig(update=update))


def params(loss, name):
    return list(getattr(loss, name).values(True, True))


@pytest.mark.parametrize("update", ["brud", "joint"])
def test_losses_decrease_on_fixed_batch(update):
    _, _, loss = make(update)
    data = mamujoco_batch()
    opt_c = torch.optim.Adam(params(loss, "qvalue_network_params"), 1e-3)
    opt_a = torch.optim.Adam(params(loss, "actor_network_params"), 3e-4)
    updater = make_target_updater(loss)
    assert isinstance(updater, SoftUpdate)
    q_losses, a_losses = [], []
    for _ in range(30):
        out = loss(data)
        q_losses.append(out["loss_qvalue"].item())
        a_losses.append(out["loss_actor"].item())
        opt_c.zero_grad()
        opt_a.zero_grad()
        (out["loss_qvalue"] + out["loss_actor"]).backward()
        opt_c.step()
        opt_a.step()
        updater.step()
    assert q_losses[-1] < 0.8 * q_losses[0]
    assert a_losses[-1] < a_losses[0]
    assert all(torch.isfinite(torch.tensor(q_losses + a_losses)))


@pytest.mark.parametrize("update", ["brud", "joint"])
def test_gradient_isolation(update):
    _, _, loss = make(update)
    out = loss(mamujoco_batch())
    out["loss_actor"].backward(retain_graph=True)
    assert all(p.grad is None for p in params(loss, "qvalue_network_params"))
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in params(loss, "actor_network_params"))
    for p in params(loss, "actor_network_params"):
        p.grad = None
    out["loss_qvalue"].backward()
    assert all(p.grad is None for p in params(loss, "actor_network_params"))
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in params(loss, "qvalue_network_params"))
    assert all(p.grad is None for p in params(loss, "target_qvalue_network_params"))


def test_brud_actor_term_uses_teammates_batch_actions():
    # the actor term equals -λ mean_i min_k Q_k(s, (μ_i, a^D_-i)) + BC + 1e-3 μ², computed by hand
    actor, critic, loss = make("brud")
    data = mamujoco_batch()
    out = loss(data)
    with torch.no_grad():
        mu, _ = actor.forward_sequence(data["agent", "observation"])
        a_d = data["agent", "action"]
        q = torch.stack([critic.q(data["state"], torch.where(
            (torch.arange(N) == i).view(N, 1), mu, a_d)).amin(0) for i in range(N)])
        lmbd = 2.5 / q.abs().flatten(1).mean(1)  # one λ_i per agent copy
        expected = -(lmbd * q.flatten(1).mean(1)).mean() + (mu - a_d).pow(2).mean() + 1e-3 * mu.pow(2).mean()
    torch.testing.assert_close(out["loss_actor"].detach(), expected)
    torch.testing.assert_close(out["lmbd"], lmbd.mean())
    # the splice itself: copy i has agent i from the policy, every teammate from the batch (detached)
    mu_g = mu.clone().requires_grad_(True)
    spliced = brud_splice(mu_g, a_d.clone().requires_grad_(True))
    assert torch.equal(spliced[0, ..., 0, :], mu[..., 0, :]) and torch.equal(spliced[0, ..., 1, :], a_d[..., 1, :])
    assert torch.equal(spliced[1, ..., 1, :], mu[..., 1, :]) and torch.equal(spliced[1, ..., 0, :], a_d[..., 0, :])
    spliced.sum().backward()
    assert torch.equal(mu_g.grad, torch.ones_like(mu))


def test_per_agent_gradient_only_through_own_copy():
    # per-agent networks: agent 0's gradient sees Q(s, (μ_0, a_1^D)) only, so changing agent 1's
    # *policy* leaves agent 0's gradient unchanged under BRUD (and changes it under the joint update)
    for update, same in [("brud", True), ("joint", False)]:
        actor, _, loss = make(update, share_params=False)
        data = mamujoco_batch()

        def grad0():
            actor.zero_grad(set_to_none=True)
            loss(data)["loss_actor"].backward()
            return actor.nets[0].fc_in.weight.grad.clone()

        g = grad0()
        with torch.no_grad():
            actor.nets[1].fc_out.bias.add_(0.3)
        assert torch.allclose(grad0(), g) == same, update


def test_targets_bootstrap_from_next_step_and_stop_at_terminals():
    actor, critic, loss = make()
    data = mamujoco_batch()
    data["next", "terminated"][:, 5] = True  # a terminal step inside the window (episode ends there)
    data["next", "done"][:, 5] = True
    y, valid = loss.bellman_targets(data)
    assert y.shape == (B, T - 1) and valid.all()  # a window of 20 gives 19 targets
    with torch.no_grad():
        is_init = torch.zeros(B, T, 1, dtype=torch.bool)
        is_init[:, 6] = True
        a_next, _ = actor.forward_sequence(data["agent", "observation"], is_init)  # target = online at init
        q_next = critic.q(data["state"][:, 1:], a_next[:, 1:]).amin(0)
    r = data["next", "agent", "reward"][:, :-1, 0, 0]
    expected = r + 0.99 * q_next
    expected[:, 5] = r[:, 5]  # no bootstrap from a terminal step
    torch.testing.assert_close(y, expected)
    # a terminal whose "done" copy is missing (e.g. a synthetic window) still resets the hidden state
    data["next", "done"][:, 5] = False
    torch.testing.assert_close(loss.bellman_targets(data)[0], expected)


def test_truncation_inside_a_window_drops_that_target_and_resets_the_hidden_state():
    _, _, loss = make()
    data = mamujoco_batch()
    data["next", "truncated"][:, 9] = True
    data["next", "done"][:, 9] = True
    y, valid = loss.bellman_targets(data)
    assert not valid[:, 9].any() and valid[:, :9].all() and valid[:, 10:].all()
    # targets after the episode end do not depend on the steps before it (hidden state reset at t = 10)
    other = data.clone()
    other["agent", "observation"][:, :10] = torch.randn(B, 10, N, O)
    y2, _ = loss.bellman_targets(other)
    torch.testing.assert_close(y2[:, 10:], y[:, 10:])
    assert not torch.allclose(y2[:, :9], y[:, :9])
    # and the truncated step adds nothing to the critic loss
    a = loss(data)["loss_qvalue"]
    data2 = data.clone()
    data2["next", "agent", "reward"][:, 9] += 100.0
    torch.testing.assert_close(loss(data2)["loss_qvalue"], a)


def test_flat_transitions_use_next_keys_and_next_missing():
    _, _, loss = make()
    flat = mamujoco_batch(b=16, t=1)[:, 0]
    flat["next_missing"] = torch.zeros(16, 1, dtype=torch.bool)
    flat["next_missing"][3] = True
    flat["next", "truncated"][3] = True
    y, valid = loss.bellman_targets(flat)
    assert y.shape == (16, 1) and valid.sum() == 15 and not valid[3]
    out = loss(flat)
    assert torch.isfinite(out["loss_qvalue"]) and torch.isfinite(out["loss_actor"])


def test_bc_loss_only_trains_the_actor_towards_the_data():
    torch.manual_seed(0)
    actor = GRUActor(GRUActorConfig(N, O, A))
    loss = BCLoss(actor)
    data = mamujoco_batch()
    opt = torch.optim.Adam(actor.parameters(), 1e-2)
    first = loss(data)["loss_actor"].item()
    for _ in range(30):
        out = loss(data)
        opt.zero_grad()
        out["loss_actor"].backward()
        opt.step()
    assert out["loss_actor"].item() < 0.7 * first


def test_bad_batches_are_clear_errors():
    _, _, loss = make()
    with pytest.raises(KeyError, match="state"):
        loss(mamujoco_batch().exclude("state"))
    with pytest.raises(ValueError, match="batches"):
        loss(mamujoco_batch().unsqueeze(0))
    with pytest.raises(ValueError, match="update"):
        MADDPGBCConfig(update="both")
