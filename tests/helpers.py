"""Small synthetic transition datasets for the tests, and the scale of their subprocess timeouts."""

import os

import torch
from tensordict import TensorDict

TIMEOUT_SCALE_VAR = "TORCHRL_CODA_TEST_TIMEOUT_SCALE"
DEFAULT_TIMEOUT_SCALE = 3.0


def timeout(seconds: float) -> float:
    """``seconds`` times ``$TORCHRL_CODA_TEST_TIMEOUT_SCALE`` (default 3): the limit of a subprocess
    or a wait in a test. The limits guard against hangs, not speed, so a loaded machine may raise them.

    Raises:
        ValueError: the variable is not a positive number (the message names it).
    """
    raw = os.environ.get(TIMEOUT_SCALE_VAR, "").strip()
    if not raw:
        return seconds * DEFAULT_TIMEOUT_SCALE
    try:
        scale = float(raw)
    except ValueError:
        scale = float("nan")
    if not scale > 0 or scale == float("inf"):
        raise ValueError(f"{TIMEOUT_SCALE_VAR} must be a positive number (a factor on the tests' subprocess "
                         f"timeouts, default {DEFAULT_TIMEOUT_SCALE:g}), got {raw!r}")
    return seconds * scale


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


def tiny_mamujoco_vault(root) -> str:
    """``<root>/2halfcheetah.vlt``, uid ``"Tiny"``: 3 random-action episodes of 30 steps of the real
    2HalfCheetah env (needs gymnasium-robotics and tensorstore)."""
    from pathlib import Path

    from torchrl_coda.data.vault import transitions_to_leaves, write_vault
    from torchrl_coda.envs import make_mamujoco_env

    path = Path(root) / "2halfcheetah.vlt"
    env = make_mamujoco_env(seed=0, max_steps=30)
    torch.manual_seed(0)
    roll = env.rollout(90, break_when_any_done=False)
    write_vault(path, "Tiny", transitions_to_leaves(roll))
    return str(path)


def tiny_train_config(vault: str, tmp_path, /, **kw):
    """A :class:`MaMuJoCoTrainConfig` of seconds on :func:`tiny_mamujoco_vault`: 6 updates of batch 4,
    windows of 5, a checkpoint every 3 updates, evaluations of 1 episode (2 at the end), a 5-step diffusion
    fit of width 8; ``kw`` overrides."""
    from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig

    base = dict(vault=vault, dataset="Tiny", updates=6, batch_size=4, seq_len=5, eval_every=6,
                eval_episodes=1, final_eval_episodes=2, env_max_steps=20, log_every=2, checkpoint_every=3, out_dir=str(tmp_path / "runs"),
                diffusion_fit_steps=5, sampler_steps=3, pool_size=8, refresh_every=3, guidance_scale="auto",
                diffusion_width=8, diffusion_held_out_episodes=1, diffusion_realism_every=2, diffusion_realism_windows=4)
    base.update(kw)
    return MaMuJoCoTrainConfig(**base)
