"""The MaMuJoCo comparison grid (datasets x methods x learners x seeds) as independent runs.

Each run is one ``examples/mamujoco_train.py`` command with one torch thread; :func:`run_grid` runs
them ``jobs`` at a time as subprocesses, fits each dataset's diffusion model first (one
``examples/mamujoco_fit_diffusion.py`` command per dataset, side by side), skips finished runs and
resumes interrupted ones (the train script does both from its run folder). :func:`grid_commands`
gives the same commands for a cluster; ``run_grid(..., launcher="ray")`` runs them as Ray tasks
(:mod:`torchrl_coda.train.mamujoco.sweep_ray`, the ``ray`` extra), locally or on an existing cluster.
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

__all__ = ["LAUNCHERS", "grid_configs", "run_status", "train_command", "fit_command", "grid_commands",
           "fit_log", "run_log", "command_env", "run_logged", "check_launcher", "run_grid"]

#: where :func:`run_grid` runs the commands: ``local`` subprocesses, or ``ray`` tasks (the ``ray`` extra)
LAUNCHERS = ("local", "ray")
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
    """``"finished"``, ``"interrupted"`` (a checkpoint or its previous, no summary) or ``"new"``."""
    folder = run_dir(cfg)
    summary = folder / "summary.json"
    if summary.exists():
        try:
            s = json.loads(summary.read_text())
        except json.JSONDecodeError:
            s = {}
        if s.get("finished") and s.get("config", {}).get("updates") == cfg.updates:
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


def _fits_needed(configs: Sequence[MaMuJoCoTrainConfig]) -> list[MaMuJoCoTrainConfig]:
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
    lines = [f"OMP_NUM_THREADS=1 {shlex.join(fit_command(c))}" for c in _fits_needed(configs)]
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
    fits = _fits_needed(configs)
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
