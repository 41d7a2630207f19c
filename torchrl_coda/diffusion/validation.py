"""Held-out losses of a fitted model: the EDM loss on windows it never saw, and denoising errors per sigma.

Both run the EMA denoiser (the one that samples) without gradients, from a seeded generator of
their own, so successive calls during a fit are comparable and leave the fit's stream alone.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_coda.data.trajectories import MASK
from torchrl_coda.diffusion.loss import edm_loss


def normalised_windows(model, windows: TensorDictBase) -> torch.Tensor:
    """``[n, C, H]`` real windows ``[n, H]`` in the network's coordinates (the model's ``codec``)."""
    x = model.layout.to_channels(windows.exclude(MASK).to(model.device))
    return model.codec(x)


@torch.no_grad()
def validation_loss(model, windows: TensorDictBase, seed: int = 0, repeats: int = 4) -> float:
    """The EDM training loss (same sigma distribution and weighting) on ``windows``, averaged over ``repeats`` draws."""
    x = normalised_windows(model, windows)
    gen = torch.Generator().manual_seed(seed)
    net = model.ema.module
    return float(torch.stack([edm_loss(net, x, model.config.loss, generator=gen) for _ in range(repeats)]).mean())


@torch.no_grad()
def denoising_error(model, windows: TensorDictBase, sigmas=(0.5, 1.0, 2.0), seed: int = 0) -> dict:
    """RMS of ``D(x + sigma n; sigma) - x`` (normalised units) at each fixed ``sigma``."""
    x = normalised_windows(model, windows)
    gen = torch.Generator().manual_seed(seed)
    net, out = model.ema.module, {}
    for s in sigmas:
        noise = torch.randn(x.shape, generator=gen).to(x.device)
        sigma = torch.full((x.shape[0],), float(s), device=x.device)
        out[f"{s:g}"] = float((net(x + s * noise, sigma) - x).pow(2).mean().sqrt())
    return out
