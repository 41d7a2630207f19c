"""The fit loop of one process: random windows, the EDM loss, Adam steps, the learning-rate schedule,
checkpoints on a period and on SIGINT/SIGTERM, and resuming from a checkpoint bit for bit.

The fit's checkpoints keep the one before beside the latest (``<name>.prev.pt``,
:func:`~torchrl_coda.checkpoint.save_with_previous`); ``resume_from=<name>.pt`` falls back to it,
with a warning, when the latest cannot be read (:func:`~torchrl_coda.checkpoint.load_latest_or_previous`).

:meth:`TrajectoryDiffusion.fit <torchrl_coda.diffusion.model.TrajectoryDiffusion.fit>` calls
:func:`fit_local`; the data-parallel fit (:func:`~torchrl_coda.diffusion.distributed.fit_distributed`)
shares its checks (:func:`fit_arguments`), its batches (:func:`draw_batch`) and its learning rate. The
functions take the model as their first argument and read its data, denoiser, EMA and optimiser.
"""

from __future__ import annotations

import math
import os
import signal
from typing import Callable

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from torchrl_coda.checkpoint import install_deferring_handlers, load_latest_or_previous, save_with_previous
from torchrl_coda.data.trajectories import gather_windows
from torchrl_coda.diffusion.loss import edm_loss
from torchrl_coda.diffusion.precision import network_autocast
from torchrl_coda.utils import rand, randint

__all__ = ["CHECKPOINT_FORMAT", "DEFAULT_FIT_STEPS", "fit_local", "fit_arguments", "draw_batch", "train_step",
           "apply_gradients", "learning_rate", "set_learning_rate", "require_model_checkpoint", "restore_generator"]

Condition = Callable[[TensorDictBase, torch.Generator | None], torch.Tensor]
class FitDiverged(RuntimeError):
    """A fit that diverged (a non-finite loss, or held-out realism that blew up) and was stopped.

    Nothing was saved at or after ``step``: the checkpoint on disk is the last periodic one before it.

    Attributes:
        step: the fit step at which it was detected.
    """

    def __init__(self, step: int, reason: str, checkpoint_path=None):
        self.step, self.reason = step, reason
        kept = (f"the last good checkpoint is kept at {os.fspath(checkpoint_path)} (its last periodic save before "
                f"step {step})" if checkpoint_path is not None else "nothing was saved")
        super().__init__(f"the diffusion fit diverged at step {step} ({reason}) and was stopped; {kept}. Lower "
                         "DiffusionConfig.lr or keep grad_clip, then resume from that checkpoint or refit")


CHECKPOINT_FORMAT = 2  # 2 adds the training generator's state and the fit target (1 still loads)
#: steps of ``fit(steps=None)``: the realistic default's fit length (8000 steps of 256 windows with
#: the cosine decay, ``docs/realism.md``); the paper's is 10,000 (``fit(steps=10_000)``)
DEFAULT_FIT_STEPS = 8000


def fit_local(
    model,
    data=None,
    steps: int | None = None,
    *,
    condition: Condition | None = None,
    generator: torch.Generator | None = None,
    progress: bool = True,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 1000,
    callback: Callable[[int, float], None] | None = None,
    resume_from: str | os.PathLike | None = None,
) -> list[float]:
    """The fit of one process: ``steps`` Adam steps of the EDM loss on random windows.

    :meth:`TrajectoryDiffusion.fit <torchrl_coda.diffusion.model.TrajectoryDiffusion.fit>` documents
    the arguments, the signal handling (a SIGINT/SIGTERM is deferred to the end of the step, the model
    saved, then the signal re-delivered) and the bit-exact resume.
    """
    if resume_from is not None:
        state, resume_from, _ = load_latest_or_previous(resume_from, map_location=model.device, unit="fit steps")
        require_model_checkpoint(state, resume_from)
        model.load_state(state)
        generator = restore_generator(state, generator)
    else:
        state = None
    steps = fit_arguments(model, data, steps, condition, checkpoint_every, state, resume_from)
    if generator is None:
        generator = model.generator
    model.generator = generator
    model._fit_target = model.step + steps
    losses: list[float] = []
    pending: list[int] = []
    previous = install_deferring_handlers(pending) if checkpoint_path is not None else {}
    model.denoiser.train()
    bar = tqdm(range(steps), desc="diffusion fit", disable=not progress, leave=False)
    saved_at = None

    def save() -> None:
        nonlocal saved_at
        if checkpoint_path is not None and saved_at != model.step:  # once per step: keep the previous
            save_with_previous(model.state(), checkpoint_path)
            saved_at = model.step

    try:
        for _ in bar:
            value = train_step(model, condition, generator)
            losses.append(value)
            if not math.isfinite(value):  # never saved: the checkpoint on disk stays the last good one
                raise FitDiverged(model.step, f"loss {value}", checkpoint_path)
            try:
                if callback is not None:
                    callback(model.step, value)
            except FitDiverged as err:  # raised by a monitor: name the checkpoint that is kept
                raise FitDiverged(err.step, err.reason, checkpoint_path) from None
            except KeyboardInterrupt:
                save()
                raise
            if pending:
                break
            if progress and model.step % 50 == 0:
                bar.set_postfix(loss=f"{value:.4f}")
            if model.step % checkpoint_every == 0:
                save()
        save()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        bar.close()
        model.denoiser.eval()
    if pending:  # saved at a step boundary: now let the previous handler act
        signal.raise_signal(pending[0])
    return losses


def fit_arguments(model, data, steps: int | None, condition: Condition | None, checkpoint_every: int,
                   state: dict | None = None, resume_from=None) -> int:
    """The checks shared by :func:`fit_local` and ``fit_distributed``; prepares ``data``; returns the steps to run.

    ``state`` is the checkpoint resumed from (``steps=None`` then means the steps its fit had left).
    """
    if state is not None and steps is None:
        if state.get("fit_target") is None:
            raise ValueError(
                f"checkpoint {os.fspath(resume_from)!r} does not record how many steps "
                "its fit had left; pass steps="
            )
        steps = max(int(state["fit_target"]) - model.step, 0)
    if steps is None:
        steps = DEFAULT_FIT_STEPS
    if steps < 0:
        raise ValueError(f"fit steps must be >= 0, got {steps}")
    if checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be >= 1, got {checkpoint_every}")
    if data is not None:
        model.prepare_data(data)
    if model._data is None:
        raise ValueError("fit() needs data the first time it is called (and after load())")
    if (model.config.cond_dim > 0) != (condition is not None):
        raise ValueError(
            "a conditional model (cond_dim > 0) needs condition=..., an unconditional one "
            f"takes none (cond_dim = {model.config.cond_dim})"
        )
    return steps


def draw_batch(model, condition: Condition | None, generator: torch.Generator | None,
                batch_size: int | None = None):
    """A random batch of normalised windows ``[b, C, H]`` and its condition and dropout mask.

    Draws, in this order, the window indices and (conditional models) the condition and its
    dropout mask from ``generator``; ``batch_size`` defaults to ``config.batch_size``.
    """
    h, dev = model.config.horizon, model.device
    starts, norm, raw = model._data["starts"], model._data["norm"], model._data["raw"]
    b = model.config.batch_size if batch_size is None else batch_size
    pick = randint(starts.numel(), (b,), generator, device=dev)
    x = model.to_coordinates(gather_windows(norm, starts[pick], h))
    cond = mask = None
    if condition is not None:
        windows = model.layout.from_channels(gather_windows(raw, starts[pick], h))
        cond = condition(windows, generator).to(dev, torch.float32)
        mask = rand(x.shape[0], generator, device=dev) >= model.config.cond_dropout
    return x, cond, mask


def train_step(model, condition: Condition | None, generator: torch.Generator | None) -> float:
    """One Adam step on a random batch of windows; returns the loss."""
    x, cond, mask = draw_batch(model, condition, generator)
    with network_autocast(model.config.autocast, model.device):  # None: a no-op
        loss = edm_loss(model.denoiser, x, model.config.loss, cond=cond, cond_mask=mask,
                        generator=generator)
    model.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    apply_gradients(model)
    return float(loss.detach())


def apply_gradients(model) -> None:
    """After the backward pass: clip the gradient norm (``config.grad_clip``), set the step's learning
    rate, take the Adam step, update the EMA and count the step."""
    if model.config.grad_clip is not None:
        torch.nn.utils.clip_grad_norm_(model.denoiser.parameters(), model.config.grad_clip)
    set_learning_rate(model)
    model.optimizer.step()
    model.ema.update_parameters(model.denoiser)
    model.step += 1


def learning_rate(model) -> float:
    """The Adam learning rate of the next step under ``config.lr_schedule``."""
    if model.config.lr_schedule == "constant" or not model._fit_target:
        return model.config.lr
    progress = min(model.step / model._fit_target, 1.0)
    return model.config.lr * 0.5 * (1.0 + math.cos(math.pi * progress))

def set_learning_rate(model) -> None:
    """Write :func:`learning_rate` into the optimiser (before each step of a fit)."""
    lr = model.learning_rate()
    for group in model.optimizer.param_groups:
        group["lr"] = lr


def require_model_checkpoint(state: dict, path) -> None:
    """Refuse a checkpoint of an unknown format or of another kind of object."""
    fmt = state.get("format")
    if fmt is not None and not (isinstance(fmt, int) and 1 <= fmt <= CHECKPOINT_FORMAT):
        raise ValueError(
            f"checkpoint {os.fspath(path)!r} has format {fmt!r}; this version reads formats 1 to "
            f"{CHECKPOINT_FORMAT} (upgrade torchrl_coda)"
        )
    for key in ("layout", "config", "denoiser", "ema", "normalizer"):
        if key not in state:
            raise ValueError(f"checkpoint {os.fspath(path)!r} is not a TrajectoryDiffusion "
                             f"checkpoint (missing {key!r})")


def restore_generator(state: dict, generator: torch.Generator | None) -> torch.Generator | None:
    """Put a checkpoint's generator state into ``generator`` (or a new generator)."""
    saved = state.get("generator")
    if saved is None:
        return generator
    try:
        if generator is None:
            generator = torch.Generator(device=state.get("generator_device") or "cpu")
        generator.set_state(saved)
    except RuntimeError as err:
        raise ValueError(
            f"the checkpoint's training generator ({state.get('generator_device')}) cannot be "
            f"restored here: {err}; pass a generator on "
            f"{state.get('generator_device')} or none"
        ) from err
    return generator
