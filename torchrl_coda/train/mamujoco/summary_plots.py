"""Figures of the MaMuJoCo comparison from a :func:`~torchrl_coda.train.mamujoco.summary.summarise` result:
final returns as a fraction of the dataset mean (:func:`plot_bars`), evaluation curves
(:func:`plot_curves`), the critic's values against the Monte-Carlo reference (:func:`plot_critic`) and
the response to the guidance scale λ (:func:`plot_lambda_response`)."""

from __future__ import annotations

import math
from pathlib import Path

from torchrl_coda.train.mamujoco.config import is_adaptive
from torchrl_coda.train.mamujoco.summary import COLOURS, arm_label, arms_present, datasets_of

__all__ = ["plot_bars", "plot_curves", "plot_critic", "lambda_response", "plot_lambda_response"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_bars(summary: dict, path: str | Path) -> None:
    """Paper-style bars: each method's final return as a fraction of the dataset's mean return, ± s.e."""
    plt = _plt()
    datasets = datasets_of(summary)
    methods = arms_present({d: summary[d] for d in datasets})
    fig, ax = plt.subplots(figsize=(2.2 + 1.6 * len(datasets), 3.5))
    width = 0.8 / max(len(methods), 1)
    for j, m in enumerate(methods):
        xs, ys, es = [], [], []
        for i, ds in enumerate(datasets):
            g, ref = summary[ds]["methods"].get(m), summary[ds]["dataset_mean_return"]
            if g is None or not ref:
                continue
            xs.append(i + (j - (len(methods) - 1) / 2) * width)
            ys.append(g["mean"] / ref)
            es.append(0.0 if math.isnan(g["se"]) else g["se"] / abs(ref))
        ax.bar(xs, ys, width, yerr=es, capsize=3, label=arm_label(m), color=COLOURS.get(m))
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xticks(range(len(datasets)), datasets)
    ax.set_ylabel("final return / dataset mean return")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_curves(summary: dict, path: str | Path) -> None:
    """Evaluation return against updates, one panel per dataset, mean ± s.e. over seeds per method."""
    plt = _plt()
    datasets = datasets_of(summary)
    fig, axes = plt.subplots(1, len(datasets), figsize=(4.2 * len(datasets), 3.4), squeeze=False)
    for ax, ds in zip(axes[0], datasets):
        for m in arms_present({ds: summary[ds]}):
            g = summary[ds]["methods"][m]
            st = [c["step"] for c in g["curve"]]
            mu = [c["mean"] for c in g["curve"]]
            se = [0.0 if math.isnan(c["se"]) else c["se"] for c in g["curve"]]
            line, = ax.plot(st, mu, marker="o", label=g["label"], color=COLOURS.get(m))
            ax.fill_between(st, [a - b for a, b in zip(mu, se)], [a + b for a, b in zip(mu, se)],
                            color=line.get_color(), alpha=0.2)
        if summary[ds]["dataset_mean_return"]:
            ax.axhline(summary[ds]["dataset_mean_return"], color="k", lw=0.8, ls="--", label="dataset mean")
        ax.set(title=ds, xlabel="update", ylabel="eval return")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_critic(summary: dict, path: str | Path) -> None:
    """Mean ``Q`` on dataset actions (solid) and on policy actions (dashed) against updates, per dataset,
    for every method with a critic, beside the dataset's Monte-Carlo return-to-go (dotted)."""
    plt = _plt()
    datasets = datasets_of(summary)
    fig, axes = plt.subplots(1, len(datasets), figsize=(4.2 * len(datasets), 3.4), squeeze=False)
    for ax, ds in zip(axes[0], datasets):
        for m, g in summary[ds]["methods"].items():
            pts = g["critic_curve"]
            if not pts:
                continue
            st = [p["step"] for p in pts]
            line, = ax.plot(st, [p["q_data"] for p in pts], label=f"{g['label']}: Q(s, a_data)", color=COLOURS.get(m))
            ax.plot(st, [p["q_policy"] for p in pts], ls="--", color=line.get_color(), label=f"{g['label']}: Q(s, a_pi)")
        if summary[ds].get("q_monte_carlo"):
            ax.axhline(summary[ds]["q_monte_carlo"], color="k", lw=0.8, ls=":", label="dataset MC return-to-go")
        ax.set(title=ds, xlabel="update", ylabel="mean Q")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def lambda_response(entry: dict) -> list[dict]:
    """The fixed-λ arms of one summary group, unconditional diffusion as λ = 0, sorted by λ: each with its
    mean return ± s.e., the fresh pools' on-policy log-likelihood and the pools' state error."""
    pts = []
    for m, g in entry["methods"].items():
        learner, method, *scale = m.split("-", 2)
        if method == "diffusion":
            lam = 0.0
        elif method == "coda" and scale and not is_adaptive(scale[0]):
            lam = float(scale[0])
        else:
            continue
        d = g["diagnostics"]
        pts.append({"arm": m, "lambda": lam, "mean": g["mean"], "se": g["se"], "n": len(g["final_returns"]),
                    "pool_logp": d.get("fresh_pool_logp") if d.get("fresh_pool_logp") is not None else d.get("pool_logp"),
                    "pool_state_error": (d.get("pool_realism") or {}).get("state_error")})
    return sorted(pts, key=lambda p: p["lambda"])


def _lambda_ticks(ax, xs) -> None:
    """Ticks at the λ values themselves, written as numbers (``0.6``, not ``6 × 10⁻¹``)."""
    from matplotlib.ticker import NullLocator

    ax.set_xticks(xs)
    ax.set_xticklabels([f"{x:g}" for x in xs])
    ax.xaxis.set_minor_locator(NullLocator())


def error_axis_limits(errors) -> tuple[float, float]:
    """The state-error axis runs from 0, so an error that barely moves with λ reads as flat (with its own
    autoscaled range, two pools of 0.1847 and 0.1850 std would span the whole axis, on top of the
    log-likelihood line)."""
    return 0.0, 1.15 * max(errors)


def plot_lambda_response(summary: dict, path: str | Path, groups=None) -> list[str]:
    """Per group with two or more λ (unconditional = 0): final return against λ (left), and the pools'
    on-policy log-likelihood with their one-step state error on a second axis (right); each adaptive arm's
    mean as a band. Returns the groups drawn (nothing is written when there are none)."""
    plt = _plt()
    groups = [g for g in (groups or datasets_of(summary)) if len(lambda_response(summary[g])) >= 2]
    if not groups:
        return []
    fig, axes = plt.subplots(len(groups), 2, figsize=(9.5, 3.4 * len(groups)), squeeze=False)
    for (ax, ax2), group in zip(axes, groups):
        e = summary[group]
        pts = lambda_response(e)
        xs = [p["lambda"] for p in pts]
        ax.errorbar(xs, [p["mean"] for p in pts], yerr=[0.0 if math.isnan(p["se"]) else p["se"] for p in pts],
                    marker="o", capsize=3, color="tab:purple", label="fixed λ (0: unconditional)")
        for arm, g in e["methods"].items():  # each adaptive arm's mean (auto, auto-knee) as a band
            _, method, *scale = arm.split("-", 2)
            if method == "coda" and scale and is_adaptive(scale[0]):
                se = 0.0 if math.isnan(g["se"]) else g["se"]
                ax.axhspan(g["mean"] - se, g["mean"] + se, color=COLOURS.get(arm, "tab:blue"), alpha=0.2,
                           label=f"{arm_label(arm)} (± s.e.)")
        if e.get("dataset_mean_return"):
            ax.axhline(e["dataset_mean_return"], color="k", lw=0.8, ls="--", label="dataset mean")
        ax.set(xscale="symlog", xlabel="guidance scale λ", ylabel="final return", title=group)
        _lambda_ticks(ax, xs)
        ax.legend(fontsize=7)
        lp = [(p["lambda"], p["pool_logp"]) for p in pts if p["pool_logp"] is not None]
        se_ = [(p["lambda"], p["pool_state_error"]) for p in pts if p["pool_state_error"] is not None]
        if lp:
            ax2.plot(*zip(*lp), marker="o", ms=8, ls="--", color="tab:green", label="pool log-likelihood (fresh)")
        ax2.set(xscale="symlog", xlabel="guidance scale λ", ylabel="nats per action entry", title=f"{group}: pools")
        _lambda_ticks(ax2, xs)
        twin = ax2.twinx()
        if se_:
            twin.plot(*zip(*se_), marker="s", color="tab:red", label="pool state error (std)")
            twin.set_ylim(*error_axis_limits([v for _, v in se_]))
        twin.set_ylabel("one-step state error (data std)")
        handles = ax2.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
        if handles:
            ax2.legend(handles, [h.get_label() for h in handles], fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return groups
