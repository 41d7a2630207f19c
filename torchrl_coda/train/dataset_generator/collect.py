"""Generate OG-MARL-style MaMuJoCo datasets: train MATD3 online, then record Poor/Medium/Good/Replay vaults.

Run ``python -m torchrl_coda.train.dataset_generator.collect --scenario HalfCheetah --agent-conf 2x3 --out DIR``.

Recipe (as in ``shared/datasets/README.md``, scaled by the config):

1. **Training.** A TorchRL ``Collector`` steps the env with the MATD3 actors plus Gaussian exploration
   noise (uniform-random actions for the first ``random_steps``); every transition goes to a TorchRL
   replay buffer holding the whole run; ``updates_per_step`` MATD3 updates per env step. Every
   ``eval_every`` steps the deterministic policy is evaluated on ``eval_episodes`` fixed-seed episodes
   and the actors are kept as a snapshot with that return.
2. **Snapshots.** Good = the best snapshot; Poor / Medium = the snapshot whose eval return is closest to
   a target, either absolute (``poor_target`` / ``medium_target``) or the fraction ``poor_fraction`` /
   ``medium_fraction`` of the way from the untrained actors' (step 0) to the best eval return.
3. **Datasets.** Poor/Medium/Good: ``episodes`` full episodes of the snapshot with noise
   ``N(0, noise_sigma²)`` clipped to [-1, 1] (the stored actions are the executed ones); Replay: every
   ``replay_every``-th episode of the training buffer. Each is written with ``write_vault`` as
   ``<out>/<vault_name>/<uid>`` with a JSON card ``<uid>.json`` and the actors in ``policies/``.

**Resumable and deterministic.** Training runs in segments of ``checkpoint_every`` env steps; each
segment builds a fresh env + collector whose resets are seeded from an episode counter
(``EpisodeSeedWrapper``), and ends with a checkpoint (learner, optimisers, buffer, snapshots, RNG states,
counters) written atomically (temp file + ``os.replace``). An episode still running at a segment end is
cut there and marked ``truncated`` (choose ``checkpoint_every`` as a multiple of the episode length to
avoid cuts). A run resumed from a checkpoint therefore produces exactly the data of an uninterrupted run.

**Two checkpoints while training.** ``<out>/checkpoint.pt`` and the one before it,
``<out>/checkpoint.prev.pt`` (:func:`~torchrl_coda.checkpoint.save_with_previous`): a latest checkpoint
that cannot be read costs the ``checkpoint_every`` env steps since the previous one (redone, with a
warning; the data are the same), not the whole run. The older one is deleted before each new one is
written, so the peak disk use stays at two checkpoints, as with one file and its temporary copy; the
previous is deleted once the datasets and ``summary.json`` are written.

This module holds the training phase, :func:`collect` and the CLI; the settings are in
:mod:`torchrl_coda.train.dataset_generator.config`, the seeded envs, rollouts and evaluation in
:mod:`torchrl_coda.train.dataset_generator.env`, and the snapshot selection and vault writing in
:mod:`torchrl_coda.train.dataset_generator.record`.
"""

from __future__ import annotations

import dataclasses
import json
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from tqdm.auto import tqdm

from torchrl_coda.checkpoint import (
    atomic_write_json,
    checkpoint_exists,
    load_latest_or_previous,
    previous_path,
    save_with_previous,
)
from torchrl_coda.cli import ArgumentParser, field_descriptions, name_the_flag, show_default
from torchrl_coda.data.keys import GROUP
from torchrl_coda.train.dataset_generator.behaviour import MATD3, MATD3Config
from torchrl_coda.train.dataset_generator.config import CollectConfig
from torchrl_coda.train.dataset_generator.record import DATASETS, select_snapshots, write_datasets
from torchrl_coda.train.dataset_generator.env import DROP, eval_snapshot, make_env, next_episode_seed

__all__ = ["CollectConfig", "collect", "main", "DATASETS", "select_snapshots"]


# --- training ------------------------------------------------------------------------------------------
def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def _train(cfg: CollectConfig, state: dict | None, ckpt: Path, log) -> dict | None:
    """Trains to ``total_steps`` from ``state``; returns the final state (``None`` if stopped early)."""
    probe = make_env(cfg, seed=cfg.seed)
    spec = probe.full_action_spec[GROUP, "action"]
    n_obs = probe.full_observation_spec[GROUP, "observation"].shape[-1]
    n_state = probe.full_observation_spec["state"].shape[-1]
    probe.close()
    if state is None:
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)
    learner = MATD3(spec, n_obs, n_state, cfg.learner)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.total_steps))  # batches: train_on_buffer
    if state is None:
        state = {"step": 0, "episode_seed": 0, "snapshots": [], "wall_s": 0.0}
        state["snapshots"].append(dict(step=0, **eval_snapshot(cfg, learner)))
    else:
        learner.load_state_dict(state["learner"])
        rb.load_state_dict(state["buffer"])
        _set_rng_state(state["rng"])

    bar = tqdm(total=cfg.total_steps, initial=state["step"], disable=not cfg.progress, desc="train",
               unit="step", dynamic_ncols=True)
    debt = state.get("debt", 0.0)
    while state["step"] < cfg.total_steps:
        t0 = time.perf_counter()
        seg = min(cfg.checkpoint_every, cfg.total_steps - state["step"])
        env = make_env(cfg, seed=cfg.seed, episode=state["episode_seed"])
        collector = Collector(env, learner.policy(), frames_per_batch=cfg.frames_per_batch, total_frames=seg,
                              init_random_frames=max(0, cfg.random_steps - state["step"]),
                              auto_register_policy_transforms=False)  # feed-forward policy: no InitTracker
        last = None
        for batch in collector:
            last = batch = MATD3.prepare(batch.exclude(*DROP))
            rb.extend(batch)
            state["step"] += batch.numel()
            bar.update(batch.numel())
            if state["step"] > cfg.random_steps:
                debt += cfg.updates_per_step * batch.numel()
                debt -= train_on_buffer(learner, rb, int(debt))
            if state["step"] % cfg.eval_every == 0:
                snap = dict(step=state["step"], **eval_snapshot(cfg, learner))
                state["snapshots"].append(snap)
                bar.set_postfix(eval_return=f"{snap['eval_return']:.1f}")
                log(f"step {state['step']}: eval return {snap['eval_return']:.1f}")
        state["episode_seed"] = next_episode_seed(env)
        collector.shutdown()
        if last is not None and not bool(last.get(("next", "done"))[-1]):
            _cut_last_episode(rb)
        state["wall_s"] += time.perf_counter() - t0
        state.update(learner=learner.state_dict(), buffer=rb.state_dict(), rng=_rng_state(),
                     debt=debt, config=cfg.signature(), phase="train")
        save_with_previous(state, ckpt)
        if cfg.stop_after is not None and state["step"] >= cfg.stop_after and state["step"] < cfg.total_steps:
            bar.close()
            return None
    bar.close()
    state["phase"] = "datasets"
    save_with_previous(state, ckpt)
    return state


def train_on_buffer(learner: MATD3, rb, n: int) -> int:
    """``n`` MATD3 updates on batches of ``learner.config.batch_size`` rows drawn uniformly (with
    replacement) from ``rb``; returns ``n``.

    The ``n`` batches are drawn in one call (``n × batch_size`` rows, then split): the same
    distribution as ``n`` calls of ``rb.sample()`` on the buffer as it is now, at a fraction of the
    per-call cost of a TorchRL sample.
    """
    if n <= 0:
        return 0
    size = learner.config.batch_size
    learner.update_batches(rb.sample(n * size).reshape(n, size))
    return n


def _cut_last_episode(rb) -> None:
    """Marks the last stored row as a truncation (the segment ended mid-episode)."""
    storage = rb._storage
    i = len(storage) - 1
    for key in [("next", "truncated"), ("next", "done"), ("next", GROUP, "truncated"), ("next", GROUP, "done")]:
        storage._storage.get(key)[i] = True


# --- the run and its CLI -------------------------------------------------------------------------------
def collect(cfg: CollectConfig, *, resume: bool = True, log=None) -> dict[str, dict] | None:
    """Runs (or resumes) a generation run.

    Args:
        cfg: settings.
        resume: continue from ``<out>/checkpoint.pt`` if it exists (its config must match), or from
            ``<out>/checkpoint.prev.pt``, with a warning, if the latest cannot be read.
        log: optional ``callable(str)`` for progress messages (the CLI passes ``tqdm.write``).

    Returns:
        ``{uid: card}`` for the four datasets, or ``None`` if stopped by ``stop_after``.
    """
    log = log or (lambda msg: None)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.pt"
    state = None
    if resume and checkpoint_exists(ckpt):
        state, which, _ = load_latest_or_previous(ckpt, unit="env steps")
        if state.get("config") != cfg.signature():
            raise ValueError(f"{which} was written with a different configuration; use another --out "
                             "or --no-resume")
        log(f"resuming from step {state['step']}")
    if state is None or state.get("phase") == "train":
        state = _train(cfg, state, ckpt, log)
        if state is None:
            return None
    t0 = time.perf_counter()
    cards = write_datasets(cfg, state, log)
    summary = {
        "train_steps": state["step"], "train_wall_s": state["wall_s"],
        "datasets_wall_s": time.perf_counter() - t0,
        "snapshots": [{k: v for k, v in s.items() if k != "actor"} for s in state["snapshots"]],
        "datasets": {uid: {k: c[k] for k in ("episodes", "transitions", "return_mean", "return_std",
                                             "return_min", "return_max", "snapshot_train_step",
                                             "snapshot_eval_return")} for uid, c in cards.items()},
    }
    atomic_write_json(out / "summary.json", summary)
    previous_path(ckpt).unlink(missing_ok=True)  # the run is complete: one checkpoint is enough
    plot_eval_curve(summary, out / "eval_curve.png", title=f"{cfg.vault_name}: MATD3 training run")
    return cards


def plot_eval_curve(summary: dict, path: Path, title: str = "") -> None:
    """The run's evaluation returns against env steps (each episode a dot, their mean a line), with the
    Poor / Medium / Good snapshots marked and their datasets' mean return beside them; a PNG."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is the "examples" extra
        return
    snaps = summary["snapshots"]
    fig, ax = plt.subplots(figsize=(7, 4))
    for s in snaps:
        ax.scatter([s["step"]] * len(s["eval_returns"]), s["eval_returns"], s=6, color="0.6")
    ax.plot([s["step"] for s in snaps], [s["eval_return"] for s in snaps], color="C0", label="eval return (mean)")
    for k, uid in enumerate(("Poor", "Medium", "Good")):
        d = summary["datasets"].get(uid) or {}
        if d.get("snapshot_train_step") is None:
            continue
        ax.scatter([d["snapshot_train_step"]], [d["snapshot_eval_return"]], s=60, marker="o", color=f"C{k + 1}",
                   zorder=3, label=f"{uid}: snapshot; dataset mean {d['return_mean']:.0f}")
    ax.set(xlabel="env step", ylabel="episode return (deterministic actors)", title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _parse(argv=None) -> tuple[CollectConfig, bool, int]:
    """The command line: every ``CollectConfig`` and ``MATD3Config`` field as a flag, with its docstring
    description and default; a bad value ends in one line naming the flag."""
    p = ArgumentParser(description=__doc__.split("\n")[0])
    d, docs = CollectConfig(), field_descriptions(CollectConfig)
    for f in dataclasses.fields(CollectConfig):
        if f.name in ("learner", "progress"):
            continue
        default = None if f.name == "vault_name" else getattr(d, f.name)  # derived from the scenario
        typ = {int: int, float: float, str: str}.get(type(default), float if "target" in f.name else int)
        shown = show_default(default)
        if f.name == "vault_name":
            typ, shown = str, "from --scenario / --agent-conf, e.g. 2halfcheetah.vlt"
        p.add_argument("--" + f.name.replace("_", "-"), type=typ, default=default,
                       help=f"{docs[f.name]} (default: {shown})".replace("%", "%%"))
    learner, learner_docs = MATD3Config(), field_descriptions(MATD3Config)
    for f in dataclasses.fields(MATD3Config):
        value = getattr(learner, f.name)
        p.add_argument("--" + f.name.replace("_", "-"), type=type(value), default=value,
                       help=f"MATD3: {learner_docs[f.name]} (default: {show_default(value)})".replace("%", "%%"))
    p.add_argument("--no-resume", action="store_true", help="start afresh even if <out>/checkpoint.pt exists")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default: %(default)s)")
    a = vars(p.parse_args(argv))
    try:
        learner = MATD3Config(**{f.name: a.pop(f.name) for f in dataclasses.fields(MATD3Config)})
        resume, threads = not a.pop("no_resume"), a.pop("threads")
        progress = not a.pop("no_progress")
        return CollectConfig(**a, learner=learner, progress=progress), resume, threads
    except ValueError as err:
        p.error(name_the_flag(CollectConfig, str(err)))


def main(argv=None) -> int:
    cfg, resume, threads = _parse(argv)
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    cards = collect(cfg, resume=resume, log=tqdm.write)
    if cards is None:
        print(f"stopped after step {cfg.stop_after}; rerun to resume")
        return 0
    print(json.dumps({"wall_s": round(time.perf_counter() - t0, 1),
                      **json.loads((Path(cfg.out) / "summary.json").read_text())}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
