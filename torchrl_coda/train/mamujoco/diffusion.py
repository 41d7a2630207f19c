"""The MaMuJoCo generator: its config, a fit that watches its own realism, and no stale models.

:func:`fit_or_load_diffusion` is what every MaMuJoCo run calls for its diffusion model:

1. the vault's episodes minus ``diffusion_held_out_episodes`` held-out ones (evenly spread over the
   vault) are the fit data; observations are derived from the generated state by MaMuJoCo's map
   (``diffusion_observations="derived"``) or generated as channels of their own (``"channels"``);
2. every ``diffusion_realism_every`` fit steps, the held-out episodes' validation loss and the
   realism report of ``diffusion_realism_windows`` unguided windows (physics re-simulation,
   observation map, temporal statistics, novelty) go to a TorchRL ``CSVLogger``
   (``<model>_fit/csv``), to ``<model>_fit.json`` and to the plot ``<model>_fit.png``; a fit whose
   loss goes non-finite or whose held-out realism blows up (:func:`diverged`) stops with
   :class:`~torchrl_coda.diffusion.fitting.FitDiverged`, naming the step, with the last good
   checkpoint kept (never a silent fallback to another model);
3. at the end, the full report on 1000 windows is written with the fit's record (``<model>.json``),
   which every run summary carries;
4. a model at the path is loaded only if its recorded fit spec (:func:`fit_spec`: the diffusion
   config, the observation mode, the hold-out, the fit length, the dataset) is the one asked for;
   otherwise a ``ValueError`` names the fields that differ;
5. a fit interrupted (the ``.pt`` without its ``.json`` record) resumes from its checkpoint or, if that
   cannot be read, from the one before (``<model>.prev.pt``, with a warning naming its step), which is
   deleted once the record is written. An unreadable record counts as an interrupted fit.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import torch

from torchrl_coda.checkpoint import (
    atomic_write_json,
    checkpoint_exists,
    load_latest_or_previous,
    previous_path,
    read_json_or_none,
)
from torchrl_coda.data.datasets import open_vault
from torchrl_coda.diffusion.config import DiffusionConfig, as_written_now
from torchrl_coda.diffusion.fitting import FitDiverged
from torchrl_coda.diffusion.loss import EDMLossConfig
from torchrl_coda.diffusion.model import TrajectoryDiffusion
from torchrl_coda.diffusion.sampler import HeunSamplerConfig
from torchrl_coda.diffusion.unet1d import UNet1DConfig
from torchrl_coda.diffusion.validation import denoising_error, validation_loss
from torchrl_coda.envs.mamujoco import SCENARIOS
from torchrl_coda.envs.mamujoco_physics import SIMULATOR_LAYOUTS, MuJoCoSimulator, mamujoco_observation_index
from torchrl_coda.realism import RealismReference, RealismThresholds, held_out_split, realism_report
from torchrl_coda.realism.physics import PhysicsRealism
from torchrl_coda.replay.adaptive_scale import AdaptiveScale
from torchrl_coda.utils import resolve_device

FIT_SEED = 12345  # weight initialisation and batch stream: the same model whichever run fits it
REPORT_WINDOWS = 1000
#: the adaptive lambda's cap on a probe's state error (data std): the 0.25 bar it was frozen with
ADAPTIVE_REALISM_MAX = 0.25
#: and on its ratio to the unguided probe's: admissible up to (1 + this) times λ = 0's reading
ADAPTIVE_REALISM_TOLERANCE = 0.25
#: the knee rule's λ grid: the default grid with 0.6 (the paper's MaMuJoCo λ) between 0.3 and 1, where the
#: pilot's probes put half of the likelihood gain (``docs/results.md``, "The pilot")
ADAPTIVE_KNEE_GRID = (0.0, 0.1, 0.3, 0.6, 1.0, 3.0, 10.0, 30.0)


def diffusion_config(cfg) -> DiffusionConfig:
    """Horizon ``seq_len + 1`` (every synthetic step of a learner window has its successor)."""
    return DiffusionConfig(horizon=cfg.seq_len + 1, unet=UNet1DConfig(dim=cfg.diffusion_width),
                           sampler=HeunSamplerConfig(num_steps=cfg.sampler_steps, S_max=cfg.sampler_churn_max),
                           loss=EDMLossConfig(P_mean=cfg.diffusion_p_mean), batch_size=cfg.diffusion_batch_size,
                           lr=cfg.diffusion_lr, lr_schedule=cfg.diffusion_lr_schedule,
                           normalizer=cfg.diffusion_normalizer)


#: DiffusionConfig entries that only matter when sampling (a run may choose them for a shared model)
SAMPLING_ONLY = ("sampler", "sample_batch_size", "trace_sampling", "trace_min_batch", "autocast")


def fit_spec(cfg) -> dict:
    """Everything that defines the fitted model of a run config (compared before a model is reused)."""
    fitted = {k: v for k, v in diffusion_config(cfg).to_dict().items() if k not in SAMPLING_ONLY}
    return {"dataset": cfg.dataset, "vault": Path(cfg.vault).name, "scenario": cfg.scenario,
            "diffusion": fitted, "observations": cfg.diffusion_observations,
            "held_out_episodes": cfg.diffusion_held_out_episodes, "fit_steps": cfg.diffusion_fit_steps,
            "seed": FIT_SEED}


def _fitted_as_now(diffusion: dict) -> dict:
    """A saved spec's ``diffusion`` entry as :func:`fit_spec` writes it now (fields added since take their
    defaults: :func:`~torchrl_coda.diffusion.config.as_written_now`)."""
    return {k: v for k, v in as_written_now(diffusion).items() if k not in SAMPLING_ONLY}


def _spec_differences(saved: dict, wanted: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(saved) | set(wanted)):
        a, b = saved.get(key), wanted.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _spec_differences(a, b, f"{prefix}{key}.")
        elif (list(a) if isinstance(a, tuple) else a) != (list(b) if isinstance(b, tuple) else b):
            out.append(f"{prefix}{key} (saved {a!r}, asked {b!r})")
    return out


def check_fit_spec(path: Path, saved: dict | None, wanted: dict) -> None:
    """Raise ``ValueError`` naming the fields when the model at ``path`` was fitted with another spec."""
    if saved is None:
        raise ValueError(
            f"the diffusion model {path} records no fit spec (fitted by an older version, whose defaults "
            "differ): delete it (and its .json) to refit, or pass another --diffusion-path"
        )
    if isinstance(saved.get("diffusion"), dict):
        saved = {**saved, "diffusion": _fitted_as_now(saved["diffusion"])}
    diff = _spec_differences(saved, wanted)
    if diff:
        raise ValueError(
            f"the diffusion model {path} was fitted with another configuration: {'; '.join(diff)}. Delete it "
            "(and its .json) to refit with this one, pass another --diffusion-path, or ask for the saved settings"
        )


def check_partial_fit(path: Path, model: TrajectoryDiffusion, wanted: dict) -> None:
    """Raise ``ValueError`` naming the fields when the interrupted fit at ``path`` is not a fit of ``wanted``.

    An interrupted fit continues under its checkpoint's own config and fit length, so one started
    with other settings (e.g. before a default changed) must not be finished and recorded as ``wanted``.
    """
    saved = {"diffusion": {k: v for k, v in model.config.to_dict().items() if k not in SAMPLING_ONLY},
             "observations": "derived" if model.layout.derives_observations else "channels",
             "fit_steps": model.fit_target}
    diff = _spec_differences(saved, {k: wanted[k] for k in saved})
    if diff:
        raise ValueError(
            f"the interrupted diffusion fit {path} was started with another configuration: {'; '.join(diff)}. "
            "Delete it (and its _fit.json) to fit this one, pass another --diffusion-path, or ask for its settings"
        )


#: held-out realism "blew up": a state error this many times the best one so far, and at least
#: ``DIVERGED_STATE_ERROR`` data std (an unrelated state is about 1.4 std from the next one)
DIVERGED_FACTOR, DIVERGED_STATE_ERROR = 3.0, 1.0


def diverged(entry: dict, previous: list[float]) -> str | None:
    """Why a fit monitor's ``entry`` says the fit diverged (``None``: it did not).

    A non-finite validation loss or state error, or a state error above both ``DIVERGED_FACTOR`` x
    the best of the ``previous`` entries and ``DIVERGED_STATE_ERROR``.
    """
    val, err = entry.get("val_loss"), entry.get("state_error")
    if val is not None and not math.isfinite(val):
        return f"held-out validation loss {val}"
    if err is None:
        return None
    if not math.isfinite(err):
        return f"held-out state error {err}"
    if previous and err > max(DIVERGED_FACTOR * min(previous), DIVERGED_STATE_ERROR):
        return (f"held-out one-step state error {err:.3g} std, over {DIVERGED_FACTOR:g} x the best so far "
                f"({min(previous):.3g}) and {DIVERGED_STATE_ERROR:g}")
    return None


class FitMonitor:
    """Validation loss and realism every ``every`` fit steps (a ``TrajectoryDiffusion.fit`` callback).

    Args:
        model: the model being fitted.
        reference: the data's realism reference (its held-out windows give the validation loss).
        simulator: the physics judge (``None``: no physics).
        every: fit steps between evaluations (``0``: never).
        windows: unguided windows per evaluation.
        logger: a TorchRL logger (``log_scalar(name, value, step)``) or ``None``.
        history: entries of an interrupted fit to continue.
    """

    def __init__(self, model, reference: RealismReference, simulator, every: int, windows: int,
                 logger=None, history: list | None = None, on_entry=None):
        self.model, self.reference, self.simulator = model, reference, simulator
        self.every, self.windows, self.logger = every, windows, logger
        self.history = list(history or [])
        self.on_entry = on_entry

    def evaluate(self, step: int, loss: float | None = None) -> dict:
        held = self.reference.held_out_windows
        entry = {"step": step, "train_loss": loss, "val_loss": validation_loss(self.model, held),
                 "denoising_error": denoising_error(self.model, held)}
        windows = self.model.sample(self.windows, generator=torch.Generator().manual_seed(0))
        entry.update(realism_report(windows, self.reference, simulator=self.simulator).headline())
        previous = [e["state_error"] for e in self.history if e.get("state_error") is not None]
        self.history.append(entry)
        if self.logger is not None:
            for key, value in entry.items():
                if key != "step" and isinstance(value, float):
                    self.logger.log_scalar(f"fit/{key}", value, step=step)
        if self.on_entry is not None:
            self.on_entry(self.history)
        reason = diverged(entry, previous)
        if reason:
            raise FitDiverged(step, reason)
        return entry

    def __call__(self, step: int, loss: float) -> None:
        if self.every and step % self.every == 0 and not any(e["step"] == step for e in self.history):
            self.evaluate(step, loss)


def fit_data(cfg, data=None):
    """``(fit, held_out)`` flat transitions of the vault (``data``: its ``VaultDataset``, or ``None`` to open it)."""
    if data is None:
        data = open_vault(cfg.vault, cfg.dataset)
    flat = data.storage.get(torch.arange(len(data)))
    if cfg.diffusion_held_out_episodes == 0:
        return flat, None
    return held_out_split(flat, cfg.diffusion_held_out_episodes, min_length=cfg.seq_len + 1)


def _observation_index(cfg):
    if cfg.diffusion_observations == "channels":
        return None
    scenario, conf = SCENARIOS[cfg.scenario]
    return mamujoco_observation_index(scenario, conf)


def _simulator(cfg):
    scenario, conf = SCENARIOS[cfg.scenario]
    return MuJoCoSimulator(scenario, conf) if scenario in SIMULATOR_LAYOUTS else None


def fit_or_load_diffusion(cfg, data=None, progress: bool = True) -> tuple[TrajectoryDiffusion, dict]:
    """Load ``cfg.model_path()`` if a finished fit of the same spec is there, else fit (resuming a partial fit).

    Returns:
        ``(model, info)``: ``info`` is the fit's record (``"spec"``, ``"fit_seconds"``, ``"realism"``:
        the final report's headline numbers on real and synthetic windows, ``"fit_history"``) plus
        ``"fitted_now"``.

    Raises:
        ValueError: the model at the path was fitted with another spec (:func:`check_fit_spec`), an
            interrupted fit there was started with another one (:func:`check_partial_fit`), the
            finished model cannot be read, or an interrupted fit's checkpoint and its previous cannot.
    """
    path = cfg.model_path()
    record_path, history_path = path.with_suffix(".json"), path.with_name(path.stem + "_fit.json")
    device = resolve_device(cfg.device)
    wanted = fit_spec(cfg)
    fit, held_out = fit_data(cfg, data)
    info = read_json_or_none(record_path, "the fit counts as interrupted and resumes from its checkpoint") \
        if path.exists() else None
    if info is not None:
        check_fit_spec(path, info.get("spec"), wanted)
        model = sampling_in(_load_finished(path, record_path, device), cfg)
        model.prepare_data(fit)  # index the data (the normaliser stays as fitted)
        return model, {**info, "fitted_now": False}
    index = _observation_index(cfg)
    reference, simulator = _judge(cfg, fit, held_out) or (None, None)
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(FIT_SEED)
    resuming = checkpoint_exists(path)
    history = (read_json_or_none(history_path, "the fit's history restarts empty") or []) if resuming else []
    with torch.random.fork_rng(devices=[]):  # the run that fits draws the same batches as the others
        if resuming:  # an interrupted fit: continue it (from the previous checkpoint if the latest is unreadable)
            state, resume_from, _ = load_latest_or_previous(path, map_location="cpu", unit="fit steps")
            model = TrajectoryDiffusion.from_state(state, resume_from, device=device)
            check_partial_fit(resume_from, model, wanted)
            history = [e for e in history if e["step"] <= model.step]  # entries of redone steps are redone
        else:
            model = TrajectoryDiffusion.from_data(fit, diffusion_config(cfg), device=device, seed=FIT_SEED,
                                                  observation_index=index)
        monitor = None
        if reference is not None and cfg.diffusion_realism_every:
            from torchrl.record.loggers import CSVLogger

            logger = CSVLogger(exp_name="csv", log_dir=str(path.with_name(path.stem + "_fit")))
            monitor = FitMonitor(model, reference, simulator, cfg.diffusion_realism_every,
                                 cfg.diffusion_realism_windows, logger, history,
                                 on_entry=lambda h: atomic_write_json(history_path, h))
        if resuming:
            model.fit(fit, resume_from=resume_from, checkpoint_path=path, progress=progress, callback=monitor)
        else:
            model.fit(steps=cfg.diffusion_fit_steps, generator=gen, checkpoint_path=path, progress=progress,
                      callback=monitor)
    fit_seconds = time.perf_counter() - t0
    info = {"path": str(path), "spec": wanted, "fit_steps": cfg.diffusion_fit_steps, "fit_seconds": fit_seconds,
            "dataset": cfg.dataset, "horizon": cfg.seq_len + 1, "width": cfg.diffusion_width,
            "batch_size": cfg.diffusion_batch_size, "lr": cfg.diffusion_lr,
            "observations": cfg.diffusion_observations, "normalizer": cfg.diffusion_normalizer,
            "fit_history": monitor.history if monitor is not None else [], "realism": None}
    if reference is not None:
        info["realism"] = final_realism(model, reference, simulator, thresholds=RealismThresholds.for_scenario(cfg.scenario))
    if monitor is not None and monitor.history:
        plot_fit(monitor.history, path.with_name(path.stem + "_fit.png"))
    atomic_write_json(record_path, info)
    previous_path(path).unlink(missing_ok=True)  # the fit is finished: its record marks the model at path
    info = json.loads(record_path.read_text())  # the record as every later run reads it (lists, not tuples)
    # every run samples from the model as loaded from the file, the one that fitted it included
    model = sampling_in(TrajectoryDiffusion.load(path, device=device), cfg)
    model.prepare_data(fit)
    return model, {**info, "fitted_now": True}


def _load_finished(path: Path, record_path: Path, device) -> TrajectoryDiffusion:
    """The finished model at ``path``; an unreadable file is a ``ValueError`` naming it and the remedy."""
    try:
        return TrajectoryDiffusion.load(path, device=device)
    except ValueError as err:
        raise ValueError(f"the fitted diffusion model {path} cannot be read ({err}); delete it and {record_path} "
                         "to refit it") from err


def realism_judge(cfg, data=None) -> tuple[RealismReference, MuJoCoSimulator | None] | None:
    """``(reference, simulator)`` that judge a run's pools (the fit's split of the vault), or ``None``
    without held-out episodes."""
    return _judge(cfg, *fit_data(cfg, data))


def _judge(cfg, fit, held_out):
    if held_out is None:
        return None
    reference = RealismReference.from_transitions(fit, held_out, cfg.seq_len + 1,
                                                  observation_index=mamujoco_observation_index(*SCENARIOS[cfg.scenario]))
    return reference, _simulator(cfg)


def adaptive_scale(model: TrajectoryDiffusion, judge, unguided: float | None = None, rule: str = "max") -> AdaptiveScale:
    """``guidance_scale="auto"`` / ``"auto-knee"`` for a MaMuJoCo run: the adaptive lambda, judged by the simulator
    where there is one.

    ``rule="max"`` (``"auto"``) takes the admissible lambda of highest probe likelihood; ``rule="knee"``
    (``"auto-knee"``) the smallest admissible one with half of that gain over lambda = 0, on
    :data:`ADAPTIVE_KNEE_GRID` (``AdaptiveScale.rule``).

    A lambda is admissible when its probe's one-step state error (:class:`PhysicsRealism`, in the
    reference's state std) is at most 1.25 x the unguided probe's and at most
    :data:`ADAPTIVE_REALISM_MAX` (0.25 data std, the generator bar the rule was set with; the
    comparison issue owns the rule, so raising :class:`RealismThresholds` does not move it). Without a judge (no held-out episodes) or a simulator: the default
    observation/state check.

    Args:
        model: the run's diffusion model (its layout reads the probes' channels).
        judge: ``(reference, simulator)`` of :func:`realism_judge`, or ``None``.
        unguided: the model's unguided state error on many windows (the fit record's
            ``realism.synthetic.state_error``, 1000 windows), or ``None``: each probe's reading is
            then its ratio to the unguided probe times this (``AdaptiveScale.realism_unguided``).
        rule: ``"max"`` or ``"knee"``.
    """
    rules = {"rule": rule} if rule == "max" else {"rule": rule, "grid": ADAPTIVE_KNEE_GRID}
    if judge is None or judge[1] is None:
        return AdaptiveScale(**rules)
    reference, simulator = judge
    realism = PhysicsRealism(simulator, model.layout, reference.state_std, reference.state_constant)
    return AdaptiveScale(realism=realism, realism_tolerance=ADAPTIVE_REALISM_TOLERANCE, realism_max=ADAPTIVE_REALISM_MAX,
                         realism_unguided=unguided, **rules)


def sampling_in(model: TrajectoryDiffusion, cfg) -> TrajectoryDiffusion:
    """The loaded model with this run's sampler (``sampler_steps``, ``sampler_churn_max``) and sampling
    precision: run choices, not part of the fitted weights (:data:`SAMPLING_ONLY`)."""
    autocast = None if cfg.sampling_precision == "float32" else cfg.sampling_precision
    model.config = dataclasses.replace(model.config, autocast=autocast, sampler=diffusion_config(cfg).sampler)
    return model


def final_realism(model, reference: RealismReference, simulator, windows: int = REPORT_WINDOWS,
                  thresholds: RealismThresholds | None = None) -> dict:
    """The report's headline numbers on ``windows`` unguided windows and on the held-out real windows,
    and the ``thresholds`` (default: 2HalfCheetah's) the synthetic ones miss."""
    sample = model.sample(windows, generator=torch.Generator().manual_seed(0))
    synthetic = realism_report(sample, reference, simulator=simulator)
    real = realism_report(reference.held_out_windows, reference, simulator=simulator)
    return {"windows": windows, "synthetic": synthetic.headline(), "real": real.headline(),
            "failures": synthetic.failures(thresholds)}


def plot_fit(history: list[dict], path: Path) -> None:
    """Validation loss and the realism headline numbers against fit steps."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is the "examples" extra
        return
    steps = [e["step"] for e in history]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for key in ("train_loss", "val_loss"):
        pts = [(e["step"], e[key]) for e in history if e.get(key) is not None]
        if pts:
            axes[0].plot(*zip(*pts), marker="o", label=key)
    axes[0].set(xlabel="fit step", ylabel="EDM loss", title="loss (validation: held-out episodes)")
    axes[0].legend()
    for key, label in (("state_error", "one-step state error (std)"), ("reward_error_rel", "reward error / reward std"),
                       ("lag1_max_diff", "max |lag-1 diff|"), ("novelty_ratio", "novelty ratio")):
        if any(e.get(key) is not None for e in history):
            axes[1].plot(steps, [e.get(key) for e in history], marker="o", label=label)
    axes[1].axhline(0.25, color="grey", ls=":", lw=1)
    axes[1].set(xlabel="fit step", title="realism of unguided windows", yscale="log")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def unguided_state_error(info: dict | None) -> float | None:
    """The fit record's unguided state error (1000 windows), or ``None`` where it has none."""
    synthetic = ((info or {}).get("realism") or {}).get("synthetic") or {}
    value = synthetic.get("state_error")
    return float(value) if value is not None and math.isfinite(value) and value > 0 else None


__all__ = ["FitMonitor", "adaptive_scale", "unguided_state_error", "diverged", "realism_judge", "check_fit_spec", "diffusion_config", "final_realism", "fit_data", "fit_or_load_diffusion",
           "fit_spec", "plot_fit", "sampling_in"]
