"""Checkpoint files: atomic writes, checked loads, a previous checkpoint kept beside the latest,
and signals deferred to a safe point.

Used by :class:`~torchrl_coda.diffusion.model.TrajectoryDiffusion`, its fit, the MaMuJoCo learner
(:mod:`torchrl_coda.train.mamujoco`) and the dataset generator (:mod:`torchrl_coda.train.dataset_generator.collect`) so
that an interrupted run never leaves a half-written file, and a latest checkpoint damaged later (a copy
cut short, a full disk elsewhere) costs the steps since the previous one, not the run:

- :func:`save_with_previous` writes ``<name>.pt`` atomically and keeps the one it replaces as
  ``<name>.prev.pt`` (:func:`previous_path`);
- :func:`load_latest_or_previous` reads the latest, or, when it cannot be read, the previous with a
  :class:`CheckpointFallbackWarning` naming the step it resumes from; neither readable: one
  ``ValueError`` line naming both files and the remedy;
- :func:`atomic_write_json` / :func:`atomic_write_text` write summaries and records (temp file in the
  same folder, fsync, ``os.replace``) and :func:`read_json_or_none` reads them back, warning on a damaged one.
"""

from __future__ import annotations

import json
import os
import re
import signal
import tempfile
import threading
import warnings
import zipfile
from pathlib import Path

import torch


class CheckpointFallbackWarning(RuntimeWarning):
    """A damaged checkpoint or record was skipped: a run resumes from an older state, or rebuilds a record."""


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


def _write_temp(path: str, write, suffix: str) -> str:
    """``write(f)`` into a new temporary file beside ``path``, flushed and fsynced; returns its name."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        os.unlink(tmp)
        raise
    return tmp


def _replace(tmp: str, path: str) -> None:
    try:
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_save(obj, path: str | os.PathLike) -> None:
    """``torch.save`` to a temporary file in the same folder, then ``os.replace`` onto ``path``."""
    path = os.fspath(path)
    _replace(_write_temp(path, lambda f: torch.save(obj, f), ".pt"), path)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically: a temporary file in the same folder, fsync,
    ``os.replace``. A crash or a full disk leaves the old file (or none), never a truncated one."""
    path = os.fspath(path)
    _replace(_write_temp(path, lambda f: f.write(text.encode("utf-8")), ".tmp"), path)


def atomic_write_json(path: str | os.PathLike, obj, indent: int | None = 1) -> None:
    """``json.dumps(obj, indent=indent)`` written with :func:`atomic_write_text` (summaries, records)."""
    atomic_write_text(path, json.dumps(obj, indent=indent))


def read_json_or_none(path: str | os.PathLike, consequence: str):
    """The JSON at ``path``; ``None`` if there is no file, or, with a :class:`CheckpointFallbackWarning`
    naming the file and ``consequence`` (what the caller does instead), if it cannot be parsed."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:  # JSONDecodeError is a ValueError
        warnings.warn(f"{path} cannot be read (truncated or corrupt: {err}); {consequence}",
                      CheckpointFallbackWarning, stacklevel=2)
        return None


def previous_path(path: str | os.PathLike) -> Path:
    """Where :func:`save_with_previous` keeps the checkpoint before ``path``: ``run/checkpoint.pt`` ->
    ``run/checkpoint.prev.pt``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def checkpoint_exists(path: str | os.PathLike) -> bool:
    """Whether there is something to resume from: the latest checkpoint at ``path`` or the previous one."""
    return Path(path).exists() or previous_path(path).exists()


def looks_complete(path: str | os.PathLike) -> bool:
    """Whether ``path`` ends with a zip end record, as every ``torch.save`` file does (a cheap test that
    catches truncation without reading the file; a full check is :func:`load_checkpoint`)."""
    try:
        return zipfile.is_zipfile(path)
    except OSError:
        return False


def save_with_previous(obj, path: str | os.PathLike) -> None:
    """Save ``obj`` atomically at ``path`` and keep the checkpoint it replaces at :func:`previous_path`.

    The order keeps a readable checkpoint at every instant and the disk use at two files, as a
    plain :func:`atomic_save`: the older previous is deleted, the new checkpoint written to a
    temporary file, the latest renamed to the previous, the temporary file renamed to the latest.
    A latest that does not look complete (:func:`looks_complete`) is dropped instead of becoming the
    previous, so a good previous is never replaced by a damaged file.
    """
    path = os.fspath(path)
    prev = os.fspath(previous_path(path))
    rotate = os.path.exists(path) and looks_complete(path)
    if rotate and os.path.exists(prev):
        os.unlink(prev)
    elif os.path.exists(path) and not rotate:
        os.unlink(path)
    tmp = _write_temp(path, lambda f: torch.save(obj, f), ".pt")
    if rotate:
        os.replace(path, prev)
    _replace(tmp, path)


def _reason(err: Exception) -> str:
    """The first sentence of the error under ``err`` (torch's messages run to several)."""
    cause = err.__cause__ or err
    text = " ".join(str(cause).split())
    return re.split(r"(?<=\.)\s", text, maxsplit=1)[0].rstrip(".") or type(cause).__name__


def load_latest_or_previous(path: str | os.PathLike, map_location=None,
                            unit: str = "updates") -> tuple[dict, Path, str | None]:
    """Read the latest checkpoint at ``path`` or, if it cannot be read, the previous one.

    Nothing on disk changes (several processes may read at once); the next
    :func:`save_with_previous` drops an unreadable latest rather than keeping it as the previous.

    Args:
        path: the latest checkpoint (``<name>.pt``); the previous is :func:`previous_path` of it.
        map_location: passed to ``torch.load``.
        unit: what the checkpoint's ``"step"`` counts, for the warning (``"updates"``, ``"fit
            steps"``, ``"env steps"``).

    Returns:
        ``(state, which, note)``: the checkpoint dict, the file it came from, and ``None`` or, when
        the previous was read, the note also issued as a :class:`CheckpointFallbackWarning`: the
        latest's fault, and the previous's step, after which the ``unit`` are redone.

    Raises:
        FileNotFoundError: neither file exists.
        ValueError: neither can be read; one line naming both files and the remedy (delete both
            to start the run again).
    """
    latest, prev = Path(path), previous_path(path)
    if not latest.exists() and not prev.exists():
        raise FileNotFoundError(f"no checkpoint at {os.fspath(latest)!r} (nor {os.fspath(prev)!r})")
    faults = {}
    for candidate in (latest, prev):
        if not candidate.exists():
            faults[candidate] = "missing"
            continue
        try:
            state = load_checkpoint(candidate, map_location=map_location)
        except ValueError as err:
            faults[candidate] = f"truncated or corrupt: {_reason(err)}"
            continue
        if candidate == latest:
            return state, latest, None
        step = state.get("step", "unknown")
        note = (f"the latest checkpoint {os.fspath(latest)} cannot be read ({faults[latest]}); resuming from "
                f"the previous one, {os.fspath(prev)}, at step {step}: the {unit} after step {step} are redone")
        warnings.warn(note, CheckpointFallbackWarning, stacklevel=2)
        return state, prev, note
    raise ValueError(f"neither checkpoint can be read: {os.fspath(latest)} ({faults[latest]}), {os.fspath(prev)} "
                     f"({faults[prev]}); delete both to start the run again")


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
