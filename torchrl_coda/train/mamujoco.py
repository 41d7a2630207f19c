"""One MaMuJoCo offline run: MADDPG+BC (or BC alone) on a vault, with or without synthetic data.

``train_mamujoco(config)`` is what ``examples/mamujoco_train.py`` runs (DESIGN §8.3, paper Algorithm 2):

1. the vault as a TorchRL replay buffer of ``[batch_size, seq_len]`` windows (``VaultDataset`` +
   ``SliceSampler``), checked against the real env's specs;
2. ``method="none"``: offline data only; ``"diffusion"``: a ``CODATransform`` mixing *unguided*
   synthetic windows (SynthER-style) into every batch; ``"coda"``: the same transform with policy
   guidance toward the live actor. The diffusion model (horizon ``seq_len + 1``) is fitted once per
   dataset by :func:`fit_or_load_diffusion` and read from its checkpoint by every run;
3. ``learner="maddpg_bc"``: :class:`~torchrl_coda.objectives.MADDPGBCLoss` (BRUD, twin critics, Adam
   3e-4, ``SoftUpdate`` τ 0.005); ``"bc"``: the same actor on the BC term alone;
4. a deterministic evaluation of ``eval_episodes`` episodes on the real env every ``eval_every``
   updates, stepping the GRU through each episode (``TensorDictPrimer`` + ``env.rollout``).

Logs go through a TorchRL ``CSVLogger`` (``<run_dir>/csv``); ``<run_dir>/summary.json`` holds the
config, every logged scalar, every evaluation and the timings, and ``curve.png`` the learning curve.
``<run_dir>/checkpoint.pt`` (atomic, every ``checkpoint_every`` updates, and on SIGINT/SIGTERM) holds
everything a resumed run needs to continue exactly as the uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import SoftUpdate
from tqdm.auto import tqdm

from torchrl_coda.checkpoint import atomic_save, install_deferring_handlers, load_checkpoint
from torchrl_coda.data.datasets import DEFAULT_VAULT, VaultDataset, open_vault
from torchrl_coda.data.keys import SYNTHETIC
from torchrl_coda.data.normalization import NORMALIZERS
from torchrl_coda.data.vault import check_vault_specs
from torchrl_coda.diffusion.config import LR_SCHEDULES
from torchrl_coda.diffusion.guidance import PolicyGuidance, pool_log_likelihood
from torchrl_coda.envs.mamujoco import SCENARIOS, make_mamujoco_env
from torchrl_coda.modules.critics import TwinCritic, TwinCriticConfig
from torchrl_coda.modules.gru_actor import GRUActor, GRUActorConfig
from torchrl_coda.objectives.maddpg_bc import BCLoss, MADDPGBCConfig, MADDPGBCLoss
from torchrl_coda.replay.transforms import CODATransform
from torchrl_coda.realism import realism_report
from torchrl_coda.train.mamujoco_diffusion import (  # noqa: F401 (diffusion_config: re-exported)
    adaptive_scale,
    diffusion_config,
    fit_or_load_diffusion,
    realism_judge,
)
from torchrl_coda.utils import resolve_device

__all__ = [
    "METHODS",
    "LEARNERS",
    "MaMuJoCoTrainConfig",
    "train_mamujoco",
    "fit_or_load_diffusion",
    "diffusion_config",
    "evaluate_actor",
    "run_dir",
    "arm_name",
    "code_version",
]

METHODS = ("none", "diffusion", "coda")
LEARNERS = ("maddpg_bc", "bc")
SAMPLING_PRECISIONS = ("float32", "bfloat16")  # DiffusionConfig.autocast None / "bfloat16"
DIFFUSION_OBSERVATIONS = ("derived", "channels")
CHECKPOINT_FORMAT = 1


@dataclass
class MaMuJoCoTrainConfig:
    """One (dataset, method, learner, seed) run. Defaults: paper / OG-MARL values, CPU budget.

    Args:
        vault: vault folder (``<vault_name>.vlt``).
        dataset: vault uid (``Replay``, ``Good``, ``Medium``, ``Poor``).
        scenario: named MaMuJoCo scenario of :data:`~torchrl_coda.envs.mamujoco.SCENARIOS`.
        method: ``"none"``, ``"diffusion"`` (unguided synthetic data) or ``"coda"`` (policy-guided).
        learner: ``"maddpg_bc"`` or ``"bc"`` (BC term alone).
        updates: gradient updates (the budget knob).
        batch_size: windows per batch (OG-MARL: 32-64).
        seq_len: window length L (OG-MARL: 20).
        actor_lr: Adam learning rate of the actor (3e-4).
        critic_lr: Adam learning rate of the critics (3e-4).
        alpha: TD3+BC coefficient α (2.5).
        eval_every: updates between evaluations (and one at the end).
        eval_episodes: episodes per evaluation (paper: 10).
        eval_seed: seed of the first evaluation episode (episode k uses ``eval_seed + k``; the same
            episodes at every evaluation and for every run).
        env_max_steps: evaluation episode length (the task's time limit: 1000).
        log_every: updates between logged training scalars.
        checkpoint_every: updates between checkpoints.
        seed: seed of the networks' initialisation, of batch sampling and of generation.
        device: learner and diffusion device (``"cpu"``, ``"cuda"``, ``"auto"``).
        threads: torch intra-op threads of this run.
        out_dir: root of the run folders (``<out_dir>/<dataset>/<arm>/seed<k>``, :func:`arm_name`).
        diffusion_path: the fitted model (default ``<out_dir>/diffusion/<dataset>.pt``).
        diffusion_fit_steps: fit steps when the model has to be fitted (the paper's "10,000 training
            epochs" on a GPU; here the realism ablation's choice, ``docs/realism.md``).
        diffusion_batch_size: windows per fit step (256 here; paper: 1000).
        diffusion_lr: Adam learning rate of the fit.
        diffusion_lr_schedule: ``"cosine"`` (decays to 0 over the fit; the ablation's choice: better
            coverage of rare behaviour) or ``"constant"`` (the paper's).
        diffusion_p_mean: EDM's P_mean, the mean of the training ``ln sigma``. EDM's -1.2 is set for
            data of std 0.5; the z-scored windows have std ~1, and -0.5 = -1.2 + ln 2 trains at the same
            noise levels relative to the data.
        diffusion_width: U-Net width. The paper's "U-Net embedding 16" learns little joint structure
            on 2HalfCheetah (one-step state error 1.47 data std); 64 is the realism ablation's choice.
        diffusion_observations: ``"derived"``: generate state, actions and reward, and derive each
            agent's observation from the state by MaMuJoCo's observation map (consistent by
            construction); ``"channels"``: generate observations as channels of their own (the paper's).
        diffusion_normalizer: ``"standard"`` (per-channel z-score, the ablation's choice) or ``"cdf"``
            (the paper's CDF + logit normaliser).
        diffusion_held_out_episodes: episodes of the vault left out of the fit (evenly spread): the
            validation loss, the realism reference's held-out windows and its novelty floor.
        diffusion_realism_every: fit steps between validation loss + realism report (``0``: off).
        diffusion_realism_windows: unguided windows of each realism report during the fit.
        sampler_steps: Heun steps (paper: 40).
        sampler_churn_max: S_max of the sampler's churn: stochastic steps only below this noise level
            (EDM / the paper's samplers: 50). Lower keeps the high-noise steps, where a window's mode is
            chosen, deterministic (better coverage of rare behaviour), and still corrects the low-noise
            ones (physics); the realism ablation's choice, ``docs/realism.md``.
        ratio: synthetic fraction α of each batch (paper Algorithm 2's mix ratio).
        refresh_every: updates between generation rounds.
        pool_size: windows generated per round (paper: 1000).
        guidance_scale: λ of policy guidance, a number or ``"auto"`` (the adaptive choice, judged by
            the simulator's one-step state error: :func:`~torchrl_coda.train.mamujoco_diffusion.adaptive_scale`).
        sampling_precision: ``"float32"`` or ``"bfloat16"``: the diffusion network's forwards when
            this run generates (``DiffusionConfig.autocast``; for GPUs). The shared model is fitted
            in float32 whichever run fits it.
    """

    vault: str = DEFAULT_VAULT
    dataset: str = "Replay"
    scenario: str = "2halfcheetah"
    method: str = "none"
    learner: str = "maddpg_bc"
    updates: int = 20_000
    batch_size: int = 32
    seq_len: int = 20
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha: float = 2.5
    eval_every: int = 5000
    eval_episodes: int = 10
    eval_seed: int = 10_000
    env_max_steps: int = 1000
    log_every: int = 100
    checkpoint_every: int = 1000
    seed: int = 0
    device: str = "cpu"
    threads: int = 1
    out_dir: str = "runs/mamujoco"
    diffusion_path: str = ""
    diffusion_fit_steps: int = 8000
    diffusion_batch_size: int = 256
    diffusion_lr: float = 1e-3
    diffusion_lr_schedule: str = "cosine"
    diffusion_p_mean: float = -0.5
    diffusion_width: int = 64
    diffusion_observations: str = "derived"
    diffusion_normalizer: str = "standard"
    diffusion_held_out_episodes: int = 5
    diffusion_realism_every: int = 500
    diffusion_realism_windows: int = 200
    sampler_steps: int = 40
    sampler_churn_max: float = 5.0
    ratio: float = 0.5
    refresh_every: int = 2000
    pool_size: int = 1000
    guidance_scale: str = "0.6"
    sampling_precision: str = "float32"

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.learner not in LEARNERS:
            raise ValueError(f"learner must be one of {LEARNERS}, got {self.learner!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {sorted(SCENARIOS)}, got {self.scenario!r}")
        for name in ("updates", "batch_size", "seq_len", "eval_every", "log_every", "checkpoint_every",
                     "refresh_every", "pool_size", "threads", "sampler_steps", "diffusion_width", "env_max_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.sampler_churn_max > 0:
            raise ValueError(f"sampler_churn_max must be > 0, got {self.sampler_churn_max}")
        if self.diffusion_observations not in DIFFUSION_OBSERVATIONS:
            raise ValueError(f"diffusion_observations must be one of {DIFFUSION_OBSERVATIONS}, "
                             f"got {self.diffusion_observations!r}")
        if self.diffusion_lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"diffusion_lr_schedule must be one of {LR_SCHEDULES}, got {self.diffusion_lr_schedule!r}")
        if self.diffusion_normalizer not in NORMALIZERS:
            raise ValueError(f"diffusion_normalizer must be one of {NORMALIZERS}, got {self.diffusion_normalizer!r}")
        for name in ("diffusion_held_out_episodes", "diffusion_realism_every", "diffusion_realism_windows"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.eval_episodes < 0:
            raise ValueError(f"eval_episodes must be >= 0, got {self.eval_episodes}")
        if not 0.0 <= self.ratio <= 1.0:
            raise ValueError(f"ratio must be in [0, 1], got {self.ratio}")
        if self.sampling_precision not in SAMPLING_PRECISIONS:
            raise ValueError(f"sampling_precision must be one of {SAMPLING_PRECISIONS}, got {self.sampling_precision!r}")
        if self.guidance_scale != "auto":
            try:
                scale = float(self.guidance_scale)
            except ValueError:
                raise ValueError(f"guidance_scale must be a number or 'auto', got {self.guidance_scale!r}") from None
            if not (math.isfinite(scale) and scale >= 0):
                raise ValueError(f"guidance_scale must be finite and >= 0, got {scale}")

    @property
    def name(self) -> str:
        """The run's arm: ``<learner>-<method>``, and for CODA its guidance scale (``maddpg_bc-coda-auto``)."""
        return arm_name(self.learner, self.method, self.guidance_scale)

    def model_path(self) -> Path:
        return Path(self.diffusion_path) if self.diffusion_path else Path(self.out_dir) / "diffusion" / f"{self.dataset}.pt"


def arm_name(learner: str, method: str, guidance_scale: str | float = "0.6") -> str:
    """``<learner>-<method>``; CODA arms add their λ (``"auto"`` or a number as ``%g``), so two λ never share
    a run folder or a summary cell. Unconditional diffusion samples at λ = 0 whatever the field says."""
    if method != "coda":
        return f"{learner}-{method}"
    scale = guidance_scale if str(guidance_scale) == "auto" else f"{float(guidance_scale):g}"
    return f"{learner}-{method}-{scale}"


def run_dir(cfg: MaMuJoCoTrainConfig) -> Path:
    """``<out_dir>/<dataset>/<arm>/seed<k>`` (the arm: :func:`arm_name`)."""
    return Path(cfg.out_dir) / cfg.dataset / cfg.name / f"seed{cfg.seed}"


# ------------------------------------------------------------------ data and env


def load_windows(cfg: MaMuJoCoTrainConfig) -> VaultDataset:
    """The vault as a buffer of ``[batch_size, seq_len]`` windows (never crossing an episode end)."""
    return open_vault(cfg.vault, cfg.dataset, batch_size=cfg.batch_size, slice_len=cfg.seq_len)


def check_data_against_env(batch: TensorDictBase, env) -> dict:
    """Raise a ``ValueError`` naming the field when the vault does not fit the learner or the env.

    Returns:
        The per-step sizes ``{"state", "observation", "action"}``.
    """
    need = ["state", ("agent", "observation"), ("agent", "action"), ("next", "agent", "reward"),
            ("next", "done"), ("next", "terminated")]
    have = set(batch.keys(True, True))
    missing = [k for k in need if k not in have]
    if missing:
        raise ValueError(f"the vault has no field(s) {missing}, which MADDPG+BC needs "
                         f"(fields: {sorted(map(str, have))})")
    check_vault_specs(batch, env)
    nb = batch.batch_dims
    return {"state": list(batch["state"].shape[nb:]), "observation": list(batch["agent", "observation"].shape[nb:]),
            "action": list(batch["agent", "action"].shape[nb:])}


def make_env(cfg: MaMuJoCoTrainConfig, seed: int | None = None):
    scenario, conf = SCENARIOS[cfg.scenario]
    return make_mamujoco_env(scenario, conf, seed=seed, episode_seeds=seed is not None, max_steps=cfg.env_max_steps)


@torch.no_grad()
def evaluate_actor(actor: GRUActor, env, episodes: int) -> list[float]:
    """Team return of ``episodes`` deterministic episodes (GRU state carried by the env's primer)."""
    returns = []
    with set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(False):
        for _ in range(episodes):
            ro = env.rollout(10_000, actor, break_when_any_done=True)
            returns.append(float(ro["next", "agent", "reward"][..., 0, 0].sum()))
    return returns


# ------------------------------------------------------------------ diffusion model


# ------------------------------------------------------------------ the run


class _Run:
    """The learner, data, transform and bookkeeping of one run (kept together for checkpoints)."""

    def __init__(self, cfg: MaMuJoCoTrainConfig):
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.data = load_windows(cfg)
        env = make_env(cfg)  # only its specs: every evaluation builds its own seeded env
        probe = self.data.sample()
        self.sizes = check_data_against_env(probe, env)
        env.close()
        n, o = probe["agent", "observation"].shape[-2:]
        a, s = probe["agent", "action"].shape[-1], probe["state"].shape[-1]
        self.actor = GRUActor(GRUActorConfig(n, o, a)).to(self.device)
        if cfg.learner == "maddpg_bc":
            critic = TwinCritic(TwinCriticConfig(s, n, a)).to(self.device)
            self.loss = MADDPGBCLoss(self.actor, critic, MADDPGBCConfig(alpha=cfg.alpha))
            self.opt_critic = torch.optim.Adam(list(self.loss.qvalue_network_params.values(True, True)), lr=cfg.critic_lr)
            self.updater = SoftUpdate(self.loss, tau=self.loss.config.tau)
        else:
            self.loss, self.opt_critic, self.updater = BCLoss(self.actor), None, None
        self.opt_actor = torch.optim.Adam(list(self.loss.actor_network_params.values(True, True)), lr=cfg.actor_lr)
        self.transform = None
        self.judge = None
        self.diffusion_info = None
        self.guidance = None
        if cfg.method != "none":
            model, self.diffusion_info = fit_or_load_diffusion(cfg, self.data, progress=False)
            guided = cfg.method == "coda"
            self.judge = realism_judge(cfg, self.data)  # judges the pools and, with "auto", each probed λ
            scale = adaptive_scale(model, self.judge) if cfg.guidance_scale == "auto" else float(cfg.guidance_scale)
            self.transform = CODATransform(
                model, self.actor if guided else None, ratio=cfg.ratio,
                refresh_every=cfg.refresh_every, num_trajectories=cfg.pool_size,
                guidance_scale=scale if guided else 0.0,  # "diffusion": unguided (SynthER-style)
                generator=torch.Generator().manual_seed(cfg.seed),
            )
            self.transform.attach(self.data)  # appended, and priority updates skip synthetic rows
            # the on-policy log-likelihood of the pool is scored with the guidance's own log-density
            self.guidance = PolicyGuidance(self.actor, 1.0)
            self.model = model
        self.step = 0
        self.history: list[dict] = []
        self.evals: list[dict] = []
        self.refreshes: list[dict] = []
        self.seconds = {"train": 0.0, "eval": 0.0, "generation": 0.0}

    # -------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "config": dataclasses.asdict(self.cfg),
            "step": self.step,
            "loss": self.loss.state_dict(),
            "opt_actor": self.opt_actor.state_dict(),
            "opt_critic": None if self.opt_critic is None else self.opt_critic.state_dict(),
            "transform": None if self.transform is None else self.transform.get_extra_state(),
            "rng": torch.get_rng_state(),
            "history": self.history,
            "evals": self.evals,
            "refreshes": self.refreshes,
            "seconds": self.seconds,
        }

    def load_state_dict(self, state: dict) -> None:
        saved = {k: v for k, v in state["config"].items() if k not in ("updates", "device", "threads")}
        now = {k: v for k, v in dataclasses.asdict(self.cfg).items() if k in saved}
        if saved != now:
            diff = sorted(k for k in saved if saved[k] != now.get(k))
            raise ValueError(f"the checkpoint was written by another configuration (fields {diff} differ); "
                             "use another out_dir or delete the run folder")
        self.step = int(state["step"])
        self.loss.load_state_dict(state["loss"])
        self.opt_actor.load_state_dict(state["opt_actor"])
        if self.opt_critic is not None:
            self.opt_critic.load_state_dict(state["opt_critic"])
        if self.transform is not None:
            self.transform.set_extra_state(state["transform"])
        torch.set_rng_state(state["rng"])
        self.history, self.evals = state["history"], state["evals"]
        self.refreshes, self.seconds = state["refreshes"], state["seconds"]

    # -------------------------------------------------------------- one update
    def update(self) -> dict:
        refreshes_before = None if self.transform is None else self.transform.num_refreshes
        old_pool = None if self.transform is None else self.transform._windows
        t0 = time.perf_counter()
        batch = self.data.sample().to(self.device)
        t_sample = time.perf_counter() - t0
        if self.transform is not None and self.transform.num_refreshes != refreshes_before:
            self.seconds["generation"] += t_sample
            self._log_refresh(old_pool, t_sample)
        out = self.loss(batch)
        total = out["loss_actor"] + (out["loss_qvalue"] if "loss_qvalue" in out.keys() else 0.0)
        self.opt_actor.zero_grad(set_to_none=True)
        if self.opt_critic is not None:
            self.opt_critic.zero_grad(set_to_none=True)
        total.backward()
        self.opt_actor.step()
        if self.opt_critic is not None:
            self.opt_critic.step()
            self.updater.step()
        self.step += 1
        return {"out": out, "batch": batch}

    def _pool_log_likelihood(self, windows) -> float:
        """``Σ_t Σ_i log N(a; μ_i(o), 1) / (L N A)`` over steps 0..L-1, nats per action entry
        (:func:`~torchrl_coda.diffusion.guidance.pool_log_likelihood`, the refresh schedule's scoring)."""
        return pool_log_likelihood(self.guidance, windows.to(self.device), self.model.layout, steps=self.cfg.seq_len)

    def _log_refresh(self, old_pool, seconds: float) -> None:
        entry = {"step": self.step, "seconds": seconds, "pool_logp": self._pool_log_likelihood(self.transform._windows)}
        last = getattr(self.transform.source, "last_round", None) or {}
        for key in ("guidance_scale", "probe_seconds", "grid", "log_likelihood", "realism"):
            if key in last:
                entry[key] = last[key]
        if old_pool is not None:
            entry["stale_pool_logp"] = self._pool_log_likelihood(old_pool)
        entry["real_logp"] = self._real_log_likelihood()
        if self.judge is not None:  # the new pool's realism: physics, reward, observation map, temporal, novelty
            t0 = time.perf_counter()
            reference, simulator = self.judge
            entry["pool_realism"] = realism_report(self.transform._windows, reference, simulator=simulator).headline()
            self.seconds["pool_realism"] = self.seconds.get("pool_realism", 0.0) + time.perf_counter() - t0
        self.refreshes.append(entry)

    @torch.no_grad()
    def _real_log_likelihood(self) -> float:
        """The same statistic on 256 fixed real windows (a reference for the pool's)."""
        starts = torch.arange(0, len(self.data) - self.cfg.seq_len, 997)[:256]
        idx = starts[:, None] + torch.arange(self.cfg.seq_len)
        windows = self.data.storage.get(idx.reshape(-1)).reshape(idx.shape)
        return self._pool_log_likelihood(windows)

    def evaluate(self) -> dict:
        t0 = time.perf_counter()
        env = make_env(self.cfg, seed=self.cfg.eval_seed)  # the same episodes at every evaluation
        env.append_transform(self.actor.make_tensordict_primer())
        returns = evaluate_actor(self.actor, env, self.cfg.eval_episodes)
        env.close()
        seconds = time.perf_counter() - t0
        self.seconds["eval"] += seconds
        entry = {"step": self.step, "returns": returns, "mean": sum(returns) / max(len(returns), 1), "seconds": seconds}
        self.evals.append(entry)
        return entry


def _scalars(out: TensorDictBase, batch: TensorDictBase) -> dict:
    row = {k: float(out[k].detach()) for k in ("loss_actor", "loss_qvalue", "q_data", "q_policy", "bc_loss", "lmbd")
           if k in out.keys()}
    if "q_data_rows" in out.keys() and SYNTHETIC in batch.keys():
        syn = batch[SYNTHETIC].reshape(batch.shape[0], -1).any(-1)
        q = out["q_data_rows"]
        if bool(syn.any()):
            row["q_data_synthetic"] = float(q[syn].mean())
        if bool((~syn).any()):
            row["q_data_real"] = float(q[~syn].mean())
    return row


def train_mamujoco(cfg: MaMuJoCoTrainConfig, progress: bool = True) -> dict:
    """Run (or resume, or skip if finished) one configuration; returns its summary dict."""
    from torchrl.record.loggers import CSVLogger

    torch.set_num_threads(cfg.threads)
    folder = run_dir(cfg)
    summary_path, ckpt_path = folder / "summary.json", folder / "checkpoint.pt"
    if summary_path.exists():
        summary = json.loads(summary_path.read_text())
        if summary.get("finished") and summary["config"]["updates"] == cfg.updates:
            return summary
    folder.mkdir(parents=True, exist_ok=True)
    t_setup = time.perf_counter()
    run = _Run(cfg)
    resumed_from = None
    if ckpt_path.exists():
        run.load_state_dict(load_checkpoint(ckpt_path))
        resumed_from = run.step
    t_setup = time.perf_counter() - t_setup
    logger = CSVLogger(exp_name="csv", log_dir=str(folder))
    pending: list[int] = []
    previous = install_deferring_handlers(pending)
    bar = tqdm(total=cfg.updates, initial=run.step, desc=f"{cfg.dataset} {cfg.name} s{cfg.seed}", disable=not progress)
    try:
        while run.step < cfg.updates:
            t0 = time.perf_counter()
            res = run.update()
            run.seconds["train"] += time.perf_counter() - t0
            if run.step % cfg.log_every == 0:
                row = {"step": run.step, **_scalars(res["out"], res["batch"])}
                run.history.append(row)
                for k, v in row.items():
                    if k != "step":
                        logger.log_scalar(k, v, step=run.step)
                bar.set_postfix(q=f"{row.get('q_data', float('nan')):.1f}", bc=f"{row.get('bc_loss', 0):.3f}")
            if cfg.eval_episodes and (run.step % cfg.eval_every == 0 or run.step == cfg.updates):
                entry = run.evaluate()
                logger.log_scalar("eval_return", entry["mean"], step=run.step)
                bar.write(f"[{cfg.dataset} {cfg.name} seed {cfg.seed}] update {run.step}: "
                          f"eval return {entry['mean']:.1f}")
            bar.update(1)
            if run.step % cfg.checkpoint_every == 0 or pending:
                atomic_save(run.state_dict(), ckpt_path)
            if pending:
                break
    finally:
        bar.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    atomic_save(run.state_dict(), ckpt_path)  # the final weights too
    if pending:
        os.kill(os.getpid(), pending[0])
        raise SystemExit(128 + pending[0])
    summary = _summary(run, resumed_from, t_setup)
    summary_path.write_text(json.dumps(summary, indent=1))
    _plot(run, folder / "curve.png")
    return summary


def code_version() -> dict:
    """The git commit of the package's checkout and whether its tracked files differ from it
    (``{"commit": None}`` outside a git checkout): every arm of a comparison should name one commit."""
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True,
                               text=True, check=True).stdout.strip() != ""
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": dirty}


def _summary(run: _Run, resumed_from, t_setup: float) -> dict:
    cfg = run.cfg
    final = run.evals[-1] if run.evals else None
    train_s = run.seconds["train"]
    return {
        "finished": True,
        "config": dataclasses.asdict(cfg),
        "dataset": cfg.dataset,
        "method": cfg.method,
        "learner": cfg.learner,
        "seed": cfg.seed,
        "arm": cfg.name,
        "code": code_version(),
        "sizes": run.sizes,
        "final_return": None if final is None else final["mean"],
        "final_returns": None if final is None else final["returns"],
        "evals": run.evals,
        "history": run.history,
        "refreshes": run.refreshes,
        "diffusion": run.diffusion_info,
        "resumed_from": resumed_from,
        "seconds": {**run.seconds, "setup": t_setup,
                    "updates_per_s": cfg.updates / train_s if train_s > 0 else None,
                    "generation_fraction_of_train": run.seconds["generation"] / train_s if train_s > 0 else None},
        "torch_threads": torch.get_num_threads(),
    }


def _plot(run: _Run, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is the "examples" extra
        return
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    if run.evals:
        axes[0].plot([e["step"] for e in run.evals], [e["mean"] for e in run.evals], marker="o")
    axes[0].set(xlabel="update", ylabel="eval return", title=f"{run.cfg.dataset} {run.cfg.name} seed {run.cfg.seed}")
    for key in ("q_data", "q_policy", "q_data_real", "q_data_synthetic", "bc_loss"):
        pts = [(h["step"], h[key]) for h in run.history if key in h]
        if pts and key != "bc_loss":
            axes[1].plot(*zip(*pts), label=key)
    axes[1].set(xlabel="update", ylabel="Q", title="critic values")
    if axes[1].lines:
        axes[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
