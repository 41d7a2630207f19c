"""Transitions <-> channels and episode windows (DESIGN §3)."""

import pytest
import torch

from helpers import random_episodes
from torchrl_coda.data.trajectories import (
    TrajectoryLayout,
    episode_ends,
    gather_windows,
    window_starts,
)


def test_layout_channel_count_halfcheetah():
    layout = TrajectoryLayout(n_agents=2, obs_dim=12, action_dim=3, state_dim=17)
    assert layout.num_channels == 17 + 2 * 12 + 2 * 3 + 1 + 1 == 49
    assert layout.action_channels == slice(41, 47)


def test_to_and_from_channels_round_trip(generator):
    td = random_episodes(3, 10, generator=generator)
    layout = TrajectoryLayout.from_tensordict(td)
    assert (layout.n_agents, layout.obs_dim, layout.action_dim, layout.state_dim) == (2, 3, 2, 4)
    flat = layout.to_channels(td)
    assert flat.shape == (30, layout.num_channels)
    starts = window_starts(episode_ends(td), 5)
    win = gather_windows(flat, starts, 5)
    out = layout.from_channels(win)
    assert out.batch_size == (starts.numel(), 5)
    idx = starts[:, None] + torch.arange(5)
    for key in ["state", ("agent", "observation"), ("agent", "action"), ("next", "agent", "reward")]:
        assert torch.allclose(out.get(key), td.get(key)[idx]), key
    # next observation inside the window is the following step's observation
    assert torch.allclose(out["next", "agent", "observation"][:, :-1], td["agent", "observation"][idx][:, 1:])
    assert bool(out["mask"][:, :-1].all()) and not bool(out["mask"][:, -1].any())
    assert bool(out["synthetic"].all())
    assert out["next", "agent", "terminated"].shape == (starts.numel(), 5, 2, 1)


def test_windows_never_cross_episode_ends(generator):
    td = random_episodes(4, 7, generator=generator)
    ends = episode_ends(td)
    for h in (1, 3, 7):
        starts = window_starts(ends, h)
        ep = td["episode"].flatten()
        idx = starts[:, None] + torch.arange(h)
        assert bool((ep[idx] == ep[idx][:, :1]).all())
        assert starts.numel() == 4 * (7 - h + 1)
    assert window_starts(ends, 8).numel() == 0


def test_episode_ends_from_done_flags(generator):
    td = random_episodes(3, 5, generator=generator)
    del td["episode"]
    assert episode_ends(td).nonzero().flatten().tolist() == [4, 9, 14]


def test_layout_check_names_the_field(generator):
    td = random_episodes(2, 4, generator=generator)
    layout = TrajectoryLayout.from_tensordict(td)
    bad = td.clone()
    bad["agent", "observation"] = torch.zeros(8, 3, 3)
    with pytest.raises(ValueError, match=r"'agent', 'observation'.*\[3, 3\].*\[2, 3\]"):
        layout.check(bad)
    missing = td.exclude(("agent", "action"))
    with pytest.raises(KeyError, match="action"):
        layout.check(missing)
