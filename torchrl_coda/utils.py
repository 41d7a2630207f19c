"""Small helpers shared by the package: device resolution and device-safe seeded randomness.

A ``torch.Generator`` lives on one device and can only fill tensors there. The package's
randomness is therefore drawn *on the generator's device* and then moved to where it is used
(:func:`randn`, :func:`rand`, :func:`randint`): a CPU generator drives a CUDA model, and the
same CPU generator seed gives the same noise on every device. Pass a CUDA generator
(``torch.Generator(device="cuda")``) to draw directly on the GPU instead (faster for large
batches, but a different random stream from the CPU one).
"""

from __future__ import annotations

import torch

__all__ = ["resolve_device", "generator_device", "randn", "rand", "randint"]


def resolve_device(name: str | torch.device | None = None) -> torch.device:
    """A ``torch.device`` from a name, checking that it is usable here.

    Args:
        name: ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``, ``"auto"`` (CUDA when available,
            else CPU), a ``torch.device``, or ``None`` (CPU).

    Returns:
        The device.

    Raises:
        ValueError: an unknown device name, or a CUDA/MPS device that is not available (the
            message says which flag to change).
    """
    if name is None:
        return torch.device("cpu")
    if isinstance(name, str) and name.strip().lower() == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError) as err:
        raise ValueError(
            f"--device {name!r} is not a device name; use 'cpu', 'cuda', 'cuda:N' or 'auto'"
        ) from err
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"--device {name} requested but CUDA is not available on this machine; "
                "pass --device cpu (or --device auto)"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(
                f"--device {name} requested but only {torch.cuda.device_count()} CUDA device(s) "
                "are visible; pass --device cuda:0 or --device cpu"
            )
    elif dev.type == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise ValueError(
                f"--device {name} requested but MPS is not available on this machine; "
                "pass --device cpu"
            )
    return dev


def generator_device(generator: torch.Generator | None, default: torch.device | str) -> torch.device:
    """Where random numbers of ``generator`` are drawn: its own device, or ``default`` if ``None``."""
    return torch.device(default) if generator is None else generator.device


def randn(shape, generator: torch.Generator | None = None, *, device=None,
          dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Standard normal noise drawn on the generator's device, returned on ``device``."""
    device = torch.device(device or "cpu")
    src = generator_device(generator, device)
    return torch.randn(shape, generator=generator, device=src, dtype=dtype).to(device)


def rand(shape, generator: torch.Generator | None = None, *, device=None,
         dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Uniform ``[0, 1)`` noise drawn on the generator's device, returned on ``device``."""
    device = torch.device(device or "cpu")
    src = generator_device(generator, device)
    return torch.rand(shape, generator=generator, device=src, dtype=dtype).to(device)


def randint(high: int, shape, generator: torch.Generator | None = None, *, device=None) -> torch.Tensor:
    """Integers in ``[0, high)`` drawn on the generator's device (CPU if ``None``), on ``device``."""
    device = torch.device(device or "cpu")
    src = torch.device("cpu") if generator is None else generator.device
    return torch.randint(high, shape, generator=generator, device=src).to(device)
