"""Policy guidance at the action bounds.

The CDF normaliser maps actions piled up exactly at +-1 to flat segments of its inverse, so a
score taken through the inverse (as the code first did) is exactly zero there. Guidance now
takes the score w.r.t. the constrained actions (paper Algorithm 1): saturated actions of data
whose policy acts in the interior are pulled inward.
"""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.modules import ProbabilisticActor, TanhNormal, recurrent_mode

from helpers import stateless_pairs
from torchrl_coda import PolicyGuidance
from torchrl_coda.diffusion.guidance import GuidanceWarning, guidance_schedule, policy_log_prob
from torchrl_coda.diffusion.model import DiffusionConfig, TrajectoryDiffusion
from torchrl_coda.diffusion.unet1d import UNet1DConfig

OBS, ACT = ("agent", "observation"), ("agent", "action")


class ConstantMean(torch.nn.Module):
    """``[*, N, O] -> [*, N, A]`` constant actions; records TorchRL's recurrent mode when called."""

    def __init__(self, mean):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.modes = []

    def forward(self, obs):
        self.modes.append(recurrent_mode())
        n, a = self.mean.shape
        return self.mean.expand(*obs.shape[:-2], n, a).clone()


def deterministic(mean):
    return TensorDictModule(ConstantMean(mean), in_keys=[OBS], out_keys=[ACT])


def tanh_normal(loc, scale):
    class Params(ConstantMean):
        def forward(self, obs):
            mu = super().forward(obs)
            return mu, torch.full_like(mu, scale)

    module = TensorDictModule(Params(loc), in_keys=[OBS], out_keys=[("agent", "loc"), ("agent", "scale")])
    return ProbabilisticActor(module, in_keys=[("agent", "loc"), ("agent", "scale")], out_keys=[ACT],
                              distribution_class=TanhNormal, return_log_prob=False)


class ThroughNormaliser(PolicyGuidance):
    """The score as it was first taken: differentiated w.r.t. the normalised actions, through the
    inverse CDF, and NaN/inf silently set to zero."""

    def gradient(self, denoised, layout, normalizer):
        acts, obs_sl = layout.action_channels, layout.slice("observation")
        z = denoised.detach()
        obs = normalizer.inverse(z[:, obs_sl], obs_sl)
        with torch.enable_grad():
            z_act = z[:, acts].clone().requires_grad_(True)
            act = normalizer.inverse(z_act, acts)
            logp = self.trajectory_log_prob(self._inputs(obs, act, None, layout), layout)
            (g,) = torch.autograd.grad(logp.sum(), z_act)
        return torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0)


def saturated_actions(n, generator):
    """``[n, 2]`` joint actions: each entry +1 w.p. 0.2, -1 w.p. 0.2, else U(-0.8, 0.8)."""
    u = torch.rand(n, 2, generator=generator)
    a = torch.rand(n, 2, generator=generator) * 1.6 - 0.8
    return torch.where(u < 0.2, torch.ones_like(a), torch.where(u < 0.4, -torch.ones_like(a), a))


@pytest.fixture(scope="module")
def model():
    g = torch.Generator().manual_seed(0)
    data = stateless_pairs(saturated_actions(2000, g))
    cfg = DiffusionConfig.paper(horizon=1, unet=UNet1DConfig(dim=16), lr=1e-2, batch_size=128, num_knots=64,
                                sampler={"num_steps": 8})  # the CDF normaliser these bounds tests are about
    m = TrajectoryDiffusion.from_data(data, cfg)
    m.fit(steps=150, generator=g, progress=False)
    return m, data


def normalised_data(model, data):
    """The data's own channels, normalised: ``x_bar`` as the denoiser would ideally return it."""
    x = model.layout.to_channels(data).unsqueeze(-1)  # [T, C, 1]
    return model.normalizer(x)


def test_score_is_nonzero_on_saturated_actions_where_the_old_one_was_zero(model):
    m, data = model
    acts = m.layout.action_channels
    z = normalised_data(m, data)
    a_bar = m.normalizer.inverse(z)[:, acts]
    sat = a_bar.abs() == 1.0
    assert 0.38 < float(sat.float().mean()) < 0.42  # ~40 % of the entries sit exactly at +-1

    policy = deterministic([[0.0], [0.0]])  # interior actions: mu = 0
    g = PolicyGuidance(policy).gradient(z, m.layout, m.normalizer)
    assert g.shape == (data.shape[0], 2, 1)
    # Gaussian surrogate, std 1: grad_a log pi = mu - a = -a, on every entry, saturated or not
    torch.testing.assert_close(g, -a_bar)
    assert bool((g[sat] != 0).all()) and bool((g[sat].sign() == -a_bar[sat].sign()).all())

    old = ThroughNormaliser(policy).gradient(z, m.layout, m.normalizer)
    assert float((old[sat] == 0).float().mean()) == 1.0  # blind on every saturated entry
    assert float((old[~sat] != 0).float().mean()) > 0.99

    # TanhNormal (open support): the straight-through clamp scores a = +-1 at the edge of the
    # box; before, the clamp's zero slope gave no gradient there either
    g = PolicyGuidance(tanh_normal([[0.0], [0.0]], 0.5)).gradient(z, m.layout, m.normalizer)
    assert bool(torch.isfinite(g).all())
    assert bool((g[sat].sign() == -a_bar[sat].sign()).all())


def test_score_pointing_out_of_the_box_is_projected_away(model):
    m, data = model
    acts = m.layout.action_channels
    z = normalised_data(m, data)
    a_bar = m.normalizer.inverse(z)[:, acts]
    g = PolicyGuidance(deterministic([[3.0], [3.0]])).gradient(z, m.layout, m.normalizer)
    at_high, at_low = a_bar == 1.0, a_bar == -1.0
    assert bool((g[at_high] == 0).all())  # mu - a = 2 > 0: the action cannot go above +1
    torch.testing.assert_close(g[at_low], torch.full_like(g[at_low], 4.0))  # inward: kept
    inside = ~(at_high | at_low)
    torch.testing.assert_close(g[inside], 3.0 - a_bar[inside])


def test_guided_samples_leave_the_bounds_and_gain_likelihood(model):
    m, _ = model
    acts = m.layout.action_channels
    policy = deterministic([[0.0], [0.0]])
    score = PolicyGuidance(policy)

    def run(guidance):
        x = m.sample_channels(256, guidance=guidance, generator=torch.Generator().manual_seed(1))
        lp = score.trajectory_log_prob(m.layout.from_channels(x), m.layout).mean()
        return x, float(lp), float((x[:, acts].abs() >= 1.0).float().mean())

    x0, lp0, sat0 = run(None)
    x_zero, _, _ = run(PolicyGuidance(policy, scale=0.0))
    assert torch.equal(x_zero, x0)  # lambda = 0 is unguided sampling, bit for bit
    _, lp_new, sat_new = run(PolicyGuidance(policy, scale=3.0))
    _, lp_old, sat_old = run(ThroughNormaliser(policy, scale=3.0))
    # measured: unguided lp -0.57 with 42 % of entries at +-1; lambda = 3 through the normaliser
    # -0.28 and 24 %; w.r.t. the constrained actions -0.07 and 1 %
    assert sat0 > 0.35
    assert sat_new < 0.08 and sat_new < sat_old - 0.1
    assert lp_new > lp0 + 0.3 and lp_new > lp_old + 0.1


def test_non_finite_score_is_reported_and_only_those_trajectories_are_unguided(model):
    m, _ = model

    def log_prob(policy, td):  # [B, H]: NaN for trajectory 0 only
        lp = -0.5 * td.get(ACT).pow(2).flatten(2).sum(-1)
        factor = torch.ones_like(lp)
        factor[0] = float("nan")  # the gradient of trajectory 0 is NaN times the score
        return lp * factor

    hook = PolicyGuidance(deterministic([[0.0], [0.0]]), scale=1.0, log_prob=log_prob).step_hook(
        m.layout, m.normalizer)
    x_hat = torch.randn(5, m.layout.num_channels, 1, generator=torch.Generator().manual_seed(0))
    message = r"2 non-finite entries .* in 1 of 5 trajectories at denoising step 3 of 8"
    with pytest.warns(GuidanceWarning, match=message):
        out = hook(x_hat, x_hat, torch.ones(5), 3, 8)
    assert bool(torch.isfinite(out).all())
    assert torch.equal(out[0], x_hat[0])  # no guidance for the trajectory with a NaN score
    acts = m.layout.action_channels
    moved = (out[1:, acts] - x_hat[1:, acts]).flatten(1).norm(dim=1)
    lam_3 = float(guidance_schedule("cosine", 8)[3])  # lambda = 1
    torch.testing.assert_close(moved, torch.full_like(moved, lam_3))  # the others: a step of lambda_n


def test_policy_is_scored_in_recurrent_mode():
    td = stateless_pairs(torch.zeros(4, 2)).unsqueeze(1)  # [4, 1] windows
    for policy in (deterministic([[0.1], [0.2]]), tanh_normal([[0.1], [0.2]], 0.5)):
        inner = next(mod for mod in policy.modules() if isinstance(mod, ConstantMean))
        lp = policy_log_prob(policy, td.select(OBS, ACT), ACT)
        assert lp.shape == (4, 1)
        assert inner.modes == [True]
        assert recurrent_mode() is None  # restored outside: the module's own default
