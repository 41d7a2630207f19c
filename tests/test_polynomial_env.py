import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_coda.envs import PolynomialGameConfig, PolynomialGameEnv, make_game, make_polynomial_env
from torchrl_coda.envs.polynomial import numerical_optima


@pytest.mark.parametrize("game", ["multiplication", "twin_peaks"])
def test_check_env_specs_and_layout(game):
    env = make_polynomial_env(game, seed=0)
    assert env.group_map == {"agent": ["agent_0", "agent_1"]}
    check_env_specs(env)
    td = env.rollout(5, break_when_any_done=True)
    assert td.batch_size == torch.Size([1])  # one step, then terminated
    assert td["agent", "observation"].shape == (1, 2, 1)
    assert td["agent", "action"].shape == (1, 2, 1)
    assert td["next", "agent", "reward"].shape == (1, 2, 1)
    assert td["next", "terminated"].all() and td["next", "done"].all() and not td["next", "truncated"].any()
    a = td["agent", "action"][0, :, 0]
    r = make_game(game).reward(a[0], a[1])
    torch.testing.assert_close(td["next", "agent", "reward"][0, :, 0], r.expand(2), atol=1e-6, rtol=0)


def test_reward_values_at_known_points():
    mult = make_game("multiplication")
    tp = make_game("twin_peaks")
    x = torch.tensor([0.0, 1.0, -1.0, 0.5, 0.3])
    y = torch.tensor([0.7, 1.0, 1.0, -0.5, 0.9])
    torch.testing.assert_close(mult.reward(x, y), x * y)
    # by hand: -(x²+y²) - 4(xy)² + 5xy
    expect = torch.tensor([-0.49, -2 - 4 + 5, -2 - 4 - 5, -0.5 - 0.25 - 1.25, -0.9 - 4 * 0.0729 + 1.35])
    torch.testing.assert_close(tp.reward(x, y), expect)
    gx, gy = tp.gradient(0.3, 0.9)
    assert gx.item() == pytest.approx(-2 * 0.3 - 8 * 0.3 * 0.81 + 5 * 0.9, abs=1e-5)
    assert gy.item() == pytest.approx(-2 * 0.9 - 8 * 0.9 * 0.09 + 5 * 0.3, abs=1e-5)


def test_optima_analytic_and_numerical():
    mult = make_game("multiplication")
    assert mult.optimal_return == 1.0 and set(mult.optima) == {(1.0, 1.0), (-1.0, -1.0)}
    tp = make_game("twin_peaks")
    t = math.sqrt(3 / 8)
    assert tp.optimal_return == pytest.approx(9 / 16)
    assert tp.optima[0] == pytest.approx((t, t)) and tp.optima[1] == pytest.approx((-t, -t))
    for a in tp.optima:
        assert tp.reward(torch.tensor(a[0]), torch.tensor(a[1])).item() == pytest.approx(9 / 16)
    pts, best = numerical_optima(tp.reward, grid_size=2001)
    assert best == pytest.approx(9 / 16, abs=1e-5)
    assert all(abs(abs(px) - t) < 2e-3 and abs(px - py) < 2e-3 for px, py in pts)
    pts, best = numerical_optima(mult.reward)
    assert best == 1.0 and set(pts) == {(1.0, 1.0), (-1.0, -1.0)}


def test_custom_games_coefficients_and_callable():
    g = make_game("custom", coefficients={(1, 1): 1.0})
    assert g.optimal_return == pytest.approx(1.0)
    h = make_game(lambda x, y: -((x - 0.5) ** 2) - (y + 0.25) ** 2)
    assert h.optimal_return == pytest.approx(0.0, abs=1e-6)
    assert h.optima == [pytest.approx((0.5, -0.25))]
    env = make_polynomial_env(h)
    check_env_specs(env)
    cfg = PolynomialGameConfig(game="twin_peaks", A=1.0, B=2.0, C=4.0)
    g2 = make_game(cfg)
    assert g2.optimal_return == pytest.approx((4 - 2) ** 2 / 8)
    with pytest.raises(ValueError):
        make_game("nope")


def test_pettingzoo_api():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(PolynomialGameEnv("twin_peaks"), num_cycles=3)
