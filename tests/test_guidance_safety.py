"""Numerical safety of policy guidance: a lambda sweep stays finite and inside the box.

Deterministic actors (Gaussian surrogate) and TorchRL ``ProbabilisticActor`` (TanhNormal),
including policies whose mean sits on the boundary of the action box (+-1), on a one-step
two-agent layout whose data hit the bounds exactly, and on a stateful H = 4 layout.
"""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.modules import ProbabilisticActor, TanhNormal

from helpers import random_episodes, stateless_pairs
from torchrl_coda import PolicyGuidance
from torchrl_coda.diffusion.model import DiffusionConfig, TrajectoryDiffusion
from torchrl_coda.diffusion.unet1d import UNet1DConfig

SCALES = [0.0, 0.1, 1.0, 3.0, 10.0]
OBS, ACT = ("agent", "observation"), ("agent", "action")


def config(horizon):
    return DiffusionConfig.paper(horizon=horizon, unet=UNet1DConfig(dim=16), lr=1e-2, batch_size=128,
                                 num_knots=64, sampler={"num_steps": 8})


@pytest.fixture(scope="module")
def models():
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    # a wide Gaussian clipped to the box: many actions are exactly -1 or +1
    pairs = stateless_pairs((0.8 * torch.randn(2000, 2, generator=g)).clamp(-1, 1))
    one_step = TrajectoryDiffusion.from_data(pairs, config(1))
    one_step.fit(steps=150, generator=g, progress=False)
    episodes = random_episodes(40, 10, generator=g)
    stateful = TrajectoryDiffusion.from_data(episodes, config(4))
    stateful.fit(steps=60, generator=g, progress=False)
    return {"one_step": one_step, "stateful": stateful}


class ConstantMean(torch.nn.Module):
    def __init__(self, mean):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))

    def forward(self, obs):  # [*, N, O] -> [*, N, A]
        n, a = self.mean.shape
        return self.mean.expand(*obs.shape[:-2], n, a).clone()


def deterministic(mean):
    return TensorDictModule(ConstantMean(mean), in_keys=[OBS], out_keys=[ACT])


def tanh_normal(loc, scale):
    class Params(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("loc", torch.as_tensor(loc, dtype=torch.float32))

        def forward(self, obs):
            n, a = self.loc.shape
            mu = self.loc.expand(*obs.shape[:-2], n, a).clone()
            return mu, torch.full_like(mu, scale)

    module = TensorDictModule(Params(), in_keys=[OBS], out_keys=[("agent", "loc"), ("agent", "scale")])
    return ProbabilisticActor(module, in_keys=[("agent", "loc"), ("agent", "scale")], out_keys=[ACT],
                              distribution_class=TanhNormal, return_log_prob=False)


def policies(action_dim):
    def full(v):
        return [[v] * action_dim, [-v] * action_dim]

    return {
        "deterministic_inside": deterministic(full(0.3)),
        "deterministic_at_boundary": deterministic(full(1.0)),
        "deterministic_outside_box": deterministic(full(3.0)),
        "tanh_normal_inside": tanh_normal(full(0.3), 0.3),
        # tanh(20) == 1 in float32: the mean sits on the boundary of the box
        "tanh_normal_at_boundary": tanh_normal(full(20.0), 0.3),
        "tanh_normal_at_boundary_narrow": tanh_normal(full(20.0), 1e-3),
        "tanh_normal_wide": tanh_normal(full(0.0), 10.0),
    }


@pytest.mark.parametrize("layout", ["one_step", "stateful"])
def test_lambda_sweep_is_finite_and_inside_the_box(models, layout):
    model = models[layout]
    acts = model.layout.action_channels
    unguided = model.sample_channels(128, generator=torch.Generator().manual_seed(1))
    for name, policy in policies(model.layout.action_dim).items():
        means = []
        for lam in SCALES:
            x = model.sample_channels(128, guidance=PolicyGuidance(policy, scale=lam),
                                      generator=torch.Generator().manual_seed(1))
            assert bool(torch.isfinite(x).all()), (name, lam)
            a = x[:, acts]
            assert float(a.min()) >= model.layout.action_low and float(a.max()) <= model.layout.action_high, (name, lam)
            if lam == 0.0:
                assert torch.equal(x, unguided), name
            td = model.layout.from_channels(x)
            assert all(bool(torch.isfinite(v).all()) for v in td.values(True, True) if v.is_floating_point())
            means.append(float(a[:, : model.layout.action_dim].mean()))  # agent 0's actions
        if name in ("deterministic_at_boundary", "tanh_normal_at_boundary"):
            # guidance pushes agent 0 toward +1 and keeps doing so at large scales
            assert all(b > a - 0.02 for a, b in zip(means, means[1:])), (name, means)
            assert means[-1] > means[0] + 0.3, (name, means)
            if not (name.startswith("tanh") and layout == "stateful"):
                assert means[-1] > 0.5, (name, means)
            # TanhNormal on uniform actions (stateful): the score w.r.t. the constrained action
            # (Algorithm 1) grows like 1/(1 - a^2) near the bounds, so the per-trajectory unit step
            # goes mostly to the few entries near +-1; measured agent-0 mean at lambda = 10: 0.33
            # (0.78 at lambda = 30), where the old score through the normaliser gave 0.81


def test_guidance_gradient_is_finite_where_the_action_is_on_the_boundary(models):
    """The hook's gradient w.r.t. normalised actions far outside the data (inverse CDF clips
    them to exactly +-1) is finite, and the guided point stays finite."""
    model = models["one_step"]
    for policy in (deterministic([[1.0], [-1.0]]), tanh_normal([[20.0], [-20.0]], 1e-3)):
        hook = PolicyGuidance(policy, scale=10.0).step_hook(model.layout, model.normalizer)
        z = torch.zeros(6, model.layout.num_channels, 1)
        z[:, model.layout.action_channels] = torch.tensor([-1e4, -30.0, 0.0, 30.0, 1e4, 5.0]).view(6, 1, 1)
        out = hook(z.clone(), z, torch.full((6,), 1.0), 0, 8)
        assert bool(torch.isfinite(out).all())
