"""Stall anatomy: a closed-loop fixed point told from motion, and the distance to the nearest data row."""

import math

import pytest
import torch

from torchrl_coda.train.mamujoco.stalls import episode_anatomy, nearest_row_distance


def test_an_episode_that_locks_in_is_static_from_its_settle_step():
    t = torch.arange(300, dtype=torch.float64)
    moving = torch.stack([torch.sin(t / 7), torch.cos(t / 5)], -1)
    held = torch.tensor([0.3, -0.2], dtype=torch.float64)
    states = torch.cat([moving[:120], held.expand(180, 2)])
    a = episode_anatomy(states, tol=1e-3)
    assert a["static"] and a["settle_step"] == 120 and a["tail_motion"] == 0.0
    assert a["final_state"] == pytest.approx([0.3, -0.2])
    # a decay into the pose: settles when the last entry comes within tol for good (0.5^k <= 1e-3 from k = 10)
    decay = held + 0.5 ** torch.arange(200, dtype=torch.float64)[:, None]
    assert episode_anatomy(decay, tol=1e-3)["settle_step"] == 10


def test_motion_short_episodes_and_bad_input():
    t = torch.arange(300, dtype=torch.float64)
    a = episode_anatomy(torch.sin(t / 7)[:, None])
    assert not a["static"] and a["settle_step"] is None and a["tail_motion"] > 1.0
    assert not episode_anatomy(torch.zeros(50, 3), tail=100)["static"]  # shorter than the tail: not judged static
    with pytest.raises(ValueError, match=r"\[T, S\]"):
        episode_anatomy(torch.zeros(5))
    with pytest.raises(ValueError, match="tol"):
        episode_anatomy(torch.zeros(5, 2), tol=-1.0)


def test_nearest_row_distance_reference_values():
    ref = torch.tensor([[0.0, 0.0, 5.0], [2.0, 2.0, 5.0]])
    scale = torch.tensor([1.0, 2.0, 0.0])  # the third entry is constant: left out
    pts = torch.tensor([[1.0, 0.0, 9.0], [2.0, 4.0, 0.0]])
    d = nearest_row_distance(pts, ref, scale)
    # point 0: to row 0 (1, 0) -> sqrt(1/2); to row 1 (-1, -1) -> 1 ; point 1: to row 1 (0, 1) -> sqrt(1/2)
    assert d.tolist() == pytest.approx([math.sqrt(0.5), math.sqrt(0.5)])
    g = torch.Generator().manual_seed(0)
    big_pts, big_ref = torch.randn(70, 4, generator=g), torch.randn(300, 4, generator=g)
    one = torch.ones(4)
    assert torch.allclose(nearest_row_distance(big_pts, big_ref, one, chunk=8),
                          nearest_row_distance(big_pts, big_ref, one, chunk=1000))
    assert nearest_row_distance(big_ref[:5], big_ref, one).abs().max() < 1e-12  # a row of the reference: 0
    assert nearest_row_distance(torch.zeros(0, 4), big_ref, one).shape == (0,)


def test_nearest_row_distance_refuses_bad_input():
    with pytest.raises(ValueError, match="share S"):
        nearest_row_distance(torch.zeros(2, 3), torch.zeros(4, 2), torch.ones(3))
    with pytest.raises(ValueError, match="no rows"):
        nearest_row_distance(torch.zeros(2, 3), torch.zeros(0, 3), torch.ones(3))
    with pytest.raises(ValueError, match="every entry of scale is 0"):
        nearest_row_distance(torch.zeros(2, 3), torch.zeros(4, 3), torch.zeros(3))
