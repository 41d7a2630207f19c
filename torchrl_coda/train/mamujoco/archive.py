"""Finished runs kept in the repository, so that a grid outlives the machines it runs on.

A comparison grid runs for tens of core-hours, in parts, on machines whose run folders do not
survive: a fresh checkout holds only what is committed. A finished run's ``summary.json`` is all that
the sweep and the summary read of it. The sweep skips a run whose summary is finished at the command's
configuration and commit (:func:`~torchrl_coda.train.mamujoco.grid.run_status`), and the tables and plots
are built from those files alone (:func:`~torchrl_coda.train.mamujoco.summary.collect_runs`).

- :func:`save_runs` copies each finished summary under a run root into an archive folder that is
  committed, at the same relative path (``<scenario>/<dataset>/<arm>/seed<k>/summary.json``), as
  compact JSON. The time the run ended goes into the archive's ``index.json``: git does not keep a
  file's modification time, and the summary reads a run's end from it.
- :func:`restore_runs` copies them back into the run root they were run in (its path is part of a run's
  configuration), on a new machine. The same sweep command then skips
  them as finished, or refuses them in one line if the command asks for another configuration or
  commit.

Checkpoints and diffusion models are not kept (they are large). A run that was interrupted starts
again, and a diffusion model is refitted when a run still needs it. Every run's summary records
the fit it used (its ``diffusion`` entry), and :func:`diffusion_fits` says when the runs of one vault used
different fits.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from torchrl_coda.checkpoint import atomic_write_text

__all__ = ["save_runs", "restore_runs", "diffusion_fits", "INDEX", "DEFAULT_ARCHIVE"]

DEFAULT_ARCHIVE = "results/grid/finished_runs"  # committed: a folder named runs/ would be git-ignored
INDEX = "index.json"  # relative path -> the time the run ended (its summary's modification time)
_PATTERN = "**/seed*/summary.json"


def _finished(path: Path) -> dict | None:
    try:
        s = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return s if isinstance(s, dict) and s.get("finished") else None


def _read_index(archive: Path) -> dict:
    path = archive / INDEX
    return json.loads(path.read_text()) if path.exists() else {}


def save_runs(root: str | Path, archive: str | Path) -> dict:
    """Copy every finished run summary under ``root`` into ``archive``.

    A run is archived once: an archived summary that differs from the run root's (a run re-run or
    extended) raises, so a committed result is never replaced in silence. Delete the archived file
    to replace it.

    Returns:
        ``{"saved": [relative paths], "unchanged": [relative paths]}``.

    Raises:
        ValueError: an archived summary differs from the run root's summary of the same run.
    """
    root, archive = Path(root), Path(archive)
    index = _read_index(archive)
    saved, unchanged = [], []
    for path in sorted(root.glob(_PATTERN)):
        summary = _finished(path)
        if summary is None:
            continue
        rel = path.relative_to(root).as_posix()
        dest = archive / rel
        if dest.exists():
            if json.loads(dest.read_text()) != summary:
                raise ValueError(f"{path} differs from its archived copy {dest}: a finished run is archived once "
                                 "(delete the archived copy to replace it)")
            unchanged.append(rel)
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(dest, json.dumps(summary, separators=(",", ":")))
        index[rel] = path.stat().st_mtime
        saved.append(rel)
    if saved:
        atomic_write_text(archive / INDEX, json.dumps(dict(sorted(index.items())), indent=0) + "\n")
    return {"saved": saved, "unchanged": unchanged}


def restore_runs(archive: str | Path, root: str | Path) -> dict:
    """Copy the archived run summaries into ``root``, where it holds no finished summary of them.

    The restored file gets the run's recorded end time as its modification time. A run root that
    already holds a different finished summary of the same run raises: which of the two counts is
    not for this function to decide.

    Returns:
        ``{"restored": [relative paths], "present": [relative paths]}``.

    Raises:
        ValueError: ``archive`` is not a folder, a run was recorded with another ``out_dir`` (part of
            its configuration: restored elsewhere, the sweep would refuse it), or a run root's finished
            summary differs from the archived one.
    """
    root, archive = Path(root), Path(archive)
    if not archive.is_dir():
        raise ValueError(f"{archive} is not an archive folder (written by save_runs)")
    index = _read_index(archive)
    restored, present = [], []
    for path in sorted(archive.glob(_PATTERN)):
        rel = path.relative_to(archive).as_posix()
        dest = root / rel
        summary = json.loads(path.read_text())
        recorded = summary.get("config", {}).get("out_dir")
        if recorded is not None and Path(recorded).resolve() != root.resolve():
            raise ValueError(f"{path} was run with --out-dir {recorded}, not {root}: the run's out_dir is part of its "
                             "configuration, so restore it there (or the sweep would refuse it)")
        here = _finished(dest) if dest.exists() else None
        if here is not None:
            if here != summary:
                raise ValueError(f"{dest} holds another finished run than its archived copy {path}: "
                                 "move one of them away first")
            present.append(rel)
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(dest, path.read_text())
        if rel in index:
            os.utime(dest, (index[rel], index[rel]))
        restored.append(rel)
    return {"restored": restored, "present": present}


def diffusion_fits(root: str | Path) -> dict[str, int]:
    """The number of distinct diffusion fits the finished runs under ``root`` used, per
    ``<scenario>/<dataset>`` (runs with synthetic data only). More than one means that the runs
    of a vault were not all generated by the same model (a model refitted on another machine that
    did not reproduce it)."""
    fits: dict[str, set] = {}
    for path in sorted(Path(root).glob(_PATTERN)):
        s = _finished(path)
        if s is None or not s.get("diffusion"):
            continue
        group = "/".join(path.relative_to(root).parts[:2])
        fits.setdefault(group, set()).add(json.dumps(_fit_identity(s["diffusion"]), sort_keys=True))
    return {g: len(v) for g, v in sorted(fits.items())}


def _fit_identity(info):
    """A fit record without what differs between two sittings of the same fit: its timings, its
    path, and whether this run fitted it or loaded it."""
    if isinstance(info, dict):
        return {k: _fit_identity(v) for k, v in info.items()
                if k not in ("path", "fitted_now") and "second" not in k and "time" not in k}
    if isinstance(info, list):
        return [_fit_identity(v) for v in info]
    return info
