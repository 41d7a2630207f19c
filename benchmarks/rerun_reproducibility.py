"""Does a grid run, re-run at the same commit on another machine, give the same numbers?

    git show cb78539:results/grid/summary.json > /tmp/previous.json
    python benchmarks/rerun_reproducibility.py --previous /tmp/previous.json --out-dir runs/grid \
        --out benchmarks/results/grid_rerun.json

``--previous`` is a ``summary.json`` that ``examples/mamujoco_summary.py`` wrote from earlier runs (its
``runs`` rows: each run's path, commit and every final evaluation episode's return). Every finished run
under ``--out-dir`` at the same ``<scenario>/<dataset>/<arm>/seed<k>`` is compared with its row: the
commit, whether the final returns are identical episode by episode, the largest absolute difference
of an episode's return, and the difference of the means. Runs on a CPU with one thread are meant to
be deterministic (seeded data order, networks, environments and evaluation episodes); a rerun that
differs says the grid's runs are tied to the machine that ran them (another CPU's floating point, or
a refitted diffusion model that did not reproduce the earlier one). Writes JSON (with this machine's CPU model and
SIMD extensions), prints a table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from realism_ablation import _cpu_name  # noqa: E402  (the other benchmarks' helpers)
from torchrl_coda.checkpoint import atomic_write_json  # noqa: E402
from torchrl_coda.cli import ArgumentParser, user_errors  # noqa: E402
from torchrl_coda.train.mamujoco.summary import collect_runs  # noqa: E402


def machine() -> dict:
    """The CPU the reruns ran on (its model name and its SIMD extensions), for the record."""
    simd = []
    try:
        flags = next((line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")), "")
        simd = sorted(f for f in flags.partition(":")[2].split() if f.startswith(("avx", "amx", "fma")))
    except OSError:
        pass
    return {"model_name": _cpu_name(), "simd": simd}


def run_key(path: str) -> str:
    """``<scenario>/<dataset>/<arm>/seed<k>``: the last four parts of a run folder's path."""
    return "/".join(Path(path).parts[-4:])


def compare(previous_rows: list[dict], runs: list[dict]) -> list[dict]:
    """One entry per run present in both, in key order."""
    before = {run_key(r["path"]): r for r in previous_rows}
    out = []
    for run in sorted(runs, key=lambda r: run_key(r["path"])):
        key = run_key(run["path"])
        if key not in before:
            continue
        old, new = before[key]["final_returns"], run["final_returns"]
        same_length = len(old) == len(new)
        out.append({
            "run": key,
            "commit_previous": (before[key].get("code") or {}).get("commit"),
            "commit_now": (run.get("code") or {}).get("commit"),
            "episodes": [len(old), len(new)],
            "identical": old == new,
            "max_abs_episode_difference": max(abs(a - b) for a, b in zip(old, new)) if same_length else None,
            "mean_previous": sum(old) / len(old),
            "mean_now": sum(new) / len(new),
            "mean_difference": sum(new) / len(new) - sum(old) / len(old),
        })
    return out


def main(argv=None) -> dict:
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--previous", required=True, help="an earlier summary.json of the summary command (required)")
    p.add_argument("--out-dir", default="runs/grid", help="the run root of the reruns (default: %(default)s)")
    p.add_argument("--out", default="benchmarks/results/grid_rerun.json", help="the JSON (default: %(default)s)")
    args = p.parse_args(argv)
    try:
        previous = json.loads(Path(args.previous).read_text())["runs"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as err:
        p.error(f"--previous {args.previous}: not a summary.json of examples/mamujoco_summary.py ({err})")
    rows = compare(previous, collect_runs(args.out_dir))
    if not rows:
        p.error(f"no finished run under {args.out_dir!r} is in {args.previous}")
    result = {"previous": args.previous, "out_dir": args.out_dir, "machine": machine(), "runs": rows,
              "identical": sum(r["identical"] for r in rows), "compared": len(rows)}
    atomic_write_json(args.out, result)
    print("| run | identical | max |Δ| of an episode | mean then | mean now |")
    print("|---|---|---:|---:|---:|")
    for r in rows:
        d = r["max_abs_episode_difference"]
        print(f"| {r['run']} | {r['identical']} | {'-' if d is None else f'{d:.3g}'} | {r['mean_previous']:.1f} | "
              f"{r['mean_now']:.1f} |")
    print(f"{result['identical']} of {result['compared']} reruns identical -> {args.out}")
    return result


if __name__ == "__main__":
    with user_errors():
        main(sys.argv[1:])
