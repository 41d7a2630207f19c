"""The comparison's power before the grid: the interval half-width that S seeds x n episodes will give.

    python benchmarks/power_check.py --summary results/mamujoco/summary.json --out benchmarks/results/power_check.json

Reads today's runs (``examples/mamujoco_summary.py``'s ``summary.json``: every seed's final evaluation
episodes, per arm and vault) and splits the variance of a paired difference of two arms into a seed
part and an episode part. On seed s, arm A's final score is the mean of n episodes,
``y_As = mu_A + b_As + e_As`` with ``Var(e_As) = sigma_wA^2 / n``, so the paired difference
``d_s = y_As - y_Bs`` has

    Var(d_s) = sigma_bd^2 + (sigma_wA^2 + sigma_wB^2) / n

``sigma_w^2`` is each arm's within-seed variance of its episode returns (pooled over seeds), and
``sigma_bd^2`` what is left of the observed ``Var(d_s)`` at today's n (floored at 0). The 95 %
seed-level t interval of the mean difference over S seeds then has half-width
``t_{0.975, S-1} * sqrt((sigma_bd^2 + (sigma_wA^2 + sigma_wB^2) / n) / S)``, reported as a fraction
of the dataset's mean return beside the effect the paper sees. Episodes within one seed are not
independent draws of the arm's mean (the seed's own luck, ``b_As``, is shared), which is why more
episodes cannot shrink the interval below the seed part.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl_coda.train.mamujoco.paired import t_quantile  # noqa: E402
from torchrl_coda.train.mamujoco.paper import paper_difference  # noqa: E402

#: (a, b) pairs of the issue's targets: the primary one first
PAIRS = (("maddpg_bc-coda-0.6", "maddpg_bc-diffusion"), ("maddpg_bc-diffusion", "maddpg_bc-none"),
         ("maddpg_bc-coda-auto", "maddpg_bc-coda-0.6"), ("maddpg_bc-coda-auto", "maddpg_bc-none"))
#: (seeds, episodes) designs of the grid's plan
DESIGNS = ((5, 10), (5, 100), (10, 100), (16, 100), (16, 10), (32, 100))


def _var(xs):
    m = sum(xs) / len(xs)
    return sum((x - m) ** 2 for x in xs) / (len(xs) - 1)


def within_seed_variance(episode_returns: list[list[float]]) -> float:
    """Pooled within-seed variance of the episode returns (each seed's ddof-1 variance, averaged)."""
    vs = [_var(r) for r in episode_returns if len(r) > 1]
    return sum(vs) / len(vs)


def pair_components(a: dict, b: dict) -> dict:
    """Seed and episode variance components of ``a − b`` over the seeds both ran (summary ``methods`` entries)."""
    sa, sb = dict(zip(a["seeds"], a["episode_returns"])), dict(zip(b["seeds"], b["episode_returns"]))
    seeds = sorted(set(sa) & set(sb))
    n0 = sorted({len(sa[s]) for s in seeds} | {len(sb[s]) for s in seeds})
    if len(n0) != 1:
        raise ValueError(f"seeds of unequal episode counts {n0}: the split needs one n")
    n0 = n0[0]
    d = [sum(sa[s]) / n0 - sum(sb[s]) / n0 for s in seeds]
    wa, wb = within_seed_variance([sa[s] for s in seeds]), within_seed_variance([sb[s] for s in seeds])
    v0 = _var(d)
    return {"seeds": seeds, "episodes": n0, "differences": d, "mean": sum(d) / len(d), "var_difference": v0,
            "within_var_a": wa, "within_var_b": wb, "seed_var": max(0.0, v0 - (wa + wb) / n0),
            "seed_var_raw": v0 - (wa + wb) / n0}


def half_width(c: dict, seeds: int, episodes: int) -> float:
    """The 95 % t half-width of the mean difference over ``seeds`` seeds of ``episodes`` episodes each."""
    v = c["seed_var"] + (c["within_var_a"] + c["within_var_b"]) / episodes
    return t_quantile(0.975, seeds - 1) * math.sqrt(v / seeds)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--summary", default="results/mamujoco/summary.json")
    p.add_argument("--out", default="benchmarks/results/power_check.json")
    p.add_argument("--table", default="benchmarks/results/power_check.md")
    args = p.parse_args(argv)
    groups = json.loads(Path(args.summary).read_text())["groups"]
    rows = []
    for group, e in groups.items():
        if group.startswith("_"):
            continue
        ref = e["dataset_mean_return"]
        for a, b in PAIRS:
            if a not in e["methods"] or b not in e["methods"]:
                continue
            c = pair_components(e["methods"][a], e["methods"][b])
            designs = {f"{s}x{n}": half_width(c, s, n) / ref for s, n in DESIGNS}
            rows.append({"group": group, "a": a, "b": b, "dataset_mean": ref, **c,
                         "mean_fraction": c["mean"] / ref,
                         "seed_sd_fraction": math.sqrt(c["seed_var"]) / ref,
                         "episode_sd_fraction": math.sqrt((c["within_var_a"] + c["within_var_b"]) / 2) / ref,
                         "half_width_fraction": designs,
                         "paper_difference_fraction": paper_difference(group if "/" in group else f"2halfcheetah/{group}", a, b)})
    out = {"summary": args.summary, "designs": [list(d) for d in DESIGNS], "rows": rows,
           "model": "Var(d_s) = seed_var + (within_var_a + within_var_b) / n; half-width t_{0.975,S-1} sqrt(Var/S)"}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    head = ["vault", "difference", "today (n seeds × episodes)", "mean, % of dataset", "seed sd, %", "episode sd, %"] + \
           [f"±, {s} × {n}" for s, n in DESIGNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join([r["group"], f"{r['a']} − {r['b']}", f"{len(r['seeds'])} × {r['episodes']}",
                                        f"{100 * r['mean_fraction']:+.1f}", f"{100 * r['seed_sd_fraction']:.1f}",
                                        f"{100 * r['episode_sd_fraction']:.1f}"]
                                       + [f"{100 * r['half_width_fraction'][f'{s}x{n}']:.1f} %" for s, n in DESIGNS]) + " |")
    Path(args.table).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return out


if __name__ == "__main__":
    main()
