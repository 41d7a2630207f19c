"""How the adaptive λ's probe reads a batch's physics, against the realism report's number.

    OMP_NUM_THREADS=1 python benchmarks/probe_realism.py --out benchmarks/results/probe_realism.json
    python benchmarks/probe_realism.py --batches 2 --windows 8 --out /tmp/probe_realism.json   # smoke test

``guidance_scale="auto"`` admits a λ when its probe's one-step state error is at most 0.25 data std,
the realism report's threshold on ``state_error`` (the RMS over every transition and dim of a pool).
Up to the comparison sweep's commit (59ed6fa) the probe scored a batch by the *mean of its
trajectories' RMS*, which Jensen's inequality puts below the RMS over the whole batch. This script samples ``--batches``
unguided probes of ``--windows`` windows from a run's fitted model (``runs/mamujoco/diffusion/
<dataset>.pt``, fitted first if absent) and writes both scores of every batch: the old one
(``PhysicsRealism(x).mean()``) and the one the probe uses now (``PhysicsRealism.batch(x)``, equal to
the report's ``state_error`` on the same windows), and their ratio.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from torchrl_coda.realism.physics import PhysicsRealism
from torchrl_coda.train.mamujoco.config import MaMuJoCoTrainConfig
from torchrl_coda.train.mamujoco.diffusion import fit_or_load_diffusion, realism_judge

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", default="Replay", help="vault uid of the model (default: %(default)s)")
    p.add_argument("--out-dir", default="runs/mamujoco", help="run root holding diffusion/ (default: %(default)s)")
    p.add_argument("--batches", type=int, default=16, help="probe batches (default: %(default)s)")
    p.add_argument("--windows", type=int, default=64, help="windows per batch: the probe's (default: %(default)s)")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "probe_realism.json"))
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = MaMuJoCoTrainConfig(dataset=a.dataset, method="diffusion", out_dir=a.out_dir)
    model, info = fit_or_load_diffusion(cfg, progress=True)
    judge = realism_judge(cfg)
    if judge is None or judge[1] is None:
        raise SystemExit(f"{a.dataset}: no held-out episodes or no simulator to judge the probes with")
    reference, simulator = judge
    realism = PhysicsRealism(simulator, model.layout, reference.state_std)
    rows, t0 = [], time.perf_counter()
    for seed in range(a.batches):
        x = model.sample_channels(a.windows, generator=torch.Generator().manual_seed(seed))
        rows.append({"seed": seed, "mean_of_trajectory_rms": float(realism(x).mean()), "batch_rms": realism.batch(x)})
        print(f"batch {seed}: mean of trajectory RMS {rows[-1]['mean_of_trajectory_rms']:.4f}, "
              f"batch RMS {rows[-1]['batch_rms']:.4f}", flush=True)
    old = statistics.mean(r["mean_of_trajectory_rms"] for r in rows)
    new = statistics.mean(r["batch_rms"] for r in rows)
    out = {"benchmark": "adaptive-λ probe: physics score of unguided probe batches, old (mean of per-trajectory "
                        "RMS) and new (batch RMS = the realism report's state_error)",
           "command": " ".join(["benchmarks/probe_realism.py", *(sys.argv[1:] if argv is None else argv)]),
           "dataset": a.dataset, "model": info["path"], "windows_per_batch": a.windows, "threshold": 0.25,
           "batches": rows, "mean_old": old, "mean_new": new, "old_over_new": old / new,
           "batches_over_threshold_old": sum(r["mean_of_trajectory_rms"] > 0.25 for r in rows),
           "batches_over_threshold_new": sum(r["batch_rms"] > 0.25 for r in rows),
           "wall_s": time.perf_counter() - t0}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(f"{a.dataset}: old score {old:.4f}, batch RMS {new:.4f} (old/new {old / new:.3f}); over 0.25: "
          f"{out['batches_over_threshold_old']} old, {out['batches_over_threshold_new']} new, of {a.batches}")
    return out


if __name__ == "__main__":
    main()
