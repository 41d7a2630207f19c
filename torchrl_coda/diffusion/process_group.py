"""The ``torch.distributed`` collectives that sharded fitting and generation use.

Every function works without a process group too (``torch.distributed`` not initialised): then
this process is rank 0 of a world of one and a collective returns its own input.
"""

from __future__ import annotations

import torch
import torch.distributed as dist

from torchrl_coda.utils import randint

__all__ = ["all_reduce_floats", "any_rank", "broadcast_", "broadcast_float", "broadcast_seed", "comm_device",
           "process_group_initialized", "world"]


def world(group=None) -> tuple[int, int]:
    """``(rank, world_size)`` in ``group`` (the default group), ``(0, 1)`` without a process group."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(group), dist.get_world_size(group)
    return 0, 1


def process_group_initialized() -> bool:
    """Whether a ``torch.distributed`` process group is up in this process."""
    return dist.is_available() and dist.is_initialized()


def comm_device(device: torch.device, group=None) -> torch.device:
    """Where tensors go for a collective: CUDA for NCCL, the CPU for gloo."""
    backend = str(dist.get_backend(group)).lower()
    if device.type == "cuda" and "nccl" in backend:
        return device
    if "nccl" in backend and "gloo" not in backend:
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def broadcast_(tensors, group=None) -> None:
    """Copy rank 0's values of ``tensors`` into every rank's (in place)."""
    src = dist.get_global_rank(group, 0) if group is not None else 0
    for t in tensors:
        dev = comm_device(t.device, group)
        buf = t.detach() if t.device == dev else t.detach().to(dev)
        dist.broadcast(buf, src, group=group)
        if buf is not t:
            with torch.no_grad():
                t.copy_(buf)


def all_reduce_floats(values: list[float], op, device: torch.device, group=None) -> list[float]:
    """Reduce a few float64 scalars over the ranks (``values`` unchanged without a group)."""
    if not process_group_initialized():
        return list(values)
    t = torch.tensor(values, dtype=torch.float64, device=comm_device(device, group))
    dist.all_reduce(t, op=op, group=group)
    return t.tolist()


def broadcast_seed(generator: torch.Generator | None, group=None) -> int:
    """A seed drawn from ``generator`` on every rank, rank 0's value returned on every rank.

    Every rank draws (so the ranks' generators advance alike); rank 0's draw wins, so the ranks
    agree even if their generators were seeded differently. Without a process group: the draw.
    """
    seed = int(randint(2**62, (1,), generator))
    if not process_group_initialized():
        return seed
    t = torch.tensor([seed], dtype=torch.int64, device=comm_device(torch.device("cpu"), group))
    dist.broadcast(t, dist.get_global_rank(group, 0) if group is not None else 0, group=group)
    return int(t.item())


def broadcast_float(value: float, group=None) -> float:
    """Rank 0's ``value`` on every rank (``value`` itself without a process group)."""
    if not process_group_initialized():
        return float(value)
    t = torch.tensor([float(value)], dtype=torch.float64, device=comm_device(torch.device("cpu"), group))
    dist.broadcast(t, dist.get_global_rank(group, 0) if group is not None else 0, group=group)
    return float(t.item())


def any_rank(flag: bool, group=None) -> bool:
    """``True`` on every rank if ``flag`` is true on any rank (``flag`` without a process group)."""
    return bool(all_reduce_floats([float(bool(flag))], dist.ReduceOp.MAX, torch.device("cpu"), group)[0])
