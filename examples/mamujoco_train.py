"""One MaMuJoCo offline run: MADDPG+BC (or BC alone) on an OG-MARL vault, optionally with CODA.

    python examples/mamujoco_train.py --dataset Replay --method none            # MADDPG+BC
    python examples/mamujoco_train.py --dataset Replay --method diffusion       # + unguided synthetic data
    python examples/mamujoco_train.py --dataset Replay --method coda            # + policy-guided data (CODA)
    python examples/mamujoco_train.py --dataset Good --learner bc               # the BC-only arm
    python examples/mamujoco_train.py --updates 200 --eval-every 100 --eval-episodes 1 --final-eval-episodes 1   # smoke run

Every flag is a field of ``MaMuJoCoTrainConfig`` (``torchrl_coda.train.mamujoco``). The run folder
``<out-dir>/<scenario>/<dataset>/<arm>/seed<k>`` gets ``summary.json`` (config, logged scalars,
evaluations with every episode's return, generation rounds, timings), ``curve.png``, TorchRL CSV logs
and ``checkpoint.pt``; the last evaluation plays ``--final-eval-episodes`` (100) episodes, the others
``--eval-episodes`` (10). Re-running the same command resumes an interrupted run and returns at once
for a finished one; a folder written by another configuration or commit is refused with one line
naming the difference. ``diffusion`` and ``coda`` read the diffusion model from ``--diffusion-path``
(default ``<out-dir>/<scenario>/diffusion/<dataset>.pt``) and fit it there first when it is absent.
"""

from __future__ import annotations

import json

from torchrl_coda.cli import check_vault, config_from_args, user_errors
from torchrl_coda.diffusion.fitting import FitDiverged
from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, run_dir, train_mamujoco
from torchrl_coda.utils import resolve_device


def _check(kw: dict) -> None:
    """Fail before any work (no run folder made) on an absent vault or dataset, or e.g. CUDA absent."""
    check_vault(kw["vault"], kw["dataset"])
    resolve_device(kw["device"])


def main(argv=None) -> dict:
    cfg = config_from_args(MaMuJoCoTrainConfig, argv, description=__doc__, check=_check)
    summary = train_mamujoco(cfg)
    print(json.dumps({"run": str(run_dir(cfg)), "final_return": summary["final_return"],
                      "updates_per_s": summary["seconds"]["updates_per_s"]}))
    return summary


if __name__ == "__main__":
    with user_errors(extra=(FitDiverged,)):  # a vault with truncated files, a diverged fit: one line
        main()
