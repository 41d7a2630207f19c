"""Exponential moving average of model weights (the weights used for sampling)."""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA(nn.Module):
    """EMA copy of a module: ``theta_ema <- d theta_ema + (1 - d) theta`` after each update.

    The decay warms up as ``d_t = min(decay, (1 + t) / (10 + t))`` (the usual warm-up, so a
    short run is not dominated by the initial weights). Buffers are copied.

    Args:
        model: the trained module (deep-copied; the copy has no grads).
        decay: the asymptotic decay.
    """

    def __init__(self, model: nn.Module, decay: float = 0.999):
        super().__init__()
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"ema decay must be in [0, 1), got {decay}")
        self.module = copy.deepcopy(model).requires_grad_(False).eval()
        self.decay = decay
        self.register_buffer("num_updates", torch.tensor(0, dtype=torch.long))

    @torch.no_grad()
    def update_parameters(self, model: nn.Module) -> None:
        """Move the EMA one step toward ``model``'s current weights."""
        t = int(self.num_updates)
        d = min(self.decay, (1.0 + t) / (10.0 + t))
        ema_p = list(self.module.parameters())
        torch._foreach_lerp_(ema_p, [p.detach() for p in model.parameters()], 1.0 - d)
        for b_ema, b in zip(self.module.buffers(), model.buffers()):
            b_ema.copy_(b)
        self.num_updates += 1


def make_ema(model: nn.Module, decay: float = 0.999) -> EMA:
    """An :class:`EMA` of ``model``."""
    return EMA(model, decay)
