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
"""

from __future__ import annotations

import argparse
import os
import sys

from torchrl_coda.train.mamujoco import LEARNERS, METHODS, MaMuJoCoTrainConfig
from torchrl_coda.train.sweep import grid_commands, grid_configs, run_grid


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--datasets", nargs="+", default=["Replay", "Poor"])
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--learners", nargs="+", default=["maddpg_bc"], choices=LEARNERS)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--guidance-scales", nargs="+", default=None, metavar="LAMBDA",
                   help="one CODA arm per λ ('auto' or a number), each in its own run folder "
                        "(default: the run config's guidance_scale, 0.6)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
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
        configs = grid_configs(args.datasets, args.methods, args.seeds, args.learners, args.guidance_scales,
                               **overrides)
    except ValueError as err:
        p.error(str(err))
    return args, configs


def main(argv=None) -> dict:
    args, configs = parse(argv)
    if args.print_only:
        print("\n".join(grid_commands(configs)))
        return {"printed": len(configs)}
    result = run_grid(configs, jobs=args.jobs)
    print(f"{result['ran']} run(s), {result['skipped']} already finished, {len(result['failed'])} failed")
    if result["failed"]:
        sys.exit(1)
    return result


if __name__ == "__main__":
    main()
