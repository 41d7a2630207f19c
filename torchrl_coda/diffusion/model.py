"""``TrajectoryDiffusion``: the one object that owns a trained CODA diffusion model.

It holds the channel layout, the CDF normaliser, the EDM-preconditioned temporal U-Net (and its
EMA), the optimiser and the config; it fits on offline transitions, samples ``[n, H]``
TensorDicts in TorchRL's transition layout (optionally policy-guided or CFG-conditioned) and
saves/loads as one file. The fit loop is in :mod:`~torchrl_coda.diffusion.fitting` (one process) and
:mod:`~torchrl_coda.diffusion.distributed` (data-parallel); the data checks and window starts in
:mod:`~torchrl_coda.diffusion.fit_data`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import logging
import time
from typing import Callable

import torch
from tensordict import TensorDict

from torchrl_coda.data.keys import TransitionKeys
from torchrl_coda.data.normalization import STEP_NORMALIZERS, make_normalizer
from torchrl_coda.data.state_differences import StateDifferences, WindowCodec
from torchrl_coda.data.trajectories import TrajectoryLayout, gather_windows
from torchrl_coda.diffusion.config import DiffusionConfig, as_written_now
from torchrl_coda.diffusion.distributed import fit_distributed
from torchrl_coda.diffusion.ema import make_ema
from torchrl_coda.diffusion.fit_data import channel_windows, flat_transitions
from torchrl_coda.diffusion.fitting import (
    CHECKPOINT_FORMAT,
    Condition,
    fit_local,
    learning_rate,
    require_model_checkpoint,
    restore_generator,
)
from torchrl_coda.diffusion.cfg import CFGDenoiser
from torchrl_coda.diffusion.guidance import PolicyGuidance
from torchrl_coda.diffusion.precision import AutocastDenoiser
from torchrl_coda.diffusion.precond import EDMPrecond
from torchrl_coda.diffusion.sampler import heun_sampler
from torchrl_coda.diffusion.schedule import karras_sigmas
from torchrl_coda.diffusion.traced import sampling_denoiser
from torchrl_coda.diffusion.unet1d import TemporalUNet1D
from torchrl_coda.checkpoint import atomic_save, load_checkpoint
from torchrl_coda.utils import randn, resolve_device

LOGGER = logging.getLogger("torchrl_coda")

# config entries that fix the weights' shapes: a checkpoint must agree on them to be loaded
ARCHITECTURE_KEYS = ("horizon", "unet", "cond_dim", "num_knots", "normalizer", "state_differences")
#: windows the state-difference coordinates are fitted on (an even stride over all windows)
DIFFERENCE_FIT_WINDOWS = 20_000


class TrajectoryDiffusion(torch.nn.Module):
    """EDM trajectory diffusion over joint multi-agent windows, with CODA guidance.

    Build with :meth:`from_data` (layout inferred from transitions) or :meth:`from_specs`
    (from a TorchRL env's specs), :meth:`fit` it, then :meth:`sample`.

    Args:
        layout: the channel layout.
        config: the model config.
        sigma_data: std of the normalised data (overrides ``config.sigma_data``).
        device: where the model lives and computes (``"cpu"``, ``"cuda"``, ``"auto"``, a
            ``torch.device``; default CPU). ``"cuda"`` without CUDA raises ``ValueError``
            (see :func:`torchrl_coda.utils.resolve_device`).

    Attributes:
        generator: the training generator of the last :meth:`fit` (or the one restored by
            :meth:`load` / ``fit(resume_from=...)``); its state is saved in checkpoints so that
            a resumed fit continues the same random stream.
    """

    def __init__(self, layout: TrajectoryLayout, config: DiffusionConfig | None = None,
                 sigma_data: float | None = None, device: str | torch.device | None = None,
                 seed: int | None = None):
        super().__init__()
        dev = resolve_device(device)
        self.layout = layout
        self.config = config or DiffusionConfig()
        c = layout.num_channels
        sd = sigma_data or self.config.sigma_data or math.pi / math.sqrt(3.0)
        self.normalizer = make_normalizer(self.config.normalizer, c, self.config.num_knots)
        # the network's coordinates: normalised channels, or first state + one-step differences
        self.coords = StateDifferences(layout.slice("state")) if self.config.state_differences and layout.state_dim else None
        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:  # weight initialisation from its own seed, global RNG untouched
                torch.manual_seed(seed)
            net = TemporalUNet1D(c, self.config.horizon, self.config.cond_dim, self.config.unet)
        self.denoiser = EDMPrecond(net, sd)
        self.ema = make_ema(self.denoiser, self.config.ema_decay)
        self.to(dev)
        self.optimizer = torch.optim.Adam(self.denoiser.parameters(), lr=self.config.lr)
        self.step = 0
        self.generator: torch.Generator | None = None
        self._fit_target: int | None = None
        self._data: dict | None = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_data(cls, data, config: DiffusionConfig | None = None,
                  keys: TransitionKeys | None = None, *, device: str | torch.device | None = None,
                  seed: int | None = None, observation_index: list | None = None,
                  **bounds) -> "TrajectoryDiffusion":
        """A model whose layout and normaliser come from offline transitions (flat ``[T]``).

        ``from_data(data)`` builds the default :class:`DiffusionConfig`, the realistic generator of
        ``docs/realism.md``. Its other half is the data's: where an agent's observation is a known
        function of the state, pass the map as ``observation_index`` so that observations are
        derived from the generated state (consistent by construction) instead of generated as
        channels of their own; this method cannot know an env's map. For MaMuJoCo that is
        ``observation_index=mamujoco_observation_index(scenario, agent_conf)``
        (:func:`torchrl_coda.envs.mamujoco_physics.mamujoco_observation_index`; 2HalfCheetah:
        the defaults), part of the realistic setting the realism checks were passed with.

        Args:
            data: transitions ``[T]``, windows ``[B, H]`` or a TorchRL replay buffer.
            config: the model config (``None``: ``DiffusionConfig()``; the paper's settings:
                :meth:`DiffusionConfig.paper`).
            keys: field names (default group ``"agent"``, state ``"state"``).
            device: where the model lives (see the class docstring).
            seed: seed of the weight initialisation (``None``: torch's global RNG).
            observation_index: the env's observation map ``[N][O]`` (state entry per
                observation entry, e.g. :func:`torchrl_coda.envs.mamujoco_observation_index`):
                observations are then derived from the generated state instead of generated
                (:class:`~torchrl_coda.data.trajectories.TrajectoryLayout`); it must hold for ``data``.
            **bounds: ``action_low`` / ``action_high`` (default ``[-1, 1]``).
        """
        td = flat_transitions(data)
        if td.batch_size.numel() == 0:
            raise ValueError("the dataset is empty (no transitions); pass a non-empty dataset")
        flat = td.reshape(-1) if td.batch_dims == 2 else td
        layout = TrajectoryLayout.from_tensordict(flat, keys, observation_index, **bounds)
        model = cls(layout, config, device=device, seed=seed)
        model.prepare_data(td)
        return model

    @classmethod
    def from_specs(cls, observation_spec, action_spec, horizon: int = 20,
                   config: DiffusionConfig | None = None, group: str = "agent",
                   state_key: str = "state", *, device: str | torch.device | None = None,
                   ) -> "TrajectoryDiffusion":
        """A model whose channel layout comes from a TorchRL env's full observation/action specs."""
        config = dataclasses.replace(config or DiffusionConfig(), horizon=horizon)
        layout = TrajectoryLayout.from_specs(observation_spec, action_spec, group, state_key)
        return cls(layout, config, device=device)

    @property
    def device(self) -> torch.device:
        return self.normalizer.fitted.device

    @property
    def codec(self):
        """Raw ``[B, C, H]`` windows <-> the network's coordinates: the normaliser, followed by the
        state-difference coordinates when ``config.state_differences`` (:class:`WindowCodec`).
        ``forward(x)`` / ``inverse(z, channels)``, the interface policy guidance reads."""
        return self.normalizer if self.coords is None else WindowCodec(self.normalizer, self.coords)

    def to_coordinates(self, z: torch.Tensor) -> torch.Tensor:
        """Normalised windows ``[B, C, H]`` -> the network's coordinates (the identity without
        state differences)."""
        return z if self.coords is None else self.coords(z)

    # ------------------------------------------------------------------ data
    def _normaliser_steps(self, flat: torch.Tensor, starts: torch.Tensor, h: int) -> dict:
        """``{"steps": [M, C]}``, every one-step change inside a window, for a normaliser whose unit is
        the step (``normalizer="step"`` or ``"step_sqrt"``); ``{}`` for the others."""
        if self.config.normalizer not in STEP_NORMALIZERS:
            return {}
        if h < 2:
            raise ValueError(f"DiffusionConfig(normalizer={self.config.normalizer!r}) needs windows of horizon >= 2 (a one-step change)")
        rows = torch.unique((starts.to(flat.device)[:, None] + torch.arange(h - 1, device=flat.device)).reshape(-1))
        return {"steps": flat[rows + 1] - flat[rows]}

    def prepare_data(self, data) -> None:
        """Validate offline transitions, fit the normaliser (once) and index the windows.

        Flat data ``[T]`` are cut into every length-H window inside an episode; windowed
        data ``[B, H]`` are used as they are.

        Raises:
            ValueError / KeyError naming the field for bad data (docs/bad_inputs.md).
        """
        h = self.config.horizon
        flat, starts = channel_windows(data, self.layout, h)
        flat = flat.to(self.device)
        t0 = time.perf_counter()
        LOGGER.info("prepare_data: %d transitions x %d channels -> %d windows of H = %d; normalising%s",
                    flat.shape[0], flat.shape[1], starts.numel(), h,
                    "" if bool(self.normalizer.fitted) else " (fitting the CDF normaliser first)")
        first = not bool(self.normalizer.fitted)
        if first:
            self.normalizer.fit(flat, **self._normaliser_steps(flat, starts, h))
        z = self.normalizer(flat.T).T.contiguous()  # the normalised data, computed once
        seen = z
        if self.coords is not None and not bool(self.coords.fitted):  # differences never cross an episode
            stride = max(1, starts.numel() // DIFFERENCE_FIT_WINDOWS)
            windows = gather_windows(z, starts.to(z.device)[::stride], h)
            seen = self.coords.fit(windows)(windows)
        if first and self.config.sigma_data is None:  # sigma_data: the std of what the network sees
            sd = float(seen.std())
            self.denoiser.sigma_data.fill_(sd if sd > 1e-3 else 1.0)
            self.ema.module.sigma_data.fill_(float(self.denoiser.sigma_data))
        self._data = {"raw": flat, "norm": z, "starts": starts.to(self.device)}
        LOGGER.info("prepare_data: done in %.1f s", time.perf_counter() - t0)

    @property
    def num_windows(self) -> int:
        return 0 if self._data is None else int(self._data["starts"].numel())

    @property
    def fit_target(self) -> int | None:
        """The step the current (or last) fit runs to, saved in checkpoints (``None`` before any
        fit): the ``K`` of the cosine schedule, and where ``fit(resume_from=..., steps=None)`` stops."""
        return self._fit_target

    # ------------------------------------------------------------------ training
    def fit(
        self,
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
        distributed=None,
    ) -> list[float]:
        """Train the denoiser for ``steps`` Adam steps on random windows of the data.

        Interruption: with ``checkpoint_path`` set, SIGINT and SIGTERM received during the
        fit are deferred to the end of the current step; the model is then saved to
        ``checkpoint_path`` and the signal is re-delivered to the handler that was installed
        before (``KeyboardInterrupt`` for SIGINT, termination for SIGTERM by default). The
        handlers are installed only for the duration of the fit (main thread only; a signal
        that was ignored stays ignored). A ``KeyboardInterrupt`` raised by ``callback`` also
        saves before propagating.

        Resuming: ``fit(data, resume_from=path)`` loads the checkpoint (weights, EMA,
        normaliser, optimiser, step, training-generator state) and continues; with
        ``steps=None`` it runs the steps the interrupted fit had left, so that the final
        weights equal those of an uninterrupted run bit for bit (given the same data and
        ``condition``). ``TrajectoryDiffusion.load(path)`` followed by ``fit(data, steps=k)``
        does the same with an explicit step count (the restored generator is used when none
        is passed).

        Args:
            data: offline transitions (``[T]`` TensorDict, ``[B, H]`` windows, or a TorchRL
                replay buffer); ``None`` reuses the data given before.
            steps: number of *additional* gradient steps (default
                :data:`~torchrl_coda.diffusion.fitting.DEFAULT_FIT_STEPS`, 8000: the realistic
                default's; the paper's 10 000; when resuming, default: the steps the
                checkpointed fit had left).
            condition: for a conditional model (``cond_dim > 0``), maps a batch of raw windows
                ``[B, H]`` (on the model's device) and the generator to conditions
                ``[B, cond_dim]``; dropped with probability ``cond_dropout``. Draw its noise on
                ``generator.device`` and move it to the windows' device.
            generator: source of all training randomness (batches, noise, dropout); may be a
                CPU generator for a CUDA model (numbers are drawn on the generator's device
                and moved). ``None``: :attr:`generator` if a checkpoint restored one, else
                torch's global RNG (then a resumed run is not bit-identical).
            progress: show a tqdm bar.
            checkpoint_path: if given, save there (atomically) every ``checkpoint_every`` steps,
                at the end, and on interruption, keeping the checkpoint before as
                ``<name>.prev.pt`` (:func:`~torchrl_coda.checkpoint.save_with_previous`).
            checkpoint_every: steps between periodic checkpoints.
            callback: called as ``callback(step, loss)`` after every step.
            resume_from: a checkpoint written by :meth:`save` / a previous fit to continue from.
                Its generator state is loaded into ``generator`` (or a new generator). If it
                cannot be read, its ``<name>.prev.pt`` is, with a
                :class:`~torchrl_coda.checkpoint.CheckpointFallbackWarning` naming the step.
            distributed: a :class:`~torchrl_coda.diffusion.distributed.DistributedConfig`: fit
                data-parallel over the ``torch.distributed`` process group (DDP, the global
                batch sharded over ranks, one seeded stream per shard;
                :func:`~torchrl_coda.diffusion.distributed.fit_distributed`); then pass no
                ``generator``. ``None`` (default): this process alone, as above.

        Returns:
            The loss of each step run by this call.

        Raises:
            ValueError: no data, a condition mismatch, a checkpoint of another configuration,
                or ``steps < 0``.
        """
        if distributed is not None:
            if generator is not None:
                raise ValueError("a distributed fit draws from one stream per shard, seeded by "
                                 "DistributedConfig.seed: pass no generator")
            return fit_distributed(self, data, steps, config=distributed, condition=condition,
                                   progress=progress, checkpoint_path=checkpoint_path,
                                   checkpoint_every=checkpoint_every, callback=callback,
                                   resume_from=resume_from)
        return fit_local(self, data, steps, condition=condition, generator=generator, progress=progress,
                         checkpoint_path=checkpoint_path, checkpoint_every=checkpoint_every, callback=callback,
                         resume_from=resume_from)

    def learning_rate(self) -> float:
        """The Adam learning rate of the next step under ``config.lr_schedule`` (:func:`~torchrl_coda.diffusion.fitting.learning_rate`)."""
        return learning_rate(self)

    # ------------------------------------------------------------------ sampling
    @torch.no_grad()
    def sample_channels(
        self,
        n: int,
        *,
        guidance: PolicyGuidance | None = None,
        cond: torch.Tensor | None = None,
        cfg_scale: float = 1.0,
        generator: torch.Generator | None = None,
        use_ema: bool = True,
        normalized: bool = False,
    ) -> torch.Tensor:
        """Sample ``[n, C, H]`` trajectories (original units; ``normalized``: the network's coordinates,
        :attr:`codec`).

        ``generator`` may live on the CPU for a CUDA model: latents and churn noise are drawn
        on the generator's device and moved, so a seed gives the same noise on every device.
        """
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        if not bool(self.normalizer.fitted):
            raise RuntimeError("the model has no fitted normaliser: fit() or load() it first")
        if cond is not None:
            if self.config.cond_dim == 0:
                raise ValueError("this model is unconditional (cond_dim = 0); cond must be None")
            cond = torch.as_tensor(cond, dtype=torch.float32, device=self.device)
            if cond.ndim == 1:
                cond = cond.expand(n, -1)
            if cond.shape != (n, self.config.cond_dim):
                raise ValueError(f"cond must be [{n}, {self.config.cond_dim}], got {list(cond.shape)}")
            if not bool(torch.isfinite(cond).all()):
                raise ValueError("cond has NaN/inf values; pass a finite condition")
        s = self.config.sampler
        sigmas = karras_sigmas(s.num_steps, s.sigma_min, s.sigma_max, s.rho)
        net = self.ema.module if use_ema else self.denoiser
        if self.config.autocast is not None:  # bfloat16 forwards, float32 sampler state (precision.py)
            net = AutocastDenoiser(net, self.config.autocast, self.device)
        elif self.config.trace_sampling:  # the same ops replayed from a trace (bit-equal), see traced.py
            net = sampling_denoiser(net, self.config.trace_min_batch)
        codec = self.codec
        hook = guidance.step_hook(self.layout, codec) if guidance is not None else None
        out = []
        c, h = self.layout.num_channels, self.config.horizon
        for lo in range(0, n, self.config.sample_batch_size):
            b = min(self.config.sample_batch_size, n - lo)
            if cond is not None:
                den = CFGDenoiser(net, cond[lo : lo + b], cfg_scale)
            else:
                den = net
            latents = randn((b, c, h), generator, device=self.device)
            z = heun_sampler(den, latents, sigmas, S_churn=s.S_churn, S_min=s.S_min,
                             S_max=s.S_max, S_noise=s.S_noise, generator=generator, step_hook=hook)
            out.append(z if normalized else codec.inverse(z))
        x = torch.cat(out)
        if not normalized:
            acts = self.layout.action_channels
            x[:, acts] = x[:, acts].clamp(self.layout.action_low, self.layout.action_high)
        return x

    def sample(self, n: int, **kwargs) -> TensorDict:
        """Sample ``n`` trajectories as a ``[n, H]`` TensorDict in TorchRL's transition layout.

        Keyword arguments are those of :meth:`sample_channels` (``guidance``, ``cond``,
        ``cfg_scale``, ``generator``, ``use_ema``). Every row has ``"synthetic" = True``;
        ``"mask"`` is False at the last step, whose next observation is unknown.
        """
        return self.layout.from_channels(self.sample_channels(n, **kwargs))

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict:
        """Everything needed to rebuild the model and resume its fit bit for bit."""
        gen = self.generator
        return {
            "format": CHECKPOINT_FORMAT,
            "layout": self.layout.to_dict(),
            "config": self.config.to_dict(),
            "denoiser": self.denoiser.state_dict(),
            "ema": self.ema.state_dict(),
            "normalizer": self.normalizer.state_dict(),
            "coords": None if self.coords is None else self.coords.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "fit_target": self._fit_target,
            "generator": None if gen is None else gen.get_state(),
            "generator_device": None if gen is None else str(gen.device),
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write weights, EMA, normaliser, optimiser, layout, config, step and the training
        generator's state to one file, atomically (a crash never leaves a partial file)."""
        atomic_save(self.state(), path)

    @classmethod
    def load(cls, path: str | os.PathLike, map_location=None,
             device: str | torch.device | None = None) -> "TrajectoryDiffusion":
        """Rebuild a model saved with :meth:`save`.

        Args:
            path: the checkpoint.
            map_location: passed to ``torch.load`` (default: the CPU).
            device: where the rebuilt model lives (default CPU).

        Raises:
            FileNotFoundError: no file at ``path``.
            ValueError: a truncated/corrupt file, or not a ``TrajectoryDiffusion`` checkpoint.
        """
        state = load_checkpoint(path, map_location if map_location is not None else "cpu")
        return cls.from_state(state, path, device=device)

    @classmethod
    def from_state(cls, state: dict, path: str | os.PathLike = "<state>",
                   device: str | torch.device | None = None) -> "TrajectoryDiffusion":
        """Rebuild a model from a checkpoint dict already read (:meth:`load` reads and calls this).

        Args:
            state: a :meth:`state` dict.
            path: the file it was read from, for the errors.
            device: where the rebuilt model lives (default CPU).

        Raises:
            ValueError: not a ``TrajectoryDiffusion`` checkpoint, or an invalid config/layout.
        """
        require_model_checkpoint(state, path)
        try:
            config = DiffusionConfig.from_dict(state["config"])
            layout = TrajectoryLayout(**state["layout"])
        except (TypeError, ValueError) as err:
            raise ValueError(f"checkpoint {os.fspath(path)!r} has an invalid config/layout: {err}") from err
        model = cls(layout, config, device=device)
        model.load_state(state)
        model.generator = restore_generator(state, None)
        return model

    def load_state(self, state: dict) -> None:
        """Load a :meth:`state` dict into this model.

        Raises:
            ValueError: the checkpoint's layout (agents, channels, bounds) or architecture
                (:data:`ARCHITECTURE_KEYS`: ``horizon``, ``unet``, ``cond_dim``, ``num_knots``,
                ``normalizer``, ``state_differences``) differs from this model's; one line naming
                each differing field with both values, and the remedy
                (``TrajectoryDiffusion.load(path)``).
        """
        if _layout_dict(state.get("layout")) != self.layout.to_dict():
            raise ValueError(
                f"checkpoint layout {state.get('layout')} does not match this model's layout "
                f"{self.layout.to_dict()}; load it with TrajectoryDiffusion.load(path) instead"
            )
        ours, theirs = self.config.to_dict(), as_written_now(state.get("config") or {})
        diff = [k for k in ARCHITECTURE_KEYS if k in theirs and _normal(theirs[k]) != _normal(ours[k])]
        if diff:
            detail = "; ".join(_differences({k: theirs[k] for k in diff}, {k: ours[k] for k in diff}))
            raise ValueError(
                f"checkpoint config differs from this model's in {diff}: {detail}; load it with "
                "TrajectoryDiffusion.load(path), which builds the model from the checkpoint's own config, "
                "or build this model with that config (a checkpoint of the paper's settings, the defaults "
                "before the realistic generator: DiffusionConfig.paper(horizon=...))"
            )
        try:
            self.denoiser.load_state_dict(state["denoiser"])
            self.ema.load_state_dict(state["ema"])
            self.normalizer.load_state_dict(state["normalizer"])
            if self.coords is not None:
                self.coords.load_state_dict(state["coords"])
            if state.get("optimizer") is not None:
                self.optimizer.load_state_dict(state["optimizer"])
        except (RuntimeError, KeyError, ValueError) as err:
            raise ValueError(f"checkpoint weights do not fit this model: {err}") from err
        self.step = int(state.get("step", 0))
        self._fit_target = state.get("fit_target")


def _layout_dict(d):
    """A checkpoint's layout as :meth:`TrajectoryLayout.to_dict` writes it now (``None`` if unreadable)."""
    try:
        return TrajectoryLayout(**d).to_dict()
    except (TypeError, ValueError):
        return d


def _differences(theirs: dict, ours: dict, prefix: str = "") -> list[str]:
    """``"unet.dim (checkpoint 16, model 64)"`` for every leaf where two config dicts differ."""
    out = []
    for key in theirs:
        a, b = theirs[key], ours.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif _normal(a) != _normal(b):
            out.append(f"{prefix}{key} (checkpoint {a!r}, model {b!r})")
    return out


def _normal(v):
    """Config values compared across checkpoints: tuples and lists alike."""
    if isinstance(v, dict):
        return {k: _normal(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_normal(x) for x in v]
    return v
