"""Fit (or finish fitting) the diffusion model of one MaMuJoCo dataset, shared by every run on it.

    python examples/mamujoco_fit_diffusion.py --dataset Replay --diffusion-fit-steps 5000

Writes ``<out-dir>/diffusion/<dataset>.pt`` (or ``--diffusion-path``) and a ``.json`` beside it with
the fit steps and seconds; an interrupted fit resumes from the checkpoint when re-run, a finished one
is left as it is. Flags are the fields of ``MaMuJoCoTrainConfig`` (only the diffusion ones matter).
"""

from __future__ import annotations

import json

from torchrl_coda.cli import config_from_args
from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, fit_or_load_diffusion


def main(argv=None) -> dict:
    import torch

    cfg = config_from_args(MaMuJoCoTrainConfig, argv, description=__doc__)
    torch.set_num_threads(cfg.threads)
    _, info = fit_or_load_diffusion(cfg)
    print(json.dumps(info))
    return info


if __name__ == "__main__":
    main()
