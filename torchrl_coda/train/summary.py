"""Tables and plots of the MaMuJoCo comparison from the runs' ``summary.json`` files.

:func:`collect_runs` reads every finished run under a root; :func:`summarise` groups them by
(dataset, learner, method) into mean ± standard error over seeds of the final evaluation return
(each seed's own mean over its evaluation episodes), learning curves, and the CODA diagnostics
(on-policy log-likelihood of the synthetic pool, critic values on real vs synthetic rows), read at the
last evaluation or at a given update (``at=``, e.g. to compare 10k-update runs with the first half of
20k-update runs). The learner diagnostics sit beside them: the critic's mean ``Q`` on dataset and on
policy actions over training against the dataset's Monte-Carlo discounted return-to-go (what a
converged critic of the behaviour data would give), and the fraction of evaluation episodes that
fail (return below half the dataset mean). :func:`markdown_table`, :func:`plot_bars`,
:func:`plot_curves` and :func:`plot_critic` render them.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

__all__ = ["collect_runs", "mean_se", "dataset_mean_return", "discounted_return_to_go", "dataset_q_reference", "summarise",
           "markdown_table", "plot_bars", "plot_curves", "plot_critic"]

GAMMA = 0.99  # MADDPGBCConfig.gamma: the discount of the critic the Monte-Carlo reference is compared with
FAILED_FRACTION = 0.5  # an evaluation episode "fails" below this fraction of the dataset mean return

COLOURS = {"maddpg_bc-none": "tab:green", "maddpg_bc-diffusion": "tab:orange", "maddpg_bc-coda": "tab:blue",
           "bc-none": "tab:gray"}
METHOD_LABELS = {
    ("maddpg_bc", "none"): "MADDPG+BC",
    ("maddpg_bc", "diffusion"): "+ unconditional diffusion",
    ("maddpg_bc", "coda"): "+ CODA",
    ("bc", "none"): "BC only",
}


def collect_runs(root: str | Path) -> list[dict]:
    """Every finished run's summary under ``root`` (``<root>/<dataset>/<learner>-<method>/seed<k>/summary.json``)."""
    runs = []
    for path in sorted(Path(root).glob("*/*/seed*/summary.json")):
        s = json.loads(path.read_text())
        if s.get("finished"):
            s["path"] = str(path.parent)
            runs.append(s)
    return runs


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error ``std(ddof=1) / sqrt(n)`` (``nan`` s.e. for one value)."""
    n = len(values)
    if n == 0:
        return math.nan, math.nan
    m = sum(values) / n
    if n == 1:
        return m, math.nan
    var = sum((v - m) ** 2 for v in values) / (n - 1)
    return m, math.sqrt(var / n)


def dataset_mean_return(vault: str | Path, uid: str) -> float | None:
    """The dataset's mean episode return: its data card (``<vault>/<uid>.json``) or, without one, the vault."""
    card = Path(vault) / f"{uid}.json"
    if card.exists():
        return float(json.loads(card.read_text())["return_mean"])
    if not (Path(vault) / uid).exists():
        return None
    from torchrl_coda.data.vault import episode_returns, load_vault

    return float(episode_returns(load_vault(vault, uid)).mean())


def discounted_return_to_go(reward, episode, terminated, gamma: float = GAMMA):
    """``G_t = r_t + γ G_{t+1}`` within each episode (0 after its last stored step or a terminal).

    Args:
        reward: ``[T]`` team reward of each transition.
        episode: ``[T]`` episode id (rows of one episode contiguous, in time order).
        terminated: ``[T]`` bool.

    Returns:
        ``[T]`` float64 tensor. A critic trained by bootstrapping on the behaviour data converges to
        about this on dataset actions (slightly above at time-limit ends, which it bootstraps through).
    """
    import torch

    r = reward.reshape(-1).double().tolist()
    ep = episode.reshape(-1).tolist()
    term = terminated.reshape(-1).bool().tolist()
    g, out = 0.0, [0.0] * len(r)
    for t in range(len(r) - 1, -1, -1):
        if t == len(r) - 1 or ep[t + 1] != ep[t] or term[t]:
            g = 0.0
        g = r[t] + gamma * g
        out[t] = g
    return torch.tensor(out, dtype=torch.float64)


def dataset_q_reference(vault: str | Path, uid: str, gamma: float = GAMMA) -> float | None:
    """Mean discounted return-to-go over the dataset's transitions (the scale a converged critic reaches)."""
    if not (Path(vault) / uid).exists():
        return None
    from torchrl_coda.data.vault import EPISODE, load_vault

    td = load_vault(vault, uid)
    reward = td.get(("next", "agent", "reward")).reshape(td.shape[0], -1).mean(-1)
    terminated = td.get(("next", "terminated")).reshape(td.shape[0], -1).any(-1)
    return float(discounted_return_to_go(reward, td.get(EPISODE), terminated, gamma).mean())


def _tail_mean(history: list[dict], key: str, frac: float = 0.25) -> float | None:
    pts = [h[key] for h in history if key in h]
    if not pts:
        return None
    k = max(1, int(len(pts) * frac))
    return sum(pts[-k:]) / k


def _eval_at(run: dict, at: int | None) -> dict | None:
    if at is None:
        return run["evals"][-1] if run.get("evals") else None
    return next((e for e in run.get("evals", []) if e["step"] == at), None)


def _until(run: dict, at: int | None) -> dict:
    """The run with its logs cut at update ``at``."""
    if at is None:
        return run
    return {**run, "history": [h for h in run["history"] if h["step"] <= at],
            "evals": [e for e in run["evals"] if e["step"] <= at],
            "refreshes": [e for e in run.get("refreshes", []) if e.get("step", 0) <= at]}


def _critic_curve(rs: Sequence[dict], every: int = 500) -> list[dict]:
    """Mean over seeds of ``q_data`` / ``q_policy`` at every ``every``-th logged update."""
    by_step: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rs:
        for h in r["history"]:
            if h["step"] % every == 0 and "q_data" in h:
                for k in ("q_data", "q_policy"):
                    by_step[h["step"]][k].append(h[k])
    return [{"step": st, **{k: sum(v) / len(v) for k, v in d.items()}, "n": len(d["q_data"])}
            for st, d in sorted(by_step.items())]


def summarise(runs: Sequence[dict], at: int | None = None, q_reference: bool = True) -> dict:
    """Group runs by dataset and (learner, method): return mean ± s.e., curves, diagnostics.

    Args:
        runs: from :func:`collect_runs`.
        at: read every run at its evaluation of update ``at`` (runs without one are left out and
            counted in ``"left_out"``); ``None``: each run's last evaluation.
        q_reference: also compute each dataset's Monte-Carlo return-to-go (reads the vault).
    """
    groups: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    left_out = defaultdict(int)
    for r in runs:
        name = f"{r['learner']}-{r['method']}"
        final = _eval_at(r, at)
        if final is None:
            left_out[f"{r['dataset']}/{name}"] += 1
            continue
        groups[r["dataset"]][name].append({**_until(r, at), "_final": final})
    out = {}
    for ds, by_method in groups.items():
        any_run = next(iter(by_method.values()))[0]
        vault = any_run["config"]["vault"]
        ref = dataset_mean_return(vault, ds)
        entry = {"dataset_mean_return": ref, "at_update": at,
                 "q_monte_carlo": dataset_q_reference(vault, ds) if q_reference else None, "methods": {}}
        for name, rs in sorted(by_method.items()):
            finals = [r["_final"]["mean"] for r in rs]
            episodes = [x for r in rs for x in r["_final"].get("returns", [])]
            m, se = mean_se(finals)
            steps = sorted({e["step"] for r in rs for e in r["evals"]})
            curve = []
            for st in steps:
                vals = [e["mean"] for r in rs for e in r["evals"] if e["step"] == st]
                cm, cse = mean_se(vals)
                curve.append({"step": st, "mean": cm, "se": cse, "n": len(vals)})
            diag = {
                "q_data_real": _tail_mean_all(rs, "q_data_real"),
                "q_data_synthetic": _tail_mean_all(rs, "q_data_synthetic"),
                "q_data": _tail_mean_all(rs, "q_data"),
                "q_policy": _tail_mean_all(rs, "q_policy"),
                "pool_logp": _refresh_mean(rs, "pool_logp"),
                "stale_pool_logp": _refresh_mean(rs, "stale_pool_logp"),
                "real_logp": _refresh_mean(rs, "real_logp"),
                "guidance_scales": sorted({str(r["config"]["guidance_scale"]) for r in rs}),
                "failed_episode_fraction": (sum(x < FAILED_FRACTION * ref for x in episodes) / len(episodes)
                                            if ref and episodes else None),
                "median_episode_return": sorted(episodes)[len(episodes) // 2] if episodes else None,
            }
            last_q = [next((h["q_data"] for h in reversed(r["history"]) if "q_data" in h), None) for r in rs]
            last_q = [q for q in last_q if q is not None]
            if last_q and entry["q_monte_carlo"]:
                diag["final_q_data_over_monte_carlo"] = sum(last_q) / len(last_q) / entry["q_monte_carlo"]
            secs = [r["seconds"] for r in rs]
            entry["methods"][name] = {
                "label": METHOD_LABELS.get(tuple(name.split("-", 1)), name),
                "seeds": [r["seed"] for r in rs],
                "final_returns": finals,
                "episode_returns": [r["_final"].get("returns", []) for r in rs],
                "mean": m,
                "se": se,
                "fraction_of_dataset_mean": (m / ref) if ref else None,
                "updates": sorted({r["config"]["updates"] for r in rs}),
                "curve": curve,
                "critic_curve": _critic_curve(rs),
                "diagnostics": diag,
                "seconds_mean": {k: sum(s.get(k) or 0.0 for s in secs) / len(secs)
                                 for k in ("train", "eval", "generation", "updates_per_s")},
            }
        out[ds] = entry
    if left_out:
        out["_left_out"] = dict(left_out)
    return out


def _tail_mean_all(rs, key):
    vals = [v for v in (_tail_mean(r["history"], key) for r in rs) if v is not None]
    return sum(vals) / len(vals) if vals else None


def _refresh_mean(rs, key):
    vals = [e[key] for r in rs for e in r.get("refreshes", []) if key in e]
    return sum(vals) / len(vals) if vals else None


def _fmt(m, se):
    if m is None or (isinstance(m, float) and math.isnan(m)):
        return "–"
    return f"{m:.1f}" if (se is None or math.isnan(se)) else f"{m:.1f} ± {se:.1f}"


def datasets_of(summary: dict) -> list[str]:
    """The dataset entries of a :func:`summarise` result (without its ``"_left_out"`` note)."""
    return [k for k in summary if not k.startswith("_")]


def markdown_table(summary: dict, order: Sequence[str] = ("maddpg_bc-none", "maddpg_bc-diffusion", "maddpg_bc-coda",
                                                           "bc-none"), fractions: bool = False) -> str:
    """Rows: datasets; columns: the dataset's mean return and each method's return (mean ± s.e., n).

    ``fractions=True`` adds each mean as a percentage of the dataset mean.
    """
    summary = {k: summary[k] for k in datasets_of(summary)}
    present = [m for m in order if any(m in e["methods"] for e in summary.values())]
    head = ["dataset", "dataset mean"] + [METHOD_LABELS.get(tuple(m.split("-", 1)), m) for m in present]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ds, e in summary.items():
        cells = [ds, _fmt(e["dataset_mean_return"], None)]
        for m in present:
            g = e["methods"].get(m)
            pct = (f", {100 * g['fraction_of_dataset_mean']:.0f} %" if fractions and g is not None
                   and g["fraction_of_dataset_mean"] is not None else "")
            cells.append("–" if g is None else f"{_fmt(g['mean'], g['se'])} (n={len(g['final_returns'])}{pct})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_bars(summary: dict, path: str | Path) -> None:
    """Paper-style bars: each method's final return as a fraction of the dataset's mean return, ± s.e."""
    plt = _plt()
    datasets = datasets_of(summary)
    order = list(COLOURS)
    methods = sorted({m for d in datasets for m in summary[d]["methods"]}, key=lambda m: (order.index(m) if m in order else 99, m))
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
        ax.bar(xs, ys, width, yerr=es, capsize=3, label=METHOD_LABELS.get(tuple(m.split("-", 1)), m),
               color=COLOURS.get(m))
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
        for m, g in sorted(summary[ds]["methods"].items(), key=lambda kv: list(COLOURS).index(kv[0]) if kv[0] in COLOURS else 99):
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
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
