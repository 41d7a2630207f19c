"""Fit monitors side by side: a generator's held-out realism against its fit steps, for several fits.

    python benchmarks/fit_histories.py \\
        --history w64=results/realism/4ant/Replay/fit_history_partial.json \\
        --history w128=results/realism/4ant/Replay/fit_history_w128.json \\
        --out benchmarks/results/fit_histories_4ant_replay.json

Each ``--history`` is ``label=path`` of a fit's monitor (the ``<model>_fit.json`` list that
``mamujoco_fit_diffusion.py`` writes every ``--diffusion-realism-every`` steps). The JSON holds, per
label, the steps and each metric's readings, and, per metric, the steps the fits share with every
label's reading there; the PNG beside it plots the metrics against the step. Fits stopped early (a
partial history) compare at the steps they share.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

#: monitor entries plotted, with their axis label
METRICS = {
    "state_error": "one-step state error (std)",
    "reward_error_rel": "reward error / reward std",
    "contact_error_rel": 'contact error / "state stays"',
    "val_loss": "validation loss",
}


def read_history(path: str | Path) -> list[dict]:
    """A fit monitor's entries, checked for the fields this script reads."""
    entries = json.loads(Path(path).read_text())
    if not isinstance(entries, list) or not entries or not all("step" in e for e in entries):
        raise ValueError(f"{path}: not a fit monitor history (a JSON list of entries with a 'step')")
    return sorted(entries, key=lambda e: e["step"])


def compare(histories: dict[str, list[dict]]) -> dict:
    """Per label its readings; per metric the readings of every label at the steps all share."""
    runs = {label: {"steps": [e["step"] for e in h],
                    **{m: [e.get(m) for e in h] for m in METRICS}} for label, h in histories.items()}
    shared = sorted(set.intersection(*(set(r["steps"]) for r in runs.values())))
    at_shared = {}
    for m in METRICS:
        rows = {label: [r[m][r["steps"].index(s)] for s in shared] for label, r in runs.items()}
        if all(v is not None for vals in rows.values() for v in vals):
            at_shared[m] = rows
    return {"runs": runs, "shared_steps": shared, "at_shared_steps": at_shared}


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [m for m in METRICS if any(any(v is not None for v in r[m]) for r in result["runs"].values())]
    fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.2), squeeze=False)
    for ax, m in zip(axes[0], metrics):
        for label, r in result["runs"].items():
            pts = [(s, v) for s, v in zip(r["steps"], r[m]) if v is not None]
            if pts:
                ax.plot(*zip(*pts), marker="o", label=label)
        ax.set_xlabel("fit step")
        ax.set_ylabel(METRICS[m])
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--history", action="append", required=True, metavar="LABEL=PATH",
                   help="a fit monitor history, repeatable (default: none; at least one)")
    p.add_argument("--out", required=True, help="JSON to write; the PNG goes beside it (default: none)")
    a = p.parse_args(argv)
    paths = {}
    for item in a.history:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            p.error(f"--history takes LABEL=PATH, got {item!r}")
        if label in paths:
            p.error(f"--history label {label!r} given twice")
        paths[label] = path
    result = {"histories": paths, **compare({label: read_history(path) for label, path in paths.items()})}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    plot(result, out.with_suffix(".png"))
    return result


if __name__ == "__main__":
    main()
