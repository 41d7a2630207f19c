"""Summary of the MaMuJoCo comparison: a Markdown table, a bar chart, learning curves and one JSON.

    python examples/mamujoco_summary.py --out-dir runs/mamujoco --results results/mamujoco

Reads every finished run under ``--out-dir`` and writes to ``--results``: ``table.md`` (final
evaluation return, mean ± s.e. over seeds, beside each dataset's mean return), ``bars.png``
(returns as a fraction of the dataset mean), ``curves.png`` (evaluation return against updates) and
``summary.json`` (all of it, per seed, with the CODA diagnostics).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from torchrl_coda.train.summary import collect_runs, markdown_table, plot_bars, plot_curves, summarise


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out-dir", default="runs/mamujoco", help="the sweep's run root")
    p.add_argument("--results", default="results/mamujoco", help="where the table, plots and JSON go")
    args = p.parse_args(argv)
    runs = collect_runs(args.out_dir)
    if not runs:
        p.error(f"no finished runs under {args.out_dir!r}")
    summary = summarise(runs)
    out = Path(args.results)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(summary)
    (out / "table.md").write_text(table + "\n")
    plot_bars(summary, out / "bars.png")
    plot_curves(summary, out / "curves.png")
    runs_brief = [{k: r[k] for k in ("dataset", "learner", "method", "seed", "final_return", "final_returns", "path")}
                  for r in runs]
    (out / "summary.json").write_text(json.dumps({"groups": summary, "runs": runs_brief}, indent=1))
    print(table)
    return summary


if __name__ == "__main__":
    main()
