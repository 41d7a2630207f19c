"""TrajectoryDiffusion end to end on a 2-D mixture: fit, sample, guide, condition, save/load."""

import copy
import dataclasses

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.modules import ProbabilisticActor, TanhNormal

from helpers import random_episodes, stateless_pairs
from torchrl_coda.diffusion.guidance import PolicyGuidance
from torchrl_coda.diffusion.model import DiffusionConfig, TrajectoryDiffusion
from torchrl_coda.diffusion.unet1d import UNet1DConfig

MODES = torch.tensor([[0.5, 0.5], [-0.5, -0.5]])


def mixture(n, generator):
    a = MODES[torch.randint(2, (n,), generator=generator)] + 0.1 * torch.randn(n, 2, generator=generator)
    return a.clamp(-1, 1)


def small_config(**kw):
    base = dict(horizon=1, unet=UNet1DConfig(dim=32), lr=1e-2, batch_size=256, sampler={"num_steps": 20})
    base.update(kw)
    return DiffusionConfig.paper(**base)  # the polynomial games' settings


@pytest.fixture(scope="module")
def trained():
    g = torch.Generator().manual_seed(0)
    data = stateless_pairs(mixture(4000, g))
    model = TrajectoryDiffusion.from_data(data, small_config())
    losses = model.fit(steps=1200, generator=g, progress=False)
    return model, data, losses


class ConstantMean(torch.nn.Module):
    def __init__(self, mean):
        super().__init__()
        self.mean = torch.as_tensor(mean, dtype=torch.float32)

    def forward(self, obs):
        return self.mean.view(1, -1, 1).expand(*obs.shape[:-1], 1).clone()


def deterministic_policy(mean):
    return TensorDictModule(ConstantMean(mean), in_keys=[("agent", "observation")], out_keys=[("agent", "action")])


def tanh_normal_policy(mean, scale=0.3):
    class Params(torch.nn.Module):
        def forward(self, obs):
            loc = torch.atanh(torch.as_tensor(mean)).view(1, -1, 1).expand(*obs.shape[:-1], 1)
            return loc.clone(), torch.full_like(loc, scale)

    module = TensorDictModule(Params(), in_keys=[("agent", "observation")], out_keys=[("agent", "loc"), ("agent", "scale")])
    return ProbabilisticActor(module, in_keys=[("agent", "loc"), ("agent", "scale")], out_keys=[("agent", "action")],
                              distribution_class=TanhNormal, return_log_prob=False)


def gaussian_loglik(td, mean):
    a = td["agent", "action"].reshape(td.shape[0], -1)
    return (-0.5 * (a - torch.tensor(mean)).pow(2).sum(-1)).mean().item()


def test_loss_decreases_and_samples_lie_on_the_mixture(trained):
    model, data, losses = trained
    assert sum(losses[-100:]) / 100 < 0.75 * sum(losses[:20]) / 20
    s = model.sample(3000, generator=torch.Generator().manual_seed(1))
    assert s.batch_size == (3000, 1)
    a = s["agent", "action"][:, 0, :, 0]
    assert bool((a.abs() <= 1).all())
    # moments of the mixture: mean 0, std ~0.51, E[ax ay] = 0.25 + ~0, modes agree in sign
    assert torch.allclose(a.mean(0), torch.zeros(2), atol=0.1)
    assert torch.allclose(a.std(0), torch.full((2,), 0.51), atol=0.08)
    assert (a[:, 0] * a[:, 1]).mean().item() == pytest.approx(0.25, abs=0.06)
    assert ((a[:, 0] > 0) == (a[:, 1] > 0)).float().mean().item() > 0.85
    # the reward channel follows the actions it was trained with
    r = s["next", "agent", "reward"][:, 0, 0, 0]
    assert torch.corrcoef(torch.stack([r, a[:, 0] * a[:, 1]]))[0, 1] > 0.5
    assert bool(s["next", "terminated"].all())


def test_same_generator_same_samples(trained):
    model, *_ = trained
    a = model.sample_channels(64, generator=torch.Generator().manual_seed(3))
    b = model.sample_channels(64, generator=torch.Generator().manual_seed(3))
    c = model.sample_channels(64, generator=torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_zero_guidance_is_bitwise_unguided(trained):
    model, *_ = trained
    policy = deterministic_policy([0.5, -0.5])
    a = model.sample_channels(64, generator=torch.Generator().manual_seed(5))
    b = model.sample_channels(64, guidance=PolicyGuidance(policy, scale=0.0), generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)


@pytest.mark.parametrize("kind", ["deterministic", "tanh_normal"])
def test_guidance_raises_policy_likelihood_with_scale(trained, kind):
    model, *_ = trained
    target = [0.5, -0.5]  # off the data's modes: guidance must move samples toward it
    policy = deterministic_policy(target) if kind == "deterministic" else tanh_normal_policy(target)
    lls = []
    for lam in (0.0, 0.02, 0.05, 0.1):
        s = model.sample(1500, guidance=PolicyGuidance(policy, scale=lam), generator=torch.Generator().manual_seed(6))
        assert torch.isfinite(s["agent", "action"]).all()
        lls.append(gaussian_loglik(s, target))
    assert all(b > a for a, b in zip(lls, lls[1:])), lls


def test_bf16_autocast_matches_fp32_in_moments_and_guided_likelihood(trained):
    model, *_ = trained
    bf16 = copy.deepcopy(model)
    bf16.config = dataclasses.replace(model.config, autocast="bfloat16")
    a32, a16 = (m.sample(3000, generator=torch.Generator().manual_seed(1))["agent", "action"][:, 0, :, 0]
                for m in (model, bf16))
    assert a16.dtype == torch.float32 and not torch.equal(a32, a16)  # another path, same distribution
    assert torch.allclose(a16.mean(0), a32.mean(0), atol=0.01)
    assert torch.allclose(a16.std(0), a32.std(0), atol=0.01)
    assert (a16[:, 0] * a16[:, 1]).mean().item() == pytest.approx((a32[:, 0] * a32[:, 1]).mean().item(), abs=0.005)
    target = [0.5, -0.5]
    ll = {}
    for name, m in (("fp32", model), ("bf16", bf16)):
        for lam in (0.0, 0.05):
            s = m.sample(1500, guidance=PolicyGuidance(deterministic_policy(target), scale=lam),
                         generator=torch.Generator().manual_seed(6))
            ll[name, lam] = gaussian_loglik(s, target)
    # guidance moves bf16 samples as it moves fp32 ones (a 0.02 gain; the precisions differ by < 0.003)
    for lam in (0.0, 0.05):
        assert ll["bf16", lam] == pytest.approx(ll["fp32", lam], abs=0.003), ll
    assert ll["bf16", 0.05] - ll["bf16", 0.0] > 0.01, ll


def test_guidance_is_stateless_and_keeps_policy_mode(trained):
    model, *_ = trained
    policy = deterministic_policy([0.5, 0.5])
    policy.train()
    model.sample(8, guidance=PolicyGuidance(policy, scale=0.5))
    assert policy.training
    with pytest.raises(ValueError, match="finite and >= 0"):
        PolicyGuidance(policy, scale=-1.0)
    with pytest.raises(ValueError, match="finite and >= 0"):
        PolicyGuidance(policy, scale=float("nan"))


def test_policy_output_shape_mismatch_is_named(trained):
    model, *_ = trained

    class Wrong(torch.nn.Module):
        def forward(self, obs):
            return torch.zeros(*obs.shape[:-2], 3, 1)

    bad = TensorDictModule(Wrong(), in_keys=[("agent", "observation")], out_keys=[("agent", "action")])
    with pytest.raises(ValueError, match="policy output"):
        model.sample(4, guidance=PolicyGuidance(bad, scale=0.5))


def test_save_load_round_trip(trained, tmp_path):
    model, *_ = trained
    path = tmp_path / "model.pt"
    model.save(path)
    loaded = TrajectoryDiffusion.load(path)
    assert loaded.step == model.step
    g = lambda: torch.Generator().manual_seed(9)  # noqa: E731
    assert torch.equal(loaded.sample_channels(32, generator=g()), model.sample_channels(32, generator=g()))
    # a checkpoint of another configuration is refused by name
    other = TrajectoryDiffusion.from_data(random_episodes(2, 6), DiffusionConfig(horizon=3, batch_size=8))
    with pytest.raises(ValueError, match="layout"):
        other.load_state(torch.load(path, weights_only=False))
    # a truncated file is reported as such
    raw = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        TrajectoryDiffusion.load(tmp_path / "cut.pt")


def test_cfg_samples_follow_the_condition():
    g = torch.Generator().manual_seed(0)
    data = stateless_pairs(mixture(4000, g))
    model = TrajectoryDiffusion.from_data(data, small_config(cond_dim=2))

    def noisy_action(windows, gen):  # y ~ N(a, 0.2^2): a Gaussian policy likelihood (DESIGN §5)
        a = windows["agent", "action"][:, 0, :, 0]
        return a + 0.2 * torch.randn(a.shape, generator=gen)

    model.fit(steps=1000, condition=noisy_action, generator=g, progress=False)
    for y in ([0.5, 0.5], [-0.5, -0.5]):
        s = model.sample(800, cond=torch.tensor(y), cfg_scale=1.0, generator=torch.Generator().manual_seed(2))
        a = s["agent", "action"][:, 0, :, 0]
        assert torch.allclose(a.mean(0), torch.tensor(y), atol=0.15), (y, a.mean(0))
    with pytest.raises(ValueError, match="cond must be"):
        model.sample(4, cond=torch.zeros(3))


def test_bad_data_errors_name_the_field():
    t = 50
    base = random_episodes(5, 10)
    cfg = DiffusionConfig(horizon=4, batch_size=8)
    bad = base.clone()
    bad["agent", "observation"][3, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"'agent', 'observation'.*NaN"):
        TrajectoryDiffusion.from_data(bad, cfg)
    bad = base.clone()
    bad["agent", "action"][0, 0, 0] = 1.5
    with pytest.raises(ValueError, match=r"'agent', 'action'.*outside the action bounds"):
        TrajectoryDiffusion.from_data(bad, cfg)
    with pytest.raises(ValueError, match="longer than every episode"):
        TrajectoryDiffusion.from_data(base, DiffusionConfig(horizon=11))
    no_ends = base.exclude("episode")
    no_ends["next", "done"].zero_()
    with pytest.raises(ValueError, match="no episode ends"):
        TrajectoryDiffusion.from_data(no_ends, cfg)
    with pytest.raises(ValueError, match="empty"):
        TrajectoryDiffusion.from_data(base[:0], cfg)
    assert base.shape[0] == t
