"""CDF + logit normaliser (DESIGN §4)."""

import math

import pytest
import torch

from torchrl_coda.data.normalization import CDFNormalizer


@pytest.fixture
def data(generator):
    t = 20_000
    return torch.stack(
        [
            torch.rand(t, generator=generator) * 2 - 1,  # action-like, bounded
            (torch.rand(t, generator=generator) < 0.1).float(),  # done flag
            torch.randn(t, generator=generator).exp() * 3,  # skewed
            torch.full((t,), 2.5),  # constant channel
            torch.randint(-1, 2, (t,), generator=generator).float(),  # heavy ties incl. bounds
        ],
        dim=1,
    )


def test_round_trip_bounds_and_finiteness(data):
    n = CDFNormalizer(5, channel_dim=-1).fit(data)
    z = n(data)
    assert torch.isfinite(z).all()
    back = n.inverse(z)
    span = data.max(0).values - data.min(0).values
    err = (back - data).abs().max(0).values
    assert bool((err <= 1e-4 * span.clamp_min(1) + 1e-6).all()), err
    # the data's min and max map to finite values and back exactly onto the bounds
    ext = torch.stack([data.min(0).values, data.max(0).values])
    assert torch.isfinite(n(ext)).all()
    assert torch.allclose(n.inverse(n(ext)), ext, atol=1e-5)
    # any latent, however extreme, lands inside [min, max] of the data
    wild = torch.tensor([[-1e4] * 5, [1e4] * 5, [float("inf")] * 5, [-float("inf")] * 5])
    x = n.inverse(wild)
    assert bool((x >= data.min(0).values).all()) and bool((x <= data.max(0).values).all())
    assert x[1, 0] <= 1.0 and x[0, 0] >= -1.0


def test_uniformisation_gives_logistic_scale(data):
    n = CDFNormalizer(5, channel_dim=-1).fit(data)
    z = n(data)
    # logit of a uniform variable has std pi / sqrt(3) (DESIGN §4), for continuous channels
    for c in (0, 2):
        assert z[:, c].std().item() == pytest.approx(math.pi / math.sqrt(3), rel=0.03)
        assert z[:, c].mean().item() == pytest.approx(0.0, abs=0.05)
    assert z[:, 3].std().item() < 1e-6


def test_ties_map_to_step_middle_and_threshold(data):
    n = CDFNormalizer(5, channel_dim=-1).fit(data)
    u = n.cdf(torch.tensor([[0.0, 0.0, 1.0, 2.5, 0.0], [0.0, 1.0, 1.0, 2.5, 0.0]]))
    p_zero = (data[:, 1] == 0).float().mean().item()
    assert u[0, 1].item() == pytest.approx(p_zero / 2, abs=0.01)
    assert u[1, 1].item() == pytest.approx((1 + p_zero) / 2, abs=0.01)
    flags = n.inverse(n(data))[:, 1]
    assert torch.equal(flags > 0.5, data[:, 1] > 0.5)


def test_inverse_is_differentiable(data):
    n = CDFNormalizer(5, channel_dim=-1).fit(data)
    z = torch.randn(64, 5, requires_grad=True)
    n.inverse(z)[:, 0].sum().backward()
    g = z.grad[:, 0]
    assert torch.isfinite(g).all() and bool((g > 0).all())  # monotone, nonzero slope
    assert z.grad[:, 3].abs().max() == 0  # constant channel has no slope


def test_channel_dim_for_trajectories(data):
    n = CDFNormalizer(5).fit(data)  # channel_dim=-2: [B, C, H]
    x = data[:300].reshape(100, 3, 5).transpose(1, 2)
    assert torch.allclose(n(x), n.__class__(5, channel_dim=-1).fit(data)(data[:300]).reshape(100, 3, 5).transpose(1, 2))


def test_state_dict_round_trip(data):
    n = CDFNormalizer(5, channel_dim=-1).fit(data)
    m = CDFNormalizer(5, channel_dim=-1)
    m.load_state_dict(n.state_dict())
    assert torch.equal(m(data[:10]), n(data[:10]))


def test_errors():
    n = CDFNormalizer(2, channel_dim=-1)
    with pytest.raises(RuntimeError, match="not fitted"):
        n(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="empty"):
        n.fit(torch.zeros(0, 2))
    with pytest.raises(ValueError, match=r"non-finite values in channels \[1\]"):
        n.fit(torch.tensor([[0.0, float("nan")], [1.0, 2.0]]))
    with pytest.raises(ValueError, match=r"\[T, 2\]"):
        n.fit(torch.zeros(4, 3))


def test_step_unit_is_the_smaller_of_spread_and_one_step_change():
    """normalizer="step": a channel that moves little per step is measured in its step, a jumpy one
    keeps its std, a constant one stays exact; the map is affine and inverts; steps are required."""
    from torchrl_coda.data.normalization import StandardNormalizer, make_normalizer

    g = torch.Generator().manual_seed(0)
    slow = torch.cumsum(torch.randn(3000, generator=g) * 0.01, 0)  # a root's pitch: drifts slowly
    jumpy = torch.randn(3000, generator=g)  # a joint velocity: decorrelates within a step
    x = torch.stack([slow, jumpy, torch.full_like(slow, 4.0)], 1).double()
    steps = x[1:] - x[:-1]
    norm = make_normalizer("step", 3).fit(x, steps=steps)
    spread, step = x.std(0, correction=0), steps.std(0, correction=0)
    torch.testing.assert_close(norm.std[0], step[0])  # 0.01-ish, not the drift's spread
    assert float(norm.std[0]) < 0.2 * float(spread[0])
    torch.testing.assert_close(norm.std[1], spread[1])  # its step (about sqrt 2 x) is wider: the std stays
    assert bool(norm.constant[2])
    z = norm(x.T[None])
    torch.testing.assert_close(norm.inverse(z)[0].T, x)
    assert bool((norm.inverse(torch.randn(2, 3, 5))[:, 2] == 4.0).all())
    with pytest.raises(ValueError, match="needs steps"):
        make_normalizer("step", 3).fit(x)
    with pytest.raises(ValueError, match="unit must be"):
        StandardNormalizer(3, unit="delta")
    # the z-score ignores steps: the same std as without them
    torch.testing.assert_close(make_normalizer("standard", 3).fit(x, steps=steps).std, spread.clamp_min(1e-3))
    # "step_sqrt": the geometric mean of the std and the step unit, between the two
    capped = make_normalizer("step_sqrt", 3).fit(x, steps=steps)
    torch.testing.assert_close(capped.std[0], (spread[0] * step[0]).sqrt())
    assert float(norm.std[0]) < float(capped.std[0]) < float(spread[0])
    torch.testing.assert_close(capped.std[1], spread[1])  # no magnification where the step is wider
    torch.testing.assert_close(capped.inverse(capped(x.T[None]))[0].T, x)
    with pytest.raises(ValueError, match="'step_sqrt'.*needs steps"):
        make_normalizer("step_sqrt", 3).fit(x)


def test_model_with_the_step_unit_fits_on_steps_inside_episodes_and_reloads(tmp_path):
    """A model's "step" normaliser reads one-step changes inside windows only (never across an episode
    end), is no wider than the z-score on any channel, and a saved model samples the same after loading."""
    from tiny_models import mamujoco_data, tiny_config
    from torchrl_coda import DiffusionConfig, TrajectoryDiffusion
    from torchrl_coda.diffusion.unet1d import UNet1DConfig

    data = mamujoco_data()
    step = TrajectoryDiffusion.from_data(data, tiny_config(6, unet=UNet1DConfig(dim=16), batch_size=32,
                                                          normalizer="step"), seed=0)
    zscore = TrajectoryDiffusion.from_data(data, tiny_config(6, unet=UNet1DConfig(dim=16), batch_size=32,
                                                            normalizer="standard"), seed=0)
    assert bool((step.normalizer.std <= zscore.normalizer.std + 1e-12).all())
    # the expected units, from the episodes' own one-step changes
    raw = step._data["raw"]
    ep = data["episode"]
    inside = (ep[1:] == ep[:-1]).nonzero().flatten()
    starts = step._data["starts"]
    rows = torch.unique((starts[:, None] + torch.arange(5)).reshape(-1))
    assert set(rows.tolist()) <= set(inside.tolist())
    expected = torch.minimum(zscore.normalizer.std, (raw[rows + 1] - raw[rows]).double().std(0, correction=0))
    varies = ~step.normalizer.constant
    torch.testing.assert_close(step.normalizer.std[varies], expected[varies])
    step.fit(steps=3, generator=torch.Generator().manual_seed(0), progress=False, checkpoint_path=tmp_path / "m.pt")
    a = step.sample(6, generator=torch.Generator().manual_seed(1))
    again = TrajectoryDiffusion.load(tmp_path / "m.pt")
    assert again.config.normalizer == "step" and again.normalizer.unit == "step"
    torch.testing.assert_close(again.sample(6, generator=torch.Generator().manual_seed(1))["state"], a["state"])
    with pytest.raises(ValueError, match="one of"):
        DiffusionConfig(normalizer="delta")
