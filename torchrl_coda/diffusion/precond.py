"""EDM preconditioning (Karras et al., 2022, Table 1 and eq. (7))."""

from __future__ import annotations

import torch
from torch import nn


def edm_coefficients(sigma: torch.Tensor, sigma_data: float | torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The four preconditioning coefficients of EDM.

    ``c_skip = sd^2/(s^2+sd^2)``, ``c_out = s sd/sqrt(s^2+sd^2)``, ``c_in = 1/sqrt(s^2+sd^2)``,
    ``c_noise = ln(s)/4``.

    Args:
        sigma: noise levels, any shape.
        sigma_data: std of the (normalised) data.

    Returns:
        ``(c_skip, c_out, c_in, c_noise)``, each shaped like ``sigma``.
    """
    sd2 = sigma_data**2
    var = sigma**2 + sd2
    c_skip = sd2 / var
    c_out = sigma * sigma_data / var.sqrt()
    c_in = var.rsqrt()
    c_noise = sigma.log() / 4
    return c_skip, c_out, c_in, c_noise


def edm_loss_weight(sigma: torch.Tensor, sigma_data: float | torch.Tensor) -> torch.Tensor:
    """EDM loss weight ``lambda(sigma) = (sigma^2 + sd^2) / (sigma sd)^2`` (= 1/c_out^2)."""
    return (sigma**2 + sigma_data**2) / (sigma * sigma_data) ** 2


class EDMPrecond(nn.Module):
    """Denoiser ``D(x; sigma) = c_skip x + c_out F(c_in x; c_noise, cond)``.

    A network that offers ``net.preconditioned(x, c_skip, c_out, c_in, c_noise, cond, cond_mask)``
    (as :class:`~torchrl_coda.diffusion.unet1d.TemporalUNet1D` does) computes the same ``D`` with
    the per-sample scalings folded into its first and last layers; any other network is called
    as ``F`` and scaled here.

    Args:
        net: the raw network ``F(x [B, C, H], c_noise [B], cond [B, Y] | None, cond_mask [B] | None)
            -> [B, C, H]``.
        sigma_data: std of the normalised training data (DESIGN §4: logit-uniform data has
            std pi/sqrt(3), not 1). Stored as a buffer so it travels with the weights.
    """

    def __init__(self, net: nn.Module, sigma_data: float):
        super().__init__()
        if not sigma_data > 0:
            raise ValueError(f"sigma_data must be > 0, got {sigma_data}")
        self.net = net
        self.register_buffer("sigma_data", torch.tensor(float(sigma_data)))

    def forward(
        self,
        x: torch.Tensor,
        sigma: torch.Tensor | float,
        cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Denoise.

        Args:
            x: noisy trajectories ``[B, C, H]``.
            sigma: noise level, scalar or ``[B]``.
            cond: optional condition ``[B, Y]``; ``None`` is the unconditional model.
            cond_mask: optional ``[B]`` bool, False where the condition is dropped
                (classifier-free training); ignored without ``cond``.

        Returns:
            Denoised estimate ``[B, C, H]``.
        """
        sigma = torch.as_tensor(sigma, dtype=x.dtype, device=x.device).reshape(-1)
        sigma = sigma.expand(x.shape[0])
        c_skip, c_out, c_in, c_noise = edm_coefficients(sigma, self.sigma_data)
        fused = getattr(self.net, "preconditioned", None)
        if fused is not None:
            return fused(x, c_skip, c_out, c_in, c_noise, cond, cond_mask)
        view = (-1, 1, 1)
        f = self.net(c_in.view(view) * x, c_noise, cond, cond_mask)
        return c_skip.view(view) * x + c_out.view(view) * f
