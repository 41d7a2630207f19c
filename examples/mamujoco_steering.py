"""On-policy steering on MaMuJoCo 2HalfCheetah (paper Fig. "On-policy steering", DESIGN §8.2).

Fits a trajectory diffusion model (H = 20, paper width 16) on an offline dataset, then samples
CODA trajectories guided toward two policies for a sweep of guidance scales lambda, and reports
the mean action log-likelihood of the samples under each policy: the Gaussian surrogate
``N(a; mu(o), 1)`` summed over the horizon and the agents (lambda = 0 is unguided diffusion).

* ``random``: a freshly initialised per-agent GRU actor (the paper's "Random");
* ``behaviour``: the dataset's own Good behaviour actors (``policies/Good_actor_<i>.pt`` beside the
  shared vaults; the paper's "Expert" is a trained learner), when those files exist.

Data: the shared vault ``../shared/datasets/mamujoco/2halfcheetah.vlt`` (``--uid``, default
Replay) when it exists, otherwise random-action rollouts of ``make_mamujoco_env``.

    python examples/mamujoco_steering.py --out outputs/steering
    python examples/mamujoco_steering.py --quick --out /tmp/steering       # smoke run
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from tqdm.auto import tqdm

from torchrl_coda import DiffusionConfig, PolicyGuidance, TrajectoryDiffusion
from torchrl_coda.cli import config_from_args
from torchrl_coda.data import load_vault
from torchrl_coda.diffusion.guidance import policy_log_prob
from torchrl_coda.diffusion.sampler import HeunSamplerConfig
from torchrl_coda.envs import make_mamujoco_env
from torchrl_coda.modules import GRUActor, GRUActorConfig
from torchrl_coda.utils import resolve_device

REPO = Path(__file__).resolve().parents[1]
VAULT = REPO.parent / "shared" / "datasets" / "mamujoco" / "2halfcheetah.vlt"


@dataclass
class Config:
    """Sweep settings (paper: H = 20, 2048 trajectories, 8 seeds; smaller here for a CPU)."""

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
    seed: int = 0
    device: str = "cpu"  # where the model samples and the policies run ("cuda", "auto")
    out: str = "outputs/steering"
    quick: bool = False

    def __post_init__(self):
        if self.quick:
            self.diffusion_steps, self.trajectories, self.seeds = 30, 16, 1
            self.scales, self.sampler_steps, self.random_episodes = (0.0, 1.0), 6, 2


def behaviour_policy(folder: Path, uid: str = "Good") -> TensorDictModule | None:
    """The dataset's deterministic actors (MLP 12 -> 128 -> 128 -> 3, tanh), one per agent."""
    files = [folder / f"{uid}_actor_{i}.pt" for i in range(2)]
    if not all(f.exists() for f in files):
        return None

    class PerAgent(nn.Module):
        def __init__(self):
            super().__init__()
            self.actors = nn.ModuleList()
            for f in files:
                net = nn.Sequential(nn.Linear(12, 128), nn.ReLU(), nn.Linear(128, 128), nn.ReLU(),
                                    nn.Linear(128, 3), nn.Tanh())
                net.load_state_dict(torch.load(f, weights_only=True))
                self.actors.append(net)

        def forward(self, obs):  # [*B, N, 12] -> [*B, N, 3]
            return torch.stack([a(obs[..., i, :]) for i, a in enumerate(self.actors)], -2)

    return TensorDictModule(PerAgent(), in_keys=[("agent", "observation")], out_keys=[("agent", "action")])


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
    data, source = offline_data(cfg)
    t0 = time.perf_counter()
    model = TrajectoryDiffusion.from_data(data, DiffusionConfig(
        horizon=cfg.horizon, lr=cfg.lr, batch_size=cfg.batch_size,
        sampler=HeunSamplerConfig(num_steps=cfg.sampler_steps)), device=cfg.device)
    losses = model.fit(steps=cfg.diffusion_steps, generator=torch.Generator().manual_seed(cfg.seed))
    fit_seconds = time.perf_counter() - t0
    model.save(os.path.join(cfg.out, "diffusion.pt"))

    policies = {"random": GRUActor(GRUActorConfig(n_agents=2, obs_dim=12, action_dim=3))}
    behaviour = behaviour_policy(Path(cfg.vault) / "policies")
    if behaviour is not None:
        policies["behaviour"] = behaviour
    policies = {name: p.to(model.device) for name, p in policies.items()}
    results = {name: {"mean": [], "stderr": [], "per_seed": []} for name in policies}
    runs = [(name, lam) for name in policies for lam in cfg.scales]
    for name, lam in tqdm(runs, desc="lambda sweep"):
        policy = policies[name]
        per_seed = []
        for s in range(cfg.seeds):
            g = torch.Generator().manual_seed(cfg.seed + 100 + s)
            guidance = PolicyGuidance(policy, lam) if lam > 0 else None
            windows = model.sample(cfg.trajectories, guidance=guidance, generator=g)
            per_seed.append(float(surrogate_log_likelihood(windows, policy).mean()))
        t = torch.tensor(per_seed)
        results[name]["per_seed"].append(per_seed)
        results[name]["mean"].append(float(t.mean()))
        results[name]["stderr"].append(float(t.std() / math.sqrt(len(per_seed))) if len(per_seed) > 1 else 0.0)

    report = {"config": dataclasses.asdict(cfg), "data": source, "fit_seconds": fit_seconds,
              "final_fit_loss": sum(losses[-50:]) / max(len(losses[-50:]), 1),
              "scales": list(cfg.scales), "log_likelihood": results}
    with open(os.path.join(cfg.out, "steering.json"), "w") as f:
        json.dump(report, f, indent=1)
    report["plot"] = plot(report, cfg.out)
    for name, r in results.items():
        print(name, " ".join(f"lambda={lam:g}: {m:.1f}" for lam, m in zip(cfg.scales, r["mean"])))
    return report


def plot(report: dict, out: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scales = report["scales"]
    x = [s if s > 0 else min(v for v in scales if v > 0) / 3 for s in scales] if len(scales) > 1 else scales
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, r in report["log_likelihood"].items():
        m, e = torch.tensor(r["mean"]), torch.tensor(r["stderr"])
        ax.plot(x, m, "o-", label=name)
        ax.fill_between(x, m - e, m + e, alpha=0.2)
    if len(scales) > 1:
        ax.set_xscale("log")
    ax.set_xlabel("guidance scale lambda (leftmost point: lambda = 0, unguided)")
    ax.set_ylabel("mean log-likelihood under the policy")
    ax.set_title(f"On-policy steering ({report['data']})", fontsize=9)
    ax.legend()
    fig.tight_layout()
    path = os.path.join(out, "steering.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def parse_args(argv=None) -> Config:
    return config_from_args(Config, argv, description=__doc__, check=lambda kw: resolve_device(kw["device"]))


if __name__ == "__main__":
    main(parse_args())
