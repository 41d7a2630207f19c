"""Summary of the MaMuJoCo comparison: a Markdown table, a bar chart, learning curves and one JSON.

    python examples/mamujoco_summary.py --out-dir runs/mamujoco --results results/mamujoco --at 10000
    python examples/mamujoco_summary.py --runs maddpg_bc-none bc-none --at 20000 --results results/mamujoco_learner

Reads every finished run under ``--out-dir`` (``--runs``: only these ``<learner>-<method>`` groups)
and writes to ``--results``: ``table.md`` (evaluation return at update ``--at``, default each run's
last, mean ± s.e. over seeds, beside each dataset's mean return), ``bars.png`` (returns as a fraction
of the dataset mean), ``curves.png`` (evaluation return against updates), ``critic.png`` (mean Q on
dataset and policy actions against updates, beside the dataset's Monte-Carlo return-to-go) and
``summary.json`` (all of it, per seed and per episode, with the CODA and learner diagnostics).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from torchrl_coda.train.summary import collect_runs, markdown_table, plot_bars, plot_critic, plot_curves, summarise


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out-dir", default="runs/mamujoco", help="the sweep's run root")
    p.add_argument("--results", default="results/mamujoco", help="where the table, plots and JSON go")
    p.add_argument("--at", type=int, default=None, help="read every run at its evaluation of this update")
    p.add_argument("--runs", nargs="+", default=None, metavar="LEARNER-METHOD",
                   help="only these groups, e.g. maddpg_bc-none bc-none")
    args = p.parse_args(argv)
    runs = collect_runs(args.out_dir)
    if args.runs:
        runs = [r for r in runs if f"{r['learner']}-{r['method']}" in args.runs]
    if not runs:
        p.error(f"no finished runs under {args.out_dir!r}" + (f" in groups {args.runs}" if args.runs else ""))
    summary = summarise(runs, at=args.at)
    out = Path(args.results)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(summary, fractions=True)
    (out / "table.md").write_text(table + "\n")
    plot_bars(summary, out / "bars.png")
    plot_curves(summary, out / "curves.png")
    plot_critic(summary, out / "critic.png")
    runs_brief = [{k: r[k] for k in ("dataset", "learner", "method", "seed", "final_return", "final_returns", "path")}
                  for r in runs]
    (out / "summary.json").write_text(json.dumps({"groups": summary, "runs": runs_brief}, indent=1))
    print(table)
    if "_left_out" in summary:
        print(f"left out (no evaluation at update {args.at}): {summary['_left_out']}")
    return summary


if __name__ == "__main__":
    main()
