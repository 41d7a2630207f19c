"""Staleness-aware regeneration against fixed refresh periods on twin peaks (policy guidance).

The ``coda_guidance`` learner of ``examples/polynomial_games.py`` (BRUD MADDPG, one bias per agent,
SGD lr 0.1, clip 1, batch 64, 256 synthetic trajectories per refresh, lambda = 2, ratio 1) on twin
peaks, from the example's default diffusion model (fitted once here), with its pool regenerated

* every K = 1, 3, 10 updates (fixed periods), or
* staleness-aware: when the pool's mean log-likelihood per action entry under the current policy
  (the guidance's Gaussian surrogate, on a 64-window probe of the pool, checked every update)
  has fallen by more than ``stale_nats`` since generation, and at the latest every
  ``max_age`` updates.

Per seed: updates to the optimum (the first update after which |R - 9/16| <= 1e-3), refreshes
until then and over the whole run, the largest return drop (``max_t max_{s<=t} R_s - R_t``; 0 on a
smooth path) and the final return. Seeds are the example's (1000, 2000, 3000, ...).

    python benchmarks/polynomial_refresh.py --out benchmarks/results/polynomial_refresh.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import polynomial_games as ex  # noqa: E402

from torchrl_coda.data import PolynomialDatasetConfig  # noqa: E402
from torchrl_coda.envs import make_polynomial_dataset  # noqa: E402
from torchrl_coda.envs import make_game  # noqa: E402
from torchrl_coda.train import largest_return_drop, updates_to_optimum  # noqa: E402

TOL = 1e-3


def arms(periods, stale_nats, max_ages) -> list[dict]:
    out = [{"name": f"K={k}", "refresh_every": k, "stale_nats": None} for k in periods]
    for age in max_ages:
        for tau in stale_nats:
            out.append({"name": f"stale {tau:g}, max age {age}", "refresh_every": age, "stale_nats": tau})
    return out


def summarise(seeds: list[dict]) -> dict:
    def col(key):
        return [s[key] for s in seeds]

    reached = [v for v in col("updates_to_optimum") if v is not None]
    return {
        "updates_to_optimum": col("updates_to_optimum"),
        "max_updates_to_optimum": max(reached) if len(reached) == len(seeds) else None,
        "refreshes_to_optimum": col("refreshes_to_optimum"),
        "num_refreshes": col("num_refreshes"),
        "largest_return_drop": col("largest_return_drop"),
        "final_return": col("final_return"),
        "seconds": col("seconds"),
    }


def main() -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="benchmarks/results/polynomial_refresh.json")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--updates", type=int, default=300)
    p.add_argument("--periods", type=int, nargs="*", default=[1, 3, 10])
    p.add_argument("--stale-nats", type=float, nargs="*", default=[0.0005, 0.001])
    p.add_argument("--max-age", type=lambda v: None if v.lower() == "none" else int(v), nargs="*", default=[20],
                   help="max pool age(s) of the staleness arms ('none': no period)")
    args = p.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = ex.Config(games=("twin_peaks",), methods=("coda_guidance",), seeds=args.seeds,
                        learner_steps=args.updates, coda_learner_steps=args.updates, out=tmp, workers=1)
        os.makedirs(os.path.join(tmp, "models"), exist_ok=True)
        torch.manual_seed(cfg.seed)  # as ex.run_game: the diffusion model's initial weights
        game = make_game("twin_peaks")
        gen = torch.Generator().manual_seed(cfg.seed)
        data = make_polynomial_dataset(game, PolynomialDatasetConfig(behaviour=cfg.behaviour, size=cfg.dataset_size), gen)
        t0 = time.perf_counter()
        models, _ = ex.fit_models(game, data, cfg, gen)
        fit_seconds = time.perf_counter() - t0
        results = {}
        for arm in arms(args.periods, args.stale_nats, args.max_age):
            # the arm's period is the CODA period; staleness is on for coda_guidance only
            acfg = dataclasses.replace(cfg, coda_refresh_every=arm["refresh_every"], stale_nats=arm["stale_nats"])
            seeds = []
            for s in range(args.seeds):
                r = ex.run_one(game, "coda_guidance", data, models, acfg, cfg.seed + 1000 * (s + 1))
                reach = updates_to_optimum(r["returns"], game.optimal_return, TOL)
                causes = [e["cause"] for e in r["refreshes"]]
                seeds.append({
                    "seed": r["seed"],
                    "updates_to_optimum": reach,
                    # refreshes for updates 0 .. reach - 1 (the pools that took it there)
                    "refreshes_to_optimum": None if reach is None else sum(e["update"] < reach for e in r["refreshes"]),
                    "num_refreshes": r["num_refreshes"],
                    "causes": {c: causes.count(c) for c in sorted(set(causes))},
                    "largest_return_drop": largest_return_drop(r["returns"]),
                    "final_return": r["final_return"],
                    "seconds": r["seconds"],
                    "refresh_updates": [e["update"] for e in r["refreshes"]],
                    "returns": r["returns"],
                })
                print(f"{arm['name']:<24} seed {r['seed']}: optimum at {reach}, {r['num_refreshes']} refreshes "
                      f"({seeds[-1]['refreshes_to_optimum']} before it), largest drop "
                      f"{seeds[-1]['largest_return_drop']:.4f}, final R {r['final_return']:.4f}", flush=True)
            results[arm["name"]] = {**arm, **summarise(seeds), "seeds": seeds}
    report = {
        "command": "python benchmarks/polynomial_refresh.py " + " ".join(sys.argv[1:]),
        "game": "twin_peaks",
        "method": "coda_guidance",
        "optimal_return": game.optimal_return,
        "tolerance": TOL,
        "updates": args.updates,
        "learning_rate": cfg.lr,
        "guidance_scale": cfg.guidance_scale,
        "num_synthetic": cfg.num_synthetic,
        "stale_check_every": cfg.stale_check_every,
        "stale_probe": 64,
        "diffusion_fit_seconds": fit_seconds,
        "arms": results,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)
    for name, a in results.items():
        print(f"{name:<24} updates to optimum {a['updates_to_optimum']}, refreshes {a['num_refreshes']}, "
              f"largest drop {[round(v, 4) for v in a['largest_return_drop']]}")
    return report


if __name__ == "__main__":
    main()
