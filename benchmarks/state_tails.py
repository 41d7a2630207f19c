"""How heavy-tailed each part of a vault's state is: the figures behind docs/realism.md's 4Ant reading.

    python benchmarks/state_tails.py --vault ../shared/datasets/mamujoco/4ant.vlt --dataset Replay --kinematic 27 \\
        --out benchmarks/results/state_tails_4ant_replay.json

For the kinematic part (the first ``--kinematic`` entries: qpos/qvel) and the rest (Ant's contact forces),
over the dims that vary: each dim's kurtosis (E z^4 of its z-score), its largest |z|, and the share of
rows on which it is exactly 0; the median and maximum over the dims of each part. ``step_to_std`` is, per
kinematic dim, the std of its one-step change within episodes over its std (the magnification of
``DiffusionConfig(normalizer="step")`` is its inverse where it is below 1).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from torchrl_coda.realism import vault_transitions


def tails(state: torch.Tensor, dims: torch.Tensor) -> dict:
    """Median / max over ``dims`` of the kurtosis, max |z| and share of exact zeros (``None``: no dims, e.g.
    HalfCheetah's state has no part beyond its kinematics)."""
    if dims.numel() == 0:
        return None
    s = state[:, dims]
    z = (s - s.mean(0)) / s.std(0)
    per = {"kurtosis": z.pow(4).mean(0), "max_abs_z": z.abs().max(0).values, "zero_share": (s == 0).double().mean(0)}
    return {"dims": int(dims.numel()), **{k: {"median": float(v.median()), "max": float(v.max())} for k, v in per.items()}}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--vault", required=True, help="vault folder")
    p.add_argument("--dataset", default="Replay", help="vault uid (default: %(default)s)")
    p.add_argument("--kinematic", type=int, required=True, help="leading qpos/qvel entries of the state")
    p.add_argument("--out", required=True, help="JSON to write")
    a = p.parse_args(argv)
    data = vault_transitions(a.vault, a.dataset)
    state = data["state"].double()
    same = data["episode"][1:] == data["episode"][:-1]  # consecutive rows of one episode
    step = (state[1:] - state[:-1])[same]
    varies = state.std(0) > 0
    kin = torch.arange(state.shape[1]) < a.kinematic
    out = {"command": " ".join(["benchmarks/state_tails.py", *(sys.argv[1:] if argv is None else argv)]), "vault": Path(a.vault).name,
           "dataset": a.dataset, "rows": int(state.shape[0]), "constant_dims": int((~varies).sum()),
           "kinematic": tails(state, (kin & varies).nonzero().flatten()),
           "rest": tails(state, (~kin & varies).nonzero().flatten()),
           "step_to_std": [round(float(v), 4) for v in (step.std(0) / state.std(0).clamp_min(1e-12))[: a.kinematic]]}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
