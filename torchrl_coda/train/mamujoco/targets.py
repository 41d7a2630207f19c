"""The comparison's targets, named before the grid runs, each measured and judged from a summary.

Every target reads :func:`~torchrl_coda.train.mamujoco.summary.summarise`'s groups and gives a verdict:

* ``"met"`` / ``"not met"``: the measurement decides it;
* ``"not shown"``: the arms are missing, there are fewer than 2 matched seeds, or the 95 % interval is
  too wide to decide (non-inferiority: it straddles the margin).

The targets (docs/results.md, "The next comparison"):

1. **primary**: CODA λ = 0.6 − unconditional diffusion on 2HalfCheetah Replay. Resolved (met) when its
   95 % seed-level t interval excludes 0, on either side; the side is read against the paper's.
2. **non-inferiority of synthetic data**: on every vault, the lower bound of + unconditional − MADDPG+BC
   is at least ``NON_INFERIORITY_MARGIN`` (−5 %) of the dataset's mean return.
3. **the adaptive λ**: its mean is at least CODA λ = 0.6's on every vault, and on Medium within
   ``NEAR_BEST`` (2 %) of the dataset mean of the best fixed λ's mean; both over matched seeds (the mean
   of the paired differences), like the other targets.
4. **4Ant go/no-go**: MADDPG+BC on 4Ant Replay averages above ``FOUR_ANT_STANDING_RETURN`` (what the
   untrained actors earn by standing still).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from torchrl_coda.train.mamujoco.config import is_adaptive
from torchrl_coda.train.mamujoco.paired import t_quantile
from torchrl_coda.train.mamujoco.paper import direction, paper_difference
from torchrl_coda.train.mamujoco.summary import PAIRS, arm_label, datasets_of, pair_of, paired_differences

__all__ = ["PRIMARY", "NON_INFERIORITY_MARGIN", "NEAR_BEST", "FOUR_ANT_STANDING_RETURN", "targets",
           "targets_table", "headline", "percent", "fixed_lambdas", "fixed_lambda_arms", "ADAPTIVE_ARMS"]

PRIMARY = ("2halfcheetah/Replay", *PAIRS[0])  # the group and the pair (a − b) named in advance
NON_INFERIORITY_MARGIN = -0.05  # of the dataset's mean return
NEAR_BEST = 0.02  # of the dataset's mean return
FOUR_ANT_STANDING_RETURN = 974.0  # 4Ant Replay: the untrained actors standing still (docs/four-ant.md)

NONE, DIFFUSION, AUTO, PAPER_LAMBDA = "maddpg_bc-none", "maddpg_bc-diffusion", "maddpg_bc-coda-auto", "maddpg_bc-coda-0.6"
#: the adaptive arms judged by the adaptive-λ targets: the rule in force (``"auto"``) and the knee
ADAPTIVE_ARMS = (AUTO, "maddpg_bc-coda-auto-knee")


def percent(x: float | None) -> str:
    """``+1.2 %`` for 0.012 (``–`` for ``None`` or nan)."""
    return "–" if x is None or math.isnan(x) else f"{100 * x:+.1f} %"


def _interval(p: dict) -> tuple[float | None, float | None, float | None]:
    f = p["fraction_of_dataset_mean"]
    low, high = f["ci_low"], f["ci_high"]
    if low is None or math.isnan(low):
        return f["mean"], None, None
    return f["mean"], low, high


def _measured(p: dict) -> str:
    mean, low, high = _interval(p)
    ci = "" if low is None else f" (95 % CI {percent(low)} … {percent(high)})"
    return f"{percent(mean)}{ci}, n = {p['n']} seeds"


def _primary(summary: dict) -> dict:
    group, a, b = PRIMARY
    row = {"target": "primary: " + f"{arm_label(a)} − {arm_label(b)}", "group": group}
    p = pair_of(summary.get(group, {}), a, b)
    if p is None:
        return {**row, "measured": "not run", "verdict": "not shown", "detail": ""}
    _, low, high = _interval(p)
    if low is None:
        return {**row, "measured": _measured(p), "verdict": "not shown", "detail": "fewer than 2 matched seeds"}
    side = direction(low, high, paper_difference(group, a, b))
    resolved = low > 0 or high < 0
    return {**row, "measured": _measured(p), "verdict": "met" if resolved else "not met",
            "detail": f"direction: {side}"}


def _non_inferiority(summary: dict) -> list[dict]:
    rows = []
    for group in datasets_of(summary):
        p = pair_of(summary[group], DIFFUSION, NONE)
        if p is None:
            continue
        _, low, high = _interval(p)
        row = {"target": f"non-inferiority: {arm_label(DIFFUSION)} − {arm_label(NONE)} ≥ {percent(NON_INFERIORITY_MARGIN)}",
               "group": group, "measured": _measured(p)}
        if low is None:
            rows.append({**row, "verdict": "not shown", "detail": "fewer than 2 matched seeds"})
        elif low >= NON_INFERIORITY_MARGIN:
            rows.append({**row, "verdict": "met", "detail": "lower bound above the margin"})
        elif high < NON_INFERIORITY_MARGIN:
            rows.append({**row, "verdict": "not met", "detail": "the whole interval below the margin"})
        else:
            rows.append({**row, "verdict": "not shown", "detail": "the interval straddles the margin"})
    return rows


def fixed_lambda_arms(methods: dict) -> dict[float, str]:
    """The MADDPG+BC CODA arms of fixed λ among a group's ``methods``: ``{λ: arm name}``."""
    out = {}
    for arm in methods:
        learner, method, *scale = arm.split("-", 2)
        if learner == "maddpg_bc" and method == "coda" and scale and not is_adaptive(scale[0]):
            out[float(scale[0])] = arm
    return out


def fixed_lambdas(methods: dict) -> dict[float, dict]:
    """:func:`fixed_lambda_arms` with each arm's entry: ``{λ: arm entry}``."""
    return {lam: methods[arm] for lam, arm in fixed_lambda_arms(methods).items()}


def _matched(methods: dict, a: str, b: str, ref: float | None) -> dict | None:
    """``a − b`` over the seeds both arms ran (:func:`paired_differences`), or ``None`` with fewer than 2."""
    p = paired_differences(methods, ref, pairs=[(a, b)])
    return p[0] if p and p[0]["n"] >= 2 else None


def _adaptive(summary: dict) -> list[dict]:
    """Each adaptive arm against CODA λ = 0.6, and on Medium against the best fixed λ: judged on the mean
    of the paired differences over the seeds both arms ran, as every target is, not on the arms' means
    over seed sets that may differ."""
    rows = []
    for group in datasets_of(summary):
        e = summary[group]
        methods, ref = e["methods"], e.get("dataset_mean_return")
        for arm in ADAPTIVE_ARMS:  # each rule's arm that ran (the grid runs the frozen one)
            if arm not in methods:
                continue
            name = arm_label(arm).removeprefix("+ CODA ")
            if PAPER_LAMBDA in methods:
                row = {"target": f"adaptive {name}: mean ≥ {arm_label(PAPER_LAMBDA)}'s", "group": group}
                p = _matched(methods, arm, PAPER_LAMBDA, ref)
                if p is None:
                    rows.append({**row, "measured": "–", "verdict": "not shown", "detail": "fewer than 2 matched seeds"})
                else:
                    rows.append({**row, "measured": _measured(p) if ref else f"{p['mean']:+.1f}, n = {p['n']} seeds",
                                 "verdict": "met" if p["mean"] >= 0 else "not met",
                                 "detail": f"over matched seeds; arm means {methods[arm]['mean']:.1f} "
                                           f"({len(methods[arm]['final_returns'])} seeds) and "
                                           f"{methods[PAPER_LAMBDA]['mean']:.1f} "
                                           f"({len(methods[PAPER_LAMBDA]['final_returns'])})"})
            fixed = fixed_lambda_arms(methods)
            if e.get("dataset") == "Medium" and fixed and ref:
                best = max(fixed, key=lambda lam: methods[fixed[lam]]["mean"])
                row = {"target": f"adaptive {name}: within {100 * NEAR_BEST:.0f} % of the best fixed λ", "group": group}
                p = _matched(methods, arm, fixed[best], ref)
                if p is None:
                    rows.append({**row, "measured": f"against λ = {best:g}", "verdict": "not shown",
                                 "detail": "fewer than 2 matched seeds"})
                else:
                    gap = p["fraction_of_dataset_mean"]["mean"]
                    rows.append({**row, "measured": f"{percent(gap)} against λ = {best:g} "
                                                    f"(of {', '.join(f'{x:g}' for x in sorted(fixed))}), n = {p['n']} seeds",
                                 "verdict": "met" if gap >= -NEAR_BEST else "not met",
                                 "detail": "over matched seeds; the best λ by its arm's mean"})
    return rows


def _four_ant(summary: dict) -> dict | None:
    e = summary.get("4ant/Replay")
    if e is None or NONE not in e["methods"]:
        return None
    g = e["methods"][NONE]
    finals = g["final_returns"]
    n = len(finals)
    ci = ""
    if n >= 2 and not math.isnan(g["se"]):
        t = t_quantile(0.975, n - 1)
        ci = f" (95 % CI {g['mean'] - t * g['se']:.1f} … {g['mean'] + t * g['se']:.1f})"
    failed = g["diagnostics"].get("failed_episode_fraction")
    failed_text = "" if failed is None else f"; {100 * failed:.0f} % of episodes failed"
    terminated = g["diagnostics"].get("terminated_episode_fraction")
    if terminated is not None:
        failed_text += (f", {100 * terminated:.0f} % terminated (mean length "
                        f"{g['diagnostics']['mean_episode_length']:.0f} steps)")
    return {"target": f"4Ant go/no-go: {arm_label(NONE)} above {FOUR_ANT_STANDING_RETURN:.0f}", "group": "4ant/Replay",
            "measured": f"{g['mean']:.1f}{ci}, n = {n} seeds{failed_text}",
            "verdict": "not shown" if n < 3 else ("met" if g["mean"] > FOUR_ANT_STANDING_RETURN else "not met"),
            "detail": "needs 3 seeds" if n < 3 else ""}


def targets(summary: dict) -> list[dict]:
    """Every target that the summary's arms allow, in the order above:
    ``{"target", "group", "measured", "verdict", "detail"}``."""
    rows = [_primary(summary), *_non_inferiority(summary), *_adaptive(summary)]
    four_ant = _four_ant(summary)
    return rows + ([four_ant] if four_ant else [])


def targets_table(rows: Sequence[dict]) -> str:
    """:func:`targets` as a Markdown table."""
    lines = ["| target | vault | measured | verdict | note |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['target']} | {r['group']} | {r['measured']} | **{r['verdict']}** | {r['detail'] or '–'} |")
    return "\n".join(lines)


def headline(summary: dict) -> str:
    """One sentence for the README: the primary comparison and its verdict."""
    r = _primary(summary)
    if r["measured"] == "not run":
        return f"The primary comparison ({r['target'][len('primary: '):]} on {r['group']}) has not run yet."
    verdict = {"met": "resolved", "not met": "not resolved", "not shown": "not shown"}[r["verdict"]]
    side = f"; {r['detail']}" if r["detail"] else ""
    return f"{r['target'][len('primary: '):]} on {r['group']}: {r['measured']}: {verdict}{side}."
