"""The sampler's denoiser as a TorchScript trace: the same ops, without Python between them.

A sampling round calls the denoiser ``2N - 1`` times on batches of the same shape with the same
weights. On a CPU the width-16 U-Net's forward is about 150 small ops, and the Python around
them (module calls, the fold cache's checks, argument parsing) is a fixed cost per call, so
it weighs more the smaller the batch. :class:`SamplingDenoiser`
records the forward once with ``torch.jit.trace`` for the batch's shapes and replays the recorded
ops; outputs are bit-equal to the module's (``tests/test_traced.py``). ``benchmarks/sampler.py``
times both: at n = 1000 the traced sampler is 1.04x faster on one thread, 1.09x as two shards on
two threads.

A trace is only valid for what it recorded, so one is kept per

* weights: every parameter's and buffer's storage and in-place version (an optimiser or EMA
  step, ``load_state_dict`` or a move between devices makes a new trace; this is the key of the
  U-Net's own fold cache too: the folded weights enter the trace as constants);
* input shapes, dtypes and devices, and which of ``cond`` / ``cond_mask`` are given;

and the module itself is called instead when autograd is on, in inference mode, under a
dispatch or function mode (``FlopCounterMode`` counts the module's ops), under ``torch.autocast``
(``DiffusionConfig.autocast``), for a ``sigma`` that is
not a tensor, or for batches under ``min_batch`` (a trace costs about two forwards to
record, which a small batch does not win back). ``torch.jit.optimized_execution(False)`` replays
the recorded graph as it is, with no graph-level rewrites. ``torch.jit.trace`` is deprecated in
torch 2.13 (in favour of ``torch.compile``, which compiles this network in about 20 s and runs it
no faster: measured by the retired ``benchmarks/forward_bound.py --compile``, at commit 279da24); ``DiffusionConfig(trace_sampling=False)``
calls the module throughout.
"""

from __future__ import annotations

import itertools
import threading
import warnings

import torch
from torch import nn

TRACE_MIN_BATCH = 256  # trajectories: below this the module is called directly
MAX_TRACES = 8  # per module: the oldest is dropped beyond this


def weights_signature(module: nn.Module) -> tuple | None:
    """``(storage, version)`` of every parameter and buffer; ``None`` when a tensor has no version
    counter (made in inference mode: then nothing can tell whether it changed)."""
    try:
        return tuple((t.data_ptr(), t._version) for t in itertools.chain(module.parameters(), module.buffers()))
    except RuntimeError:
        return None


def _intercepted() -> bool:
    """Whether something sits between Python and the kernels: a ``TorchDispatchMode`` (e.g.
    ``FlopCounterMode``, which sees no op of a replayed trace, and under which a trace would record
    the mode's results as constants), a ``TorchFunctionMode``, a trace, a ``torch.compile``, or an
    enabled ``torch.autocast`` (traces are recorded, and tested, in float32 only)."""
    return (torch.utils._python_dispatch._get_current_dispatch_mode() is not None
            or torch._C._is_torch_function_mode_enabled() or torch.jit.is_tracing()
            or torch.compiler.is_compiling()
            or any(torch.is_autocast_enabled(d) for d in ("cpu", "cuda")))


def _spec(t: torch.Tensor | None):
    return None if t is None else (tuple(t.shape), t.dtype, t.device)


class SamplingDenoiser:
    """``module(x, sigma, cond, cond_mask)`` replayed from cached traces (see the module docstring).

    Args:
        module: a denoiser ``D(x [B, C, H], sigma [B], cond=None, cond_mask=None) -> [B, C, H]``
            (:class:`~torchrl_coda.diffusion.precond.EDMPrecond`).
        min_batch: smallest batch that is traced.

    Safe to call from several threads at once (shards on threads): traces are built under a lock,
    and a trace is replayed concurrently like any TorchScript function.
    """

    def __init__(self, module: nn.Module, min_batch: int = TRACE_MIN_BATCH):
        self.module, self.min_batch = module, int(min_batch)
        self._traces: dict = {}
        self._lock = threading.Lock()
        self.num_traced = 0  # traces recorded so far (for tests and benchmarks)

    def _eager(self, x, sigma) -> bool:
        return (torch.is_grad_enabled() or torch.is_inference_mode_enabled() or not isinstance(sigma, torch.Tensor)
                or x.shape[0] < self.min_batch or _intercepted())

    def __call__(self, x, sigma, cond=None, cond_mask=None) -> torch.Tensor:
        if self._eager(x, sigma):
            return self.module(x, sigma, cond, cond_mask)
        signature = weights_signature(self.module)
        if signature is None:
            return self.module(x, sigma, cond, cond_mask)
        args = tuple(a for a in (x, sigma, cond, cond_mask) if a is not None)
        key = (signature, tuple(_spec(a) for a in (x, sigma, cond, cond_mask)))
        with self._lock:
            fn = self._traces.get(key)
            if fn is None:
                fn = self._trace(args, cond is not None, cond_mask is not None)
                if len(self._traces) >= MAX_TRACES:
                    self._traces.pop(next(iter(self._traces)))
                self._traces[key] = fn
        with torch.jit.optimized_execution(False):
            return fn(*args)

    def _trace(self, args, has_cond: bool, has_mask: bool):
        forward = _Positional(self.module, has_cond, has_mask)  # (its weights stay parameters of the trace)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            # torch.jit.trace is deprecated in favour of torch.compile / torch.export; compiling
            # gains nothing on this network (module docstring); pyproject pins torch < 2.14
            warnings.filterwarnings("ignore", message=r".*torch\.jit\.trace.* is deprecated", category=DeprecationWarning)
            forward(*args)  # fills the U-Net's fold cache, so its folded weights enter the trace as constants
            fn = torch.jit.trace(forward, args, check_trace=False)
        self.num_traced += 1
        return fn


class _Positional(nn.Module):
    """``module(x, sigma, cond, cond_mask)`` with only the given tensors as positional inputs."""

    def __init__(self, module: nn.Module, has_cond: bool, has_mask: bool):
        super().__init__()
        self.module, self.has_cond, self.has_mask = module, has_cond, has_mask

    def forward(self, x, sigma, *rest):
        cond = rest[0] if self.has_cond else None
        mask = rest[-1] if self.has_mask else None
        return self.module(x, sigma, cond, mask)


def sampling_denoiser(module: nn.Module, min_batch: int = TRACE_MIN_BATCH) -> SamplingDenoiser:
    """The :class:`SamplingDenoiser` of ``module``, kept with the module so its traces are reused
    across sampling calls (and dropped, not copied, when the module is deep-copied or pickled)."""
    holder = module.__dict__.get("_sampling_denoiser")
    if holder is None or holder.denoiser.min_batch != int(min_batch):
        holder = _Holder(SamplingDenoiser(module, min_batch))
        module.__dict__["_sampling_denoiser"] = holder
    return holder.denoiser


class _Holder:
    """Keeps a module's :class:`SamplingDenoiser` out of ``copy.deepcopy`` and pickles (a copy of
    the module starts without traces: they hold the original's weights as constants)."""

    def __init__(self, denoiser: SamplingDenoiser):
        self.denoiser = denoiser

    def __deepcopy__(self, memo):
        return None

    def __reduce__(self):
        return (type(None), ())
