"""Does realism pay? The unconditional arm on one vault at a generator, against the committed MADDPG+BC runs.

    python benchmarks/realism_pays.py --runs runs/poor_w96 --dataset Poor --out benchmarks/results/realism_pays_poor.json

Reads the new runs' summaries under ``--runs`` (any layout :func:`collect_runs` reads) and the committed
comparison's per-seed, per-episode returns (``--baseline``, ``examples/mamujoco_summary.py``'s
``summary.json``). Both evaluate with the same episode seeds ``eval_seed + k``, so the new runs' first
10 final episodes are the baseline's 10 episodes; their 100 are reported beside them. Gives each arm's
mean, the ratio of means (the issue's target: ≥ 90 % of MADDPG+BC), the share of failed episodes
(below 10 % of the dataset mean) and the seed-paired difference with its 95 % t interval, over the
seeds both ran.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl_coda.train.mamujoco.paired import paired_difference  # noqa: E402
from torchrl_coda.train.mamujoco.summary import FAILED_FRACTION, collect_runs  # noqa: E402


def _mean(xs):
    return sum(xs) / len(xs)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", required=True, help="root of the new runs")
    p.add_argument("--dataset", default="Poor")
    p.add_argument("--arm", default="maddpg_bc-diffusion", help="the new runs' arm")
    p.add_argument("--baseline", default="results/mamujoco/summary.json", help="the committed comparison's summary")
    p.add_argument("--baseline-arm", default="maddpg_bc-none")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    groups = json.loads(Path(a.baseline).read_text())["groups"]
    base_group = groups.get(a.dataset) or groups[f"2halfcheetah/{a.dataset}"]
    base = base_group["methods"][a.baseline_arm]
    ref = base_group["dataset_mean_return"]
    runs = [r for r in collect_runs(a.runs) if r["dataset"] == a.dataset and r.get("arm") == a.arm]
    if not runs:
        raise SystemExit(f"no finished {a.arm} runs on {a.dataset} under {a.runs}")
    new = {r["seed"]: r["evals"][-1]["returns"] for r in sorted(runs, key=lambda r: r["seed"])}
    old = dict(zip(base["seeds"], base["episode_returns"]))
    n_old = min(len(v) for v in old.values())
    failed = lambda eps: sum(x < FAILED_FRACTION * ref for x in eps) / len(eps)  # noqa: E731
    arms = {
        a.baseline_arm: {"seeds": sorted(old), "episodes": n_old, "seed_means": {s: _mean(v) for s, v in old.items()},
                         "failed": failed([x for v in old.values() for x in v])},
        f"{a.arm} (first {n_old} episodes)": {"seeds": sorted(new), "episodes": n_old,
                                              "seed_means": {s: _mean(v[:n_old]) for s, v in new.items()},
                                              "failed": failed([x for v in new.values() for x in v[:n_old]])},
        f"{a.arm} (all episodes)": {"seeds": sorted(new), "episodes": min(len(v) for v in new.values()),
                                    "seed_means": {s: _mean(v) for s, v in new.items()},
                                    "failed": failed([x for v in new.values() for x in v])},
    }
    for v in arms.values():
        v["mean"] = _mean(list(v["seed_means"].values()))
        v["fraction_of_dataset_mean"] = v["mean"] / ref
    base_mean = arms[a.baseline_arm]["mean"]
    matched = arms[f"{a.arm} (first {n_old} episodes)"]
    out = {"dataset": a.dataset, "dataset_mean_return": ref, "runs": a.runs, "baseline": a.baseline,
           "arms": arms, "ratio_to_baseline": matched["mean"] / base_mean if base_mean else None,
           "ratio_to_baseline_all_episodes": arms[f"{a.arm} (all episodes)"]["mean"] / base_mean if base_mean else None,
           "target_ratio": 0.9,
           "paired": paired_difference(matched["seed_means"], arms[a.baseline_arm]["seed_means"]),
           "episode_returns": {str(k): v for k, v in new.items()},
           "curves": {str(r["seed"]): [(e["step"], e["mean"]) for e in r["evals"]] for r in runs},
           "generator": runs[0].get("diffusion", {}).get("spec"),
           "pool_realism": [e.get("pool_realism") for r in runs for e in r.get("refreshes", [])],
           "commits": sorted({str((r.get("code") or {}).get("commit")) for r in runs})}
    out["met"] = out["ratio_to_baseline"] is not None and out["ratio_to_baseline"] >= 0.9
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    for name, v in arms.items():
        print(f"{name}: {v['mean']:.1f} ({100 * v['fraction_of_dataset_mean']:.0f} % of the dataset mean), "
              f"failed {100 * v['failed']:.0f} %, seeds {v['seeds']}")
    d = out["paired"]
    print(f"ratio {out['ratio_to_baseline']:.2f} (target 0.9: {'met' if out['met'] else 'not met'}); paired "
          f"difference {d['mean']:.1f} (95 % CI {d['ci_low']:.1f} … {d['ci_high']:.1f}, n = {d['n']})")
    return out


if __name__ == "__main__":
    main()
