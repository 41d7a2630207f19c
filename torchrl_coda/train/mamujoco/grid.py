"""The comparison grid's runs as commands: configs, run status, command lines, logs, one command run.

What both launchers share (:mod:`~torchrl_coda.train.mamujoco.sweep`, local subprocesses, and
:mod:`~torchrl_coda.train.mamujoco.sweep_ray`, Ray tasks): a run is one ``examples/mamujoco_train.py``
command with one thread, a dataset's model one ``examples/mamujoco_fit_diffusion.py`` command, so
results cannot depend on the launcher.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from torchrl_coda.checkpoint import checkpoint_exists
from torchrl_coda.train.mamujoco.config import MaMuJoCoTrainConfig, run_dir
from torchrl_coda.train.mamujoco.identity import check_same_run

__all__ = ["grid_configs", "run_status", "train_command", "fit_command", "fits_needed", "grid_commands",
           "fit_log", "run_log", "command_env", "run_logged"]

#: seconds an interrupted :func:`run_logged` gives its command to checkpoint and exit before killing it
STOP_GRACE_S = 60.0
REPO = Path(__file__).resolve().parents[3]
TRAIN_SCRIPT = REPO / "examples" / "mamujoco_train.py"
FIT_SCRIPT = REPO / "examples" / "mamujoco_fit_diffusion.py"


def grid_configs(
    datasets: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    learners: Sequence[str] = ("maddpg_bc",),
    guidance_scales: Sequence[str] | None = None,
    **overrides,
) -> list[MaMuJoCoTrainConfig]:
    """One config per (dataset, seed, learner, method[, λ]); ``overrides`` set the other fields of every run.

    Runs are ordered seed by seed within a dataset, so a sweep stopped part-way has matched seeds of
    every arm. ``guidance_scales`` (e.g. ``("auto", "0.6")``) gives CODA one arm per λ, each in its own
    run folder (:func:`~torchrl_coda.train.mamujoco.arm_name`); ``None``: the config's ``guidance_scale``.
    The BC-only learner has no use for synthetic data: it gets ``method="none"`` only.
    """
    if guidance_scales and "guidance_scale" in overrides:
        raise ValueError("give guidance_scales (one CODA arm per λ) or a guidance_scale override, not both")
    out = []
    for ds, seed, learner, method in itertools.product(datasets, seeds, learners, methods):
        if learner == "bc" and method != "none":
            continue
        scales = guidance_scales if (method == "coda" and guidance_scales) else [None]
        for scale in scales:
            extra = {} if scale is None else {"guidance_scale": str(scale)}
            out.append(MaMuJoCoTrainConfig(dataset=ds, learner=learner, method=method, seed=seed, **overrides, **extra))
    names = [str(run_dir(c)) for c in out]
    if len(set(names)) != len(names):
        raise ValueError(f"two runs of the grid share a run folder: {sorted({n for n in names if names.count(n) > 1})}")
    return out


def run_status(cfg: MaMuJoCoTrainConfig) -> str:
    """``"finished"``, ``"interrupted"`` (a checkpoint or its previous, no summary) or ``"new"``.

    Raises:
        ValueError: the folder holds a finished run of another configuration or commit (one line naming
            the differences, :func:`~torchrl_coda.train.mamujoco.identity.check_same_run`).
    """
    folder = run_dir(cfg)
    summary = folder / "summary.json"
    if summary.exists():
        try:
            s = json.loads(summary.read_text())
        except json.JSONDecodeError:
            s = {}
        if s.get("finished"):
            check_same_run(s["config"], s.get("code"), cfg, folder, "a finished run")
            if s["config"].get("updates") == cfg.updates:
                return "finished"
    return "interrupted" if checkpoint_exists(folder / "checkpoint.pt") else "new"


def _flags(cfg: MaMuJoCoTrainConfig, fields: Sequence[str] | None = None) -> list[str]:
    default = MaMuJoCoTrainConfig()
    args = []
    for f in dataclasses.fields(cfg):
        if fields is not None and f.name not in fields:
            continue
        value = getattr(cfg, f.name)
        if fields is None and value == getattr(default, f.name):
            continue
        args += [f"--{f.name.replace('_', '-')}", str(value)]
    return args


def train_command(cfg: MaMuJoCoTrainConfig) -> list[str]:
    """The ``examples/mamujoco_train.py`` command of one run (only the fields that differ from the defaults)."""
    return [sys.executable, str(TRAIN_SCRIPT), *_flags(cfg)]


def fit_command(cfg: MaMuJoCoTrainConfig) -> list[str]:
    """The command that fits ``cfg``'s diffusion model (shared by every run on that dataset)."""
    names = ["vault", "dataset", "scenario", "seq_len", "out_dir", "sampler_steps", "sampler_churn_max", "device",
             "threads"] + [f.name for f in dataclasses.fields(cfg) if f.name.startswith("diffusion_")]
    return [sys.executable, str(FIT_SCRIPT), *_flags(cfg, names)]


def fits_needed(configs: Sequence[MaMuJoCoTrainConfig]) -> list[MaMuJoCoTrainConfig]:
    seen, out = set(), []
    for cfg in configs:
        if cfg.method == "none" or run_status(cfg) == "finished":
            continue
        path = cfg.model_path()
        if path in seen or (path.exists() and path.with_suffix(".json").exists()):
            continue
        seen.add(path)
        out.append(cfg)
    return out


def grid_commands(configs: Sequence[MaMuJoCoTrainConfig]) -> list[str]:
    """Shell lines: the diffusion fits first, then one line per run (``OMP_NUM_THREADS=1`` each)."""
    lines = [f"OMP_NUM_THREADS=1 {shlex.join(fit_command(c))}" for c in fits_needed(configs)]
    lines += [f"OMP_NUM_THREADS=1 {shlex.join(train_command(c))}" for c in configs]
    return lines


def fit_log(cfg: MaMuJoCoTrainConfig) -> Path:
    """The log file of ``cfg``'s diffusion fit (next to the model)."""
    return cfg.model_path().with_suffix(".log")


def run_log(cfg: MaMuJoCoTrainConfig) -> Path:
    """The log file of ``cfg``'s run (in its run folder)."""
    return run_dir(cfg) / "stdout.log"


def command_env() -> dict[str, str]:
    """This process's environment with one thread per run (``OMP_NUM_THREADS=1``, ``MKL_NUM_THREADS=1``)."""
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def run_logged(command: Sequence[str], log: str | os.PathLike, grace: float = STOP_GRACE_S) -> int:
    """Run one command to its end with :func:`command_env`, its output appended to ``log``.

    Interrupted (e.g. a cancelled Ray task's ``KeyboardInterrupt``), it stops the command with SIGTERM,
    on which the train script checkpoints and exits, waits ``grace`` seconds, then kills it.

    Returns:
        Its exit status, or 127 when it cannot start (e.g. no such interpreter), the reason in ``log``.
    """
    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as fh:
        try:
            proc = subprocess.Popen(list(command), stdout=fh, stderr=subprocess.STDOUT, env=command_env())
        except OSError as err:
            fh.write(f"cannot start {shlex.join(command)}: {err}\n")
            return 127
        try:
            while proc.poll() is None:  # (polled: an interruption lands between two polls, not after the run)
                time.sleep(0.5)
            return proc.returncode
        except BaseException:
            _stop(proc, grace)
            raise


def _stop(proc: subprocess.Popen, grace: float) -> None:
    """SIGTERM (the train script checkpoints and exits), then SIGKILL after ``grace`` seconds."""
    proc.terminate()
    try:
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
