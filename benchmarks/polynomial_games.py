"""Wall time of the polynomial-games figure run, per method (target: whole run < 2 min on 2 cores).

Runs ``examples/polynomial_games.py`` with its default (full) settings and writes the timings:
the whole run, the diffusion fits of each game, and the learner time of each method summed over
seeds (including its synthetic-data regenerations).

    python benchmarks/polynomial_games.py --out benchmarks/results/polynomial_games.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import polynomial_games  # noqa: E402


def main() -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="benchmarks/results/polynomial_games.json")
    p.add_argument("--seeds", type=int, default=polynomial_games.Config.seeds, help="seeds (the example's default)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        report = polynomial_games.main(polynomial_games.Config(seeds=args.seeds, out=tmp))
    games = report["games"]
    result = {
        "command": "python examples/polynomial_games.py (defaults)",
        "seeds": args.seeds,
        "workers": report["config"]["workers"],
        "wall_seconds": report["wall_seconds"],
        "target_wall_seconds": 120.0,
        "diffusion_fit_seconds": {g: r["diffusion_fit_seconds"] for g, r in games.items()},
        "learner_seconds_per_method": {
            g: {m: v["seconds"] for m, v in r["methods"].items()} for g, r in games.items()
        },
        "final_return": {g: {m: v["final_return"] for m, v in r["methods"].items()} for g, r in games.items()},
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps({k: result[k] for k in ("wall_seconds", "learner_seconds_per_method")}, indent=1))
    return result


if __name__ == "__main__":
    main()
