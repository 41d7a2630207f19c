"""Small synthetic transition datasets for the tests."""

import torch
from tensordict import TensorDict


def stateless_pairs(actions: torch.Tensor) -> TensorDict:
    """One-step two-agent transitions (polynomial-game shaped) from joint actions ``[T, 2]``."""
    t = actions.shape[0]
    reward = (actions[:, 0] * actions[:, 1])[:, None, None].expand(t, 2, 1).clone()
    ones = torch.ones(t, 1, dtype=torch.bool)
    return TensorDict(
        {
            ("agent", "observation"): torch.zeros(t, 2, 1),
            ("agent", "action"): actions[:, :, None].clone(),
            ("next", "agent", "observation"): torch.zeros(t, 2, 1),
            ("next", "agent", "reward"): reward,
            ("next", "done"): ones,
            ("next", "terminated"): ones,
            ("next", "truncated"): ~ones,
        },
        [t],
    )


def random_episodes(
    n_episodes: int, length: int, n_agents=2, obs_dim=3, act_dim=2, state_dim=4, generator=None
) -> TensorDict:
    """Flat ``[n_episodes * length]`` random transitions with truncation at each episode end."""
    t = n_episodes * length
    g = generator
    obs = torch.randn(t, n_agents, obs_dim, generator=g)
    done = torch.zeros(t, 1, dtype=torch.bool)
    done[length - 1 :: length] = True
    td = TensorDict(
        {
            "state": torch.randn(t, state_dim, generator=g),
            ("agent", "observation"): obs,
            ("agent", "action"): torch.rand(t, n_agents, act_dim, generator=g) * 2 - 1,
            ("next", "agent", "reward"): torch.randn(t, 1, 1, generator=g).expand(t, n_agents, 1).clone(),
            ("next", "done"): done,
            ("next", "truncated"): done.clone(),
            ("next", "terminated"): torch.zeros_like(done),
            "episode": torch.arange(t)[:, None] // length,
        },
        [t],
    )
    return td
