"""What makes a run folder's contents the run a command asks for: its configuration and its code.

A comparison is only as good as its arms' sameness: every run of a grid must run the command's
configuration (evaluation settings included) at one commit. :func:`run_differences` names what a
recorded run (its summary or its checkpoint) does not share with a command, and
:func:`check_same_run` turns that into a one-line error, so a folder written by another
configuration or another checkout is never skipped as finished or resumed in silence.
"""

from __future__ import annotations

import dataclasses
import subprocess
from pathlib import Path

__all__ = ["RESUMABLE_FIELDS", "code_version", "run_differences", "check_same_run"]

#: fields that may change between the sittings of one run: its length (a finished run is extended),
#: and where and on how many threads it runs
RESUMABLE_FIELDS = ("updates", "device", "threads")
_ABSENT = "<absent>"


def code_version() -> dict:
    """The git commit of the package's checkout and whether its tracked files differ from it
    (``{"commit": None}`` outside a git checkout): every arm of a comparison should name one commit."""
    root = Path(__file__).resolve().parents[3]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True,
                               text=True, check=True).stdout.strip() != ""
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": dirty}


def run_differences(recorded_config: dict, recorded_code: dict | None, cfg, code: dict | None = None,
                    strict: bool = True) -> list[str]:
    """``"field (recorded X, asked Y)"`` for every difference between a recorded run and ``cfg``.

    Args:
        recorded_config: the ``config`` a summary or checkpoint recorded.
        recorded_code: its ``code`` (:func:`code_version`); ``None`` or an unknown commit on either
            side is not compared (a run outside a git checkout).
        cfg: the command's :class:`~torchrl_coda.train.mamujoco.MaMuJoCoTrainConfig`.
        code: this checkout's :func:`code_version` (computed when ``None``).
        strict: a field the record lacks counts as a difference (a finished run recorded before the field
            existed ran without it); ``False`` compares the recorded fields only (a checkpoint resumed
            under a newer field takes the command's value from then on).
    """
    now = dataclasses.asdict(cfg)
    names = (set(recorded_config) | set(now)) if strict else set(recorded_config)
    out = [f"{k} (recorded {recorded_config.get(k, _ABSENT)!r}, asked {now.get(k, _ABSENT)!r})"
           for k in sorted(names - set(RESUMABLE_FIELDS))
           if recorded_config.get(k, _ABSENT) != now.get(k, _ABSENT)]
    was = (recorded_code or {}).get("commit")
    is_ = (code if code is not None else code_version()).get("commit")
    if was and is_ and was != is_:
        out.append(f"commit (recorded {was[:12]}, this checkout {is_[:12]})")
    return out


def check_same_run(recorded_config: dict, recorded_code: dict | None, cfg, folder, what: str,
                   strict: bool = True) -> None:
    """Raise a one-line ``ValueError`` when the run in ``folder`` is not the one ``cfg`` asks for.

    ``what`` names the record (``"a finished run"``, ``"a checkpoint"``).
    """
    diff = run_differences(recorded_config, recorded_code, cfg, strict=strict)
    if diff:
        raise ValueError(f"{folder} holds {what} of another configuration or code: {'; '.join(diff)}. "
                         "A comparison runs one configuration at one commit (a pinned worktree): use another "
                         "--out-dir, check out the recorded commit, or delete the folder")
