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

    python examples/polynomial_games.py --out outputs/polynomial_games        # full figure run
    python examples/polynomial_games.py --quick                                # smoke run
    python examples/polynomial_games.py --quick --device cuda                  # diffusion on GPU
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from tqdm.auto import tqdm

from torchrl_coda import (
    CODATransform,
    DiffusionConfig,
    PolicyGuidance,
    TrajectoryDiffusion,
)
from torchrl_coda.cli import config_from_args
from torchrl_coda.data import PolynomialDatasetConfig, make_polynomial_dataset
from torchrl_coda.diffusion.sampler import HeunSamplerConfig
from torchrl_coda.diffusion.unet1d import UNet1DConfig
from torchrl_coda.envs import (
    brud_field_multiplication,
    brud_fixed_point_twin_peaks,
    make_game,
)
from torchrl_coda.modules import BiasActor, KnownRewardCritic
from torchrl_coda.objectives import MADDPGLoss
from torchrl_coda.replay.synthetic import SyntheticConfig, SyntheticSource
from torchrl_coda.train import BiasTrainConfig, largest_return_drop, train_bias_actor, updates_to_optimum
from torchrl_coda.utils import resolve_device

METHODS = ("none", "unconditional", "return_conditioned", "coda_cfg", "coda_guidance")
OPTIMUM_TOL = 1e-3  # "reached the optimum": |R - R*| <= 1e-3


@dataclass
class Config:
    """Settings of the figure run (paper Tables "Polynomial games" and "MADDPG configuration")."""

    games: tuple[str, ...] = ("multiplication", "twin_peaks")
    methods: tuple[str, ...] = METHODS
    seeds: int = 3
    behaviour: str = "uniform"  # offline behaviour distribution (full coverage, centred)
    dataset_size: int = 4000  # paper: 4000 transitions
    diffusion_steps: int = 800
    diffusion_batch: int = 256
    diffusion_lr: float = 1e-2  # paper: 1e-2
    diffusion_width: int = 32  # paper: U-Net embedding 32
    sampler_steps: int = 20
    learner_steps: int = 300  # updates of the baselines (they drift slowly to their BRUD points)
    coda_learner_steps: int = 100  # updates of the CODA methods: at K = 3 they converge in < 50
    batch_size: int = 64
    lr: float = 0.1
    refresh_every: int = 10  # updates between regenerations, baselines (pools that ignore the policy)
    coda_refresh_every: int = 3  # updates between regenerations, CODA: stable iff (1 - 2 lr)^K > 3/7
    stale_nats: float | None = None  # coda_guidance: also regenerate when the pool is this stale
    stale_check_every: int = 1  # updates between staleness checks (one actor forward each)
    num_synthetic: int = 256  # trajectories per regeneration
    ratio: float = 1.0  # alpha: synthetic fraction of each batch
    guidance_scale: float = 2.0  # lambda; the action block has only 2 dims here
    cfg_scale: float = 1.0  # paper: 1.0
    cond_noise: float = 0.1  # y ~ N(a, s^2) for the policy-conditioned CFG model
    return_quantile: float = 0.9
    tail: int = 150  # the reached point is the mean theta over the last `tail` updates (SGD noise)
    workers: int = 2
    seed: int = 0
    out: str = "outputs/polynomial_games"
    device: str = "cpu"  # where the diffusion models train and sample ("cuda", "auto")
    quick: bool = False

    def __post_init__(self):
        bad = sorted(set(self.methods) - set(METHODS))
        if bad:
            raise ValueError(f"unknown methods {bad}; choose from {METHODS}")
        if self.quick:
            self.seeds, self.diffusion_steps, self.learner_steps, self.coda_learner_steps = 1, 60, 40, 40
            self.num_synthetic, self.sampler_steps, self.tail = 64, 8, 10


def fit_models(game, data, cfg: Config, gen: torch.Generator) -> tuple[dict, dict]:
    """The diffusion models the methods need, each trained on the offline data."""
    need = set()
    if {"unconditional", "coda_guidance"} & set(cfg.methods):
        need.add("unconditional")
    if "return_conditioned" in cfg.methods:
        need.add("return")
    if "coda_cfg" in cfg.methods:
        need.add("action")

    def noisy_action(windows, g):  # p(y | tau) = N(y; a, s^2): a Gaussian policy likelihood
        a = windows["agent", "action"][:, 0, :, 0]
        return a + cfg.cond_noise * torch.randn(a.shape, generator=g).to(a.device)

    def window_return(windows, g):
        return windows["next", "agent", "reward"][:, :, 0, 0].sum(1, keepdim=True)

    conditions = {"unconditional": None, "return": window_return, "action": noisy_action}
    models, seconds = {}, {}
    for kind in sorted(need):
        dc = DiffusionConfig(
            horizon=1,
            unet=UNet1DConfig(dim=cfg.diffusion_width),
            lr=cfg.diffusion_lr,
            batch_size=cfg.diffusion_batch,
            sampler=HeunSamplerConfig(num_steps=cfg.sampler_steps),
            cond_dim={"unconditional": 0, "return": 1, "action": 2}[kind],
        )
        t0 = time.perf_counter()
        model = TrajectoryDiffusion.from_data(data, dc, device=cfg.device)
        model.fit(steps=cfg.diffusion_steps, condition=conditions[kind], generator=gen, progress=False)
        seconds[kind] = time.perf_counter() - t0
        model.save(os.path.join(cfg.out, "models", f"{game.name}_{kind}.pt"))
        models[kind] = model
    return models, seconds


def brud_point(game, actions: torch.Tensor) -> dict:
    """Analytic BRUD prediction from the moments of a dataset's joint actions (DESIGN §7)."""
    if game.name == "multiplication":
        return {"constant_field": list(brud_field_multiplication(actions))}
    if game.name == "twin_peaks":
        c = game.config
        return {"fixed_point": list(brud_fixed_point_twin_peaks(actions, c.A, c.B, c.C))}
    return {}


def run_one(game, method, data, models, cfg: Config, seed: int) -> dict:
    torch.manual_seed(seed)  # the replay buffer's sampler draws from the global RNG
    gen = torch.Generator().manual_seed(seed)
    actor = BiasActor()
    loss = MADDPGLoss(actor, KnownRewardCritic(game.reward))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]), batch_size=cfg.batch_size)
    rb.extend(data)
    transform = None
    if method != "none":
        syn = SyntheticConfig(num_trajectories=cfg.num_synthetic, cfg_scale=cfg.cfg_scale)
        if method == "unconditional":
            source = SyntheticSource(models["unconditional"], config=syn, generator=gen)
        elif method == "coda_guidance":
            source = SyntheticSource(
                models["unconditional"], guidance=PolicyGuidance(actor, cfg.guidance_scale),
                config=syn, generator=gen)
        elif method == "coda_cfg":  # condition on the current joint deterministic action theta
            source = SyntheticSource(
                models["action"], condition=lambda: actor.theta.detach().flatten(), config=syn,
                generator=gen)
        else:  # return-conditioned on a fixed high quantile of the dataset's returns
            high = torch.quantile(data["next", "agent", "reward"][:, 0, 0], cfg.return_quantile)
            source = SyntheticSource(models["return"], condition=lambda: high.view(1), config=syn,
                                     generator=gen)
        coda = method in ("coda_cfg", "coda_guidance")
        stale = cfg.stale_nats if method == "coda_guidance" else None
        transform = CODATransform(source=source, ratio=cfg.ratio,
                                  refresh_every=cfg.coda_refresh_every if coda else cfg.refresh_every,
                                  generator=gen, stale_nats=stale, stale_check_every=cfg.stale_check_every)
        rb.append_transform(transform)
    seen, refreshes = [], []

    def batches(batch_size, g):
        batch = rb.sample()
        seen.append(batch["agent", "action"][:, :, 0].detach())
        r = None if transform is None else transform.last_refresh
        if r is not None and r["step"] == transform.num_samples - 1:  # refreshed for this update
            refreshes.append({"update": r["step"], "cause": r["cause"], "drop": r["drop"]})
        return batch

    steps = cfg.coda_learner_steps if method in ("coda_cfg", "coda_guidance") else cfg.learner_steps
    t0 = time.perf_counter()
    res = train_bias_actor(actor, loss, batches,
                           BiasTrainConfig(steps=steps, batch_size=cfg.batch_size, lr=cfg.lr),
                           reward=game.reward, generator=gen)
    seconds = time.perf_counter() - t0
    thetas = res.thetas
    reached = thetas[-cfg.tail:].mean(0)
    out = {
        "seed": seed,
        "final_theta": thetas[-1].tolist(),
        "reached_theta": reached.tolist(),
        "final_return": float(res.returns[-1]),
        "thetas": thetas.tolist(),
        "returns": res.returns.tolist(),
        "seconds": seconds,
        "num_refreshes": len(refreshes),
        "refreshes": refreshes,
        "updates_to_optimum": updates_to_optimum(res.returns, game.optimal_return, OPTIMUM_TOL),
        "largest_return_drop": largest_return_drop(res.returns),
    }
    if method in ("none", "unconditional"):
        trained_on = torch.cat(seen)  # everything the learner saw: its training data
        theory = brud_point(game, trained_on)
        out["analytic"] = theory
        if "fixed_point" in theory:
            out["distance_to_fixed_point"] = float((reached - torch.tensor(theory["fixed_point"])).norm())
        if "constant_field" in theory:
            # estimated field = mean SGD step / lr over updates that did not touch the bounds
            steps = (thetas[1:] - thetas[:-1]) / cfg.lr
            inside = (thetas[1:].abs() < 1).all(1) & (thetas[:-1].abs() < 1).all(1)
            est = steps[inside].mean(0) if bool(inside.any()) else torch.full((2,), math.nan)
            out["measured_field"] = est.tolist()
            out["field_standard_error"] = (steps[inside].std(0) / max(int(inside.sum()), 1) ** 0.5).tolist()
    return out


def run_game(name: str, cfg: Config) -> dict:
    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)  # the diffusion models' initial weights come from the global RNG
    game = make_game(name)
    gen = torch.Generator().manual_seed(cfg.seed)
    data = make_polynomial_dataset(game, PolynomialDatasetConfig(behaviour=cfg.behaviour, size=cfg.dataset_size), gen)
    actions = data["agent", "action"][:, :, 0]
    models, fit_seconds = fit_models(game, data, cfg, gen)
    result = {
        "game": name,
        "optima": game.optima,
        "optimal_return": game.optimal_return,
        "dataset": {"behaviour": cfg.behaviour, "size": cfg.dataset_size,
                    "mean": actions.mean(0).tolist(), "std": actions.std(0, unbiased=False).tolist(),
                    "analytic": brud_point(game, actions)},
        "diffusion_fit_seconds": fit_seconds,
        "methods": {},
    }
    runs = [(m, s) for m in cfg.methods for s in range(cfg.seeds)]
    for method, seed in tqdm(runs, desc=name, leave=False):
        r = run_one(game, method, data, models, cfg, cfg.seed + 1000 * (seed + 1))
        result["methods"].setdefault(method, {"seeds": []})["seeds"].append(r)
    for method, m in result["methods"].items():
        m["final_return"] = [s["final_return"] for s in m["seeds"]]
        m["final_theta"] = [s["final_theta"] for s in m["seeds"]]
        m["seconds"] = sum(s["seconds"] for s in m["seeds"])
        m["updates_to_optimum"] = [s["updates_to_optimum"] for s in m["seeds"]]
        m["num_refreshes"] = [s["num_refreshes"] for s in m["seeds"]]
        m["largest_return_drop"] = [s["largest_return_drop"] for s in m["seeds"]]
    result["dataset_actions"] = actions[:1000].tolist()
    return result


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


def main(cfg: Config) -> dict:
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
    with open(os.path.join(cfg.out, "results.json"), "w") as f:
        json.dump(report, f, indent=1)
    report["plots"] = plot(results, cfg.out)
    print(summary(results))
    print(f"wall time {wall:.1f} s; results in {os.path.join(cfg.out, 'results.json')}")
    return report


def parse_args(argv=None) -> Config:
    return config_from_args(Config, argv, description=__doc__, check=lambda kw: resolve_device(kw["device"]))


if __name__ == "__main__":
    main(parse_args())
