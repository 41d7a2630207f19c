"""EDM pieces: schedule, preconditioning, loss, sampler (DESIGN §4)."""


import pytest
import torch

from torchrl_coda.diffusion.precond import EDMPrecond, edm_coefficients, edm_loss_weight
from torchrl_coda.diffusion.sampler import heun_sampler
from torchrl_coda.diffusion.schedule import karras_sigmas, sample_training_sigma


def test_karras_schedule_endpoints_and_monotone():
    s = karras_sigmas(40, 0.002, 80.0, 7.0)
    assert s.shape == (41,)
    assert s[0].item() == pytest.approx(80.0, rel=1e-12)
    assert s[-2].item() == pytest.approx(0.002, rel=1e-12)
    assert s[-1].item() == 0.0
    assert bool((s[1:] < s[:-1]).all())
    # rho-th root is linear in i
    r = s[:-1] ** (1 / 7)
    assert torch.allclose(r[1:] - r[:-1], (r[1] - r[0]).expand(39), atol=1e-12)


def test_training_sigma_lognormal_and_clipped(generator):
    s = sample_training_sigma((200_000,), generator=generator, dtype=torch.float64)
    ln = s.log()
    assert ln.mean().item() == pytest.approx(-1.2, abs=0.02)
    assert ln.std().item() == pytest.approx(1.2, abs=0.02)
    assert s.min() >= 0.002 and s.max() <= 80.0


def test_preconditioning_limits():
    sd = 1.8
    small = torch.tensor([1e-8])
    c_skip, c_out, c_in, c_noise = edm_coefficients(small, sd)
    assert c_skip.item() == pytest.approx(1.0, abs=1e-12)
    assert c_out.item() == pytest.approx(0.0, abs=1e-7)
    big = torch.tensor([1e6])
    c_skip, c_out, c_in, _ = edm_coefficients(big, sd)
    assert c_skip.item() == pytest.approx(0.0, abs=1e-9)
    assert c_out.item() == pytest.approx(sd, rel=1e-6)
    # unit variance of the network input and of the training target (EDM eq. 7 derivation)
    s = torch.tensor([0.3, 1.0, 5.0])
    c_skip, c_out, c_in, c_noise = edm_coefficients(s, sd)
    assert torch.allclose(c_in**2 * (s**2 + sd**2), torch.ones(3))
    assert torch.allclose(c_noise, s.log() / 4)
    assert torch.allclose(edm_loss_weight(s, sd), 1 / c_out**2)


def test_precond_identity_at_zero_noise():
    net = torch.nn.Module()
    net.forward = lambda x, c_noise, cond, mask: torch.full_like(x, 123.0)
    d = EDMPrecond(net, 1.5)
    x = torch.randn(4, 3, 5)
    assert torch.allclose(d(x, torch.full((4,), 1e-9)), x, atol=1e-6)


def _gaussian_denoiser(mu, var):
    """Exact optimal denoiser of N(mu, var) per channel: E[x0 | x] = mu + var/(var+s^2) (x - mu)."""

    def denoise(x, sigma):
        s2 = sigma.view(-1, 1, 1) ** 2
        return mu + var / (var + s2) * (x - mu)

    return denoise


@pytest.mark.parametrize("churn", [0.0, 80.0])
def test_sampler_recovers_gaussian_with_exact_denoiser(churn):
    mu = torch.tensor([1.5, -2.0, 0.0]).view(1, 3, 1)
    var = torch.tensor([0.25, 4.0, 1.0]).view(1, 3, 1)
    g = torch.Generator().manual_seed(0)
    latents = torch.randn(20_000, 3, 2, generator=g, dtype=torch.float64)
    # the stochastic sampler is consistent: its discretisation error shrinks with N (at N = 40
    # full churn inflates the variance by ~6%), so it is checked with a fine schedule
    x = heun_sampler(
        _gaussian_denoiser(mu.double(), var.double()),
        latents,
        karras_sigmas(40 if churn == 0 else 200),
        S_churn=churn,
        S_noise=1.0,
        generator=g,
    )
    flat = x.transpose(1, 2).reshape(-1, 3)
    m, v = mu.flatten().double(), var.flatten().double()
    if churn == 0.0:
        # the ODE starts from N(0, sigma_max^2) rather than N(mu, var + sigma_max^2); the exact
        # probability-flow map x0 = mu + sqrt(var / (var + s^2)) (x - mu) carries that offset over
        shrink = (v / (v + 80.0**2)).sqrt()
        m, v = m * (1 - shrink), v * 80.0**2 / (v + 80.0**2)
    # (with churn the re-injected noise forgets the starting offset)
    assert torch.allclose(flat.mean(0), m, atol=0.02)
    assert torch.allclose(flat.var(0), v, rtol=0.035)


def test_sampler_calls_denoiser_2n_minus_1_times():
    calls = []

    def d(x, s):
        calls.append(float(s[0]))
        return torch.zeros_like(x)

    heun_sampler(d, torch.randn(2, 1, 1), karras_sigmas(10), S_churn=0.0)
    assert len(calls) == 2 * 10 - 1


def test_sampler_seeded_determinism():
    den = _gaussian_denoiser(torch.tensor(0.3), torch.tensor(0.5))
    outs = []
    for _ in range(2):
        g = torch.Generator().manual_seed(7)
        lat = torch.randn(64, 2, 3, generator=g)
        outs.append(heun_sampler(den, lat, karras_sigmas(12), S_churn=40.0, generator=g))
    assert torch.equal(outs[0], outs[1])
    g = torch.Generator().manual_seed(8)
    other = heun_sampler(den, torch.randn(64, 2, 3, generator=g), karras_sigmas(12), S_churn=40.0, generator=g)
    assert not torch.equal(outs[0], other)


def test_sampler_rejects_bad_schedule():
    with pytest.raises(ValueError, match="ending with 0"):
        heun_sampler(lambda x, s: x, torch.randn(1, 1, 1), torch.tensor([1.0, 0.5]))
