"""The comparison grid on Ray: each dataset's diffusion fit, then each run, as a one-CPU Ray task.

A task runs the very command line of the local launcher (:func:`~torchrl_coda.train.mamujoco.sweep.fit_command`,
:func:`~torchrl_coda.train.mamujoco.sweep.train_command`) as a subprocess with one thread, its output appended to
the same log file (:func:`~torchrl_coda.train.mamujoco.grid.run_logged`): a run's results cannot depend on the
launcher, and the train script skips a finished run and resumes an interrupted one from its run folder,
as it does under the local launcher. A run that needs a diffusion model the grid fits waits for that
fit's task; the other runs start at once.

Run folders: a shared filesystem. Each task writes where its command says (``out_dir``, the model next
to it), on the node that runs it; nothing is gathered back. A local Ray instance (the default) shares
this machine's disk. On a cluster, ``out_dir`` and the vault must be on a filesystem that every node
mounts at the same path, and every node needs this checkout and Python at the driver's paths (the
commands name them): otherwise a run's folder, its checkpoint (what resumes it) and the fitted model
stay on whichever node ran it.

Ray is imported only when a launch needs it (:func:`import_ray`), so the package and the local launcher
work without it.
"""

from __future__ import annotations

import shlex
import socket
from collections.abc import Callable, Sequence
from types import ModuleType

from torchrl_coda.train.mamujoco.config import MaMuJoCoTrainConfig
from torchrl_coda.train.mamujoco.grid import (
    STOP_GRACE_S,
    fits_needed,
    fit_command,
    fit_log,
    grid_commands,
    run_log,
    run_logged,
    run_status,
    train_command,
)

__all__ = ["import_ray", "check_address", "connect", "run_grid_ray"]

#: seconds to wait for a cluster's address to accept a connection before giving up
CONNECT_TIMEOUT_S = 5.0


def import_ray() -> ModuleType:
    """The ``ray`` module.

    Raises:
        ImportError: Ray is not installed, naming the remedy (``pip install torchrl_coda[ray]``).
    """
    try:
        import ray
    except ImportError:
        raise ImportError("--launcher ray needs Ray, which is not installed: pip install 'torchrl_coda[ray]' "
                          "(or pip install 'ray>=2.40')") from None
    return ray


def _host_port(address: str) -> tuple[str, int] | None:
    """``(host, port)`` of ``host:port`` or ``ray://host:port``; ``None`` for what Ray resolves itself (``auto``)."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def check_address(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Checks that something accepts connections at a cluster address, within ``timeout`` seconds.

    Raises:
        ConnectionError: nothing answers, naming the address and the remedy.
    """
    target = _host_port(address)
    if target is None:
        return
    try:
        socket.create_connection(target, timeout=timeout).close()
    except OSError as err:
        raise ConnectionError(f"--address {address}: no Ray cluster answers there ({err}); start one with "
                              "`ray start --head` and pass the address it prints, or drop --address for a "
                              "local Ray instance") from None


def connect(ray: ModuleType, address: str | None, num_cpus: int) -> bool:
    """Connects this process to Ray: the cluster at ``address``, or a new local instance of ``num_cpus`` CPUs.

    A process already connected (``ray.is_initialized()``) is left as it is.

    Returns:
        Whether this call connected (so the caller shuts Ray down when done).

    Raises:
        ConnectionError: the cluster cannot be reached or refuses the connection, in one line.
    """
    if ray.is_initialized():
        return False
    if address is None:
        ray.init(num_cpus=num_cpus, include_dashboard=False)
        return True
    check_address(address)
    try:
        ray.init(address=address)
    except ConnectionError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConnectionError(f"--address {address}: cannot connect to the Ray cluster there ({first}); "
                              "check the address `ray start --head` printed") from None
    return True


def _run_after(command: Sequence[str], log: str, after: int | None = None) -> int:
    """The Ray task: :func:`~torchrl_coda.train.mamujoco.grid.run_logged` (``after``: a fit's status, waited for)."""
    return run_logged(command, log)


def _gather(ray: ModuleType, tasks: dict, on_exit: Callable[[str, list[str], int], None]) -> None:
    """Waits for every ``{ref: (kind, command)}`` task; ``on_exit(kind, command, status)`` as each ends.

    On an interruption (Ctrl-C) the unfinished tasks are cancelled and waited for (a cancelled run's
    subprocess gets SIGTERM, checkpoints and exits: the next sweep resumes it), then the exception
    propagates.
    """
    pending = list(tasks)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                kind, command = tasks[ref]
                on_exit(kind, command, ray.get(ref))
    except BaseException:
        for ref in pending:
            ray.cancel(ref)
        if pending:
            ray.wait(pending, num_returns=len(pending), timeout=STOP_GRACE_S + 10)
        raise


def run_grid_ray(configs: Sequence[MaMuJoCoTrainConfig], num_cpus: int = 2, address: str | None = None,
                 echo: Callable[[str], object] = print) -> dict:
    """:func:`~torchrl_coda.train.mamujoco.sweep.run_grid` with one Ray task per diffusion fit and per run.

    Args:
        configs: the runs (:func:`~torchrl_coda.train.mamujoco.sweep.grid_configs`).
        num_cpus: CPUs of the local Ray instance (one task each); unused with ``address``.
        address: an existing cluster (``host:port``, ``ray://host:port`` or ``auto``); ``None``: a new
            local instance, shut down at the end. A process already connected to Ray uses that.
        echo: called with each line of progress.

    Returns:
        ``{"skipped": n, "ran": n, "failed": [commands]}``, as the local launcher.

    Raises:
        ImportError: Ray is not installed.
        ConnectionError: ``address`` cannot be reached.
    """
    from tqdm.auto import tqdm

    ray = import_ray()
    started = connect(ray, address, num_cpus)
    try:
        for line in grid_commands(configs):
            echo(line)
        task = ray.remote(num_cpus=1)(_run_after)
        todo = [c for c in configs if run_status(c) != "finished"]
        fits, tasks = {}, {}
        for c in fits_needed(configs):
            fits[c.model_path()] = ref = task.remote(fit_command(c), str(fit_log(c)))
            tasks[ref] = ("fit", fit_command(c))
        if fits:
            echo(f"fitting {len(fits)} diffusion model(s) ...")
        for c in todo:  # a run whose model the grid fits waits for that fit's task
            after = fits.get(c.model_path()) if c.method != "none" else None
            tasks[task.remote(train_command(c), str(run_log(c)), after)] = ("run", train_command(c))
        failed, bar = [], tqdm(total=len(todo), desc="runs")

        def ended(kind, command, status):
            line = shlex.join(command)
            if kind == "fit":
                echo(f"[fit rc={status}] {line}")
            else:
                bar.update(1)
                if status != 0:
                    bar.write(f"[failed rc={status}] {line}")
            if status != 0:
                failed.append(line)

        _gather(ray, tasks, ended)
        bar.close()
    finally:
        if started:
            ray.shutdown()
    return {"skipped": len(configs) - len(todo), "ran": len(todo), "failed": failed}
