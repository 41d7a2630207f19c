"""Checkpoint files: atomic writes, checked loads, and signals deferred to a safe point.

Used by :class:`~torchrl_coda.diffusion.model.TrajectoryDiffusion` and the dataset generator
(:mod:`torchrl_coda.train.collect`) so that an interrupted run never leaves a half-written file.
"""

from __future__ import annotations

import os
import signal
import tempfile
import threading

import torch


def install_deferring_handlers(pending: list[int]) -> dict:
    """Make SIGINT/SIGTERM append to ``pending`` instead of acting; returns the old handlers.

    Only in the main thread (Python allows handlers nowhere else), and never for a signal that
    is ignored or whose handler was not installed from Python.
    """
    if threading.current_thread() is not threading.main_thread():
        return {}

    def defer(signum, frame):
        pending.append(signum)

    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        old = signal.getsignal(sig)
        if old is None or old is signal.SIG_IGN:
            continue
        previous[sig] = old
        signal.signal(sig, defer)
    return previous


def atomic_save(obj, path: str | os.PathLike) -> None:
    """``torch.save`` to a temporary file in the same folder, then ``os.replace`` onto ``path``."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pt", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_checkpoint(path: str | os.PathLike, map_location=None) -> dict:
    """Load a checkpoint dict; a truncated or corrupt file raises ``ValueError`` naming the path."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no checkpoint at {path!r}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as err:  # zip/pickle errors for truncated files
        raise ValueError(f"checkpoint {path!r} is truncated or corrupt: {err}") from err
    if not isinstance(state, dict):
        raise ValueError(f"checkpoint {path!r} does not hold a dict")
    return state
