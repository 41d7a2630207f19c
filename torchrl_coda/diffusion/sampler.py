"""Stochastic Heun sampler of EDM (Karras et al., 2022, Algorithm 2).

A stateless function of ``(denoiser, latents, sigmas, generator)``. Guidance plugs in as a
*step hook* called between the denoiser evaluation and the Euler step (CODA Algorithm 1,
lines "apply guidance to the noised actions"); with no hook this is EDM Algorithm 2 verbatim.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Protocol

import torch

from torchrl_coda.utils import randn

Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class StepHook(Protocol):
    """Moves the churned point ``x_hat`` after the denoiser has been evaluated there.

    Called once per step ``n`` as ``hook(x_hat, denoised, sigma_hat, n, num_steps)`` and
    returns the new ``x_hat``; the Euler direction ``d = (x_hat - denoised)/sigma_hat`` is
    computed *before* the hook and is not changed by it.
    """

    def __call__(
        self,
        x_hat: torch.Tensor,
        denoised: torch.Tensor,
        sigma_hat: torch.Tensor,
        step: int,
        num_steps: int,
    ) -> torch.Tensor: ...


@dataclass
class HeunSamplerConfig:
    """EDM Algorithm 2 settings.

    Defaults: N = 40 steps, sigma in [0.002, 80], rho = 7 (paper); the churn parameters are
    the SynthER / policy-guided-diffusion defaults (S_churn 80, S_min 0.05, S_noise 1.003)
    except the churn range's top, ``S_max = 5`` (theirs and :func:`heun_sampler`'s: 50): the
    high-noise steps, where a window's mode is chosen, stay deterministic (better coverage of
    rare behaviour) and the low-noise ones are still corrected (the MaMuJoCo realism ablation,
    ``docs/realism.md``; the paper's 50:
    :meth:`~torchrl_coda.diffusion.config.DiffusionConfig.paper`). ``S_churn = 0`` gives the
    deterministic Heun ODE sampler.
    """

    num_steps: int = 40
    sigma_min: float = 0.002
    sigma_max: float = 80.0
    rho: float = 7.0
    S_churn: float = 80.0
    S_min: float = 0.05
    S_max: float = 5.0
    S_noise: float = 1.003


def heun_sampler(
    denoiser: Denoiser,
    latents: torch.Tensor,
    sigmas: torch.Tensor,
    *,
    S_churn: float = 80.0,
    S_min: float = 0.05,
    S_max: float = 50.0,
    S_noise: float = 1.003,
    generator: torch.Generator | None = None,
    step_hook: StepHook | None = None,
) -> torch.Tensor:
    """Sample with EDM's stochastic Heun method (2N - 1 denoiser calls for N steps).

    For ``n = 0 .. N-1``::

        gamma_n = min(S_churn / N, sqrt(2) - 1) if S_min <= sigma_n <= S_max else 0
        sigma_hat = sigma_n (1 + gamma_n)
        x_hat = x_n + sqrt(sigma_hat^2 - sigma_n^2) S_noise eps,   eps ~ N(0, I)
        x_bar = D(x_hat; sigma_hat);  d = (x_hat - x_bar) / sigma_hat
        x_hat = step_hook(x_hat, x_bar, sigma_hat, n)               # guidance, if any
        x_{n+1} = x_hat + (sigma_{n+1} - sigma_hat) d
        if sigma_{n+1} != 0:                                        # Heun correction
            d' = (x_{n+1} - D(x_{n+1}; sigma_{n+1})) / sigma_{n+1}
            x_{n+1} = x_hat + (sigma_{n+1} - sigma_hat) (d + d') / 2

    Args:
        denoiser: ``D(x [B, C, H], sigma [B]) -> [B, C, H]``.
        latents: standard-normal noise ``[B, C, H]``; the start is ``latents * sigmas[0]``.
        sigmas: the schedule ``[N + 1]`` ending in 0 (see :func:`karras_sigmas`).
        S_churn, S_min, S_max, S_noise: EDM stochasticity parameters.
        generator: source of the churn noise (same generator state => same samples); the
            noise is drawn on the generator's device and moved to ``latents``' device.
        step_hook: optional guidance (see :class:`StepHook`).

    Returns:
        Samples ``[B, C, H]`` in the normalised space.
    """
    if sigmas.ndim != 1 or sigmas.numel() < 2 or float(sigmas[-1]) != 0.0:
        raise ValueError("sigmas must be a 1-D schedule of length N + 1 ending with 0")
    num_steps = sigmas.numel() - 1
    sigma_list = [float(s) for s in sigmas]
    batch = latents.shape[0]
    x = latents * sigma_list[0]
    gamma_max = min(S_churn / num_steps, math.sqrt(2.0) - 1.0) if S_churn > 0 else 0.0
    for n in range(num_steps):
        sigma, sigma_next = sigma_list[n], sigma_list[n + 1]
        gamma = gamma_max if S_min <= sigma <= S_max else 0.0
        sigma_hat = sigma * (1.0 + gamma)
        if gamma > 0:  # churn: x_hat = x + sqrt(sigma_hat^2 - sigma^2) S_noise eps
            eps = randn(x.shape, generator, device=x.device, dtype=x.dtype)
            x_hat = torch.add(x, eps, alpha=math.sqrt(sigma_hat**2 - sigma**2) * S_noise)
        else:
            x_hat = x
        sigma_hat_t = x.new_full((batch,), sigma_hat)
        denoised = denoiser(x_hat, sigma_hat_t)
        d = torch.sub(x_hat, denoised).div_(sigma_hat)  # d = (x_hat - x_bar) / sigma_hat
        if step_hook is not None:
            x_hat = step_hook(x_hat, denoised, sigma_hat_t, n, num_steps)
        h = sigma_next - sigma_hat
        x = torch.add(x_hat, d, alpha=h)  # Euler step
        if sigma_next != 0.0:  # Heun: average d with d' = (x - D(x; sigma_next)) / sigma_next
            d_prime = torch.sub(x, denoiser(x, x.new_full((batch,), sigma_next))).div_(sigma_next)
            x = torch.add(x_hat, d.add_(d_prime), alpha=0.5 * h)
    return x
