"""On-policy steering on MaMuJoCo 2HalfCheetah (paper Fig. "On-policy steering", DESIGN §8.2).

Fits a trajectory diffusion model (H = 20, the paper's settings: ``DiffusionConfig.paper``, width 16)
on an offline dataset, then samples CODA trajectories guided toward two policies for a sweep of
guidance scales lambda, and reports the mean action log-likelihood of the samples under each
policy: the Gaussian surrogate ``N(a; mu(o), 1)`` summed over the horizon and the agents
(lambda = 0 is unguided diffusion).

* ``random``: a freshly initialised per-agent GRU actor (the paper's "Random");
* ``behaviour``: the dataset's own Good behaviour actors (``policies/Good_actor_<i>.pt`` beside the
  shared vaults; the paper's "Expert" is a trained learner), when those files exist.

Beside the sweep, for each policy and seed, the adaptive scale (``AdaptiveScale``: a probe of
``--probe-trajectories`` per lambda of ``--adaptive-grid``, realism by the observation/state
consistency learned from the vault) picks lambda and generates the same number of trajectories;
the JSON records each choice, the probe's likelihoods and realism, and its seconds. ``--before``
also sweeps the score as it was taken before the guidance fix at the bounds (through the CDF normaliser), for the
before/after figure.

Data: the shared vault ``../shared/datasets/mamujoco/2halfcheetah.vlt`` (``--uid``, default
Replay) when it exists, otherwise random-action rollouts of ``make_mamujoco_env``.

    python examples/mamujoco_steering.py --out outputs/steering
    python examples/mamujoco_steering.py --before --out outputs/steering   # + the old score
    python examples/mamujoco_steering.py --quick --out /tmp/steering       # smoke run
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from tqdm.auto import tqdm

from torchrl_coda import DiffusionConfig, PolicyGuidance, TrajectoryDiffusion
from torchrl_coda.checkpoint import atomic_write_json
from torchrl_coda.cli import check_vault, config_from_args, user_errors
from torchrl_coda.data import load_vault
from torchrl_coda.diffusion.guidance import policy_log_prob
from torchrl_coda.envs import make_mamujoco_env
from torchrl_coda.modules import GRUActor, GRUActorConfig
from torchrl_coda.modules.behaviour_actors import load_behaviour_actors
from torchrl_coda.replay.synthetic import AdaptiveScale, SyntheticConfig, SyntheticSource
from torchrl_coda.utils import resolve_device

REPO = Path(__file__).resolve().parents[1]
VAULT = REPO.parent / "shared" / "datasets" / "mamujoco" / "2halfcheetah.vlt"


@dataclass
class Config:
    """Sweep settings (paper: H = 20, 2048 trajectories, 8 seeds; smaller here for a CPU).

    Args:
        vault: the vault folder; when it is absent the data are random-action rollouts instead.
        uid: the vault's dataset the model is fitted on (``Replay``, ``Good``, ``Medium``, ``Poor``).
        horizon: window length H of the diffusion model.
        diffusion_steps: fit steps of the diffusion model.
        batch_size: windows per fit step.
        lr: Adam learning rate of the fit.
        scales: guidance scales lambda of the sweep (0: unguided diffusion).
        trajectories: trajectories sampled per (policy, lambda, seed), and per adaptive round.
        seeds: sampling seeds per (policy, lambda); the plot shows their mean and standard error.
        sampler_steps: Heun steps of the sampler.
        random_episodes: 200-step random-action episodes of the fallback data (vault absent).
        adaptive_grid: candidate lambdas of the adaptive scale (increasing, starting at 0).
        probe_trajectories: trajectories the adaptive scale samples per candidate lambda.
        realism_tolerance: the adaptive scale admits a lambda whose realism mismatch is at most
            ``1 + realism_tolerance`` times lambda = 0's.
        before: also sweep the score taken through the CDF normaliser (as before the guidance fix at the bounds).
        seed: seed of the fit, the random actor and the sampling seeds.
        device: where the model samples and the policies run (``cpu``, ``cuda``, ``auto``).
        out: output folder (``steering.json``, ``steering.png``, ``diffusion.pt``).
        quick: tiny settings for a smoke run (overrides the sizes above).
    """

    vault: str = str(VAULT)
    uid: str = "Replay"
    horizon: int = 20
    diffusion_steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    scales: tuple[float, ...] = (0.0, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0)
    trajectories: int = 256
    seeds: int = 3
    sampler_steps: int = 40
    random_episodes: int = 10  # fallback dataset when the vault is absent
    adaptive_grid: tuple[float, ...] = AdaptiveScale.grid
    probe_trajectories: int = AdaptiveScale.probe_trajectories
    realism_tolerance: float = AdaptiveScale.realism_tolerance
    before: bool = False  # also sweep the score through the CDF normaliser (before the guidance fix at the bounds)
    seed: int = 0
    device: str = "cpu"  # where the model samples and the policies run ("cuda", "auto")
    out: str = "outputs/steering"
    quick: bool = False

    def __post_init__(self):
        if self.quick:
            self.diffusion_steps, self.trajectories, self.seeds = 30, 16, 1
            self.scales, self.sampler_steps, self.random_episodes = (0.0, 1.0), 6, 2
            self.adaptive_grid, self.probe_trajectories = (0.0, 1.0), 8


class ThroughNormaliser(PolicyGuidance):
    """The score before the guidance fix at the bounds, for the before/after comparison: differentiated w.r.t. the
    normalised actions through the inverse CDF (zero on the flat segments at +-1), NaN/inf
    set to zero."""

    def gradient(self, denoised, layout, normalizer):
        acts, obs_sl = layout.action_channels, layout.slice("observation")
        z = denoised.detach()
        obs = normalizer.inverse(z[:, obs_sl], obs_sl)
        with torch.enable_grad():
            z_act = z[:, acts].clone().requires_grad_(True)
            act = normalizer.inverse(z_act, acts)
            logp = self.trajectory_log_prob(self._inputs(obs, act, None, layout), layout)
            (g,) = torch.autograd.grad(logp.sum(), z_act)
        return torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0)


def behaviour_policy(folder: Path, uid: str = "Good") -> TensorDictModule | None:
    """The dataset's deterministic actors (MLP 12 -> 128 -> 128 -> 3, tanh), one per agent (``None`` if absent)."""
    try:
        return load_behaviour_actors(folder, uid)
    except FileNotFoundError:
        return None


def offline_data(cfg: Config):
    if Path(cfg.vault).exists():
        return load_vault(cfg.vault, cfg.uid), f"vault {Path(cfg.vault).name}/{cfg.uid}"
    env = make_mamujoco_env(seed=cfg.seed, max_steps=200)
    parts = [env.rollout(200, break_when_any_done=True) for _ in range(cfg.random_episodes)]
    env.close()
    return torch.cat(parts), f"random rollouts ({cfg.random_episodes} x 200 steps)"


def surrogate_log_likelihood(windows, policy) -> torch.Tensor:
    """``[n]`` sum over horizon and agents of ``log N(a; mu(o), I)`` (the full Gaussian density)."""
    td = windows.select(("agent", "observation"), ("agent", "action")).clone()
    is_init = torch.zeros(*td.shape, 1, dtype=torch.bool, device=td.device)
    is_init[:, 0] = True  # each window is one sequence for the recurrent actor
    td.set("is_init", is_init)
    lp = policy_log_prob(policy, td, ("agent", "action"))  # [n, H]: -||a - mu(o)||^2 / 2
    dims = windows["agent", "action"][0].numel()
    return lp.sum(1) - 0.5 * dims * math.log(2 * math.pi)


def main(cfg: Config) -> dict:
    os.makedirs(cfg.out, exist_ok=True)
    torch.manual_seed(cfg.seed)
    data, source_name = offline_data(cfg)
    t0 = time.perf_counter()
    # the paper's settings (width 16, CDF normaliser, ...): the committed steering figures were made with them
    model = TrajectoryDiffusion.from_data(data, DiffusionConfig.paper(
        horizon=cfg.horizon, lr=cfg.lr, batch_size=cfg.batch_size,
        sampler={"num_steps": cfg.sampler_steps}), device=cfg.device)
    losses = model.fit(steps=cfg.diffusion_steps, generator=torch.Generator().manual_seed(cfg.seed))
    fit_seconds = time.perf_counter() - t0
    model.save(os.path.join(cfg.out, "diffusion.pt"))

    policies = {"random": GRUActor(GRUActorConfig(n_agents=2, obs_dim=12, action_dim=3))}
    behaviour = behaviour_policy(Path(cfg.vault) / "policies")
    if behaviour is not None:
        policies["behaviour"] = behaviour
    policies = {name: p.to(model.device) for name, p in policies.items()}

    def sweep(guidance_cls) -> dict:
        results = {name: {"mean": [], "stderr": [], "per_seed": []} for name in policies}
        runs = [(name, lam) for name in policies for lam in cfg.scales]
        for name, lam in tqdm(runs, desc=f"lambda sweep ({guidance_cls.__name__})"):
            policy = policies[name]
            per_seed = []
            for s in range(cfg.seeds):
                g = torch.Generator().manual_seed(cfg.seed + 100 + s)
                guidance = guidance_cls(policy, lam) if lam > 0 else None
                windows = model.sample(cfg.trajectories, guidance=guidance, generator=g)
                per_seed.append(float(surrogate_log_likelihood(windows, policy).mean()))
            results[name]["per_seed"].append(per_seed)
            results[name]["mean"].append(sum(per_seed) / len(per_seed))
            results[name]["stderr"].append(_stderr(per_seed))
        return results

    results = sweep(PolicyGuidance)
    before = sweep(ThroughNormaliser) if cfg.before else None

    adaptive = {}
    for name, policy in tqdm(policies.items(), desc="adaptive lambda"):
        rounds, lls = [], []
        for s in range(cfg.seeds):
            source = SyntheticSource(
                model, guidance=PolicyGuidance(policy),
                adaptive=AdaptiveScale(grid=cfg.adaptive_grid, probe_trajectories=cfg.probe_trajectories,
                                       realism_tolerance=cfg.realism_tolerance),
                config=SyntheticConfig(num_trajectories=cfg.trajectories),
                generator=torch.Generator().manual_seed(cfg.seed + 100 + s))
            windows = source.generate_windows()
            lls.append(float(surrogate_log_likelihood(windows, policy).mean()))
            rounds.append(source.last_round)
        adaptive[name] = {
            "chosen": [r["guidance_scale"] for r in rounds], "log_likelihood": lls,
            "mean": sum(lls) / len(lls), "stderr": _stderr(lls), "rounds": rounds,
            "probe_seconds": [r["probe_seconds"] for r in rounds],
            "generate_seconds": [r["seconds"] for r in rounds],
        }

    report = {"config": dataclasses.asdict(cfg), "data": source_name, "fit_seconds": fit_seconds,
              "final_fit_loss": sum(losses[-50:]) / max(len(losses[-50:]), 1),
              "scales": list(cfg.scales), "log_likelihood": results, "adaptive": adaptive}
    if before is not None:
        report["log_likelihood_through_normaliser"] = before
    atomic_write_json(os.path.join(cfg.out, "steering.json"), report)
    report["plot"] = plot(report, cfg.out)
    for name, r in results.items():
        print(name, " ".join(f"lambda={lam:g}: {m:.1f}" for lam, m in zip(cfg.scales, r["mean"])))
        if before is not None:
            print("  before (through the normaliser): " + " ".join(f"{m:.1f}" for m in before[name]["mean"]))
        a = adaptive[name]
        print(f"  adaptive: lambda = {a['chosen']}, log-likelihood {a['mean']:.1f} +- {a['stderr']:.1f}, "
              f"probe {sum(a['probe_seconds']) / len(a['probe_seconds']):.1f} s vs generation "
              f"{sum(a['generate_seconds']) / len(a['generate_seconds']):.1f} s per round")
    return report


def _stderr(values) -> float:
    """Standard error of the mean over seeds (0 for one seed)."""
    t = torch.tensor(values)
    return float(t.std() / math.sqrt(len(values))) if len(values) > 1 else 0.0


def plot(report: dict, out: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scales = report["scales"]
    positive = [v for v in scales if v > 0]
    zero_at = min(positive) / 3 if positive else 1.0

    def xs(values):
        return [v if v > 0 else zero_at for v in values]

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    before = report.get("log_likelihood_through_normaliser")
    for k, (name, r) in enumerate(report["log_likelihood"].items()):
        color = f"C{k}"
        m, e = torch.tensor(r["mean"]), torch.tensor(r["stderr"])
        ax.plot(xs(scales), m, "o-", color=color, label=name)
        ax.fill_between(xs(scales), m - e, m + e, color=color, alpha=0.2)
        if before is not None:
            ax.plot(xs(scales), before[name]["mean"], "s--", color=color, alpha=0.6, ms=3,
                    label=f"{name}, before (score through the normaliser)")
        a = report["adaptive"].get(name)
        if a is not None:
            ax.plot(xs(a["chosen"]), a["log_likelihood"], "*", color=color, ms=13, mec="k",
                    label=f"{name}, adaptive lambda")
    if len(scales) > 1:
        ax.set_xscale("log")
    ax.set_xlabel("guidance scale lambda (leftmost point: lambda = 0, unguided)")
    ax.set_ylabel("mean log-likelihood under the policy")
    ax.set_title(f"On-policy steering ({report['data']})", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = os.path.join(out, "steering.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _check(kw: dict) -> None:
    """Fail before any work on a dataset the vault lacks (an absent vault is the fallback) or e.g. CUDA absent."""
    if Path(kw["vault"]).exists():
        check_vault(kw["vault"], kw["uid"], uid_flag="--uid")
    resolve_device(kw["device"])


def parse_args(argv=None) -> Config:
    return config_from_args(Config, argv, description=__doc__, check=_check)


if __name__ == "__main__":
    with user_errors():  # a vault with truncated files: one line, not a traceback
        main(parse_args())
