"""Mixed precision for the denoiser: its forwards under ``torch.autocast`` (``DiffusionConfig.autocast``).

With ``DiffusionConfig(autocast="bfloat16")`` every network forward - the sampler's denoiser calls
and the fit's EDM-loss forwards (and so their backward) - runs under
``torch.autocast(device_type, dtype=torch.bfloat16)``: convolutions and linear layers compute in
bfloat16, LayerNorms in float32. Everything else stays float32: the weights and the optimiser
(bfloat16 keeps float32's exponent range, so no loss scaling is needed), the loss, the sampler's
state and its Heun arithmetic (the denoiser's output is cast back to float32), the guidance's
policy scores, the normaliser. Samples match float32 sampling in their moments and guided
likelihood (``tests/test_model.py``), not bit for bit.

It pays on hardware with fast bfloat16 matrix units (GPUs; CPUs with AMX). On CPUs without them
PyTorch emulates bfloat16 convolutions, which is slower than float32 (on the AVX2 development
machine, unguided sampling of 200 trajectories takes 5.1x as long, guided 3.1x:
``benchmarks/sampler.py --autocast bfloat16``, ``benchmarks/results/sampler_bf16_cpu.json``): it
is off by default.
"""

from __future__ import annotations

import contextlib

import torch

AUTOCAST_DTYPES = {"bfloat16": torch.bfloat16}


def check_autocast(name: str | None) -> None:
    """Raise a ``ValueError`` for an ``autocast`` setting other than ``None`` or a supported dtype name."""
    if name is not None and name not in AUTOCAST_DTYPES:
        raise ValueError(f"DiffusionConfig.autocast must be None or one of {sorted(AUTOCAST_DTYPES)}, got "
                         f"{name!r} (float16 would need loss scaling in the fit; use bfloat16)")


def network_autocast(name: str | None, device: torch.device) -> contextlib.AbstractContextManager:
    """``torch.autocast(device.type, dtype)`` for the dtype named ``name``; a no-op context for ``None``.

    Autocast is thread-local: enter it on the thread that runs the forward.
    """
    check_autocast(name)
    if name is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=AUTOCAST_DTYPES[name])


class AutocastDenoiser:
    """``denoiser(x, sigma, ...)`` under :func:`network_autocast`, its output cast back to ``x``'s dtype.

    Args:
        denoiser: any denoiser ``D(x [B, C, H], sigma [B], cond=None, cond_mask=None) -> [B, C, H]``.
        name: the autocast dtype's name (``"bfloat16"``).
        device: the device whose autocast is entered.
    """

    def __init__(self, denoiser, name: str, device: torch.device):
        check_autocast(name)
        self.denoiser, self.name, self.device = denoiser, name, torch.device(device)

    def __call__(self, x: torch.Tensor, sigma: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        with network_autocast(self.name, self.device):
            out = self.denoiser(x, sigma, *args, **kwargs)
        return out.to(x.dtype)
