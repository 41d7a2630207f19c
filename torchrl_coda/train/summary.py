"""Tables and plots of the MaMuJoCo comparison from the runs' ``summary.json`` files.

:func:`collect_runs` reads every finished run under a root; :func:`summarise` groups them by
(dataset, learner, method) into mean ± standard error over seeds of the final evaluation return
(each seed's own mean over its evaluation episodes), learning curves, and the CODA diagnostics
(on-policy log-likelihood of the synthetic pool, critic values on real vs synthetic rows).
:func:`markdown_table`, :func:`plot_bars` and :func:`plot_curves` render them.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

__all__ = ["collect_runs", "mean_se", "dataset_mean_return", "summarise", "markdown_table", "plot_bars", "plot_curves"]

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


def _tail_mean(history: list[dict], key: str, frac: float = 0.25) -> float | None:
    pts = [h[key] for h in history if key in h]
    if not pts:
        return None
    k = max(1, int(len(pts) * frac))
    return sum(pts[-k:]) / k


def summarise(runs: Sequence[dict]) -> dict:
    """Group runs by dataset and (learner, method): final return mean ± s.e., curves, diagnostics."""
    groups: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        groups[r["dataset"]][f"{r['learner']}-{r['method']}"].append(r)
    out = {}
    for ds, by_method in groups.items():
        any_run = next(iter(by_method.values()))[0]
        entry = {"dataset_mean_return": dataset_mean_return(any_run["config"]["vault"], ds), "methods": {}}
        for name, rs in sorted(by_method.items()):
            finals = [r["final_return"] for r in rs if r["final_return"] is not None]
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
            }
            secs = [r["seconds"] for r in rs]
            entry["methods"][name] = {
                "label": METHOD_LABELS.get(tuple(name.split("-", 1)), name),
                "seeds": [r["seed"] for r in rs],
                "final_returns": finals,
                "mean": m,
                "se": se,
                "fraction_of_dataset_mean": (m / entry["dataset_mean_return"]) if entry["dataset_mean_return"] else None,
                "updates": sorted({r["config"]["updates"] for r in rs}),
                "curve": curve,
                "diagnostics": diag,
                "seconds_mean": {k: sum(s.get(k) or 0.0 for s in secs) / len(secs)
                                 for k in ("train", "eval", "generation", "updates_per_s")},
            }
        out[ds] = entry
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


def markdown_table(summary: dict, order: Sequence[str] = ("maddpg_bc-none", "maddpg_bc-diffusion", "maddpg_bc-coda",
                                                           "bc-none")) -> str:
    """Rows: datasets; columns: the dataset's mean return and each method's final return (mean ± s.e., n)."""
    present = [m for m in order if any(m in e["methods"] for e in summary.values())]
    head = ["dataset", "dataset mean"] + [METHOD_LABELS.get(tuple(m.split("-", 1)), m) for m in present]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ds, e in summary.items():
        cells = [ds, _fmt(e["dataset_mean_return"], None)]
        for m in present:
            g = e["methods"].get(m)
            cells.append("–" if g is None else f"{_fmt(g['mean'], g['se'])} (n={len(g['final_returns'])})")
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
    datasets = list(summary)
    order = list(COLOURS)
    methods = sorted({m for e in summary.values() for m in e["methods"]}, key=lambda m: (order.index(m) if m in order else 99, m))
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
    datasets = list(summary)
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
