"""Summary of the MaMuJoCo comparison: Markdown tables, a results page, plots and one JSON.

    python examples/mamujoco_summary.py --out-dir runs/mamujoco --results results/mamujoco --page docs/comparison.md
    python examples/mamujoco_summary.py --runs maddpg_bc-none bc-none --at 20000 --results results/mamujoco_learner
    python examples/mamujoco_summary.py ... --results-section docs/results.md --headline README.md

Reads every finished run under ``--out-dir`` (``--runs``: only these arms, ``--datasets``: only these
datasets) and writes to ``--results``: ``table.md`` (evaluation return at update ``--at``, default
each run's last, mean ± s.e. over seeds, beside each dataset's mean return), ``paired.md`` (paired
differences over matched seeds with 95 % t intervals), ``failure_split.md`` (each paired difference
split into the share of failed episodes and the mean of the episodes that ran), ``realism.md`` (each synthetic arm's pool
realism, λ and generation cost), ``critic.md`` (the critic's on-policy value error at the final
evaluation's first states), ``lambda_rules.md`` (the λ that other rules would have chosen in the adaptive
rounds, replayed on their recorded probes, beside the fixed-λ arms' returns), ``paper.md`` (the paper's Table 1 beside ours, with the directions), ``targets.md`` (the comparison's
targets, each measured: met, not met or not shown),
``lambda.png`` (return, pool likelihood and realism against a fixed λ, where two or more ran), ``bars.png`` (returns as a fraction of the dataset mean),
``curves.png`` (evaluation return against updates), ``critic.png`` (mean Q on dataset and policy
actions against updates, beside the dataset's Monte-Carlo return-to-go) and ``summary.json`` (all of
it, per seed and per episode, with the CODA and learner diagnostics). ``--page`` also writes the
three tables and the figures as one Markdown page (never edited by hand); ``--results-section
docs/results.md`` rewrites the paper's table, the targets, the paired CIs and the λ response between that page's
``mamujoco-summary`` markers, and ``--headline README.md`` the primary comparison's verdict between its
``mamujoco-headline`` markers.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path

from torchrl_coda.checkpoint import atomic_write_json
from torchrl_coda.cli import ArgumentParser, user_errors
from torchrl_coda.train.mamujoco.summary import arm_of, collect_runs, summarise
from torchrl_coda.train.mamujoco.summary_plots import plot_bars, plot_critic, plot_curves, plot_lambda_response
from torchrl_coda.train.mamujoco.summary_tables import (critic_table, failure_split_table, lambda_rules_table,
                                                         markdown_table, paired_table, paper_table, realism_table,
                                                         replace_marked, results_page, results_section)
from torchrl_coda.train.mamujoco.targets import headline, targets, targets_table

FIGURES = ("bars.png", "curves.png", "critic.png")


def main(argv=None) -> dict:
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out-dir", default="runs/mamujoco", help="the sweep's run root (default: %(default)s)")
    p.add_argument("--results", default="results/mamujoco",
                   help="where the tables, plots and JSON go (default: %(default)s)")
    p.add_argument("--page", default=None, help="also write the results page here, e.g. docs/comparison.md "
                   "(default: no page)")
    p.add_argument("--results-section", default=None, metavar="PAGE",
                   help="also rewrite the paper's table, the targets, the paired CIs and the λ response between PAGE's "
                        "'mamujoco-summary' markers, e.g. docs/results.md (default: none)")
    p.add_argument("--headline", default=None, metavar="PAGE",
                   help="also rewrite the primary comparison's one-line verdict between PAGE's 'mamujoco-headline' "
                        "markers, e.g. README.md (default: none)")
    p.add_argument("--at", type=int, default=None,
                   help="read every run at its evaluation of this update (default: each run's last)")
    p.add_argument("--runs", nargs="+", default=None, metavar="ARM",
                   help="only these arms, e.g. maddpg_bc-none maddpg_bc-coda-auto (default: all)")
    p.add_argument("--datasets", nargs="+", default=None, help="only these datasets (default: all)")
    args = p.parse_args(argv)
    for flag, page, name in (("--results-section", args.results_section, "mamujoco-summary"),
                             ("--headline", args.headline, "mamujoco-headline")):
        if page is not None:  # checked before any work: the page must exist and hold its markers
            if not Path(page).is_file():
                p.error(f"{flag} {page}: no such file")
            try:
                replace_marked(Path(page).read_text(), name, "")
            except ValueError as err:
                p.error(f"{flag} {page}: {err}")
    runs = collect_runs(args.out_dir)
    if args.runs:
        runs = [r for r in runs if arm_of(r) in args.runs]
    if args.datasets:
        runs = [r for r in runs if r["dataset"] in args.datasets]
    if not runs:
        p.error(f"no finished runs under {args.out_dir!r}" + (f" in arms {args.runs}" if args.runs else "")
                + (f" on datasets {args.datasets}" if args.datasets else ""))
    summary = summarise(runs, at=args.at)
    out = Path(args.results)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(summary, fractions=True)
    (out / "table.md").write_text(table + "\n")
    (out / "paired.md").write_text(paired_table(summary) + "\n")
    (out / "failure_split.md").write_text(failure_split_table(summary) + "\n")
    (out / "realism.md").write_text(realism_table(summary) + "\n")
    (out / "lambda_rules.md").write_text(lambda_rules_table(summary) + "\n")
    (out / "critic.md").write_text(critic_table(summary) + "\n")
    (out / "paper.md").write_text(paper_table(summary) + "\n")
    judged = targets(summary)
    (out / "targets.md").write_text(targets_table(judged) + "\n")
    plot_bars(summary, out / "bars.png")
    plot_curves(summary, out / "curves.png")
    plot_critic(summary, out / "critic.png")
    figures = list(FIGURES) + (["lambda.png"] if plot_lambda_response(summary, out / "lambda.png") else [])
    keys = ("dataset", "arm", "learner", "method", "seed", "final_return", "final_returns", "path", "code")
    runs_brief = [{**{k: r.get(k) for k in keys}, "arm": arm_of(r)} for r in runs]
    atomic_write_json(out / "summary.json", {"groups": summary, "runs": runs_brief, "targets": judged})
    command = ("python examples/mamujoco_summary.py " + shlex.join(argv if argv is not None else sys.argv[1:])).strip()
    if args.page:
        page = Path(args.page)
        page.parent.mkdir(parents=True, exist_ok=True)
        page.write_text(results_page(summary, command, [os.path.relpath(out / f, page.parent) for f in figures]))
    if args.results_section:  # the comparison's part of a hand-written page, between its markers
        page = Path(args.results_section)
        lam = [os.path.relpath(out / "lambda.png", page.parent)] if "lambda.png" in figures else []
        page.write_text(replace_marked(page.read_text(), "mamujoco-summary", results_section(summary, command, lam)))
    if args.headline:  # the README's Results bullet
        page = Path(args.headline)
        page.write_text(replace_marked(page.read_text(), "mamujoco-headline", headline(summary)))
    print(table)
    if "_left_out" in summary:
        print(f"left out (no evaluation at update {args.at}): {summary['_left_out']}")
    return summary


if __name__ == "__main__":
    with user_errors():  # e.g. a run's vault gone or truncated (its returns are read): one line
        main()
