"""Classifier-free guidance (paper's CFG baseline): a conditional denoiser pushed away from its
unconditional self, ``D~ = (1 + w) D(x; σ, y) − w D(x; σ)``, both halves in one batched call."""

from __future__ import annotations

import math

import torch

__all__ = ["CFGDenoiser"]


class CFGDenoiser:
    """Classifier-free guidance ``D~(x; sigma, y) = (1 + w) D(x; sigma, y) - w D(x; sigma)``.

    Args:
        denoiser: an :class:`EDMPrecond` trained with condition dropout.
        cond: the condition ``y`` ``[B, Y]`` (one row per sample).
        scale: w >= 0 (paper: 1.0); ``w = 0`` is the plain conditional model.
    """

    def __init__(self, denoiser, cond: torch.Tensor, scale: float = 1.0):
        scale = float(scale)
        if not math.isfinite(scale) or scale < 0:
            raise ValueError(f"CFG scale must be finite and >= 0, got {scale}")
        self.denoiser, self.cond, self.scale = denoiser, cond, scale

    def __call__(self, x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        if self.scale == 0.0:
            return self.denoiser(x, sigma, self.cond)
        b = x.shape[0]
        mask = torch.ones(2 * b, dtype=torch.bool, device=x.device)
        mask[b:] = False
        both = self.denoiser(
            torch.cat([x, x]), torch.cat([sigma, sigma]), torch.cat([self.cond, self.cond]), mask
        )
        cond, uncond = both[:b], both[b:]
        return (1 + self.scale) * cond - self.scale * uncond
