"""Temporal U-Net shapes, conditioning and gradients."""

import pytest
import torch

from torchrl_coda.diffusion.unet1d import TemporalUNet1D, UNet1DConfig


@pytest.mark.parametrize("horizon", [1, 2, 5, 20])
@pytest.mark.parametrize("dim", [16, 32])
def test_shapes_all_horizons(horizon, dim):
    net = TemporalUNet1D(7, horizon, cond_dim=2, config=UNet1DConfig(dim=dim))
    x = torch.randn(3, 7, horizon)
    out = net(x, torch.randn(3), torch.randn(3, 2), torch.tensor([True, False, True]))
    assert out.shape == x.shape


def test_zero_initialised_output_and_condition_effect(generator):
    net = TemporalUNet1D(4, 6, cond_dim=2)
    x = torch.randn(5, 4, 6, generator=generator)
    assert net(x, torch.zeros(5)).abs().max() == 0  # EDM starts as the identity skip
    torch.nn.init.normal_(net.out.linear.weight)
    y = torch.randn(5, 2, generator=generator)
    a = net(x, torch.zeros(5), y, torch.ones(5, dtype=torch.bool))
    b = net(x, torch.zeros(5), y, torch.zeros(5, dtype=torch.bool))
    c = net(x, torch.zeros(5))
    assert not torch.allclose(a, b)
    assert torch.allclose(b, c)  # a dropped condition is the unconditional model


def test_temporal_mixing_and_errors():
    net = TemporalUNet1D(3, 8)
    torch.nn.init.normal_(net.out.linear.weight)
    x = torch.zeros(1, 3, 8, requires_grad=True)
    net(x, torch.zeros(1))[0, :, 0].sum().backward()
    assert x.grad[0, :, 1:].abs().sum() > 0  # output at t=0 sees later steps
    with pytest.raises(ValueError, match=r"\[B, 3, 8\]"):
        net(torch.zeros(1, 3, 7), torch.zeros(1))
    with pytest.raises(ValueError, match="cond_dim=0"):
        net(torch.zeros(1, 3, 8), torch.zeros(1), torch.zeros(1, 2))


# ------------------------------------------------------------------ the fast forward vs the reference network

import importlib.util  # noqa: E402
from pathlib import Path  # noqa: E402

from torchrl_coda.diffusion.precond import EDMPrecond, edm_coefficients  # noqa: E402
from torchrl_coda.diffusion.unet1d import _upsample_cat  # noqa: E402

_spec = importlib.util.spec_from_file_location(
    "reference_unet", Path(__file__).resolve().parents[1] / "benchmarks" / "reference_unet.py")
reference_unet = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(reference_unet)

CASES = [  # (channels, horizon, cond_dim, config)
    (49, 20, 0, UNet1DConfig()),
    (49, 21, 0, UNet1DConfig()),
    (7, 1, 2, UNet1DConfig(dim=32)),
    (5, 2, 0, UNet1DConfig(dim=8)),
    (6, 11, 3, UNet1DConfig(dim=8, dim_mults=(1, 2, 3), emb_dim=12)),
    (4, 9, 0, UNet1DConfig(dim=8, dim_mults=(1,), kernel_size=5)),
]


def _random_pair(channels, horizon, cond_dim, config, seed=0):
    """A fast ``EDMPrecond(TemporalUNet1D)`` with random (non-zero) weights and the reference
    denoiser with the same ``state_dict``."""
    torch.manual_seed(seed)
    new = EDMPrecond(TemporalUNet1D(channels, horizon, cond_dim, config), 1.7)
    with torch.no_grad():
        for p in new.parameters():
            p.normal_(0.0, 0.3)
    return new, reference_unet.reference_denoiser_like(new)


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"C{c[0]}H{c[1]}y{c[2]}")
def test_fast_forward_equals_reference_network(case, generator):
    new, ref = _random_pair(*case)
    channels, horizon, cond_dim, _ = case
    b = 6
    x = torch.randn(b, channels, horizon, generator=generator) * 3
    sigma = torch.tensor([0.002, 0.05, 0.7, 1.8, 20.0, 80.0])
    cond = torch.randn(b, cond_dim, generator=generator) if cond_dim else None
    mask = torch.tensor([True, False] * 3) if cond_dim else None
    with torch.no_grad():
        want = ref(x, sigma, cond, mask)
        got = new(x, sigma, cond, mask)  # the fused preconditioned path
        assert got.is_contiguous()
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        # the raw network F alone (EDMPrecond's generic path uses it)
        _, _, c_in, c_noise = edm_coefficients(sigma, 1.7)
        torch.testing.assert_close(new.net(c_in.view(-1, 1, 1) * x, c_noise, cond, mask),
                                   ref.net(c_in.view(-1, 1, 1) * x, c_noise, cond, mask), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("case", CASES[:3] + CASES[4:5], ids=lambda c: f"C{c[0]}H{c[1]}y{c[2]}")
def test_fast_forward_gradients_equal_reference(case, generator):
    """Training goes through the same forward: the loss gradients match the reference's."""
    new, ref = _random_pair(*case)
    channels, horizon, cond_dim, _ = case
    x = torch.randn(4, channels, horizon, generator=generator)
    sigma = torch.tensor([0.1, 0.5, 2.0, 10.0])
    cond = torch.randn(4, cond_dim, generator=generator) if cond_dim else None
    grads = []
    for model in (new, ref):
        model.zero_grad()
        xg = x.clone().requires_grad_(True)
        (model(xg, sigma, cond) - x.flip(0)).square().sum().backward()
        grads.append([xg.grad] + [p.grad for p in model.parameters()])
    for g_new, g_ref in zip(*grads):
        torch.testing.assert_close(g_new, g_ref, rtol=1e-4, atol=1e-4)


def test_state_dict_is_the_reference_layout():
    """Same parameter names and shapes as before the fast forward: old checkpoints load as they are."""
    new, ref = _random_pair(49, 20, 2, UNet1DConfig())
    a, b = new.state_dict(), ref.state_dict()
    assert list(a) == list(b)
    assert all(a[k].shape == b[k].shape for k in a)
    fresh = EDMPrecond(TemporalUNet1D(49, 20, 2), 1.0)
    fresh.load_state_dict(b)  # a reference-era state dict, strict
    x = torch.randn(3, 49, 20)
    with torch.no_grad():
        torch.testing.assert_close(fresh(x, torch.ones(3)), ref(x, torch.ones(3)), rtol=1e-5, atol=1e-5)


def test_folded_weight_cache_follows_parameter_updates(generator):
    """Weight-only tensors are cached without autograd; any in-place change of a parameter
    (optimiser step, EMA update, load_state_dict) must rebuild them."""
    new, ref = _random_pair(7, 6, 0, UNet1DConfig(dim=8))
    x = torch.randn(3, 7, 6, generator=generator)
    s = torch.ones(3)
    with torch.no_grad():
        first = new(x, s)
        assert torch.equal(new(x, s), first)  # served from the cache
        for p in new.net.down[0].parameters():
            p.mul_(1.5)  # in place: bumps the version counter
        for p in ref.net.down[0].parameters():
            p.mul_(1.5)
        torch.testing.assert_close(new(x, s), ref(x, s), rtol=1e-5, atol=1e-5)
        assert not torch.allclose(new(x, s), first)
        new.load_state_dict(_random_pair(7, 6, 0, UNet1DConfig(dim=8), seed=1)[0].state_dict())
        ref.load_state_dict(new.state_dict())
        torch.testing.assert_close(new(x, s), ref(x, s), rtol=1e-5, atol=1e-5)
    opt = torch.optim.SGD(new.parameters(), lr=0.1)
    new(x, s).square().sum().backward()
    opt.step()
    ref.load_state_dict(new.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(new(x, s), ref(x, s), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("length", [1, 2, 3, 10, 20, 21])
def test_upsample_cat_is_nearest_upsampling(length):
    src = (length - 1) // 2 + 1
    h, skip = torch.randn(2, src, 3), torch.randn(2, length, 4)
    idx = torch.arange(length) * src // length  # nearest: step t reads floor(t L' / L)
    torch.testing.assert_close(_upsample_cat(h, skip), torch.cat([h[:, idx], skip], -1), rtol=0, atol=0)


def test_cache_under_inference_mode_and_input_gradients_of_frozen_weights(generator):
    """A frozen (EMA-like) network serves its cache in inference mode and under autograd w.r.t.
    the input, with the reference's input gradient."""
    new, ref = _random_pair(5, 7, 0, UNet1DConfig(dim=8))
    new.requires_grad_(False)
    ref.requires_grad_(False)
    x = torch.randn(2, 5, 7, generator=generator)
    s = torch.tensor([0.5, 3.0])
    with torch.inference_mode():
        a = new(x, s)  # builds nothing persistent in inference mode
    with torch.no_grad():
        b = new(x, s)  # builds the cache
    with torch.inference_mode():
        c = new(x, s)  # reads it
    assert torch.equal(a, b) and torch.equal(b, c)
    grads = []
    for model in (new, ref):
        xg = x.clone().requires_grad_(True)
        model(xg, s).square().sum().backward()
        grads.append(xg.grad)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-4, atol=1e-4)


def test_attention_block_starts_as_the_identity_and_mixes_time(generator):
    """``attention_heads`` adds a residual self-attention block after the middle block: built, it is the
    identity (zero output projection), so the network equals the convolution-only one with the same
    weights; trained away from zero, every step reads the whole window in one layer."""
    torch.manual_seed(0)
    plain = TemporalUNet1D(5, 21, config=UNet1DConfig(dim=16))
    torch.nn.init.normal_(plain.out.linear.weight)
    attn = TemporalUNet1D(5, 21, config=UNet1DConfig(dim=16, attention_heads=4))
    missing = attn.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert sorted(missing) == sorted(f"mid_attn.{k}" for k in attn.mid_attn.state_dict())
    x = torch.randn(3, 5, 21, generator=generator)
    with torch.no_grad():
        torch.testing.assert_close(attn(x, torch.ones(3)), plain(x, torch.ones(3)))
        torch.nn.init.normal_(attn.mid_attn.proj.weight, std=0.1)
        moved = attn(x, torch.ones(3))
    assert (moved - plain(x, torch.ones(3))).abs().max() > 1e-3
    # the block alone: the output at step 0 depends on the last step's input (one layer, no convolution)
    block = attn.mid_attn
    h = torch.randn(1, 11, 32, generator=generator, requires_grad=True)
    block(h)[0, 0].sum().backward()
    assert h.grad[0, -1].abs().sum() > 0
    with pytest.raises(ValueError, match="attention_heads"):
        UNet1DConfig(dim=16, attention_heads=5)  # 32 is not a multiple of 5


@pytest.mark.parametrize("kernel_size", [3, 5])
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("length", [2, 3, 4, 11, 21])
def test_training_convolution_is_the_convolution_and_its_gradient(kernel_size, stride, length, generator):
    """With a gradient needed on the CPU, temporal_conv runs as stacked time shifts times the weight
    (unet1d._ShiftedLinear): the same values as conv1d (zero padding, the stride's output length),
    and a backward that gradcheck accepts, with and without a bias."""
    import torch.nn.functional as F

    from torchrl_coda.diffusion import unet1d

    x = torch.randn(3, length, 4, generator=generator, dtype=torch.float64, requires_grad=True)
    w = torch.randn(6, kernel_size * 4, generator=generator, dtype=torch.float64, requires_grad=True)
    b = torch.randn(6, generator=generator, dtype=torch.float64, requires_grad=True)
    want = F.conv1d(x.transpose(1, 2), w.view(6, kernel_size, 4).permute(0, 2, 1), b, stride=stride,
                    padding=kernel_size // 2).transpose(1, 2)
    got = unet1d.temporal_conv(x, w, b, kernel_size, stride)
    assert got.grad_fn is not None and "ShiftedLinear" in type(got.grad_fn).__name__
    torch.testing.assert_close(got, want)
    assert torch.autograd.gradcheck(lambda *a: unet1d._ShiftedLinear.apply(*a, kernel_size, stride), (x, w, b))
    assert torch.autograd.gradcheck(lambda *a: unet1d._ShiftedLinear.apply(*a, None, kernel_size, stride), (x, w))
    with torch.no_grad():  # the sampling path (conv2d) gives the same values
        torch.testing.assert_close(unet1d.temporal_conv(x, w, b, kernel_size, stride), want)


def test_both_training_convolutions_give_the_same_gradients(monkeypatch, generator):
    """CPU_TRAINING_CONV picks the kernel a fit's backward runs, never its maths."""
    from torchrl_coda.diffusion import unet1d

    new, _ = _random_pair(*CASES[4])
    channels, horizon, cond_dim, _ = CASES[4]
    cond = torch.randn(4, cond_dim, generator=generator)
    x = torch.randn(4, channels, horizon, generator=generator)
    sigma = torch.tensor([0.1, 0.5, 2.0, 10.0])
    grads = {}
    for backend in ("im2col", "conv2d"):
        monkeypatch.setattr(unet1d, "CPU_TRAINING_CONV", backend)
        new.zero_grad()
        (new(x, sigma, cond) - x.flip(0)).square().sum().backward()
        grads[backend] = torch.cat([p.grad.flatten() for p in new.parameters()])
    torch.testing.assert_close(grads["im2col"], grads["conv2d"], rtol=1e-4, atol=1e-4)
    assert grads["im2col"].abs().sum() > 0
