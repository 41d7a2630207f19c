"""The polynomial-game experiment (paper Fig. 1-2) as a library: any dataset, every method, seeds.

Four ways of feeding the same BRUD MADDPG learner (one bias per agent, known-reward critic, SGD lr 0.1,
grad clip 1, batch 64) from a TorchRL replay buffer of offline joint actions, besides the data alone:

  none                 the offline data only
  unconditional        + unconditional diffusion samples (SynthER-style, guidance lambda = 0)
  return_conditioned   + diffusion samples conditioned (CFG) on a high return (EAQ-style)
  coda_cfg             + CODA: CFG on the *current* joint action theta (DESIGN §5)
  coda_guidance        + CODA: policy guidance toward the current actor (paper Algorithm 1)

:func:`run_game` runs them on one game, on the dataset you pass (``data=``) or on one it generates;
:func:`fit_models` fits the diffusion models the methods need, :func:`run_one` trains one learner.
``examples/polynomial_games.py`` is the command line around them (plots, the table, the JSON).
The refresh period and its stability limit are explained in the example's docstring.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from tqdm.auto import tqdm

from torchrl_coda.data.polynomial import PolynomialDatasetConfig
from torchrl_coda.envs.polynomial import make_polynomial_dataset
from torchrl_coda.diffusion import DiffusionConfig, PolicyGuidance, TrajectoryDiffusion
from torchrl_coda.envs import brud_field_multiplication, brud_fixed_point_twin_peaks, make_game
from torchrl_coda.modules import BiasActor, KnownRewardCritic
from torchrl_coda.objectives import MADDPGLoss
from torchrl_coda.replay.synthetic import SyntheticConfig, SyntheticSource
from torchrl_coda.replay.transforms import CODATransform
from torchrl_coda.train.polynomial import BiasTrainConfig, largest_return_drop, train_bias_actor, updates_to_optimum

__all__ = ["METHODS", "PolynomialExperimentConfig", "fit_models", "brud_point", "run_one", "run_game", "check_game_data"]

METHODS = ("none", "unconditional", "return_conditioned", "coda_cfg", "coda_guidance")
OPTIMUM_TOL = 1e-3  # "reached the optimum": |R - R*| <= 1e-3


@dataclass
class PolynomialExperimentConfig:
    """Settings of the figure run (paper Tables "Polynomial games" and "MADDPG configuration").

    Args:
        games: polynomial games to run (``multiplication``, ``twin_peaks``).
        methods: the ways of feeding the learner (``METHODS``: ``none``, ``unconditional``,
            ``return_conditioned``, ``coda_cfg``, ``coda_guidance``).
        seeds: learner seeds per (game, method); the baselines that depend on a diffusion fit vary from seed
            to seed (and machine).
        behaviour: offline behaviour distribution of the dataset (``uniform``: full coverage, centred).
        dataset_size: offline transitions per game (paper: 4000).
        diffusion_steps: fit steps of each diffusion model.
        diffusion_batch: samples per diffusion fit step.
        diffusion_lr: Adam learning rate of the diffusion fits (paper: 1e-2).
        diffusion_width: U-Net width of the diffusion models (paper: embedding 32).
        sampler_steps: Heun steps of the sampler.
        learner_steps: updates of the baselines (they drift slowly to their BRUD points).
        coda_learner_steps: updates of the CODA methods (at K = 3 they converge in < 50).
        batch_size: transitions per learner batch.
        lr: SGD learning rate of the learner.
        refresh_every: updates between regenerations of the baselines' pools (which ignore the policy).
        coda_refresh_every: updates between regenerations of the CODA pools (stable iff (1 - 2 lr)^K > 3/7).
        stale_nats: ``coda_guidance`` only: also regenerate when the pool's log-likelihood per action entry
            under the current policy has fallen by this many nats (``None``: off).
        stale_check_every: updates between staleness checks (one actor forward each).
        num_synthetic: synthetic trajectories per regeneration.
        ratio: synthetic fraction α of each batch.
        guidance_scale: λ of policy guidance (the action block has only 2 dims here).
        cfg_scale: classifier-free guidance scale of the conditioned models (paper: 1.0).
        cond_noise: std s of the policy condition ``y ~ N(a, s^2)`` of the ``coda_cfg`` model.
        return_quantile: quantile of the dataset's rewards that ``return_conditioned`` asks for.
        tail: the reached point is the mean θ over the last ``tail`` updates (averages out SGD noise).
        workers: processes running the games side by side (1: in this process).
        seed: base seed of the data, the diffusion fits and the learner seeds.
        out: output folder (``results.json``, plots, ``table.md``, ``summary.json``, ``models/``).
        device: where the diffusion models train and sample (``cpu``, ``cuda``, ``auto``).
        quick: tiny settings for a smoke run (1 seed, short fits and runs).
    """

    games: tuple[str, ...] = ("multiplication", "twin_peaks")
    methods: tuple[str, ...] = METHODS
    seeds: int = 5  # the baselines that depend on a diffusion fit vary from seed to seed (and machine)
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


def diffusion_config(cfg: PolynomialExperimentConfig, cond_dim: int = 0) -> DiffusionConfig:
    """The diffusion config of the figure's models: the paper's settings (``DiffusionConfig.paper``:
    the CDF normaliser, a constant rate, ``P_mean`` -1.2, churn up to ``S_max`` 50), H = 1, and the
    experiment's width, learning rate, batch and Heun steps. Not the library's defaults (tuned on
    MaMuJoCo's windows): the committed figures were made with these."""
    return DiffusionConfig.paper(horizon=1, unet={"dim": cfg.diffusion_width}, lr=cfg.diffusion_lr,
                                 batch_size=cfg.diffusion_batch, sampler={"num_steps": cfg.sampler_steps},
                                 cond_dim=cond_dim)


def fit_models(game, data, cfg: PolynomialExperimentConfig, gen: torch.Generator) -> tuple[dict, dict]:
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
    for i, kind in enumerate(sorted(need)):
        dc = diffusion_config(cfg, cond_dim={"unconditional": 0, "return": 1, "action": 2}[kind])
        t0 = time.perf_counter()
        # initial weights from their own seed (not the global RNG), one per model kind
        model = TrajectoryDiffusion.from_data(data, dc, device=cfg.device, seed=cfg.seed + 100 * i)
        model.fit(steps=cfg.diffusion_steps, condition=conditions[kind], generator=gen, progress=False)
        seconds[kind] = time.perf_counter() - t0
        if cfg.out:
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


def run_one(game, method, data, models, cfg: PolynomialExperimentConfig, seed: int) -> dict:
    torch.manual_seed(seed)  # the replay buffer's sampler draws from the global RNG
    gen = torch.Generator().manual_seed(seed)
    actor = BiasActor()
    loss = MADDPGLoss(actor, KnownRewardCritic(game.reward))
    # the offline data as the buffer's storage (a TensorStorage over it: no copy-in, and none of the
    # "Initialized LazyTensorStorage" INFO lines a lazy storage logs once per run into the progress bars)
    rb = TensorDictReplayBuffer(storage=TensorStorage(data.clone()), batch_size=cfg.batch_size)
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


def check_game_data(data: TensorDictBase, game) -> None:
    """Raise a ``ValueError`` naming the field when ``data`` is not transitions of ``game``'s layout."""
    need = {("agent", "action"): (2, 1), ("agent", "observation"): None, ("next", "agent", "reward"): (2, 1)}
    have = set(data.keys(True, True))
    missing = [k for k in need if k not in have]
    if missing:
        raise ValueError(f"polynomial-game data needs {missing} (the layout of make_polynomial_dataset); "
                         f"got {sorted(map(str, have))}")
    if data.batch_dims != 1:
        raise ValueError(f"polynomial-game data must be transitions [T], got batch size {list(data.batch_size)}")
    for key, shape in need.items():
        if shape is not None and tuple(data.get(key).shape[1:]) != shape:
            raise ValueError(f"{key}: expected [T, {', '.join(map(str, shape))}] (two agents, one action each), "
                             f"got {list(data.get(key).shape)}")
    a = data.get(("agent", "action"))
    if bool((a.abs() > 1).any()):
        raise ValueError(f"{game.name}: joint actions must lie in [-1, 1]^2 (max |a| = {float(a.abs().max()):.3f})")


def run_game(game: str | object, cfg: PolynomialExperimentConfig, data: TensorDictBase | None = None) -> dict:
    """Every method × seed of ``cfg`` on one polynomial game (paper Fig. 1-2).

    Args:
        game: a game name (``"multiplication"``, ``"twin_peaks"``) or a game object from
            :func:`torchrl_coda.envs.make_game`.
        cfg: the experiment's settings.
        data: your own offline transitions ``[T]`` in the layout of
            :func:`torchrl_coda.envs.make_polynomial_dataset` (joint actions in ``[-1, 1]^2``,
            rewards from the game); ``None``: ``cfg.dataset_size`` transitions of ``cfg.behaviour``.

    Returns:
        A JSON-able dict: the dataset's moments and analytic BRUD point, the diffusion fits' seconds,
        and per method every seed's path, returns and diagnostics.
    """
    torch.set_num_threads(1)
    game = make_game(game) if isinstance(game, str) else game
    name = game.name
    gen = torch.Generator().manual_seed(cfg.seed)
    if data is None:
        data = make_polynomial_dataset(game, PolynomialDatasetConfig(behaviour=cfg.behaviour, size=cfg.dataset_size), gen)
        origin = {"behaviour": cfg.behaviour, "size": cfg.dataset_size}
    else:
        check_game_data(data, game)
        origin = {"behaviour": "given", "size": int(data.shape[0])}
    actions = data["agent", "action"][:, :, 0]
    models, fit_seconds = fit_models(game, data, cfg, gen)
    result = {
        "game": name,
        "optima": game.optima,
        "optimal_return": game.optimal_return,
        "dataset": {**origin,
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
