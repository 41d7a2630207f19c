"""The MaMuJoCo comparison grid (datasets x methods x learners x seeds) as independent runs.

Each run is one ``examples/mamujoco_train.py`` command with one torch thread; :func:`run_grid` runs
them ``jobs`` at a time as subprocesses, fits each dataset's diffusion model first (one
``examples/mamujoco_fit_diffusion.py`` command per dataset, side by side), skips finished runs and
resumes interrupted ones (the train script does both from its run folder). :func:`grid_commands`
gives the same commands for a cluster; ``run_grid(..., launcher="ray")`` runs them as Ray tasks
(:mod:`torchrl_coda.train.mamujoco.sweep_ray`, the ``ray`` extra), locally or on an existing cluster.
"""

from __future__ import annotations

import shlex
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

from torchrl_coda.train.mamujoco.config import MaMuJoCoTrainConfig
from torchrl_coda.train.mamujoco.grid import (  # noqa: F401 - re-exported: the sweep's names before the split
    FIT_SCRIPT,
    REPO,
    STOP_GRACE_S,
    TRAIN_SCRIPT,
    command_env,
    fit_command,
    fit_log,
    fits_needed,
    grid_commands,
    grid_configs,
    run_log,
    run_logged,
    run_status,
    train_command,
)

__all__ = ["LAUNCHERS", "grid_configs", "run_status", "train_command", "fit_command", "grid_commands",
           "fit_log", "run_log", "command_env", "run_logged", "check_launcher", "run_grid"]
# (the commands and run status live in grid.py, which sweep_ray.py imports too: no import cycle)

#: where :func:`run_grid` runs the commands: ``local`` subprocesses, or ``ray`` tasks (the ``ray`` extra)
LAUNCHERS = ("local", "ray")


def _run_pool(commands: list[tuple[list[str], Path]], jobs: int, on_exit) -> None:
    """Run ``(command, log file)`` pairs ``jobs`` at a time; ``on_exit(command, returncode)`` for each."""
    env = command_env()
    pending, running = list(commands), []
    while pending or running:
        while pending and len(running) < jobs:
            cmd, log = pending.pop(0)
            log.parent.mkdir(parents=True, exist_ok=True)
            fh = open(log, "a")
            running.append((subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env), fh, cmd))
        time.sleep(1.0)
        for item in list(running):
            proc, fh, cmd = item
            if proc.poll() is not None:
                fh.close()
                running.remove(item)
                on_exit(cmd, proc.returncode)


def check_launcher(launcher: str, address: str | None = None) -> None:
    """Checks the launcher (one of :data:`LAUNCHERS`) and that ``address`` is only given to ``ray``.

    Raises:
        ValueError: naming the value and the remedy.
    """
    if launcher not in LAUNCHERS:
        raise ValueError(f"unknown launcher {launcher!r}: use one of {', '.join(LAUNCHERS)}")
    if address is not None and launcher != "ray":
        raise ValueError(f"address {address!r} is a Ray cluster's, but the launcher is {launcher!r}: "
                         "add --launcher ray, or drop --address")


def run_grid(configs: Sequence[MaMuJoCoTrainConfig], jobs: int = 2, echo=print, launcher: str = "local",
             address: str | None = None) -> dict:
    """Fit the needed diffusion models, then run every unfinished config, ``jobs`` at a time.

    Args:
        configs: the runs (:func:`grid_configs`).
        jobs: runs side by side (``local``), or the CPUs of the local Ray instance (``ray`` without
            ``address``; one per run). Ignored on an existing cluster: its CPUs decide.
        echo: called with each line of progress (the commands, the fits' exit statuses).
        launcher: ``"local"`` (subprocesses of this process) or ``"ray"`` (one Ray task per fit and
            per run, each running the same command: :func:`~torchrl_coda.train.mamujoco.sweep_ray.run_grid_ray`).
        address: an existing Ray cluster (``ray.init(address=...)``); ``None``: a local Ray instance.

    Returns:
        ``{"skipped": n, "ran": n, "failed": [commands]}``.

    Raises:
        ValueError: an unknown ``launcher``, or an ``address`` without the ``ray`` launcher.
    """
    check_launcher(launcher, address)
    if launcher == "ray":
        from torchrl_coda.train.mamujoco.sweep_ray import run_grid_ray

        return run_grid_ray(configs, num_cpus=jobs, address=address, echo=echo)
    from tqdm.auto import tqdm

    for line in grid_commands(configs):
        echo(line)
    failed = []
    fits = fits_needed(configs)
    if fits:
        echo(f"fitting {len(fits)} diffusion model(s) ...")

        def fitted(cmd, rc):
            echo(f"[fit rc={rc}] {shlex.join(cmd)}")
            if rc != 0:
                failed.append(shlex.join(cmd))

        _run_pool([(fit_command(c), fit_log(c)) for c in fits], jobs, fitted)
    todo = [c for c in configs if run_status(c) != "finished"]
    bar = tqdm(total=len(todo), desc="runs")

    def done(cmd, rc):
        bar.update(1)
        if rc != 0:
            failed.append(shlex.join(cmd))
            bar.write(f"[failed rc={rc}] {shlex.join(cmd)}")

    _run_pool([(train_command(c), run_log(c)) for c in todo], jobs, done)
    bar.close()
    return {"skipped": len(configs) - len(todo), "ran": len(todo), "failed": failed}
