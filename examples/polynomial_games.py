"""Polynomial games (paper Fig. 1-2): BRUD MADDPG fails to coordinate offline; CODA fixes it.

Four ways of feeding the same BRUD MADDPG learner (one bias per agent, known-reward critic,
SGD lr 0.1, grad clip 1, batch 64) from a TorchRL replay buffer of offline joint actions:

  none                 the offline data only
  unconditional        + unconditional diffusion samples (SynthER-style, guidance lambda = 0)
  return_conditioned   + diffusion samples conditioned (CFG) on a high return (EAQ-style)
  coda_cfg             + CODA: CFG on the *current* joint action theta (DESIGN §5)
  coda_guidance        + CODA: policy guidance toward the current actor (paper Algorithm 1)

The synthetic pool is regenerated from the current policy every ``coda_refresh_every`` updates
for the CODA methods (``refresh_every`` for the baselines, whose pools do not follow the policy)
and mixed into each batch at ratio ``ratio`` by :class:`torchrl_coda.CODATransform`.

Refresh period and stability. Between refreshes a CODA pool is pinned to the policy of its
refresh, so each agent best-responds to where its teammate *was*. Linearised at the origin of
twin peaks (learning rate eta, q = (1 - 2 A eta)^K over a period of K updates, C / 2A = 2.5) the
antisymmetric mode a_x = -a_y is multiplied by 3.5 q - 2.5 per refresh: the guided path is stable
only for q > 3/7, i.e. K < ln(7/3) / -ln(1 - 2 A eta) (about K eta < ln(7/3) / 2 ~= 0.42): K <= 3
at eta = 0.1, the default. With K = 10 the return fell to about -1 after every refresh and the
path zig-zagged across the origin for 170-220 updates. ``stale_nats`` adds
staleness-aware regeneration (policy guidance only): the pool is also regenerated as soon as its
log-likelihood per action entry under the current policy has fallen by that many nats. For the
baselines the script prints the analytic BRUD point of their training data (DESIGN §7) beside
what the run reached.

The experiment itself is library code (``torchrl_coda.train.polynomial.games``: ``run_game(game,
cfg, data=...)`` takes your own dataset); this script adds the plots, the table and the JSON.

    python examples/polynomial_games.py --out outputs/polynomial_games        # full figure run
    python examples/polynomial_games.py --quick                                # smoke run
    python examples/polynomial_games.py --quick --device cuda                  # diffusion on GPU
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor

import torch

from torchrl_coda.checkpoint import atomic_write_json
from torchrl_coda.cli import config_from_args, user_errors
from torchrl_coda.envs import make_game
from torchrl_coda.train.mamujoco.summary import mean_se
from torchrl_coda.train.polynomial.games import (  # noqa: F401 - re-exported for tests and benchmarks
    METHODS,
    PolynomialExperimentConfig,
    brud_point,
    fit_models,
    run_game,
    run_one,
)
from torchrl_coda.utils import resolve_device

Config = PolynomialExperimentConfig  # the name this script's settings had before they moved to the library


def plot(results: dict, out: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = dict(zip(METHODS, ["tab:gray", "tab:blue", "tab:orange", "tab:green", "tab:red"]))
    grid = torch.linspace(-1, 1, 201)
    paths = []
    for name, res in results.items():
        game = make_game(name)
        ax_, ay_ = torch.meshgrid(grid, grid, indexing="xy")
        z = game.reward(ax_, ay_)
        fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
        for ax in axes[:2]:
            cs = ax.contourf(ax_, ay_, z, levels=30, cmap="viridis")
            ax.set_xlabel("$a_x$"), ax.set_ylabel("$a_y$"), ax.set_aspect("equal")
        fig.colorbar(cs, ax=axes[1], label="R")
        d = torch.tensor(res["dataset_actions"])
        axes[0].scatter(d[:, 0], d[:, 1], s=3, c="white", alpha=0.5)
        axes[0].set_title(f"{name}: offline dataset ({res['dataset']['behaviour']})")
        for method, m in res["methods"].items():
            for i, s in enumerate(m["seeds"]):
                th = torch.tensor(s["thetas"])
                axes[1].plot(th[:, 0], th[:, 1], color=colours[method], lw=1.2,
                             label=method if i == 0 else None)
                axes[1].plot(th[-1, 0], th[-1, 1], "o", color=colours[method], ms=4)
            r = torch.tensor([s["returns"] for s in m["seeds"]])
            axes[2].plot(r.mean(0), color=colours[method], label=method)
            if r.shape[0] > 1:
                axes[2].fill_between(range(r.shape[1]), r.min(0).values, r.max(0).values,
                                     color=colours[method], alpha=0.15)
        for opt in game.optima:
            axes[1].plot(*opt, "*", color="white", ms=12, mec="k")
        axes[1].set_title("policy paths from (-0.64, 0.65); stars: optima")
        axes[2].axhline(game.optimal_return, ls="--", color="k", lw=0.8, label="optimum")
        axes[2].set_xlabel("update"), axes[2].set_ylabel("R(theta)"), axes[2].set_title("return")
        axes[2].legend(fontsize=7)
        fig.tight_layout()
        path = os.path.join(out, f"{name}.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def table(results: dict) -> str:
    """Markdown: final return per game and method, mean ± s.e. over seeds, and the per-seed range."""
    lines = ["| game | method | final R, mean ± s.e. (n) | min .. max over seeds |", "|---|---|---|---|"]
    for name, res in results.items():
        for method, m in res["methods"].items():
            mean, se = mean_se(m["final_return"])
            se_txt = "" if math.isnan(se) else f" ± {se:.3f}"
            lines.append(f"| {name} (R* = {res['optimal_return']:.3f}) | {method} | {mean:.3f}{se_txt} "
                         f"(n={len(m['final_return'])}) | {min(m['final_return']):.3f} .. {max(m['final_return']):.3f} |")
    return "\n".join(lines)


def compact(report: dict) -> dict:
    """The figures of ``results.json`` without the per-update paths (small enough to commit)."""
    keep = ("final_return", "updates_to_optimum", "num_refreshes", "largest_return_drop", "seconds")
    games = {}
    for name, res in report["games"].items():
        methods = {}
        for method, m in res["methods"].items():
            mean, se = mean_se(m["final_return"])
            methods[method] = {**{k: m[k] for k in keep}, "mean": mean, "se": se,
                               "reached_theta": [s["reached_theta"] for s in m["seeds"]],
                               "seeds": [s["seed"] for s in m["seeds"]]}
        games[name] = {"optimal_return": res["optimal_return"], "dataset": res["dataset"],
                       "diffusion_fit_seconds": res["diffusion_fit_seconds"], "methods": methods}
    return {"config": report["config"], "wall_seconds": report["wall_seconds"], "games": games}


def summary(results: dict) -> str:
    lines = []
    for name, res in results.items():
        lines.append(f"{name} (optimum R = {res['optimal_return']:.4f}); dataset analytic: {res['dataset']['analytic']}")
        for method, m in res["methods"].items():
            rets = ", ".join(f"{r:.3f}" for r in m["final_return"])
            line = f"  {method:<19} final R per seed: {rets}"
            if method.startswith("coda"):
                line += (f"; updates to the optimum {m['updates_to_optimum']}, refreshes {m['num_refreshes']}, "
                         f"largest return drop {', '.join(f'{v:.4f}' for v in m['largest_return_drop'])}")
            s0 = m["seeds"][0]
            if "distance_to_fixed_point" in s0:
                pts = "; ".join(f"reached ({s['reached_theta'][0]:+.3f}, {s['reached_theta'][1]:+.3f}) vs "
                                f"analytic ({s['analytic']['fixed_point'][0]:+.3f}, {s['analytic']['fixed_point'][1]:+.3f})"
                                for s in m["seeds"])
                line += f"\n      {pts}"
            if "measured_field" in s0:
                pts = "; ".join(f"measured ({s['measured_field'][0]:+.3f}, {s['measured_field'][1]:+.3f}) vs "
                                f"analytic ({s['analytic']['constant_field'][0]:+.3f}, {s['analytic']['constant_field'][1]:+.3f})"
                                for s in m["seeds"])
                line += f"\n      BRUD field {pts}"
            lines.append(line)
    return "\n".join(lines)


def main(cfg: PolynomialExperimentConfig) -> dict:
    resolve_device(cfg.device)  # fail before any work if e.g. CUDA is absent
    os.makedirs(os.path.join(cfg.out, "models"), exist_ok=True)
    t0 = time.perf_counter()
    if cfg.workers > 1 and len(cfg.games) > 1:
        with ProcessPoolExecutor(max_workers=min(cfg.workers, len(cfg.games))) as pool:
            outs = list(pool.map(run_game, cfg.games, [cfg] * len(cfg.games)))
    else:
        outs = [run_game(g, cfg) for g in cfg.games]
    results = {r["game"]: r for r in outs}
    wall = time.perf_counter() - t0
    report = {"config": dataclasses.asdict(cfg), "wall_seconds": wall, "games": results}
    atomic_write_json(os.path.join(cfg.out, "results.json"), report)
    report["plots"] = plot(results, cfg.out)
    with open(os.path.join(cfg.out, "table.md"), "w") as f:
        f.write(table(results) + "\n")
    atomic_write_json(os.path.join(cfg.out, "summary.json"), compact(report))
    print(summary(results))
    print(table(results))
    print(f"wall time {wall:.1f} s; results in {os.path.join(cfg.out, 'results.json')}")
    return report


def parse_args(argv=None) -> PolynomialExperimentConfig:
    return config_from_args(PolynomialExperimentConfig, argv, description=__doc__, check=lambda kw: resolve_device(kw["device"]))


if __name__ == "__main__":
    with user_errors():
        main(parse_args())
