"""How real are a model's MaMuJoCo windows? The realism report, judged by the simulator.

    python examples/mamujoco_realism.py --model runs/mamujoco/2halfcheetah/diffusion/Replay.pt --out outputs/realism --check
    python examples/mamujoco_realism.py --scenario 4ant --vault ../shared/datasets/mamujoco/4ant.vlt \
        --model runs/mamujoco_4ant/4ant/diffusion/Replay.pt --out outputs/realism_4ant --check

Samples ``--windows`` unguided windows from each of ``--seeds`` and runs the realism report on them and,
as its floor, on real windows of the held-out episodes: one-step re-simulation in MuJoCo
(state error in data std, reward error), each agent's observation against MaMuJoCo's map of the
state, lag-1 autocorrelation and step sizes per state channel, per-channel Wasserstein distances
and novelty against the training windows. ``--policies Good Medium`` adds pools guided by the
vault's behaviour actors at each of ``--scales``. Writes ``realism.json`` and ``realism.png`` to
``--out``; with ``--check`` it exits 1 when the unguided windows' mean over the seeds misses a
threshold (:class:`~torchrl_coda.realism.RealismThresholds.for_scenario`: 4Ant's kinematic bar is 0.15
std, 2HalfCheetah's 0.10). A model whose fit record (``<model>.json``) names another scenario, vault
or dataset, or whose layout is another scenario's, is refused with the field that differs.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from torchrl_coda import PolicyGuidance, TrajectoryDiffusion
from torchrl_coda.checkpoint import atomic_write_json
from torchrl_coda.cli import check_vault, config_from_args, fail, user_errors
from torchrl_coda.envs.mamujoco import SCENARIOS
from torchrl_coda.envs.mamujoco_physics import MuJoCoSimulator, mamujoco_observation_index
from torchrl_coda.modules.behaviour_actors import load_behaviour_actors
from torchrl_coda.realism import (
    RealismReference,
    RealismThresholds,
    held_out_split,
    realism_report,
    threshold_failures,
    vault_transitions,
)
from torchrl_coda.data.datasets import DEFAULT_VAULT


@dataclass
class RealismConfig:
    """Settings of one report.

    Args:
        model: the fitted ``TrajectoryDiffusion`` checkpoint.
        scenario: the MaMuJoCo scenario of the vault (``2halfcheetah``, ``4ant``): its simulator,
            observation map and thresholds.
        vault: the vault folder the model was fitted on.
        dataset: the vault uid (``Replay``, ``Medium``, ...).
        windows: unguided windows sampled for each seed's report.
        seeds: seeds of the sampler's noise (one report each; the check reads their mean).
        held_out_episodes: episodes held out of the model's fit (the same split as the fit's).
        policies: behaviour actors of the vault (``policies/<uid>_actor_<i>.pt``) that guide extra pools.
        scales: guidance scales lambda of those pools.
        guided_windows: windows per guided pool.
        check: exit 1 when the unguided windows miss a threshold.
        out: output folder (``realism.json``, ``realism.png``).
        threads: torch intra-op threads.
        sampler_steps: Heun steps of the sampler (0: the model's own, those it was fitted with; a run's
            ``--sampler-steps`` is a sampling choice, so judge a model at the run's value).
        sampler_churn_max: S_max of the sampler's churn (0: the model's own).
    """

    model: str = ""
    scenario: str = "2halfcheetah"
    vault: str = DEFAULT_VAULT
    dataset: str = "Replay"
    windows: int = 1000
    seeds: tuple[int, ...] = (0, 1, 2)
    held_out_episodes: int = 5
    policies: tuple[str, ...] = ()
    scales: tuple[float, ...] = (0.0, 0.6, 1.0, 3.0, 10.0)
    guided_windows: int = 500
    check: bool = False
    out: str = "outputs/realism"
    threads: int = 1
    sampler_steps: int = 0
    sampler_churn_max: float = 0.0

    def __post_init__(self):
        if not self.model:
            raise ValueError("--model is required: the checkpoint of a fitted TrajectoryDiffusion")
        if not Path(self.model).exists():
            raise ValueError(f"--model {self.model!r}: no such file")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"--scenario must be one of {sorted(SCENARIOS)}, got {self.scenario!r}")
        if not self.seeds:
            raise ValueError("--seeds needs at least one seed")
        for name in ("windows", "guided_windows", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        for name in ("sampler_steps", "sampler_churn_max"):
            if getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0 (0: the model's own), got {getattr(self, name)}")


def main(argv=None) -> dict:
    cfg = config_from_args(RealismConfig, argv, description=__doc__,
                           check=lambda kw: check_vault(kw["vault"], kw["dataset"]))
    torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    model = TrajectoryDiffusion.load(cfg.model)
    sampler = model.config.sampler
    sampler = dataclasses.replace(sampler, num_steps=cfg.sampler_steps or sampler.num_steps,
                                  S_max=cfg.sampler_churn_max or sampler.S_max)
    model.config = dataclasses.replace(model.config, sampler=sampler)
    try:
        check_model_matches(cfg, model)
    except ValueError as err:  # one line and status 2, as for any other bad flag
        fail(str(err))
    task, conf = SCENARIOS[cfg.scenario]
    fit, held_out = held_out_split(vault_transitions(cfg.vault, cfg.dataset), cfg.held_out_episodes)
    reference = RealismReference.from_transitions(fit, held_out, model.config.horizon,
                                                  observation_index=mamujoco_observation_index(task, conf))
    simulator = MuJoCoSimulator(task, conf)
    real = realism_report(reference.held_out_windows, reference, simulator=simulator)
    reports = [realism_report(model.sample(cfg.windows, generator=torch.Generator().manual_seed(seed)), reference,
                              simulator=simulator) for seed in tqdm(cfg.seeds, desc="unguided")]
    headlines = [r.headline() for r in reports]
    mean = {k: sum(h[k] for h in headlines) / len(headlines) for k in headlines[0] if headlines[0][k] is not None}
    thresholds = RealismThresholds.for_scenario(cfg.scenario)
    result = {"config": asdict(cfg), "model_config": model.config.to_dict(), "model_layout": model.layout.to_dict(),
              "model_step": model.step, "thresholds": asdict(thresholds), "real": real.summary(),
              "synthetic": reports[0].summary(), "synthetic_headlines": headlines, "synthetic_mean": mean,
              "failures": threshold_failures(mean, thresholds), "guided": {}}
    for uid in cfg.policies:
        actor = load_behaviour_actors(Path(cfg.vault) / "policies", uid)
        for scale in tqdm(cfg.scales, desc=f"guided by {uid}"):
            guidance = PolicyGuidance(actor, scale=scale)
            pool = model.sample(cfg.guided_windows, guidance=guidance if scale > 0 else None,
                                generator=torch.Generator().manual_seed(cfg.seeds[0] + 1))
            rep = realism_report(pool, reference, simulator=simulator, guidance=guidance, layout=model.layout)
            result["guided"].setdefault(uid, {})[str(scale)] = rep.summary()
    result["failures"] += guided_failures(result["guided"], thresholds)
    result["seconds"] = time.perf_counter() - t0
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "realism.json", result)
    (out / "table.md").write_text(markdown_tables(result))
    plot_report(result, out / "realism.png")
    print(json.dumps({"real": real.headline(), "synthetic_mean": mean, "failures": result["failures"]}))
    if cfg.check and result["failures"]:
        print("realism check failed: " + "; ".join(result["failures"]), file=sys.stderr)
        raise SystemExit(1)
    return result


def guided_failures(guided: dict, thresholds: RealismThresholds) -> list[str]:
    """Guided pools whose state error exceeds the unguided pool's (lambda 0, same actors and seed) by more
    than ``guided_ratio_1`` at lambda <= 1 or ``guided_ratio_3`` at lambda <= 3 (one line each)."""
    from torchrl_coda.realism import RealismReport

    bad = []
    for uid, pools in guided.items():
        if "0.0" not in pools:
            continue
        base = RealismReport(**pools["0.0"]).headline()["state_error"]
        for scale, rep in pools.items():
            lam = float(scale)
            limit = thresholds.guided_ratio_1 if lam <= 1 else thresholds.guided_ratio_3 if lam <= 3 else None
            ratio = RealismReport(**rep).headline()["state_error"] / base
            if limit is not None and ratio > limit:
                bad.append(f"guided by {uid} at lambda {scale}: state error {ratio:.3g} x the unguided pool's, needs <= {limit}")
    return bad


def check_model_matches(cfg: RealismConfig, model: TrajectoryDiffusion) -> None:
    """Refuse a model fitted for another scenario, vault or dataset (``ValueError`` naming the field).

    The fit record beside the model (``<model>.json``, written by ``mamujoco_fit_diffusion.py``) names
    what it was fitted on; without one, the layout still tells the scenario (its state and agent count).
    """
    task, conf = SCENARIOS[cfg.scenario]
    state_dim = MuJoCoSimulator(task, conf).state_dim
    n_agents = int(conf.split("x")[0])
    layout = model.layout
    if (layout.state_dim, layout.n_agents) != (state_dim, n_agents):
        raise ValueError(f"--model {cfg.model}: its layout has {layout.n_agents} agents and a state of "
                         f"{layout.state_dim} entries, --scenario {cfg.scenario} has {n_agents} and {state_dim}: "
                         "the model was fitted for another scenario; pass its --scenario or another --model")
    record = Path(cfg.model).with_suffix(".json")
    spec = json.loads(record.read_text()).get("spec") if record.exists() else None
    if not spec:
        return
    asked = {"scenario": cfg.scenario, "vault": Path(cfg.vault).name, "dataset": cfg.dataset}
    for field, value in asked.items():
        if field in spec and spec[field] != value:
            raise ValueError(f"--model {cfg.model} was fitted on {field} {spec[field]!r} (its record {record.name}), "
                             f"not --{field} {value!r}: pass --{field} {spec[field]} or the model of {value!r}")


HEADLINE = [("state_error", "state error (std)"), ("state_error_max_dim", "worst state dim (std)"),
            ("reward_error_rel", "reward error / reward std"), ("reward_bias_rel", "reward bias / reward std"),
            ("contact_error_rel", "contact error / state stays"), ("observation_mismatch", "obs mismatch (std)"), ("lag1_max_diff", "max lag-1 diff"),
            ("novelty_ratio", "novelty ratio"), ("w1_mean", "mean W1 (std)"), ("window_return_w1", "window-return W1 (std)")]


def markdown_tables(result: dict) -> str:
    """The headline numbers: real floor, each seed and their mean; then the guided pools."""
    def row(name, h):
        return f"| {name} | " + " | ".join("–" if h.get(k) is None else f"{h[k]:.3f}" for k, _ in HEADLINE) + " |"

    from torchrl_coda.realism import RealismReport

    cfg = result["config"]
    lines = [f"Unguided windows ({cfg['windows']} per seed) of `{cfg['model']}` on {cfg['dataset']}; "
             f"thresholds {result['thresholds']}; failures of the mean: {result['failures'] or 'none'}.", "",
             "| windows | " + " | ".join(label for _, label in HEADLINE) + " |", "|---|" + "---:|" * len(HEADLINE)]
    lines.append(row("real (held-out episodes)", RealismReport(**result["real"]).headline()))
    for seed, h in zip(cfg["seeds"], result["synthetic_headlines"]):
        lines.append(row(f"synthetic, seed {seed}", h))
    lines.append(row("**synthetic, mean**", result["synthetic_mean"]))
    for uid, pools in result["guided"].items():
        lines += ["", f"Pools of {cfg['guided_windows']} windows guided by the {uid} behaviour actors:", "",
                  "| λ | log-likelihood per action entry | state error (std) | × unguided | reward error / reward std |",
                  "|---:|---:|---:|---:|---:|"]
        unguided = RealismReport(**pools["0.0"]).headline()["state_error"] if "0.0" in pools else None
        for scale, rep in pools.items():
            h = RealismReport(**rep).headline()
            ratio = h["state_error"] / unguided if unguided else float("nan")
            lines.append(f"| {scale} | {h['log_likelihood']:.3f} | {h['state_error']:.3f} | {ratio:.2f} | "
                         f"{h['reward_error_rel']:.3f} |")
    return "\n".join(lines) + "\n"


def plot_report(result: dict, path: Path) -> None:
    """Per-dim state error, lag-1 autocorrelation and marginal distances: synthetic against real."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    syn, real = result["synthetic"], result["real"]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4))
    dims = range(len(syn["temporal"]["lag1"]))
    nan = lambda v: [float("nan") if x is None else x for x in v]  # noqa: E731 (constant dims: no std)
    if syn["physics"]:
        axes[0].bar([d - 0.2 for d in dims], nan(syn["physics"]["state_error_per_dim"]), 0.4, label="synthetic")
        axes[0].bar([d + 0.2 for d in dims], nan(real["physics"]["state_error_per_dim"]), 0.4, label="real (held out)")
        axes[0].set_title(f"one-step state error (RMS {syn['physics']['state_error_rms']:.3f} std)")
        axes[0].set_xlabel("state dim")
        axes[0].set_ylabel("RMS error / data std")
        axes[0].legend()
    axes[1].plot(dims, nan(syn["temporal"]["lag1"]), "o-", label="synthetic")
    axes[1].plot(dims, nan(syn["temporal"]["data_lag1"]), "s--", label="data")
    axes[1].set_title("lag-1 autocorrelation per state channel")
    axes[1].set_xlabel("state dim")
    axes[1].legend()
    names = syn["marginal"]["channels"]
    axes[2].bar(range(len(names)), syn["marginal"]["w1"], label="synthetic")
    axes[2].plot(range(len(names)), real["marginal"]["w1"], "k.", label="real (held out)")
    axes[2].set_title("per-channel W1 to the data (std units)")
    axes[2].set_xlabel("channel (state | actions | reward)")
    axes[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    with user_errors():  # a vault with truncated files: one line, not a traceback
        main()
