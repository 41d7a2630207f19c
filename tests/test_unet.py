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
