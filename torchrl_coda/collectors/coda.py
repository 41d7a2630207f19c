"""``CODACollector``: a TorchRL collector of policy-guided synthetic data (paper Algorithm 2).

Where TorchRL's ``Collector`` steps an environment with the live policy, ``CODACollector``
samples the diffusion model *toward* the live policy (CODA's on-policy synthetic data) through
the same :class:`~torchrl_coda.replay.synthetic.SyntheticSource` routine that
:class:`~torchrl_coda.replay.transforms.CODATransform` uses::

    collector = CODACollector(model, actor, frames_per_batch=2000, total_frames=200_000,
                              guidance_scale=0.6)
    for windows in collector:                  # [n, H] synthetic windows, n = ceil(2000 / H)
        ...                                    # train on them (or write them to a buffer)
        collector.update_policy_weights_()     # no-op: the collector holds the live actor

Layout of a batch (no ``replay_buffer``): ``[n, H]`` windows (dim names ``[None, "time"]``)
in TorchRL's transition layout (DESIGN §3), with ``"synthetic"`` True, ``"mask"`` ``[n, H, 1]``
(False at the last step, whose successor is unknown) and ``("collector", "traj_ids")``
``[n, H]`` (one id per window, unique over the collector's life).

Synthetic terminals: a window that terminates before its last step goes on with no reset; the
steps after the terminal are cut: ``("collector", "mask")`` ``[n, H, 1]`` (TorchRL's validity
mask, honoured by stock losses and ``MADDPGBCLoss``) is False there and at the last step
(``"mask"``), and ``"is_init"`` is True on the first step after the terminal.

With ``replay_buffer``: each batch's *valid flat transitions* (``valid_transitions``: the
steps whose successor is known, or that terminate, and that do not follow a terminal;
``"mask"`` dropped) are written with ``replay_buffer.extend`` and the iterator yields ``None``,
like the stock ``Collector``. Each new batch *replaces* the synthetic set (paper Algorithm 2:
``D_syn`` is regenerated for the current policy, not accumulated): the online part of an
``OfflineToOnlineReplayBuffer`` is emptied before the write; any other buffer must hold only
the collector's data (it is emptied before each write; a buffer that already holds rows at the
first write is refused). ``accumulate=True`` keeps every batch instead (the buffer then mixes
data from all past policies).
Windows stay recoverable from the buffer with ``SliceSampler(traj_key=("collector",
"traj_ids"))``. With a :class:`torchrl.data.OfflineToOnlineReplayBuffer` the synthetic
transitions go to its online part and are mixed with the offline data at its
``offline_fraction``; its ``sample`` concatenates both parts, so the synthetic rows are given
exactly the keys of one offline sample (``like``; see :func:`conform_to`).

Regeneration: by default every iteration generates a new batch (``refresh_every=1``). With
``refresh_every=K`` and/or ``stale_nats`` (staleness-aware regeneration, see
:class:`~torchrl_coda.replay.refresh.RefreshSchedule`) an iteration reuses the last batch
while it is fresh: it yields that batch again (a copy), or, with ``replay_buffer``, writes
nothing and yields ``None``; a new batch is generated when the last one is ``K`` iterations
old or when its mean log-likelihood per action entry under the current policy (a probe of
``stale_probe`` windows, the guidance's log-density) has fallen by more than ``stale_nats``
since it was generated, checked every ``stale_check_every`` iterations (one actor forward on
the probe each). ``collector.last_refresh`` records each generation and its cause
(``"first"``, ``"period"``, ``"stale"``, ``"restored"``), ``collector.num_refreshes`` counts them; each is logged (a line on
the ``"torchrl_coda"`` logger, and the scalars of :mod:`torchrl_coda.replay.progress` on a TorchRL
``logger=``; the synthetic fraction is 1 without a buffer, ``1 - offline_fraction`` with an
``OfflineToOnlineReplayBuffer`` and the synthetic share of the buffer otherwise).

Frames: the counter advances by ``frames_per_batch`` per batch (so ``len(collector) ==
ceil(total_frames / frames_per_batch)``, as for the stock collector); a batch holds
``n * H >= frames_per_batch`` window steps (``collector.frames_per_batch``), of which about
``n * (H - 1)`` are valid transitions (counted in ``collector.num_transitions``).
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.collectors import BaseCollector

from torchrl_coda.collectors.coda_config import CODACollectorConfig
from torchrl_coda.collectors.synthetic_set import empty_synthetic_set, offline_template, synthetic_fraction
from torchrl_coda.diffusion.guidance import PolicyGuidance
from torchrl_coda.diffusion.model import TrajectoryDiffusion
from torchrl_coda.replay.adaptive_scale import AdaptiveScale, resolve_guidance_scale
from torchrl_coda.replay.progress import LOGGER, report_refresh, report_start
from torchrl_coda.replay.refresh import RefreshSchedule
from torchrl_coda.replay.rows import conform_to, cut_after_terminal, valid_transitions
from torchrl_coda.replay.synthetic import SyntheticConfig, SyntheticSource, policy_fingerprint

TRAJ_IDS = ("collector", "traj_ids")


class CODACollector(BaseCollector):
    """Collector of guided synthetic transitions for the live policy.

    Args:
        model: the trained :class:`TrajectoryDiffusion` (or pass ``source=``).
        policy: the live actor that guidance follows (held by reference: pass the actor
            you train, and :meth:`update_policy_weights_` is a no-op; pass a copy and
            :meth:`update_policy_weights_` copies new weights into it). ``None``: no policy
            guidance (unconditional, or CFG with ``condition``).

    Keyword Args:
        frames_per_batch: requested transitions per batch (see the module docstring).
        total_frames: total frames before the iterator stops (``-1``: endless).
        guidance_scale: lambda of policy guidance, or ``"auto"`` (chosen per batch; the
            choice, the probe's likelihoods/realism and its seconds are in
            ``collector.source.last_round``).
        schedule: guidance schedule name.
        condition: ``() -> y`` returning the current CFG condition (conditional models).
        cfg_scale: CFG weight.
        replay_buffer: if given, batches are written there (valid flat transitions) and the
            iterator yields ``None``.
        like: a template batch whose keys the output gets exactly (:func:`conform_to`);
            defaults to one sample of ``replay_buffer.offline_buffer`` when
            ``replay_buffer`` is an ``OfflineToOnlineReplayBuffer``.
        source: a ready :class:`SyntheticSource` (replaces ``model``, ``policy``,
            ``guidance_scale``, ``schedule``, ``condition`` and ``cfg_scale``).
        seed: seed of a new generator (when ``generator`` is not given).
        generator: the randomness of the sampler (shared with ``source`` if both exist).
        device: device of the yielded/written batches (``None``: the model's).
        postproc: optional ``TensorDict -> TensorDict`` applied to each batch.
        refresh_every: iterations a generated batch is reused for (default 1: a new batch
            every iteration, as the stock collector; ``None``: only when stale).
        stale_nats: staleness threshold, nats per action entry (``None``: off; needs policy
            guidance). See the module docstring.
        stale_check_every: iterations between staleness checks (one actor forward on the probe).
        stale_probe: windows of the batch in the staleness probe.
        accumulate: with ``replay_buffer``, keep all batches (default ``False``: each new batch
            replaces the previous synthetic set; see the module docstring).
        fill: ``{key: value}`` for keys of ``like`` the model does not generate (:func:`conform_to`).
        logger: a TorchRL ``Logger`` receiving the scalars of every generation
            (:mod:`torchrl_coda.replay.progress`).
        snapshot_policy: guide each round with a frozen copy of the policy
            (:class:`~torchrl_coda.replay.synthetic.SyntheticConfig`).
        distributed: inside a ``torch.distributed`` job, generate each batch sharded across the
            ranks and gathered on every rank (``True`` or a ``DistributedConfig``;
            :class:`~torchrl_coda.replay.synthetic.SyntheticConfig`); every rank must iterate
            the collector in step. On one machine,
            ``DistributedConfig(num_shards=2, shard_threads=2)`` generates each batch as two
            shards on two threads of this process (no process group needed).

    Attributes:
        num_refreshes: batches generated so far.
        last_refresh: the last generation: step (iteration), cause, seconds, the probe's
            log-likelihoods (:class:`~torchrl_coda.replay.refresh.RefreshSchedule`).
        last_check: the last staleness check.
    """

    def __init__(
        self,
        model: TrajectoryDiffusion | None = None,
        policy: nn.Module | None = None,
        *,
        frames_per_batch: int,
        total_frames: int = -1,
        guidance_scale: float | str | AdaptiveScale = 1.0,
        schedule: str = "cosine",
        condition: Callable[[], torch.Tensor] | None = None,
        cfg_scale: float = 1.0,
        replay_buffer=None,
        like: TensorDictBase | None = None,
        source: SyntheticSource | None = None,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
        postproc: Callable[[TensorDictBase], TensorDictBase] | None = None,
        refresh_every: int | None = 1,
        stale_nats: float | None = None,
        stale_check_every: int = 1,
        stale_probe: int = 64,
        accumulate: bool = False,
        fill: Mapping | None = None,
        logger=None,
        snapshot_policy: bool = True,
        distributed=False,
    ):
        super().__init__()
        self.config = CODACollectorConfig(frames_per_batch, total_frames, guidance_scale, schedule, cfg_scale,
                                          refresh_every, stale_nats, stale_check_every, stale_probe, accumulate)
        if source is None:
            if model is None:
                raise ValueError("CODACollector needs a model (or a SyntheticSource via source=)")
            scale, adaptive = resolve_guidance_scale(guidance_scale)
            if adaptive is not None and policy is None:
                raise ValueError("guidance_scale='auto' needs a policy to guide toward (policy=)")
            guidance = PolicyGuidance(policy, scale, schedule=schedule) if policy is not None else None
            source = SyntheticSource(model, guidance=guidance, condition=condition,
                                     config=SyntheticConfig(cfg_scale=cfg_scale, snapshot_policy=snapshot_policy,
                                                            distributed=distributed),
                                     adaptive=adaptive)
        elif policy is not None and source.policy is not policy:
            raise ValueError("policy= differs from the policy of source=; give one of them")
        if generator is None:
            generator = source.generator if source.generator is not None else torch.Generator()
            if seed is not None:
                generator.manual_seed(seed)
        source.generator = generator
        self.source = source
        self.schedule = RefreshSchedule(source, refresh_every=refresh_every, stale_nats=stale_nats,
                                        stale_check_every=stale_check_every, stale_probe=stale_probe)
        self.num_refreshes = 0
        self._windows: TensorDictBase | None = None
        self.generator = generator
        self.horizon = source.model.config.horizon
        self.windows_per_batch = math.ceil(frames_per_batch / self.horizon)
        # the stock collector's names: requested size, and the size actually produced
        self.requested_frames_per_batch = int(frames_per_batch)
        self.frames_per_batch = self.windows_per_batch * self.horizon
        self.total_frames = int(total_frames)
        self.replay_buffer = replay_buffer
        if like is None and replay_buffer is not None and hasattr(replay_buffer, "offline_buffer"):
            like = offline_template(replay_buffer)
        self.like = like
        self.device = torch.device(device) if device is not None else None
        self.postproc = postproc
        self.accumulate = bool(accumulate)
        self.fill = dict(fill or {})
        self.logger = logger
        self._written = 0  # rows of the current synthetic set in replay_buffer
        self._restored_fingerprint: str | None = None
        self._frames = 0
        self._iter = -1
        self._traj_count = 0
        self.num_transitions = 0
        self._shutdown = False

    # ------------------------------------------------------------------ policy
    @property
    def policy(self) -> nn.Module | None:
        """The policy that guidance follows (``None`` without policy guidance)."""
        return self.source.policy

    def update_policy_weights_(
        self,
        policy_or_weights: TensorDictBase | nn.Module | Mapping | None = None,
        *,
        weights: TensorDictBase | Mapping | None = None,
        policy: nn.Module | None = None,
        **kwargs,
    ) -> None:
        """Copy new weights into the collector's policy (in place, no-op for the live reference).

        Args:
            policy_or_weights: a module (its parameters and buffers are copied), a TensorDict
                of weights (e.g. ``TensorDict.from_module(actor)``), or a ``state_dict``.
                ``None``, or the collector's own policy object: nothing to do, the collector
                already reads the live weights.
            weights: keyword form of a TensorDict / state_dict.
            policy: keyword form of a module.
            **kwargs: ``worker_ids`` / ``model_id`` of the stock API; a single local worker
                holds the only policy (``model_id`` must be ``None`` or ``"policy"``).

        Raises:
            ValueError: more than one source of weights, or another ``model_id``.
            RuntimeError: weights are given but the collector has no policy.
        """
        given = [x for x in (policy_or_weights, weights, policy) if x is not None]
        if len(given) > 1:
            raise ValueError("give one of policy_or_weights, weights= or policy=")
        model_id = kwargs.pop("model_id", None)
        kwargs.pop("worker_ids", None)
        if model_id not in (None, "policy"):
            raise ValueError(f"CODACollector holds one model, 'policy'; got model_id={model_id!r}")
        if kwargs:
            raise TypeError(f"unexpected arguments {sorted(kwargs)}")
        src = given[0] if given else None
        target = self.policy
        if src is None or src is target:
            return
        if target is None:
            raise RuntimeError("this collector has no policy (no policy guidance) to update")
        if isinstance(src, nn.Module):
            src = TensorDict.from_module(src)
        if isinstance(src, TensorDictBase):
            dst = TensorDict.from_module(target)
            with torch.no_grad():
                dst.update_(src.to(dst.device) if dst.device is not None else src)
        elif isinstance(src, Mapping):
            target.load_state_dict(src)
        else:
            raise TypeError(f"cannot take weights from a {type(src).__name__}")

    @property
    def last_refresh(self) -> dict | None:
        """The last generation and its cause (``RefreshSchedule.last_refresh``)."""
        return self.schedule.last_refresh

    @property
    def last_check(self) -> dict | None:
        """The last staleness check (``RefreshSchedule.last_check``)."""
        return self.schedule.last_check

    @property
    def _reuses(self) -> bool:
        """Whether a batch can serve more than one iteration."""
        return self.schedule.refresh_every != 1

    # ------------------------------------------------------------------ iteration
    def _next_windows(self) -> tuple[TensorDictBase, bool]:
        """This iteration's windows and whether they were generated now (else reused)."""
        cause = self._restored_cause() or self.schedule.due(self._iter, self._windows)
        if cause is None:
            return self._windows.clone(), False
        previous = self._windows
        report_start(type(self).__name__, self.windows_per_batch, cause)
        t0 = time.perf_counter()
        windows = self._batch()
        seconds = time.perf_counter() - t0
        self._windows = windows
        self.num_refreshes += 1
        self.schedule.refreshed(self._iter, cause, windows, seconds, self.num_refreshes, previous)
        return (windows.clone() if self._reuses else windows), True

    def _restored_cause(self) -> str | None:
        saved, self._restored_fingerprint = self._restored_fingerprint, None
        if saved is None or self._windows is None:
            return None
        now = policy_fingerprint(self.policy)
        if now is None or now == saved:
            return None
        LOGGER.warning("CODACollector: the batch restored by load_state_dict was saved under other policy "
                       "weights (fingerprint %s, now %s): generating a new one", saved[:8], now[:8])
        return "restored"

    def _synthetic_fraction(self) -> float:
        return synthetic_fraction(self.replay_buffer, self._written)

    def _write(self, out: TensorDictBase) -> None:
        """Write a new batch to the buffer: replace the synthetic set (default) or add to it."""
        if not self.accumulate:
            empty_synthetic_set(self.replay_buffer, self._written)
            self._written = 0
        self.replay_buffer.extend(out)
        self._written += out.shape[0]

    def _batch(self) -> TensorDictBase:
        windows = self.source.generate_windows(self.windows_per_batch)
        n, h = windows.shape
        ids = torch.arange(self._traj_count, self._traj_count + n, device=windows.device)
        windows.set(TRAJ_IDS, ids[:, None].expand(n, h).clone())
        cut_after_terminal(windows)
        self._traj_count += n
        return windows

    def iterator(self) -> Iterator[TensorDictBase | None]:
        """Yields ``[n, H]`` windows (or ``None`` after writing to ``replay_buffer``)."""
        while not self._shutdown and (self.total_frames < 0 or self._frames < self.total_frames):
            self._iter += 1
            if self.pre_collect_hook is not None:
                self.pre_collect_hook()
            windows, new = self._next_windows()
            self._frames += self.requested_frames_per_batch
            if self.replay_buffer is not None and not new:
                yield None  # the buffer already holds this batch: nothing new to write
                continue
            valid = valid_transitions(windows)
            if new:
                self.num_transitions += valid.numel()
            out = valid if self.replay_buffer is not None else windows
            if self.like is not None:
                out = conform_to(out, self.like, fill=self.fill)
            if self.device is not None:
                out = out.to(self.device)
            if self.postproc is not None:
                out = self.postproc(out)
            if self.post_collect_hook is not None:
                self.post_collect_hook(out)
            if self.replay_buffer is not None:
                self._write(out)
            if new:
                report_refresh(type(self).__name__, self.last_refresh, self.source.last_round, logger=self.logger,
                               synthetic_fraction=self._synthetic_fraction())
            if self.replay_buffer is not None:
                yield None
            else:
                yield out

    # ------------------------------------------------------------------ bookkeeping
    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Reseed the sampler's generator: the same seed gives the same batches (same weights).

        Args:
            seed: the seed.
            static_seed: unused (one generator, no per-worker increment).

        Returns:
            ``seed``.
        """
        self.generator.manual_seed(int(seed))
        return int(seed)

    def state_dict(self) -> OrderedDict:
        """Counters, the generator and refresh-schedule state (not the policy or model weights).

        When a batch can be reused (``refresh_every != 1``) the last batch is saved too.
        """
        return OrderedDict(
            frames=self._frames,
            iter=self._iter,
            traj_count=self._traj_count,
            num_transitions=self.num_transitions,
            generator=self.generator.get_state(),
            num_refreshes=self.num_refreshes,
            schedule=self.schedule.state_dict(),
            windows=self._windows if self._reuses else None,
            written=self._written,
            policy_fingerprint=policy_fingerprint(self.policy) if self._reuses else None,
        )

    def load_state_dict(self, state_dict: Mapping, **kwargs) -> None:
        """Restore :meth:`state_dict`: iteration resumes with the same next batch."""
        self._frames = int(state_dict["frames"])
        self._iter = int(state_dict["iter"])
        self._traj_count = int(state_dict.get("traj_count", 0))
        self.num_transitions = int(state_dict.get("num_transitions", 0))
        if state_dict.get("generator") is not None:
            self.generator.set_state(state_dict["generator"])
        self.num_refreshes = int(state_dict.get("num_refreshes", 0))
        self._windows = state_dict.get("windows")
        self._written = int(state_dict.get("written", 0))
        saved = state_dict.get("policy_fingerprint")  # as CODATransform.set_extra_state
        self._restored_fingerprint = None if saved is None or saved == policy_fingerprint(self.policy) else saved
        if "schedule" in state_dict:
            self.schedule.load_state_dict(state_dict["schedule"])
        if self._windows is None:  # nothing to reuse: the next iteration generates
            self.schedule.refreshed_at = None

    def shutdown(self, timeout: float | None = None, close_env: bool = True,
                 raise_on_error: bool = True) -> None:
        """Stop iterating (there is no environment or worker to close)."""
        self._shutdown = True

    def __repr__(self) -> str:
        total = "endless" if self.total_frames < 0 else self.total_frames
        return (f"{type(self).__name__}(frames_per_batch={self.requested_frames_per_batch}, "
                f"windows_per_batch={self.windows_per_batch}, horizon={self.horizon}, "
                f"total_frames={total}, frames={self._frames}, guidance={self.source.guidance!r}, "
                f"conditional={self.source.condition is not None}, "
                f"replay_buffer={type(self.replay_buffer).__name__ if self.replay_buffer is not None else None})")
