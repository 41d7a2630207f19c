"""How steadily the adaptive λ's probe reads the physics: raw, and calibrated by the fit record.

    OMP_NUM_THREADS=1 python benchmarks/probe_steadiness.py --out benchmarks/results/probe_steadiness.json
    python benchmarks/probe_steadiness.py --probes 2 --windows 8 --precise 16 --out /tmp/p.json   # smoke test

For ``--probes`` seeds, one probe as ``guidance_scale="auto"`` draws it: ``--windows`` unguided windows
and, from the same noise, ``--windows`` windows guided by the vault's ``--policy`` behaviour actors at
``--scale``. Each is scored by ``PhysicsRealism.batch`` (the report's ``state_error``). The guided
reading is also calibrated as the run does it (``AdaptiveScale.realism_unguided``): its ratio to the
unguided probe times the fit record's 1000-window unguided state error. ``--precise`` guided windows from
another seed give the number the readings estimate. Writes every probe's readings and the spreads.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from torchrl_coda import PolicyGuidance
from torchrl_coda.modules.behaviour_actors import load_behaviour_actors
from torchrl_coda.realism.physics import PhysicsRealism
from torchrl_coda.replay.adaptive_scale import calibrated
from torchrl_coda.train.mamujoco.config import MaMuJoCoTrainConfig
from torchrl_coda.train.mamujoco.diffusion import fit_or_load_diffusion, realism_judge, unguided_state_error

REPO = Path(__file__).resolve().parents[1]


def spread(values: list[float]) -> dict:
    """Mean, std, min, max and the half-range of readings."""
    return {"mean": statistics.mean(values), "std": statistics.pstdev(values), "min": min(values),
            "max": max(values), "half_range": (max(values) - min(values)) / 2}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", default="Replay", help="vault uid of the model (default: %(default)s)")
    p.add_argument("--out-dir", default="runs/mamujoco", help="run root holding <scenario>/diffusion/ (default: %(default)s)")
    p.add_argument("--model", default="", help="the fitted model (default: the run root's, <out-dir>/2halfcheetah/diffusion/<dataset>.pt)")
    p.add_argument("--width", type=int, default=None, help="its U-Net width, when not the default's")
    p.add_argument("--policy", default="Good", help="behaviour actors that guide (default: %(default)s)")
    p.add_argument("--scale", type=float, default=1.0, help="guidance scale λ (default: %(default)s)")
    p.add_argument("--probes", type=int, default=16, help="probes (default: %(default)s)")
    p.add_argument("--windows", type=int, default=64, help="windows per probe, the run's (default: %(default)s)")
    p.add_argument("--precise", type=int, default=1000, help="guided windows of the precise reading (default: %(default)s)")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "probe_steadiness.json"))
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    extra = {} if a.width is None else {"diffusion_width": a.width}
    cfg = MaMuJoCoTrainConfig(dataset=a.dataset, method="coda", out_dir=a.out_dir, diffusion_path=a.model, **extra)
    model, info = fit_or_load_diffusion(cfg, progress=True)
    reference, simulator = realism_judge(cfg)
    realism = PhysicsRealism(simulator, model.layout, reference.state_std, reference.state_constant)
    guidance = PolicyGuidance(load_behaviour_actors(Path(cfg.vault) / "policies", a.policy), scale=a.scale)
    unguided = unguided_state_error(info)
    rows, t0 = [], time.perf_counter()
    for seed in range(a.probes):
        plain = realism.batch(model.sample_channels(a.windows, generator=torch.Generator().manual_seed(seed)))
        guided = realism.batch(model.sample_channels(a.windows, guidance=guidance,
                                                     generator=torch.Generator().manual_seed(seed)))
        rows.append({"seed": seed, "unguided": plain, "guided": guided,
                     "guided_calibrated": calibrated([plain, guided], unguided)[1]})
        print(f"probe {seed}: unguided {plain:.4f}, guided {guided:.4f}, calibrated {rows[-1]['guided_calibrated']:.4f}",
              flush=True)
    precise = realism.batch(model.sample_channels(a.precise, guidance=guidance,
                                                  generator=torch.Generator().manual_seed(10_000)))
    out = {"benchmark": "adaptive-λ probe readings (PhysicsRealism.batch) over probes of the run's size: unguided, "
                        "guided, and guided calibrated by the fit record's unguided state error",
           "command": " ".join(["benchmarks/probe_steadiness.py", *(sys.argv[1:] if argv is None else argv)]),
           "dataset": a.dataset, "model": info["path"], "policy": a.policy, "scale": a.scale,
           "windows_per_probe": a.windows, "fit_record_unguided": unguided, "precise_windows": a.precise,
           "precise_guided": precise, "probes": rows,
           "spread": {k: spread([r[k] for r in rows]) for k in ("unguided", "guided", "guided_calibrated")},
           "wall_s": time.perf_counter() - t0}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(json.dumps({"precise_guided": precise, "fit_record_unguided": unguided, "spread": out["spread"]}, indent=1))
    return out


if __name__ == "__main__":
    main()
