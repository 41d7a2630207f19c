"""Markdown of the MaMuJoCo comparison from a :func:`~torchrl_coda.train.mamujoco.summary.summarise` result.

:func:`markdown_table` gives the returns, :func:`realism_table` each arm's synthetic-pool realism and
generation cost beside its return, :func:`paired_table` the paired differences with their 95 % t
intervals, :func:`failure_split_table` each split into failed episodes and the episodes that ran, and
:func:`results_page` the tables as one page, with the commands that made it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from torchrl_coda.train.mamujoco.config import is_adaptive
from torchrl_coda.train.mamujoco.paper import PAPER_ARMS, PAPER_TABLE, direction, paper_difference
from torchrl_coda.train.mamujoco.summary import ARM_ORDER, FAILED_FRACTION, PAIRS, arm_label, arms_present, datasets_of, pair_of
from torchrl_coda.train.mamujoco.targets import percent as _pct
from torchrl_coda.train.mamujoco.targets import fixed_lambdas, targets, targets_table

__all__ = ["markdown_table", "realism_table", "paired_table", "failure_split_table", "critic_table", "paper_table", "results_page",
           "results_section", "marker", "replace_marked"]


def _fmt(m, se):
    if m is None or (isinstance(m, float) and math.isnan(m)):
        return "–"
    return f"{m:.1f}" if (se is None or math.isnan(se)) else f"{m:.1f} ± {se:.1f}"


def markdown_table(summary: dict, order: Sequence[str] = ARM_ORDER, fractions: bool = False) -> str:
    """Rows: (scenario/)datasets; columns: the dataset's mean return and each arm's return (mean ± s.e.,
    n seeds, and the share of its final evaluation episodes that failed, below 10 % of the dataset mean).

    ``fractions=True`` adds each mean as a percentage of the dataset mean. Arms not in ``order``
    follow it, sorted.
    """
    summary = {k: summary[k] for k in datasets_of(summary)}
    present = arms_present(summary, order)
    head = ["dataset", "dataset mean"] + [arm_label(m) for m in present]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ds, e in summary.items():
        cells = [ds, _fmt(e["dataset_mean_return"], None)]
        for m in present:
            g = e["methods"].get(m)
            pct = (f", {100 * g['fraction_of_dataset_mean']:.0f} %" if fractions and g is not None
                   and g["fraction_of_dataset_mean"] is not None else "")
            failed = None if g is None else g["diagnostics"].get("failed_episode_fraction")
            fail = "" if failed is None else f", {100 * failed:.0f} % failed"
            cells.append("–" if g is None else f"{_fmt(g['mean'], g['se'])} (n={len(g['final_returns'])}{pct}{fail})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _num(x, fmt="{:.3f}"):
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def _scales(g: dict) -> str:
    chosen = g["diagnostics"].get("chosen_guidance_scales") or []
    if not chosen:
        return "–"
    asked = g["diagnostics"].get("guidance_scales") or []
    values = sorted(float(v) for v in chosen)
    if not any(is_adaptive(v) for v in asked) and len(set(values)) == 1:
        return f"{values[0]:g}"
    text = f"{values[0]:g}–{values[-1]:g} (median {values[len(values) // 2]:g})"
    binding = g["diagnostics"].get("lambda_binding")
    if binding:  # why the adaptive rounds chose so (summary.binding_reason)
        text += f"; bound by realism {binding['realism']:.0%}, at the grid's edge {binding['grid_edge']:.0%}"
        if binding.get("knee"):  # summaries written before the knee rule have no such share
            text += f", below the maximum by the knee {binding['knee']:.0%}"
    return text


def realism_table(summary: dict, order: Sequence[str] = ARM_ORDER) -> str:
    """One row per (dataset, arm with synthetic data): return, λ used at the refreshes, the pools' realism
    (state and reward error of the one-step re-simulation, observation mismatch; mean over refreshes
    and seeds), the pools' on-policy log-likelihood fresh and stale at the same refreshes with their
    paired difference, and the fraction of training time spent generating."""
    head = ["dataset", "arm", "return (% of dataset)", "λ at refreshes", "pool state error (std)",
            "pool reward error", "pool obs mismatch", "pool logp fresh / stale", "stale − fresh (stale higher)",
            "generation / train"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ds in datasets_of(summary):
        e = summary[ds]
        for m in arms_present({ds: e}, order):
            g = e["methods"][m]
            d = g["diagnostics"]
            if d.get("pool_logp") is None:
                continue
            r = d.get("pool_realism") or {}
            frac = g["fraction_of_dataset_mean"]
            ret = _fmt(g["mean"], g["se"]) + ("" if frac is None else f" ({100 * frac:.0f} %)")
            lines.append("| " + " | ".join([
                ds, g["label"], ret, _scales(g), _num(r.get("state_error")), _num(r.get("reward_error_rel")),
                _num(r.get("observation_mismatch")),
                f"{_num(d.get('fresh_pool_logp'), '{:.3f}')} / {_num(d.get('stale_pool_logp'), '{:.3f}')}",
                _stale_minus_fresh(d),
                _num(g["seconds_mean"].get("generation_fraction_of_train"), "{:.0%}")]) + " |")
    return "\n".join(lines)


def lambda_rules_table(summary: dict) -> str:
    """Per dataset and adaptive arm (``auto``, ``auto-knee``): how often each λ was chosen by each rule of
    :data:`~torchrl_coda.train.mamujoco.lambda_rules.RULES`, replayed on the arm's recorded probes,
    beside the returns of the fixed-λ arms (the evidence a rule is set against)."""
    lines = []
    for ds in datasets_of(summary):
        e = summary[ds]
        fixed = sorted(fixed_lambdas(e["methods"]).items())
        for arm, g in e["methods"].items():
            replay = arm.startswith("maddpg_bc-coda-") and g["diagnostics"].get("lambda_rule_replay")
            if not replay:
                continue
            rounds = len(replay["_recorded"]["chosen"])
            lines += [f"**{ds}**, {arm_label(arm)} ({rounds} adaptive rounds over {len(g['seeds'])} seed(s); "
                      f"return {_fmt(g['mean'], g['se'])})", "",
                      "| rule | λ chosen (rounds) | median |", "|---|---|---:|"]
            for name, r in replay.items():
                if name.startswith("_"):
                    continue
                counts = ", ".join(f"{k}: {v}" for k, v in sorted(r["counts"].items(), key=lambda kv: float(kv[0])))
                lines.append(f"| {name} | {counts} | {r['median']:g} |")
            if fixed:
                lines += ["", "| fixed λ | " + " | ".join(f"{v:g}" for v, _ in fixed) + " |",
                          "|---|" + "---:|" * len(fixed),
                          "| return (seeds) | " + " | ".join(f"{_fmt(f['mean'], f['se'])} ({len(f['seeds'])})"
                                                        for _, f in fixed) + " |"]
            lines.append("")
    return "\n".join(lines).strip() or "No adaptive rounds."


def _stale_minus_fresh(d: dict) -> str:
    if d.get("stale_minus_fresh_logp") is None:
        return "–"
    return f"{d['stale_minus_fresh_logp']:+.4f} ({d['stale_above_fresh_fraction']:.0%})"


def paired_table(summary: dict) -> str:
    """One row per (dataset, pair): the mean paired difference of final returns over matched seeds,
    its 95 % t interval, both as a percentage of the dataset's mean return, and n."""
    head = ["dataset", "difference", "n", "mean ± s.e.", "95 % CI", "mean, % of dataset", "95 % CI, % of dataset"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ds in datasets_of(summary):
        for p in summary[ds].get("paired", []):
            f = p["fraction_of_dataset_mean"]
            ci = "–" if math.isnan(p["ci_low"]) else f"[{p['ci_low']:.1f}, {p['ci_high']:.1f}]"
            ci_pct = "–" if f["ci_low"] is None or math.isnan(f["ci_low"]) else f"[{_pct(f['ci_low'])}, {_pct(f['ci_high'])}]"
            lines.append("| " + " | ".join([ds, p["label"], str(p["n"]), _fmt(p["mean"], p["se"]), ci,
                                            _pct(f["mean"]), ci_pct]) + " |")
    return "\n".join(lines)


def _ci(d: dict, scale: float = 1.0, fmt: str = "{:+.1f}") -> str:
    if d["n"] == 0:
        return "–"
    mean = fmt.format(d["mean"] * scale)
    if math.isnan(d["ci_low"]):
        return mean
    return f"{mean} [{fmt.format(d['ci_low'] * scale)}, {fmt.format(d['ci_high'] * scale)}]"


def failure_split_table(summary: dict) -> str:
    """One row per (dataset, pair): the paired difference split into its two parts
    (:func:`~torchrl_coda.train.mamujoco.summary.failure_split`): the share of final episodes that failed,
    in percentage points, and the mean return of the episodes that ran, each with its 95 % t interval."""
    head = ["dataset", "difference", "n", "failed episodes, points [95 % CI]", "n running",
            "episodes that ran, mean [95 % CI]", "the same, % of dataset"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ds in datasets_of(summary):
        ref = summary[ds].get("dataset_mean_return")
        for p in summary[ds].get("paired", []):
            if "failed_share" not in p:
                continue
            f, r = p["failed_share"], p["running_mean"]
            lines.append("| " + " | ".join([ds, p["label"], str(f["n"]), _ci(f, 100.0), str(r["n"]),
                                            _ci(r), _ci(r, 100.0 / ref) if ref else "–"]) + " |")
    return "\n".join(lines)


def critic_table(summary: dict, order: Sequence[str] = ARM_ORDER) -> str:
    """One row per (dataset, arm with a critic): the critic's on-policy value at the final evaluation's
    first states, ``min_k Q_k(s_0, π(s_0))``, against the discounted return of the same episodes, and the
    error ``Q − G`` (absolute and as a fraction of ``|G|``); means over seeds."""
    head = ["dataset", "arm", "Q(s₀, π(s₀))", "discounted return from s₀", "Q − G", "(Q − G) / ‖G‖"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ds in datasets_of(summary):
        e = summary[ds]
        for m in arms_present({ds: e}, order):
            d = e["methods"][m]["diagnostics"]
            if d.get("on_policy_value_error") is None:
                continue
            lines.append("| " + " | ".join([ds, e["methods"][m]["label"], _num(d["on_policy_q0"], "{:.1f}"),
                                            _num(d["on_policy_mc_return"], "{:.1f}"),
                                            _num(d["on_policy_value_error"], "{:+.1f}"),
                                            _pct(d["on_policy_value_error_rel"])]) + " |")
    return "\n".join(lines)


def paper_table(summary: dict) -> str:
    """The paper's Table 1 in its shape (task × dataset × MADDPG+BC, + diffusion, CODA), ours beside it (the
    arms present) with our adaptive-λ column, then the primary difference (CODA λ 0.6 − unconditional) and + unconditional −
    MADDPG+BC: our paired 95 % interval as a % of the dataset mean, the paper's difference as a % of its
    baseline arm, and the direction (:func:`~torchrl_coda.train.mamujoco.paper.direction`)."""
    present = set(arms_present(summary))
    ours = [m for m in list(PAPER_ARMS) + ["maddpg_bc-coda-auto"] if m in present]
    pairs = [(a, b) for a, b in (PAIRS[0], ("maddpg_bc-diffusion", "maddpg_bc-none")) if {a, b} <= present]
    head = (["task", "dataset"] + [f"ours: {arm_label(m)}" for m in ours] + [f"paper: {v}" for v in PAPER_ARMS.values()]
            + [f"{arm_label(a)} − {arm_label(b)}: ours (95 % CI) / paper → direction" for a, b in pairs])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for group in datasets_of(summary):
        e = summary[group]
        task, ds = group.split("/", 1) if "/" in group else ("2halfcheetah", group)
        cells = [task, ds]
        for m in ours:
            g = e["methods"].get(m)
            cells.append("–" if g is None else f"{_fmt(g['mean'], g['se'])} (n={len(g['final_returns'])})")
        paper = PAPER_TABLE.get(f"{task}/{ds}", {})
        cells += [("–" if m not in paper else f"{paper[m][0]:.1f} ± {paper[m][1]:.1f}") for m in PAPER_ARMS]
        for a, b in pairs:
            p, theirs = pair_of(e, a, b), paper_difference(f"{task}/{ds}", a, b)
            if p is None:
                cells.append("–")
                continue
            f = p["fraction_of_dataset_mean"]
            ci = ("–" if f["ci_low"] is None or math.isnan(f["ci_low"])
                  else f"{_pct(f['mean'])} ({_pct(f['ci_low'])} … {_pct(f['ci_high'])}, n={p['n']})")
            verdict = direction(f["ci_low"], f["ci_high"], theirs) if f["ci_low"] is not None else "–"
            cells.append(f"{ci} / {_pct(theirs)} → {verdict}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


FAILURE_SPLIT_TEXT = ("Each paired difference split in two, over the same matched seeds: the share of each seed's final "
                      f"episodes that failed (below {100 * FAILED_FRACTION:g} % of the dataset mean), a − b in percentage "
                      "points, and the mean return of the episodes that ran (over the seeds where both arms ran at least one).")


def results_page(summary: dict, command: str, figures: Sequence[str] = (), title: str = "MaMuJoCo comparison") -> str:
    """The whole results page: how it was made, the three tables, the figures, the commits and the time.

    Args:
        summary: a :func:`~torchrl_coda.train.mamujoco.summary.summarise` result.
        command: the command that wrote the page (printed on it: the page is never edited by hand).
        figures: paths of the figures, relative to the page.
    """
    datasets = datasets_of(summary)
    commits = sorted({c for ds in datasets for g in summary[ds]["methods"].values() for c in g.get("commits", [])})
    at = {summary[ds]["at_update"] for ds in datasets}
    lines = [f"# {title}", "",
             f"Generated by `{command}` from the runs' `summary.json` files; do not edit by hand.", "",
             "Final return: each seed's mean over its deterministic evaluation episodes at "
             + ("its last evaluation" if at == {None} else f"update {', '.join(str(a) for a in sorted(at, key=str))}")
             + "; mean ± standard error over seeds, n seeds, the percentage of the dataset's mean episode return, "
             "and the share of all those episodes that failed (return below 10 % of the dataset mean).",
             "", "## The paper's table", "",
             "The paper's Table 1 (16 seeds × 10 episodes on OG-MARL's datasets) beside ours (other datasets of "
             "the same tasks: compare directions, not levels). The last two columns are the primary comparison, "
             "named in advance, and synthetic data's non-inferiority.", "",
             paper_table(summary), "",
             "## Targets", "",
             "Named before the grid ran (`torchrl_coda/train/mamujoco/targets.py`): met, not met, or not shown "
             "(arms missing, fewer than 2 matched seeds, or an interval too wide to decide).", "",
             targets_table(targets(summary)), "",
             "## Returns", "", markdown_table(summary, fractions=True), "",
             "## Paired differences over matched seeds", "",
             "Each seed's difference of final returns between two arms (same seed: same initialisation and "
             "real batches); 95 % interval of Student's t with n − 1 degrees of freedom.", "",
             paired_table(summary), "",
             "### Failed episodes and the episodes that ran", "",
             FAILURE_SPLIT_TEXT, "", failure_split_table(summary), "",
             "## Synthetic pools: realism and on-policy likelihood", "",
             "Mean over every refresh of every seed. State and reward error: one-step MuJoCo re-simulation of "
             "the pool's windows, in units of the data's per-dimension std and of the reward std "
             "(`torchrl_coda.realism`). Log-likelihood: nats per action entry under the current policy, of "
             "the pool just made (fresh) and of the previous pool at the same moment (stale), over the refreshes "
             "that have both (the first, at update 0, has no previous pool); stale − fresh is their paired "
             "difference, with the fraction of refreshes where the stale pool scores higher.", "",
             realism_table(summary), "",
             "## The critic on the policy's own states", "",
             "At the final evaluation: the critic's value of each episode's first state and action, "
             "min over the twin critics, against the episode's discounted return (γ of the learner); mean over "
             "episodes, then seeds. CODA's argument predicts a smaller error when the critic trains on "
             "on-policy data.", "",
             critic_table(summary), ""]
    if figures:
        lines += ["## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in figures] + [""]
    lines += ["## Time", "", "| dataset | runs | run time, all runs (h) | wall span (h) |", "|---|---|---|---|"]
    for ds in datasets:
        t = summary[ds].get("time") or {}
        lines.append(f"| {ds} | {t.get('runs', '–')} | {_num(t.get('run_hours'), '{:.2f}')} | "
                     f"{_num(t.get('wall_hours'), '{:.2f}')} |")
    lines += ["", "Code: " + (", ".join(f"`{c[:12]}`" for c in commits) if commits else "not recorded"), ""]
    return "\n".join(lines)


def results_section(summary: dict, command: str, figures: Sequence[str] = ()) -> str:
    """The comparison's part of ``docs/results.md``: the paper's table, the targets, the paired differences
    and the λ response.

    Args:
        summary: a :func:`~torchrl_coda.train.mamujoco.summary.summarise` result.
        command: the command that wrote it.
        figures: the λ-response figure (or others), relative to the page.
    """
    lines = [f"Written by `{command}`; do not edit by hand.", "",
             "The paper's Table 1 beside ours (other datasets of the same tasks: compare directions, not levels):",
             "", paper_table(summary), "", "The targets:", "", targets_table(targets(summary)), "",
             "The paired differences over matched seeds (95 % t intervals, n − 1 degrees of freedom):", "",
             paired_table(summary) if _has_pairs(summary) else "None yet: no vault has two arms of a pair.", ""]
    if _has_pairs(summary):
        lines += [FAILURE_SPLIT_TEXT, "", failure_split_table(summary), ""]
    lines += [f"![{Path(f).stem}]({f})" for f in figures]
    return "\n".join(lines).rstrip() + "\n"


def _has_pairs(summary: dict) -> bool:
    return any(summary[ds].get("paired") for ds in datasets_of(summary))


def marker(name: str) -> tuple[str, str]:
    """The begin and end comments that bound a generated part of a Markdown page."""
    return f"<!-- {name}: begin (generated) -->", f"<!-- {name}: end -->"


def replace_marked(text: str, name: str, body: str) -> str:
    """``text`` with what lies between :func:`marker` ``name``'s comments replaced by ``body`` (indented as
    the begin comment is, so that a part inside a list item stays in it).

    Raises:
        ValueError: the page lacks the pair (naming both comments, to paste where the part belongs).
    """
    begin, end = marker(name)
    if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
        raise ValueError(f"the page needs one {begin!r} followed by one {end!r} around its generated {name!r} part")
    before, rest = text.split(begin, 1)
    after = rest.split(end, 1)[1]
    indent = before[before.rfind("\n") + 1:]  # inside a list item: the part keeps the item's indentation
    indent = indent if indent.isspace() else ""
    lines = [indent + line if line else line for line in body.rstrip("\n").split("\n")]
    return before + begin + "\n" + "\n".join(lines) + "\n" + indent + end + after
