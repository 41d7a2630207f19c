"""The MaMuJoCo comparison grid: datasets x methods x seeds (x learners), one thread per run.

    python examples/mamujoco_sweep.py --datasets Replay Poor --methods none diffusion coda --seeds 0 1 2
    python examples/mamujoco_sweep.py --datasets Replay --methods none diffusion coda --guidance-scales auto 0.6
    python examples/mamujoco_sweep.py ... --print-only     # the commands, e.g. to submit on a cluster
    python examples/mamujoco_summary.py --out-dir runs/mamujoco

Runs ``--jobs`` runs side by side (default: the number of cores), each ``OMP_NUM_THREADS=1``. The
diffusion model of each dataset is fitted once, first, and reused by every seed and method. Finished
runs are skipped and interrupted ones resumed, so re-running the same command continues a sweep.
Any other ``--flag value`` is passed to every run (a field of ``MaMuJoCoTrainConfig``, e.g.
``--updates 10000 --eval-every 5000 --device cuda``).

    python examples/mamujoco_sweep.py ... --launcher ray                       # a local Ray, --jobs CPUs
    python examples/mamujoco_sweep.py ... --launcher ray --address HEAD:6379   # an existing Ray cluster

``--launcher ray`` (``pip install 'torchrl_coda[ray]'``) makes each diffusion fit, then each run, a
one-CPU Ray task that runs the same command line as a subprocess, so results do not depend on the
launcher and finished / interrupted runs are skipped / resumed alike. Run folders are written on a
shared filesystem, nothing is gathered back: on a cluster, --out-dir and --vault must be on a
filesystem every node mounts at the same path, with this checkout and Python at the same paths on
every node (see docs/scale-out.md).
"""

from __future__ import annotations

import argparse
import os
import sys

from torchrl_coda.cli import ArgumentParser, check_vault, name_the_flag, show_default, user_errors
from torchrl_coda.train.mamujoco import LEARNERS, METHODS, MaMuJoCoTrainConfig
from torchrl_coda.train.mamujoco.sweep import LAUNCHERS, check_launcher, grid_commands, grid_configs, run_grid
from torchrl_coda.train.mamujoco.sweep_ray import import_ray


EPILOG = """\
run flags: any other --flag value is passed to every run, as a field of MaMuJoCoTrainConfig (the flags of
examples/mamujoco_train.py, listed with their meaning and default by `python examples/mamujoco_train.py
--help`), e.g. --updates 10000 --eval-every 5000 --device cuda --vault DIR.vlt."""


def parse(argv=None):
    p = ArgumentParser(description=__doc__, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    datasets, methods, learners, seeds = ["Replay", "Poor"], list(METHODS), ["maddpg_bc"], [0, 1, 2]
    p.add_argument("--datasets", nargs="+", default=datasets,
                   help="vault datasets (uids), one diffusion model and one set of runs each "
                        f"(default: {show_default(datasets)})")
    p.add_argument("--methods", nargs="+", default=methods, choices=METHODS,
                   help="none: offline data only, diffusion: + unguided synthetic data, coda: + policy-guided "
                        f"(default: {show_default(methods)})")
    p.add_argument("--learners", nargs="+", default=learners, choices=LEARNERS,
                   help=f"maddpg_bc, or bc (the BC term alone; method none only) (default: {show_default(learners)})")
    p.add_argument("--seeds", nargs="+", type=int, default=seeds, help=f"run seeds (default: {show_default(seeds)})")
    p.add_argument("--guidance-scales", nargs="+", default=None, metavar="LAMBDA",
                   help="one CODA arm per λ ('auto', 'auto-knee' or a number), each in its own run folder "
                        "(default: the run config's guidance_scale, 0.6)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                   help="runs side by side, one thread each; with --launcher ray the CPUs of the local Ray "
                        "instance, unused with --address (default: the number of cores, %(default)s)")
    p.add_argument("--launcher", default="local", choices=LAUNCHERS,
                   help="local: subprocesses of this process; ray: one single-CPU Ray task per fit and per run, "
                        "each running the same command, run folders written where --out-dir says: a shared "
                        "filesystem on a cluster (default: local)")
    p.add_argument("--address", default=None,
                   help="with --launcher ray: an existing Ray cluster, e.g. HEAD:6379, ray://HEAD:10001 or auto "
                        "(default: none, a local Ray instance of --jobs CPUs)")
    p.add_argument("--print-only", action="store_true", help="print the commands and exit")
    args, rest = p.parse_known_args(argv)
    fields = {f.replace("_", "-"): f for f in MaMuJoCoTrainConfig.__dataclass_fields__}
    overrides, i = {}, 0
    while i < len(rest):
        flag = rest[i]
        if not flag.startswith("--") or flag[2:] not in fields or i + 1 >= len(rest):
            p.error(f"unknown or incomplete run flag {flag!r} (run flags are MaMuJoCoTrainConfig fields)")
        name = fields[flag[2:]]
        kind = type(getattr(MaMuJoCoTrainConfig(), name))
        try:
            overrides[name] = kind(rest[i + 1])
        except ValueError:
            p.error(f"{flag} expects a {kind.__name__}, got {rest[i + 1]!r}")
        i += 2
    try:
        check_launcher(args.launcher, args.address)
        if args.launcher == "ray" and not args.print_only:
            import_ray()  # before any run starts
    except (ValueError, ImportError) as err:
        p.error(str(err))
    try:
        configs = grid_configs(args.datasets, args.methods, args.seeds, args.learners, args.guidance_scales,
                               **overrides)
        if not args.print_only:  # (printed commands may run where the vault is)
            for vault, dataset in dict.fromkeys((c.vault, c.dataset) for c in configs):
                check_vault(vault, dataset, uid_flag="--datasets")  # before any run starts
    except ValueError as err:
        p.error(name_the_flag(MaMuJoCoTrainConfig, str(err)))
    return args, configs


def main(argv=None) -> dict:
    args, configs = parse(argv)
    if args.print_only:
        print("\n".join(grid_commands(configs)))
        return {"printed": len(configs)}
    result = run_grid(configs, jobs=args.jobs, launcher=args.launcher, address=args.address)
    print(f"{result['ran']} run(s), {result['skipped']} already finished, {len(result['failed'])} failed")
    if result["failed"]:
        sys.exit(1)
    return result


if __name__ == "__main__":
    with user_errors(extra=(ConnectionError,)):  # an unreachable --address: one line
        main()
