"""Noise levels of EDM (Karras et al., 2022): the sampling schedule and the training distribution."""

from __future__ import annotations

import torch

from torchrl_coda.utils import randn


def karras_sigmas(
    num_steps: int = 40,
    sigma_min: float = 0.002,
    sigma_max: float = 80.0,
    rho: float = 7.0,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """EDM sampling schedule, eq. (5) of Karras et al. (2022).

    ``sigma_i = (sigma_max^(1/rho) + i/(N-1) (sigma_min^(1/rho) - sigma_max^(1/rho)))^rho`` for
    ``i < N``, followed by ``sigma_N = 0``.

    Args:
        num_steps: N, the number of noise levels before the final zero.
        sigma_min: the last non-zero level.
        sigma_max: the first level, also the std of the initial noise.
        rho: schedule curvature.
        device: device of the result.
        dtype: dtype of the result (float64 keeps the endpoints exact; the sampler casts).

    Returns:
        Tensor of shape ``[N + 1]``, decreasing, ``[sigma_max, ..., sigma_min, 0]``.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if not 0 < sigma_min <= sigma_max:
        raise ValueError(f"need 0 < sigma_min <= sigma_max, got {sigma_min}, {sigma_max}")
    if num_steps == 1:
        ramp = torch.zeros(1, dtype=dtype, device=device)
    else:
        ramp = torch.arange(num_steps, dtype=dtype, device=device) / (num_steps - 1)
    min_inv, max_inv = sigma_min ** (1.0 / rho), sigma_max ** (1.0 / rho)
    sigmas = (max_inv + ramp * (min_inv - max_inv)) ** rho
    return torch.cat([sigmas, sigmas.new_zeros(1)])


def sample_training_sigma(
    shape: tuple[int, ...] | torch.Size,
    *,
    P_mean: float = -1.2,
    P_std: float = 1.2,
    sigma_min: float = 0.002,
    sigma_max: float = 80.0,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Training noise levels, ``ln sigma ~ N(P_mean, P_std^2)`` clipped to ``[sigma_min, sigma_max]``.

    Args:
        shape: shape of the result (usually ``[B]``).
        P_mean: mean of ``ln sigma``.
        P_std: std of ``ln sigma``.
        sigma_min: lower clip.
        sigma_max: upper clip.
        generator: source of randomness (drawn on its own device, then moved to ``device``).

    Returns:
        Tensor of noise levels with the given shape.
    """
    ln_sigma = randn(shape, generator, device=device, dtype=dtype) * P_std + P_mean
    return ln_sigma.exp().clamp(sigma_min, sigma_max)
