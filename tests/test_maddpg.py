import math

import pytest
import torch

from torchrl_coda.data import PolynomialDatasetConfig, uniform_batch_sampler
from torchrl_coda.envs import make_polynomial_dataset
from torchrl_coda.envs import brud_field_multiplication, brud_fixed_point_twin_peaks, make_game
from torchrl_coda.modules import BiasActor, BiasActorConfig, KnownRewardCritic
from torchrl_coda.objectives import MADDPGLoss, brud_splice
from torchrl_coda.train import BiasTrainConfig, train_bias_actor


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def setup(game, update="brud", init=(-0.64, 0.65)):
    g = make_game(game)
    actor = BiasActor(BiasActorConfig(init=init))
    return g, actor, MADDPGLoss(actor, KnownRewardCritic(g.reward), update=update)


def ascent_grad(actor, loss, batch):
    actor.zero_grad(set_to_none=True)
    loss(batch)["loss_actor"].backward()
    return -actor.module.bias.grad.reshape(-1).double()  # ∇_θ J = -∇_θ L


def test_splice():
    pi = torch.arange(6.0).reshape(3, 2, 1)
    data = -torch.arange(6.0).reshape(3, 2, 1)
    s = brud_splice(pi, data)
    assert s.shape == (2, 3, 2, 1)
    assert torch.equal(s[0, :, 0], pi[:, 0]) and torch.equal(s[0, :, 1], data[:, 1])
    assert torch.equal(s[1, :, 1], pi[:, 1]) and torch.equal(s[1, :, 0], data[:, 0])


def test_no_value_loss_with_known_reward():
    g, actor, loss = setup("multiplication")
    assert not loss.learn_value and loss.out_keys == ["loss_actor"]
    batch = make_polynomial_dataset(g, PolynomialDatasetConfig(size=8), gen())
    out = loss(batch)
    assert set(out.keys()) == {"loss_actor"}
    assert loss.loss_value(batch)[0].item() == 0.0


def test_brud_gradient_multiplication_is_batch_mean():
    g, actor, loss = setup("multiplication")
    batch = make_polynomial_dataset(g, PolynomialDatasetConfig("offset_gaussian", size=64), gen())
    grad = ascent_grad(actor, loss, batch)
    a = batch["agent", "action"][:, :, 0].double()
    torch.testing.assert_close(grad, torch.stack([a[:, 1].mean(), a[:, 0].mean()]), atol=1e-6, rtol=0)
    assert grad.tolist() == pytest.approx(brud_field_multiplication(batch), abs=1e-6)
    # joint update: ∇R at θ = (θy, θx)
    _, actor_j, loss_j = setup("multiplication", "joint")
    torch.testing.assert_close(ascent_grad(actor_j, loss_j, batch), torch.tensor([0.65, -0.64], dtype=torch.float64), atol=1e-6, rtol=0)


def test_brud_gradient_twin_peaks_matches_analytic():
    A, B, C = 1.0, 4.0, 5.0
    g, actor, loss = setup("twin_peaks")
    batch = make_polynomial_dataset(g, PolynomialDatasetConfig("uniform", size=64), gen())
    grad = ascent_grad(actor, loss, batch)
    a = batch["agent", "action"][:, :, 0].double()
    tx, ty = -0.64, 0.65
    ex = -2 * A * tx - 2 * B * tx * (a[:, 1] ** 2).mean() + C * a[:, 1].mean()
    ey = -2 * A * ty - 2 * B * ty * (a[:, 0] ** 2).mean() + C * a[:, 0].mean()
    torch.testing.assert_close(grad, torch.stack([ex, ey]), atol=1e-5, rtol=0)
    # the joint gradient is ∇R(θ), and differs from BRUD's
    _, actor_j, loss_j = setup("twin_peaks", "joint")
    gj = ascent_grad(actor_j, loss_j, batch)
    jx = -2 * A * tx - 2 * B * tx * ty**2 + C * ty
    jy = -2 * A * ty - 2 * B * ty * tx**2 + C * tx
    torch.testing.assert_close(gj, torch.tensor([jx, jy], dtype=torch.float64), atol=1e-5, rtol=0)
    assert (gj - grad).abs().max() > 1.0


def test_bias_actor_bounds_straight_through_and_projection():
    g, actor, loss = setup("multiplication", init=(1.0, 1.0))
    batch = make_polynomial_dataset(g, PolynomialDatasetConfig("offset_gaussian", mean=(-0.5, -0.5), std=(0.1, 0.1), size=64), gen())
    grad = ascent_grad(actor, loss, batch)
    assert (grad < 0).all()  # at the bound the gradient still points back inside
    with torch.no_grad():
        actor.module.bias.fill_(1.5)
    assert actor.project_().theta.tolist() == [1.0, 1.0]


def test_twin_peaks_brud_converges_to_analytic_fixed_point():
    g, actor, loss = setup("twin_peaks")
    data = make_polynomial_dataset(g, PolynomialDatasetConfig("gaussian", std=(0.4, 0.4)), gen())
    fixed = torch.tensor(brud_fixed_point_twin_peaks(data))
    res = train_bias_actor(actor, loss, uniform_batch_sampler(data), BiasTrainConfig(steps=400), reward=g.reward, generator=gen(1))
    assert res.thetas.shape == (401, 2) and res.returns.shape == (401,)
    tail = res.thetas[-100:].mean(0)  # minibatch noise: average the stationary tail
    assert (tail - fixed).abs().max() < 0.02
    assert tail.abs().max() < 0.02  # centred data: the BRUD fixed point is (0, 0)
    assert res.returns[-1] < 0.1  # far from the optimum 9/16
    # full-batch BRUD lands on the analytic fixed point
    actor2 = BiasActor()
    loss2 = MADDPGLoss(actor2, KnownRewardCritic(g.reward))
    train_bias_actor(actor2, loss2, lambda n, gnr: data, BiasTrainConfig(steps=100))
    assert (actor2.theta - fixed).abs().max() < 1e-4


def test_offset_data_brud_fixed_point():
    g, actor, loss = setup("twin_peaks")
    data = make_polynomial_dataset(g, PolynomialDatasetConfig("offset_gaussian"), gen())
    fixed = torch.tensor(brud_fixed_point_twin_peaks(data))
    res = train_bias_actor(actor, loss, uniform_batch_sampler(data), BiasTrainConfig(steps=400), generator=gen(2))
    assert (res.thetas[-100:].mean(0) - fixed).abs().max() < 0.02


def test_twin_peaks_joint_update_reaches_optimum():
    g, actor, loss = setup("twin_peaks", "joint")
    data = make_polynomial_dataset(g, PolynomialDatasetConfig("gaussian"), gen())
    res = train_bias_actor(actor, loss, uniform_batch_sampler(data), BiasTrainConfig(steps=200), reward=g.reward, generator=gen(1))
    assert res.returns[-1] >= 0.55
    t = math.sqrt(3 / 8)
    assert (res.thetas[-1].abs() - t).abs().max() < 0.01


def test_multiplication_brud_follows_constant_field():
    g = make_game("multiplication")
    data = make_polynomial_dataset(g, PolynomialDatasetConfig("offset_gaussian", mean=(0.3, -0.2), std=(0.3, 0.3)), gen())
    field = torch.tensor(brud_field_multiplication(data))
    moves = []
    for init in [(-0.64, 0.65), (0.1, -0.2)]:
        actor = BiasActor(BiasActorConfig(init=init))
        loss = MADDPGLoss(actor, KnownRewardCritic(g.reward))
        res = train_bias_actor(actor, loss, uniform_batch_sampler(data), BiasTrainConfig(steps=3), generator=gen(5))
        moves.append(res.thetas[-1] - res.thetas[0])
    # constant field: identical displacement from any start (same batches), along (ā_y, ā_x)
    torch.testing.assert_close(moves[0], moves[1], atol=1e-6, rtol=0)
    cos = torch.nn.functional.cosine_similarity(moves[0], field, dim=0)
    assert cos > 0.98
    # and the direction is the field's, not ∇R(θ) = (θy, θx)
    actor = BiasActor()
    res = train_bias_actor(actor, MADDPGLoss(actor, KnownRewardCritic(g.reward)), uniform_batch_sampler(data), BiasTrainConfig(steps=10), generator=gen(6))
    step = res.thetas[-1] - res.thetas[0]
    assert torch.nn.functional.cosine_similarity(step, field, dim=0) > 0.98
    assert torch.nn.functional.cosine_similarity(step, torch.tensor([0.65, -0.64]), dim=0) < 0.5
