"""Shards of a fit's batch or of a generation: their seeded streams, sizes, owners and threads.

The work is split into ``S`` shards; shard ``s`` has its own random stream (:func:`shard_generator`,
seeded by the hash :func:`shard_seed` of ``(seed, s)``), gets :func:`shard_sizes` ``(n, S)[s]``
items, and belongs to the rank :func:`local_shards` gives it. A process runs its shards one after
the other or side by side on threads (:func:`map_shards`). See
:mod:`torchrl_coda.diffusion.distributed` for the fit and the generation built on them.
"""

from __future__ import annotations

import contextlib
import hashlib
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import torch

from torchrl_coda.diffusion.process_group import world

__all__ = ["check_threads_device", "local_shards", "map_shards", "one_intra_op_thread", "shard_generator",
           "shard_seed", "shard_sizes"]


def shard_seed(seed: int, shard: int) -> int:
    """The seed of shard ``shard``'s stream: a 63-bit hash of ``(seed, shard)``."""
    digest = hashlib.blake2b(f"torchrl_coda/shard/{int(seed)}/{int(shard)}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & (2**63 - 1)


def shard_generator(seed: int, shard: int, device: str | torch.device = "cpu") -> torch.Generator:
    """A ``torch.Generator`` on ``device`` seeded with :func:`shard_seed` ``(seed, shard)``."""
    return torch.Generator(device=device).manual_seed(shard_seed(seed, shard))


def shard_sizes(n: int, num_shards: int) -> list[int]:
    """``n`` items over ``num_shards`` shards: ``n // S`` each, one more for the first ``n % S``."""
    q, r = divmod(int(n), int(num_shards))
    return [q + (s < r) for s in range(int(num_shards))]


@contextlib.contextmanager
def one_intra_op_thread():
    """PyTorch's intra-op thread count set to 1 for the block, then restored.

    Threads started inside the block (:func:`map_shards`'s) take that count when they first run a
    parallel op; the block restores the caller's count once they are joined.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def check_threads_device(threads: int, device) -> None:
    """Raise ``ValueError`` for ``threads > 1`` on a non-CPU device (see :func:`map_shards`)."""
    if threads > 1 and torch.device(device).type != "cpu":
        raise ValueError(f"shard_threads > 1 runs shards on CPU threads; this model is on {device}: "
                         "run one process per device with torchrun instead")


def map_shards(fn: Callable, shards, threads: int = 1, device: torch.device | str = "cpu") -> list:
    """``[fn(s) for s in shards]``, the shards run concurrently on up to ``threads`` threads.

    Each thread has one intra-op thread (:func:`one_intra_op_thread`), so ``W`` shards on ``W``
    cores run side by side instead of splitting every small op ``W`` ways: with the paper's
    width-16 U-Net on 2 idle cores, two shards on two threads sample 1.11x and fit 1.11x faster
    than the same work on two intra-op threads (``benchmarks/sampler.py --threads 2``, 1000
    trajectories / windows). PyTorch releases the GIL inside its ops, and
    each shard is the same computation with its own generator as when run alone with one
    intra-op thread, so the results are bit-equal to the loop (``tests/test_distributed.py``).
    Grad mode is per thread: ``fn`` sets its own (a new thread starts with grad enabled).

    Raises:
        ValueError: ``threads > 1`` on a non-CPU device (one process per GPU instead: torchrun).
    """
    shards = list(shards)
    threads = min(int(threads), len(shards))
    if threads <= 1:
        return [fn(s) for s in shards]
    check_threads_device(threads, device)
    with one_intra_op_thread(), ThreadPoolExecutor(threads, thread_name_prefix="torchrl_coda-shard") as pool:
        return list(pool.map(fn, shards))


def local_shards(num_shards: int | None, group=None) -> tuple[int, int, int, range]:
    """``(rank, world_size, S, this rank's shards)``; checks that ``W`` divides ``S``."""
    rank, size = world(group)
    s = size if num_shards is None else int(num_shards)
    if s < 1 or s % size:
        raise ValueError(f"num_shards = {s} must be a positive multiple of the world size {size}")
    k = s // size
    return rank, size, s, range(rank * k, (rank + 1) * k)
