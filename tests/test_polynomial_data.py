import pytest
import torch

from torchrl_coda.data import PolynomialDatasetConfig, sample_behaviour_actions, uniform_batch_sampler
from torchrl_coda.envs import make_polynomial_dataset
from torchrl_coda.data.polynomial import BEHAVIOURS
from torchrl_coda.envs import brud_field_multiplication, brud_fixed_point_twin_peaks, brud_gradient, make_game, make_polynomial_env


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_moments_of_behaviours():
    n = 20000
    a = sample_behaviour_actions(PolynomialDatasetConfig("uniform"), n, gen())
    torch.testing.assert_close(a.mean(0), torch.zeros(2), atol=0.02, rtol=0)
    torch.testing.assert_close(a.var(0), torch.full((2,), 1 / 3), atol=0.01, rtol=0)
    a = sample_behaviour_actions(PolynomialDatasetConfig("gaussian", std=(0.2, 0.3)), n, gen())
    torch.testing.assert_close(a.mean(0), torch.zeros(2), atol=0.01, rtol=0)
    torch.testing.assert_close(a.std(0), torch.tensor([0.2, 0.3]), atol=0.01, rtol=0)
    a = sample_behaviour_actions(PolynomialDatasetConfig("offset_gaussian", mean=(0.4, -0.3), std=(0.1, 0.1)), n, gen())
    torch.testing.assert_close(a.mean(0), torch.tensor([0.4, -0.3]), atol=0.01, rtol=0)
    cfg = PolynomialDatasetConfig("mixture", components=((0.25, (0.5, 0.5), (0.05, 0.05)), (0.75, (-0.5, -0.5), (0.05, 0.05))))
    a = sample_behaviour_actions(cfg, n, gen())
    assert (a[:, 0] > 0).float().mean().item() == pytest.approx(0.25, abs=0.02)
    torch.testing.assert_close(a.mean(0), torch.full((2,), -0.25), atol=0.02, rtol=0)


@pytest.mark.parametrize("behaviour", BEHAVIOURS)
def test_bounds_layout_and_determinism(behaviour):
    cfg = PolynomialDatasetConfig(behaviour, size=500, std=(1.0, 1.0))
    d = make_polynomial_dataset("twin_peaks", cfg, gen(3))
    a = d["agent", "action"]
    assert d.batch_size == (500,) and a.shape == (500, 2, 1)
    assert a.min() >= -1 and a.max() <= 1
    assert d["next", "agent", "observation"].shape == (500, 2, 1)
    assert d["next", "terminated"].all() and d["next", "done"].all() and not d["next", "truncated"].any()
    r = make_game("twin_peaks").reward(a[:, 0, 0], a[:, 1, 0])
    torch.testing.assert_close(d["next", "agent", "reward"], r[:, None, None].expand(500, 2, 1))
    d2 = make_polynomial_dataset("twin_peaks", cfg, gen(3))
    assert (d2 == d).all()
    assert not torch.equal(make_polynomial_dataset("twin_peaks", cfg, gen(4))["agent", "action"], a)
    # same keys as an env rollout
    env = make_polynomial_env("twin_peaks")
    assert set(env.rollout(1).keys(True, True)) == set(d.keys(True, True))


def test_brud_theory_by_hand():
    acts = torch.tensor([[0.2, -0.4], [0.6, 0.2], [-0.2, 0.8], [0.0, 0.2]])
    # ā_x = 0.15, ā_y = 0.2, E[a_y²] = (0.16+0.04+0.64+0.04)/4 = 0.22, E[a_x²] = (0.04+0.36+0.04)/4 = 0.11
    gy, gx = brud_field_multiplication(acts)
    assert (gy, gx) == (pytest.approx(0.2), pytest.approx(0.15))
    tx, ty = brud_fixed_point_twin_peaks(acts, A=1.0, B=4.0, C=5.0)
    assert tx == pytest.approx(5 * 0.2 / (2 + 8 * 0.22))
    assert ty == pytest.approx(5 * 0.15 / (2 + 8 * 0.11))
    # the BRUD gradient vanishes at the fixed point, and equals the appendix formula elsewhere
    tp = make_game("twin_peaks")
    torch.testing.assert_close(brud_gradient(tp.reward, (tx, ty), acts), torch.zeros(2, dtype=torch.float64), atol=1e-12, rtol=0)
    g = brud_gradient(tp.reward, (0.3, -0.1), acts)
    assert g[0].item() == pytest.approx(-2 * 0.3 - 8 * 0.3 * 0.22 + 5 * 0.2)
    # accepts datasets too: centred data gives a near-origin fixed point
    d = make_polynomial_dataset("twin_peaks", PolynomialDatasetConfig("gaussian"), gen())
    assert max(map(abs, brud_fixed_point_twin_peaks(d))) < 0.02


def test_batch_sampler_seeded():
    d = make_polynomial_dataset("multiplication", PolynomialDatasetConfig(size=100), gen())
    s = uniform_batch_sampler(d)
    b1, b2 = s(64, gen(1)), s(64, gen(1))
    assert b1.batch_size == (64,) and (b1 == b2).all()
