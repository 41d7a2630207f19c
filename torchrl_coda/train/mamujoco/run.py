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
everything a resumed run needs to continue exactly as the uninterrupted one; the checkpoint before it
is kept as ``checkpoint.prev.pt``, which a re-run resumes from (with a warning naming its step) when the
latest cannot be read (:func:`~torchrl_coda.checkpoint.load_latest_or_previous`). A ``summary.json``
that cannot be read is rebuilt from the final checkpoint, with a warning.

The configuration (:class:`MaMuJoCoTrainConfig`, :func:`arm_name`, :func:`run_dir`) is in
:mod:`torchrl_coda.train.mamujoco.config`, the vault / env helpers (:func:`load_windows`,
:func:`check_data_against_env`, :func:`make_env`, :func:`evaluate_actor`) in
:mod:`torchrl_coda.train.mamujoco.env` and the diffusion model's fit in
:mod:`torchrl_coda.train.mamujoco.diffusion`; all are re-exported by the package (:mod:`torchrl_coda.train.mamujoco`).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.objectives import SoftUpdate
from tqdm.auto import tqdm

from torchrl_coda.checkpoint import (
    atomic_write_json,
    checkpoint_exists,
    install_deferring_handlers,
    load_latest_or_previous,
    read_json_or_none,
    save_with_previous,
)
from torchrl_coda.data.keys import SYNTHETIC
from torchrl_coda.diffusion.guidance import PolicyGuidance, pool_log_likelihood
from torchrl_coda.modules.critics import TwinCritic, TwinCriticConfig
from torchrl_coda.modules.gru_actor import GRUActor, GRUActorConfig
from torchrl_coda.objectives.maddpg_bc import BCLoss, MADDPGBCConfig, MADDPGBCLoss
from torchrl_coda.replay.transforms import CODATransform
from torchrl_coda.realism import realism_report
from torchrl_coda.train.mamujoco.config import (
    ADAPTIVE_RULES,
    DIFFUSION_OBSERVATIONS,
    LEARNERS,
    METHODS,
    SAMPLING_PRECISIONS,
    MaMuJoCoTrainConfig,
    arm_name,
    run_dir,
)
from torchrl_coda.train.mamujoco.diffusion import (  # noqa: F401 (diffusion_config: re-exported)
    adaptive_scale,
    diffusion_config,
    fit_or_load_diffusion,
    realism_judge,
    unguided_state_error,
)
from torchrl_coda.train.mamujoco.env import check_data_against_env, evaluate_actor, evaluate_episodes, load_windows, make_env
from torchrl_coda.train.mamujoco.identity import check_same_run, code_version
from torchrl_coda.utils import resolve_device

__all__ = [
    "METHODS",
    "LEARNERS",
    "SAMPLING_PRECISIONS",
    "DIFFUSION_OBSERVATIONS",
    "MaMuJoCoTrainConfig",
    "train_mamujoco",
    "fit_or_load_diffusion",
    "diffusion_config",
    "evaluate_actor",
    "load_windows",
    "check_data_against_env",
    "make_env",
    "run_dir",
    "arm_name",
    "code_version",
]

CHECKPOINT_FORMAT = 1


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
            scale = (adaptive_scale(model, self.judge, unguided_state_error(self.diffusion_info),
                                    rule=ADAPTIVE_RULES[cfg.guidance_scale])
                     if cfg.guidance_scale in ADAPTIVE_RULES else float(cfg.guidance_scale))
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
            "code": code_version(),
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

    def load_state_dict(self, state: dict, folder=None) -> None:
        # the recorded fields only: a checkpoint from before a field existed resumes under the command's value
        check_same_run(state["config"], state.get("code"), self.cfg, folder or run_dir(self.cfg), "a checkpoint",
                       strict=False)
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
        for key in ("guidance_scale", "probe_seconds", "grid", "log_likelihood", "realism", "realism_probe", "admissible",
                    "rule", "stopped_at_collapse"):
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

    def evaluate(self, episodes: int, final: bool = False) -> dict:
        """``episodes`` deterministic episodes, episode k seeded ``eval_seed + k`` (the same for every arm).

        Every episode's return, length and ``terminated`` flag are recorded (``returns``, ``lengths``,
        ``terminated``). The final evaluation of a run with a critic also scores each episode's first step,
        ``min_k Q_k(s_0, π(s_0))``, beside the episode's discounted return (``critic_q0``,
        ``discounted_returns``): the critic's on-policy value error, which CODA's argument predicts is
        smaller when the critic is trained on on-policy data.
        """
        t0 = time.perf_counter()
        env = make_env(self.cfg, seed=self.cfg.eval_seed)  # the same episodes at every evaluation
        env.append_transform(self.actor.make_tensordict_primer())
        gamma = self.loss.config.gamma if self.opt_critic is not None else 0.99
        played = evaluate_episodes(self.actor, env, episodes, gamma=gamma)
        env.close()
        returns = [e["return"] for e in played]
        entry = {"step": self.step, "returns": returns, "mean": sum(returns) / max(len(returns), 1),
                 "lengths": [e["length"] for e in played], "terminated": [e["terminated"] for e in played]}
        if final and self.opt_critic is not None and played:
            with torch.no_grad():
                state = torch.stack([e["state0"] for e in played])[:, None].to(self.device)  # [E, 1, S]
                action = torch.stack([e["action0"] for e in played])[:, None].to(self.device)  # [E, 1, N, A]
                q0 = self.loss._q(self.loss.qvalue_network_params, state, action).amin(0)[:, 0]  # [E]
            entry["critic_q0"] = q0.cpu().tolist()
            entry["discounted_returns"] = [e["discounted_return"] for e in played]
        entry["seconds"] = time.perf_counter() - t0
        self.seconds["eval"] += entry["seconds"]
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
    """Run (or resume, or skip if finished) one configuration; returns its summary dict.

    Resumes from ``checkpoint.pt`` or, if it cannot be read, from ``checkpoint.prev.pt`` (a
    :class:`~torchrl_coda.checkpoint.CheckpointFallbackWarning` names its step).

    Raises:
        ValueError: the folder's finished run or checkpoint is of another configuration or commit
            (:func:`~torchrl_coda.train.mamujoco.identity.check_same_run`), or neither checkpoint can
            be read (one line naming both files).
    """
    from torchrl.record.loggers import CSVLogger

    torch.set_num_threads(cfg.threads)
    folder = run_dir(cfg)
    summary_path, ckpt_path = folder / "summary.json", folder / "checkpoint.pt"
    summary = read_json_or_none(summary_path, "the run's summary is rebuilt from its checkpoint")
    if summary is not None and summary.get("finished"):
        # finished means finished *as asked*: same config, evaluation settings and commit, or a one-line error
        check_same_run(summary["config"], summary.get("code"), cfg, folder, "a finished run")
        if summary["config"]["updates"] == cfg.updates:
            return summary
    folder.mkdir(parents=True, exist_ok=True)
    t_setup = time.perf_counter()
    run = _Run(cfg)
    resumed_from = None
    if checkpoint_exists(ckpt_path):
        run.load_state_dict(load_latest_or_previous(ckpt_path, unit="updates")[0], folder)
        resumed_from = run.step
    saved_at = resumed_from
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
            last = run.step == cfg.updates  # the final evaluation plays final_eval_episodes, the others eval_episodes
            if cfg.eval_episodes and (last or run.step % cfg.eval_every == 0):
                entry = run.evaluate((cfg.final_eval_episodes or cfg.eval_episodes) if last else cfg.eval_episodes,
                                     final=last)
                logger.log_scalar("eval_return", entry["mean"], step=run.step)
                bar.write(f"[{cfg.dataset} {cfg.name} seed {cfg.seed}] update {run.step}: "
                          f"eval return {entry['mean']:.1f}")
            bar.update(1)
            if run.step % cfg.checkpoint_every == 0 or pending:
                save_with_previous(run.state_dict(), ckpt_path)
                saved_at = run.step
            if pending:
                break
    finally:
        bar.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if saved_at != run.step:  # the final weights too (once: a second save would rotate away the previous)
        save_with_previous(run.state_dict(), ckpt_path)
    if pending:
        os.kill(os.getpid(), pending[0])
        raise SystemExit(128 + pending[0])
    summary = _summary(run, resumed_from, t_setup)
    atomic_write_json(summary_path, summary)
    _plot(run, folder / "curve.png")
    return summary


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
