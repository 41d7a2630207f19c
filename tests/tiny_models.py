"""Tiny trained diffusion models shared by the collector / transform / augmented-loss tests.

Cached per process (``lru_cache``): build once, use read-only.
"""

from functools import lru_cache

import torch
from tensordict import TensorDict

from helpers import random_episodes, stateless_pairs
from torchrl_coda.diffusion.model import DiffusionConfig, TrajectoryDiffusion
from torchrl_coda.diffusion.unet1d import UNet1DConfig

MODES = torch.tensor([[0.5, 0.5], [-0.5, -0.5]])


def mixture(n, generator):
    a = MODES[torch.randint(2, (n,), generator=generator)] + 0.1 * torch.randn(n, 2, generator=generator)
    return a.clamp(-1, 1)


def tiny_config(horizon, **kw):
    """The paper's settings (``DiffusionConfig.paper``: the models these tests were tuned on), small."""
    base = dict(horizon=horizon, unet=UNet1DConfig(dim=32), lr=1e-2, batch_size=128, sampler={"num_steps": 10})
    base.update(kw)
    return DiffusionConfig.paper(**base)


@lru_cache(maxsize=None)
def stateless_model(steps=300):
    """H = 1 model of the two-mode polynomial-game mixture (actions near +-(0.5, 0.5))."""
    g = torch.Generator().manual_seed(0)
    data = stateless_pairs(mixture(2000, g))
    model = TrajectoryDiffusion.from_data(data, tiny_config(1))
    model.fit(steps=steps, generator=g, progress=False)
    return model, data


@lru_cache(maxsize=None)
def window_model(horizon=4, steps=20):
    """H > 1 model of random episodes (4 state, 2 agents x 3 obs, 2 act), barely trained."""
    g = torch.Generator().manual_seed(1)
    data = random_episodes(8, 12, generator=g)
    model = TrajectoryDiffusion.from_data(data, tiny_config(horizon, batch_size=32))
    model.fit(steps=steps, generator=g, progress=False)
    return model, data


def mamujoco_data(n_episodes=6, length=30, seed=0, S=17, N=2, O=12, A=3):
    """2HalfCheetah-shaped random transitions ``[n_episodes * length]`` (truncated episodes)."""
    g = torch.Generator().manual_seed(seed)
    t = n_episodes * length
    done = torch.zeros(t, 1, dtype=torch.bool)
    done[length - 1 :: length] = True
    f = torch.zeros(t, N, 1, dtype=torch.bool)
    obs = torch.randn(t, N, O, generator=g)
    state = torch.randn(t, S, generator=g)
    nxt = lambda x: torch.cat([x[1:], x[-1:]])  # noqa: E731 (episode ends keep their row)
    return TensorDict(
        {
            "state": state,
            ("agent", "observation"): obs,
            ("agent", "action"): torch.rand(t, N, A, generator=g) * 2 - 1,
            ("next", "state"): nxt(state),
            ("next", "agent", "observation"): nxt(obs),
            ("next", "agent", "reward"): torch.randn(t, 1, 1, generator=g).expand(t, N, 1).clone(),
            ("next", "agent", "done"): done[:, None].expand(t, N, 1).clone(),
            ("next", "agent", "terminated"): f.clone(),
            ("next", "agent", "truncated"): done[:, None].expand(t, N, 1).clone(),
            ("next", "done"): done.clone(),
            ("next", "terminated"): torch.zeros_like(done),
            ("next", "truncated"): done.clone(),
            "episode": torch.arange(t) // length,  # [T] ids, as load_vault gives them
        },
        [t],
    )


@lru_cache(maxsize=None)
def mamujoco_model(horizon=6, steps=50):
    """H = 6 model of 2HalfCheetah-shaped random data, trained ``steps`` steps (width 16)."""
    g = torch.Generator().manual_seed(2)
    data = mamujoco_data()
    model = TrajectoryDiffusion.from_data(data, tiny_config(horizon, unet=UNet1DConfig(dim=16), batch_size=64))
    model.fit(steps=steps, generator=g, progress=False)
    return model, data
