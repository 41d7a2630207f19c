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
            "episode": torch.arange(t) // length,  # [T] ids, as load_vault gives them
        },
        [t],
    )
    return td


def mamujoco_batch(b=8, t=20, s=17, n=2, o=12, a=3, seed=0, terminated=False, truncated=False) -> TensorDict:
    """Random 2HalfCheetah-shaped windows ``[b, t]`` with all done flags set as asked."""
    g = torch.Generator().manual_seed(seed)
    f = torch.zeros(b, t, n, 1, dtype=torch.bool)
    term, trunc = f | terminated, f | truncated
    return TensorDict(
        {
            "state": torch.randn(b, t, s, generator=g),
            ("agent", "observation"): torch.randn(b, t, n, o, generator=g),
            ("agent", "action"): torch.rand(b, t, n, a, generator=g) * 2 - 1,
            ("next", "state"): torch.randn(b, t, s, generator=g),
            ("next", "agent", "observation"): torch.randn(b, t, n, o, generator=g),
            ("next", "agent", "reward"): torch.randn(b, t, 1, 1, generator=g).expand(b, t, n, 1).clone(),
            ("next", "agent", "done"): term | trunc,
            ("next", "agent", "terminated"): term,
            ("next", "agent", "truncated"): trunc,
            ("next", "done"): (term | trunc)[..., 0, :].clone(),
            ("next", "terminated"): term[..., 0, :].clone(),
            ("next", "truncated"): trunc[..., 0, :].clone(),
        },
        [b, t],
    )


def tanh_normal_actor(n=2, o=12, a=3):
    """A TorchRL ``ProbabilisticActor`` (shared MultiAgentMLP -> TanhNormal on [-1, 1])."""
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torch import nn
    from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal

    net = nn.Sequential(
        MultiAgentMLP(o, 2 * a, n_agents=n, centralised=False, share_params=True, depth=2, num_cells=64),
        NormalParamExtractor(),
    )
    policy = TensorDictModule(net, in_keys=[("agent", "observation")], out_keys=[("agent", "loc"), ("agent", "scale")])
    return ProbabilisticActor(policy, in_keys=[("agent", "loc"), ("agent", "scale")], out_keys=[("agent", "action")],
                              distribution_class=TanhNormal, distribution_kwargs={"low": -1.0, "high": 1.0},
                              return_log_prob=False)
