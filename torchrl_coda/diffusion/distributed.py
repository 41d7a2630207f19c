"""Scale-out on ``torch.distributed``: data-parallel fitting and sharded generation.

Launch one process per device with ``torchrun`` (NCCL on GPUs, gloo on CPUs) and call, on every
rank, the same code a single process would run::

    dist.init_process_group("nccl")                       # or "gloo" on CPU
    torch.cuda.set_device(local_rank)                     # GPU: one device per rank
    model = TrajectoryDiffusion.from_data(data, config, seed=0, device=f"cuda:{local_rank}")
    model.fit(steps=10_000, distributed=DistributedConfig(seed=0))       # DDP
    x = sample_channels_distributed(model, 65_536, seed=1, guidance=guidance)   # every rank: all

Both split the work into ``S`` *shards* (``DistributedConfig.num_shards``, default the world size
``W``; ``S`` must be a multiple of ``W``). Shard ``s`` has its own random stream, a
``torch.Generator`` seeded with :func:`shard_seed` ``(seed, s)`` (a hash, so that the shards'
Mersenne-Twister seeds are unrelated), and rank ``r`` owns the contiguous shards
``r k, ..., r k + k - 1`` with ``k = S / W`` (with the default ``S = W``: rank ``r`` owns shard
``r`` and its stream ``(seed, r)``).

Fitting (:func:`fit_distributed`, or ``TrajectoryDiffusion.fit(distributed=...)``). The global
batch of ``B = config.batch_size`` windows is the concatenation, in shard order, of ``S`` shards
of ``b = B / S`` windows; shard ``s`` draws its windows, its noise levels, its noise (and, for a
CFG model, its condition and dropout mask) from its own stream, exactly as a single-process step
draws its batch (:func:`~torchrl_coda.diffusion.fitting.draw_batch` then :func:`edm_loss`). The loss of the
step is the mean over the global batch,

    L = (1 / B) sum_{i < B} l_i = (1 / S) sum_s L_s,      L_s = (1 / b) sum_{i in shard s} l_i,

so its gradient is the mean of the shards' gradients: each rank back-propagates
``(1 / k) sum_{its shards} L_s`` (DDP's ``no_sync`` for all but its last shard) and
``DistributedDataParallel`` averages the ranks' gradients. Gradient clipping, Adam and the EMA
then act on the same averaged gradient on every rank, so the weights stay equal on every rank.
For given ``(seed, S)`` the fit is therefore the same computation for every ``W`` dividing ``S``,
including ``W = 1`` (no process group: the shards run one after the other in this process):
equal in exact arithmetic, and in floating point up to the order of the gradient reduction.
Before the first step rank 0's weights, EMA, normaliser (its knots and ``sigma_data``) are
broadcast to every rank (``broadcast_state``), so every rank starts from the same model even if
each built or fitted its own; each rank keeps the data it was given (the same dataset on every
rank is the case above; a rank may instead hold its own part of a dataset, and then draws its
shards from that part). Checkpoints are written by rank 0 only; they hold the streams of all
``S`` shards (gathered from the ranks), so ``fit_distributed(resume_from=path)`` continues the
same random streams and a resumed fit equals an uninterrupted one.

Generation (:func:`sample_channels_distributed`, :func:`sample_distributed`, or
``SyntheticConfig(distributed=True)`` for :class:`~torchrl_coda.replay.synthetic.SyntheticSource`,
:class:`~torchrl_coda.replay.transforms.CODATransform` and
:class:`~torchrl_coda.collectors.coda.CODACollector`). ``n`` trajectories are split into ``S``
shards of ``n // S`` or ``n // S + 1`` (the first ``n % S`` shards get one more); each shard is
sampled with its own stream and the results are gathered (``all_gather``) so that every rank
holds all ``n`` trajectories in shard order. The result is a function of ``(seed, S, n)`` and the
weights, not of which rank computed which shard.

Without a process group (``torch.distributed`` not initialised) every function runs in this
process with ``W = 1``, and nothing in the package changes unless one of them is called (or
``distributed=`` is passed): the single-process paths are untouched.

Within a process the shards run one after the other, or side by side on
``DistributedConfig.shard_threads`` threads with one intra-op thread each
(:func:`~torchrl_coda.diffusion.shards.map_shards`; CPU only, not under DDP for the fit): the
result is the same, bit for bit, as the loop at one intra-op thread. The shard streams, sizes and
threads live in :mod:`torchrl_coda.diffusion.shards`, the collectives in
:mod:`torchrl_coda.diffusion.process_group`; both are re-exported here.
"""

from __future__ import annotations

import contextlib
import inspect
import os
import signal
from dataclasses import dataclass
from typing import Callable

import torch
import torch.distributed as dist
from tensordict import TensorDict
from tqdm.auto import tqdm

from torchrl_coda.checkpoint import install_deferring_handlers, load_latest_or_previous, save_with_previous
from torchrl_coda.diffusion.fitting import apply_gradients, draw_batch, fit_arguments, require_model_checkpoint
from torchrl_coda.diffusion.loss import edm_loss
from torchrl_coda.diffusion.precision import network_autocast
from torchrl_coda.diffusion.process_group import (  # noqa: F401 - re-exported: part of this module's API
    all_reduce_floats,
    any_rank,
    broadcast_,
    broadcast_float,
    broadcast_seed,
    comm_device,
    process_group_initialized,
    world,
)
from torchrl_coda.diffusion.shards import (  # noqa: F401 - re-exported: part of this module's API
    check_threads_device,
    local_shards,
    map_shards,
    one_intra_op_thread,
    shard_generator,
    shard_seed,
    shard_sizes,
)

__all__ = [
    "DistributedConfig",
    "any_rank",
    "broadcast_float",
    "broadcast_seed",
    "process_group_initialized",
    "fit_distributed",
    "map_shards",
    "one_intra_op_thread",
    "sample_channels_distributed",
    "sample_distributed",
    "shard_generator",
    "shard_seed",
    "shard_sizes",
    "world",
]


@dataclass
class DistributedConfig:
    """Options of the data-parallel fit and of sharded generation.

    Attributes:
        seed: base seed of the fit's shard streams (shard ``s`` uses ``shard_seed(seed, s)``).
            Generation takes its seed per call (``SyntheticSource`` draws one per round from its
            generator, rank 0's value broadcast).
        num_shards: shards ``S`` of the global batch / of the trajectories (``None``: the world
            size). Must be a multiple of the world size; for the fit, ``batch_size`` must be a
            multiple of ``S``. Fixing ``S`` makes the result independent of the world size.
        generator_device: device of the shards' generators (``"cpu"``: the same streams on every
            device; ``"cuda"``: drawn on the GPU, faster for large batches, another stream).
        broadcast_state: before the fit, copy rank 0's weights, EMA and normaliser to all ranks.
        find_unused_parameters: passed to ``DistributedDataParallel``.
        shard_threads: run this process's shards concurrently on up to this many threads, each
            with one intra-op thread (CPU models; see :func:`map_shards`). The result does not
            depend on it. With no process group and ``shard_threads > 1``, a
            :class:`~torchrl_coda.replay.synthetic.SyntheticSource` given this config shards its
            rounds in this process. A fit with it needs no process group or a world of one
            (and calls a conditional model's ``condition`` from several threads at once).
    """

    seed: int = 0
    num_shards: int | None = None
    generator_device: str = "cpu"
    broadcast_state: bool = True
    find_unused_parameters: bool = False
    shard_threads: int = 1

    def __post_init__(self):
        if self.num_shards is not None and int(self.num_shards) < 1:
            raise ValueError(f"DistributedConfig.num_shards must be >= 1 or None, got {self.num_shards}")
        if int(self.shard_threads) < 1:
            raise ValueError(f"DistributedConfig.shard_threads must be >= 1, got {self.shard_threads}")


# ------------------------------------------------------------------------ fit


class _Denoiser:
    """The DDP-wrapped denoiser, with the ``sigma_data`` that :func:`edm_loss` reads."""

    def __init__(self, module, wrapped):
        self.sigma_data = module.sigma_data
        self._wrapped = wrapped

    def __call__(self, *args):
        return self._wrapped(*args)


def _sync_start(model, config: DistributedConfig, group) -> None:
    """Check that the ranks agree on the step; broadcast rank 0's model state to all ranks."""
    lo, hi = all_reduce_floats([-float(model.step), float(model.step)], dist.ReduceOp.MAX, model.device, group)
    if -lo != hi:
        raise ValueError(f"the ranks' models are at different fit steps ({int(-lo)} to {int(hi)}); "
                         "start every rank from the same model or checkpoint")
    if config.broadcast_state:
        with torch.no_grad():
            broadcast_(list(model.parameters()) + list(model.buffers()), group)
        rank, _ = world(group)
        if rank != 0 and model._data is not None:  # normalised windows under rank 0's normaliser
            model._data["norm"] = model.normalizer(model._data["raw"].T).T.contiguous()


def _gather_states(gens: list[torch.Generator], device: torch.device, group) -> list[torch.Tensor]:
    """The states of all shards' generators, in shard order (every rank gets them)."""
    if not process_group_initialized():
        return [g.get_state() for g in gens]
    local = torch.stack([g.get_state() for g in gens])
    dev = comm_device(device, group)
    parts = [torch.empty_like(local, device=dev) for _ in range(world(group)[1])]
    dist.all_gather(parts, local.to(dev), group=group)
    # one tensor per state, not views of one storage (Generator.set_state needs an offset of 0)
    return [s.cpu().clone() for p in parts for s in p]


def _streams(model, config: DistributedConfig, num_shards: int, mine: range) -> list[torch.Generator]:
    """This rank's shard generators: those of the model's last distributed fit when it had the
    same seed and shards (a later call continues the streams), else new ones from the seed."""
    key = (int(config.seed), num_shards, tuple(mine), str(config.generator_device))
    last = getattr(model, "_distributed_streams", None)
    if last is not None and last[:4] == key:
        return last[4]
    gens = [shard_generator(config.seed, s, config.generator_device) for s in mine]
    model._distributed_streams = (*key, gens)
    return gens


def _save(model, path, gens, num_shards: int, group) -> None:
    """Gather the shard streams (collective) and write the checkpoint on rank 0."""
    states = _gather_states(gens, model.device, group)
    if world(group)[0] == 0:
        seed = model._distributed_streams[0]
        save_with_previous({**model.state(), "shards": {"seed": seed, "num_shards": num_shards,
                                                        "generator_device": str(gens[0].device),
                                                        "generators": states}}, path)


def fit_distributed(
    model,
    data=None,
    steps: int | None = None,
    *,
    config: DistributedConfig | None = None,
    condition: Callable | None = None,
    progress: bool = True,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 1000,
    callback: Callable[[int, float], None] | None = None,
    resume_from: str | os.PathLike | None = None,
    group=None,
) -> list[float]:
    """Fit ``model`` data-parallel over the process group (see the module docstring).

    Call it on every rank with the same arguments (each rank with its data). Without a process
    group it runs the ``S`` shards in this process (``S = 1`` by default: then it is
    ``model.fit(generator=shard_generator(seed, 0))`` exactly). A later call with the same seed
    and shards continues the shard streams where the last one stopped (as repeated
    ``fit(generator=g)`` calls continue ``g``).

    Args:
        model: a :class:`~torchrl_coda.diffusion.model.TrajectoryDiffusion` on this rank's device.
        data: offline transitions (as for :meth:`TrajectoryDiffusion.fit`); ``None`` reuses the
            model's prepared data.
        steps: additional Adam steps (default :data:`~torchrl_coda.diffusion.fitting.DEFAULT_FIT_STEPS`,
            8000; when resuming, the steps left).
        config: seed, number of shards, DDP options.
        condition: for a conditional model, as for :meth:`TrajectoryDiffusion.fit` (called with
            each shard's windows and generator).
        progress: a tqdm bar on rank 0.
        checkpoint_path: rank 0 writes the model and all shard streams there every
            ``checkpoint_every`` steps, at the end and on SIGINT/SIGTERM (deferred to the end of
            the step on every rank, as for the single-process fit), keeping the one before as
            ``<name>.prev.pt``.
        checkpoint_every: steps between checkpoints.
        callback: ``callback(step, loss)`` on every rank after every step (``loss``: the global
            batch's loss, the same on every rank). It must not raise on one rank only.
        resume_from: a checkpoint written by a distributed fit with the same ``num_shards``
            (its ``<name>.prev.pt``, with a warning, if it cannot be read).
        group: the process group (default: the whole world).

    Returns:
        The global batch's loss at each step (the same list on every rank).

    Raises:
        ValueError: ``num_shards`` not a multiple of the world size, ``batch_size`` not a
            multiple of ``num_shards``, ranks at different steps, a checkpoint of another
            shard count, or the errors of :meth:`TrajectoryDiffusion.fit`.
    """

    config = config or DistributedConfig()
    rank, size, num_shards, mine = local_shards(config.num_shards, group)
    batch = model.config.batch_size
    if batch % num_shards:
        raise ValueError(f"batch_size = {batch} must be a multiple of num_shards = {num_shards} "
                         "(each shard draws batch_size / num_shards windows)")
    gens = _streams(model, config, num_shards, mine)
    if resume_from is not None:
        state, resume_from, _ = load_latest_or_previous(resume_from, map_location=model.device, unit="fit steps")
        require_model_checkpoint(state, resume_from)
        shards = state.get("shards")
        if shards is None or int(shards["num_shards"]) != num_shards:
            found = None if shards is None else shards["num_shards"]
            raise ValueError(f"checkpoint {os.fspath(resume_from)!r} holds the streams of {found} shards "
                             f"(None: not a distributed fit), this fit has {num_shards}; resume with "
                             "DistributedConfig(num_shards=...) equal to the checkpoint's")
        model.load_state(state)
        gens = [torch.Generator(device=shards["generator_device"]) for _ in mine]
        for g, s in zip(gens, mine):
            g.set_state(shards["generators"][s].clone())  # a view at an offset would crash set_state
        model._distributed_streams = (int(shards["seed"]), num_shards, tuple(mine),
                                      str(config.generator_device), gens)
    else:
        state = None
    steps = fit_arguments(model, data, steps, condition, checkpoint_every, state, resume_from)
    if process_group_initialized():
        _sync_start(model, config, group)

    ddp = None
    forward = model.denoiser
    if process_group_initialized() and size > 1:
        from torch.nn.parallel import DistributedDataParallel

        dev = model.device
        # the denoiser's only buffer (sigma_data) is constant and was synchronised above
        no_buffer_sync = ({"forward_sync_buffers": False}
                          if "forward_sync_buffers" in inspect.signature(DistributedDataParallel).parameters
                          else {"broadcast_buffers": False})
        ddp = DistributedDataParallel(
            model.denoiser, device_ids=[dev.index] if dev.type == "cuda" else None,
            find_unused_parameters=config.find_unused_parameters, process_group=group, **no_buffer_sync)
        forward = _Denoiser(model.denoiser, ddp)
    b, k = batch // num_shards, len(gens)
    threads = min(int(config.shard_threads), k)
    if threads > 1 and ddp is not None:
        raise ValueError("DistributedConfig.shard_threads > 1 fits without DistributedDataParallel: use it "
                         "with no process group (or a world of one), or one thread per rank")
    params = [p for p in model.denoiser.parameters() if p.requires_grad]

    def shard_loss(j: int, forward=forward) -> torch.Tensor:
        """Shard ``j``'s loss ``L_j``: its windows, noise levels and noise from its own stream."""
        x, cond, mask = draw_batch(model, condition, gens[j], b)
        with network_autocast(model.config.autocast, model.device):  # (thread-local: entered here)
            return edm_loss(forward, x, model.config.loss, cond=cond, cond_mask=mask, generator=gens[j])

    def shard_gradients(j: int) -> tuple[float, tuple]:
        """``L_j`` and the gradients of ``L_j / k`` (on a thread of its own)."""
        loss = shard_loss(j)
        return float(loss.detach()), torch.autograd.grad(loss / k, params, allow_unused=True)

    check_threads_device(threads, model.device)
    model._fit_target = model.step + steps
    losses: list[float] = []
    pending: list[int] = []
    previous = install_deferring_handlers(pending) if checkpoint_path is not None else {}
    model.denoiser.train()
    bar = tqdm(range(steps), desc="diffusion fit (distributed)", disable=not progress or rank != 0, leave=False)
    stop = False
    saved_at = None
    try:
        for _ in bar:
            model.optimizer.zero_grad(set_to_none=True)
            local = 0.0
            if threads > 1:  # the shards side by side; their gradients summed in shard order, as
                # the loop's backward passes accumulate them (bit-equal to it at one intra-op thread)
                results = map_shards(shard_gradients, range(k), threads, model.device)
                for p, *grads in zip(params, *(r[1] for r in results)):
                    grads = [g for g in grads if g is not None]
                    p.grad = sum(grads[1:], grads[0]) if grads else None
                local = sum((r[0] for r in results), 0.0)
            else:
                for j in range(k):
                    sync = ddp is None or j == k - 1  # DDP reduces the gradients once, after the last shard
                    with contextlib.nullcontext() if sync else ddp.no_sync():
                        loss = shard_loss(j)
                        (loss / k if k > 1 else loss).backward()
                    local += float(loss.detach())
            apply_gradients(model)  # the same averaged gradient on every rank: the weights stay equal
            total, flag = all_reduce_floats([local, float(bool(pending))], dist.ReduceOp.SUM, model.device, group)
            value = total / num_shards
            losses.append(value)
            if callback is not None:
                callback(model.step, value)
            if flag:  # a signal on some rank: every rank stops at this step
                stop = True
                break
            if progress and rank == 0 and model.step % 50 == 0:
                bar.set_postfix(loss=f"{value:.4f}")
            if checkpoint_path is not None and model.step % checkpoint_every == 0:
                _save(model, checkpoint_path, gens, num_shards, group)
                saved_at = model.step
        if checkpoint_path is not None and saved_at != model.step:  # once per step: keep the previous
            _save(model, checkpoint_path, gens, num_shards, group)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        bar.close()
        model.denoiser.eval()
        del ddp, forward
    if stop and pending:  # saved at a step boundary: now let the previous handler act
        signal.raise_signal(pending[0])
    return losses


# ------------------------------------------------------------------------ generation


@torch.no_grad()
def sample_channels_distributed(
    model,
    n: int,
    *,
    seed: int,
    config: DistributedConfig | None = None,
    group=None,
    **kwargs,
) -> torch.Tensor:
    """``[n, C, H]`` trajectories sampled shard by shard across the ranks, on every rank.

    Shard ``s`` (``shard_sizes(n, S)[s]`` trajectories) is sampled by the rank that owns it with
    :meth:`TrajectoryDiffusion.sample_channels` and the generator ``shard_generator(seed, s)``;
    the ranks' shards are then all-gathered, in shard order. Call it on every rank with the same
    arguments (and the same weights and policy: the union is then ``n`` draws of one sampler).

    Args:
        model: the trained model (the same weights on every rank).
        n: total number of trajectories.
        seed: base seed of the shard streams (the same on every rank).
        config: ``num_shards``, ``generator_device`` and ``shard_threads`` (``seed`` there is the
            fit's and unused).
        group: the process group (default: the whole world).
        **kwargs: ``guidance``, ``cond`` (``[Y]`` or ``[n, Y]``, split with the shards),
            ``cfg_scale``, ``use_ema``, ``normalized`` of :meth:`sample_channels`.

    Returns:
        All ``n`` trajectories, on the model's device.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    config = config or DistributedConfig()
    rank, size, num_shards, mine = local_shards(config.num_shards, group)
    sizes = shard_sizes(n, num_shards)
    offsets = [sum(sizes[:s]) for s in range(num_shards)]
    cond = kwargs.pop("cond", None)
    if cond is not None:
        cond = torch.as_tensor(cond, dtype=torch.float32)
        if cond.ndim == 2 and cond.shape[0] != n:
            raise ValueError(f"cond must be [{n}, Y] or [Y], got {list(cond.shape)}")
    c, h = model.layout.num_channels, model.config.horizon

    def shard(s: int) -> torch.Tensor:
        shard_cond = cond if cond is None or cond.ndim == 1 else cond[offsets[s]: offsets[s] + sizes[s]]
        return model.sample_channels(sizes[s], cond=shard_cond,
                                     generator=shard_generator(seed, s, config.generator_device), **kwargs)

    parts = map_shards(shard, [s for s in mine if sizes[s] > 0], config.shard_threads, model.device)
    local = torch.cat(parts) if parts else torch.empty(0, c, h, device=model.device)
    if not process_group_initialized() or size == 1:
        return local
    k = num_shards // size
    counts = [sum(sizes[r * k:(r + 1) * k]) for r in range(size)]
    dev = comm_device(model.device, group)
    padded = torch.zeros(max(counts), c, h, dtype=local.dtype, device=dev)
    padded[: local.shape[0]] = local.to(dev)
    gathered = [torch.empty_like(padded) for _ in range(size)]
    dist.all_gather(gathered, padded, group=group)
    out = [local if r == rank else gathered[r][: counts[r]].to(model.device) for r in range(size)]
    return torch.cat(out)


def sample_distributed(model, n: int, *, seed: int, config: DistributedConfig | None = None,
                       group=None, **kwargs) -> TensorDict:
    """:func:`sample_channels_distributed` as ``[n, H]`` windows (as :meth:`TrajectoryDiffusion.sample`)."""
    return model.layout.from_channels(
        sample_channels_distributed(model, n, seed=seed, config=config, group=group, **kwargs))
