"""Observations derived from the generated state by the env's map, and the affine normaliser."""

import pytest
import torch

from helpers import random_episodes
from torchrl_coda import PolicyGuidance, TrajectoryDiffusion
from torchrl_coda.data.normalization import StandardNormalizer, make_normalizer
from torchrl_coda.data.trajectories import TrajectoryLayout
from torchrl_coda.diffusion.guidance import pool_log_likelihood
from tiny_models import tiny_config

# 2 agents, 3 observation entries each, read from a 4-dim state; agent 1's last entry is a pad
INDEX = [[2, 0, 1], [3, 0, -1]]


def mapped_episodes(generator, n=3, length=10):
    td = random_episodes(n, length, generator=generator)
    s = td["state"]
    obs = torch.stack([s[:, [2, 0, 1]], torch.cat([s[:, [3, 0]], torch.zeros(s.shape[0], 1)], -1)], 1)
    td.set(("agent", "observation"), obs)
    return td


def test_derived_layout_drops_the_observation_channels_and_rebuilds_them(generator):
    td = mapped_episodes(generator)
    layout = TrajectoryLayout.from_tensordict(td, observation_index=INDEX)
    assert layout.derives_observations and layout.num_channels == 4 + 2 * 2 + 1 + 1
    assert layout.slice("observation") == slice(4, 4)
    x = layout.to_channels(td[:10].unsqueeze(0))  # one window [1, C, 10]
    out = layout.from_channels(x)
    torch.testing.assert_close(out["agent", "observation"][0], td["agent", "observation"][:10])
    torch.testing.assert_close(out["next", "agent", "observation"][0, :-1], td["agent", "observation"][1:10])
    assert layout.to_dict()["observation_index"] == INDEX
    assert "observation_index" not in TrajectoryLayout(2, 3, 2, 4).to_dict()  # old checkpoints read as before
    assert TrajectoryLayout(**layout.to_dict()) == layout


def test_a_map_that_does_not_hold_for_the_data_is_named(generator):
    td = mapped_episodes(generator)
    with pytest.raises(ValueError, match=r"'agent', 'observation'.*agent 1 entry 0"):
        TrajectoryLayout.from_tensordict(td, observation_index=[[2, 0, 1], [1, 0, -1]]).check(td)
    with pytest.raises(ValueError, match="observation_index must be"):
        TrajectoryLayout(2, 3, 2, 4, observation_index=[[0, 1, 2]])
    with pytest.raises(ValueError, match=r"state channels in \[0, 4\)"):
        TrajectoryLayout(2, 3, 2, 4, observation_index=[[0, 1, 9], [0, 1, 2]])
    with pytest.raises(ValueError, match="needs a state"):
        TrajectoryLayout(2, 3, 2, 0, observation_index=INDEX)


def test_model_with_derived_observations_fits_samples_and_guides(generator):
    td = mapped_episodes(generator, n=4)
    model = TrajectoryDiffusion.from_data(td, tiny_config(4, normalizer="standard"), seed=0, observation_index=INDEX)
    model.fit(steps=3, generator=torch.Generator().manual_seed(0), progress=False)
    w = model.sample(5, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(w["agent", "observation"][..., 0, :], w["state"][..., [2, 0, 1]])
    assert bool((w["agent", "observation"][..., 1, 2] == 0).all())
    actor = torch.nn.Linear(3, 2)
    from tensordict.nn import TensorDictModule

    policy = TensorDictModule(actor, in_keys=[("agent", "observation")], out_keys=[("agent", "action")])
    guided = model.sample(5, guidance=PolicyGuidance(policy, scale=1.0), generator=torch.Generator().manual_seed(0))
    assert guided.shape == (5, 4) and torch.isfinite(guided["agent", "action"]).all()
    # the on-policy statistic: the Gaussian surrogate (up to its constant) per action entry, on the
    # observations the guidance reads
    g = PolicyGuidance(policy, scale=1.0)
    with torch.no_grad():
        expect = (-0.5 * (w["agent", "action"] - actor(w["agent", "observation"])) ** 2).mean()
    assert abs(pool_log_likelihood(g, w, model.layout) - float(expect)) < 1e-4


def test_standard_normalizer_round_trips_and_is_affine(generator):
    x = torch.randn(500, 3, generator=generator) * torch.tensor([1.0, 10.0, 0.0]) + torch.tensor([0.0, 5.0, 2.0])
    norm = StandardNormalizer(3).fit(x)
    z = norm(x.T[None])  # [1, C, T]
    torch.testing.assert_close(norm.inverse(z)[0].T, x, atol=1e-5, rtol=1e-5)
    assert abs(float(z[0, 1].std()) - 1.0) < 1e-2 and float(z[0, 2].abs().max()) == 0.0  # constant channel: floor std
    torch.testing.assert_close(norm.inverse(z[:, 1:2], slice(1, 2)), x.T[None, 1:2], atol=1e-4, rtol=1e-5)
    with pytest.raises(RuntimeError, match="not fitted"):
        StandardNormalizer(3)(x.T[None])
    with pytest.raises(ValueError, match="unknown normalizer"):
        make_normalizer("minmax", 3)
