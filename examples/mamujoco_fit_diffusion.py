"""Fit (or finish fitting) the diffusion model of one MaMuJoCo dataset, shared by every run on it.

    python examples/mamujoco_fit_diffusion.py --dataset Replay --diffusion-fit-steps 5000

Writes ``<out-dir>/<scenario>/diffusion/<dataset>.pt`` (or ``--diffusion-path``) and a ``.json`` beside it with
the fit steps and seconds; an interrupted fit resumes from the checkpoint when re-run, a finished one
is left as it is. Flags are the fields of ``MaMuJoCoTrainConfig`` (only the diffusion ones matter).
"""

from __future__ import annotations

import json

from torchrl_coda.cli import check_vault, config_from_args, user_errors
from torchrl_coda.diffusion.fitting import FitDiverged
from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, fit_or_load_diffusion
from torchrl_coda.utils import resolve_device


def _check(kw: dict) -> None:
    """Fail before any work on an absent vault or dataset, or e.g. CUDA absent."""
    check_vault(kw["vault"], kw["dataset"])
    resolve_device(kw["device"])


def main(argv=None) -> dict:
    import torch

    cfg = config_from_args(MaMuJoCoTrainConfig, argv, description=__doc__, check=_check)
    torch.set_num_threads(cfg.threads)
    _, info = fit_or_load_diffusion(cfg)
    print(json.dumps(info))
    return info


if __name__ == "__main__":
    with user_errors(extra=(FitDiverged,)):  # a vault with truncated files, a diverged fit: one line
        main()
