"""EDM training loss (Karras et al., 2022, eq. (8) with the log-normal sigma distribution)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torchrl_coda.diffusion.precond import EDMPrecond, edm_loss_weight
from torchrl_coda.diffusion.schedule import sample_training_sigma
from torchrl_coda.utils import randn


@dataclass
class EDMLossConfig:
    """Training-noise distribution of EDM (paper Table: "Noise distribution (training)").

    Attributes:
        P_mean: mean of ``ln sigma``. Default -0.5 = -1.2 + ln 2: EDM's -1.2 is set for data of
            std 0.5, the default z-scored windows have std ~1, so -0.5 trains at the same noise
            levels relative to the data (the paper's -1.2:
            :meth:`~torchrl_coda.diffusion.config.DiffusionConfig.paper`).
        P_std: std of ``ln sigma``.
        sigma_min: lower clip of the training noise.
        sigma_max: upper clip of the training noise.
    """

    P_mean: float = -0.5
    P_std: float = 1.2
    sigma_min: float = 0.002
    sigma_max: float = 80.0


def edm_loss(
    denoiser: EDMPrecond,
    x: torch.Tensor,
    config: EDMLossConfig | None = None,
    *,
    cond: torch.Tensor | None = None,
    cond_mask: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Weighted denoising loss ``E_sigma,n [ lambda(sigma) ||D(y + n; sigma) - y||^2 ]``.

    ``lambda(sigma) = (sigma^2 + sigma_data^2) / (sigma sigma_data)^2``; the squared error is
    averaged over channels and time, then over the batch.

    Args:
        denoiser: the preconditioned denoiser.
        x: clean normalised trajectories ``y`` of shape ``[B, C, H]``.
        config: training-noise distribution (``EDMLossConfig()`` when ``None``).
        cond: optional condition ``[B, Y]``.
        cond_mask: optional ``[B]`` bool, False where the condition is dropped.
        generator: source of the noise levels and of the noise (on any device: the noise is
            drawn where the generator lives and moved to ``x``'s device).

    Returns:
        Scalar loss.
    """
    config = config or EDMLossConfig()
    sigma = sample_training_sigma(
        (x.shape[0],),
        P_mean=config.P_mean,
        P_std=config.P_std,
        sigma_min=config.sigma_min,
        sigma_max=config.sigma_max,
        generator=generator,
        device=x.device,
        dtype=x.dtype,
    )
    noise = randn(x.shape, generator, device=x.device, dtype=x.dtype)
    denoised = denoiser(x + sigma.view(-1, 1, 1) * noise, sigma, cond, cond_mask)
    per_sample = (denoised - x).pow(2).flatten(1).mean(1)
    return (edm_loss_weight(sigma, denoiser.sigma_data) * per_sample).mean()
