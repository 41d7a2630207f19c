"""``CODATransform``: drop CODA into an existing TorchRL replay buffer (paper Algorithm 2, "replay mix").

Appended to a ``ReplayBuffer`` / ``TensorDictReplayBuffer`` holding offline data, it replaces a
fraction ``ratio`` (alpha) of every sampled batch with synthetic transitions drawn from a pool
that is regenerated for the *live* policy every ``refresh_every`` samples (and, with
``stale_nats``, as soon as the pool has gone stale for the current policy)::

    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=256)
    rb.extend(offline_data)
    rb.append_transform(CODATransform(model, actor, ratio=0.5, refresh_every=1000))
    batch = rb.sample()          # same keys and batch size; batch["synthetic"] marks the new rows

Staleness-aware regeneration: ``CODATransform(..., stale_nats=0.01, stale_check_every=10)``
also regenerates when the pool's mean log-likelihood per action entry under the current policy
(the guidance's log-density on a fixed probe of the pool) has fallen by more than 0.01 nats
since generation (:class:`~torchrl_coda.replay.refresh.RefreshSchedule`). Every refresh and
its cause (``"first"``, ``"period"``, ``"stale"``, ``"manual"``) is in ``transform.last_refresh``,
the last check in ``transform.last_check``.

Batches of transitions ``[B]`` get synthetic transitions; batches of windows ``[B, L]`` (e.g.
from ``SliceSampler``) get synthetic windows (``L <= H - 1``, H the model horizon, so every
synthetic step has a known successor). Keys of the batch that the model does not generate are
filled by the rules of :func:`~torchrl_coda.replay.synthetic.conform_to` (bookkeeping keys:
``"index"`` -1, ``"episode"`` -1, ``"next_missing"`` False, per-agent / root done flags from
each other, ``("collector", ...)`` keys, ...); any other key is an error naming it unless its
value is given with ``fill={key: value}``. A ``VaultDataset`` batch needs no ``fill``.

Synthetic terminals. A generated window that terminates at step ``t < L - 1`` goes on with no
reset; those steps are *cut*: window batches get TorchRL's validity mask ``("collector",
"mask")`` ``[B, L, 1]`` (True on every real step; False on the synthetic steps after a
terminal), which stock losses (``TD3BCLoss``, ``IQLLoss``: ``loss_mask_key="auto"``) and
``MADDPGBCLoss`` leave out of their reductions, and ``"is_init"`` True on the first step after
the terminal where the batch has an ``"is_init"`` key (a recurrent actor restarts there).
Batches of transitions simply never draw those steps.

Priorities. ``TensorDictReplayBuffer`` writes its ``"index"`` (and other sampling info) *after*
the transforms have run (torchrl 0.15), so synthetic rows would carry the storage slot of the
real row they replaced and ``rb.update_tensordict_priority(batch)`` would give real rows
synthetic TD errors. Add the transform with :meth:`CODATransform.attach` (``transform.attach(rb)``
instead of ``rb.append_transform(transform)``): the buffer's ``sample`` then sets ``"index"`` to
-1 on synthetic rows (TorchRL's "no slot", which ``PrioritizedSampler.update_priority`` skips),
and its ``update_tensordict_priority`` / ``update_priority`` drop synthetic rows and negative
indices before they reach the sampler. ``transform.last_synthetic`` is the ``[B]`` mask of the
synthetic rows of the last batch the transform made (with ``prefetch``, a batch made ahead; the
guard itself reads each batch's own ``"synthetic"`` flag). With a plain ``append_transform`` the
synthetic rows keep the replaced row's slot: filter ``~batch["synthetic"]`` yourself.

Prefetch. Each generation round guides a frozen copy of the policy taken when the round starts
(``snapshot_policy=True``, the default), so a buffer with ``prefetch`` (``sample`` in a
background thread) runs no autograd through the live actor while the learner updates it. (The
copy itself, and the staleness checks' forward passes under ``no_grad``, read the live weights:
with ``prefetch`` they may see an optimizer step half-applied, as any background reader would.)

Checkpoints. ``get_extra_state`` stores the pool with a fingerprint of the policy's weights at
save time; after ``set_extra_state`` the next ``sample()`` compares it with the current weights:
equal (a run resumed with the weights of its checkpoint) keeps the pool as it is; different
regenerates it (cause ``"restored"``, with a warning on the ``"torchrl_coda"`` logger).

Progress. Every refresh logs an INFO line on the ``"torchrl_coda"`` logger (one before a
generation starts, one after) and, with ``logger=`` (a TorchRL ``Logger``), the scalars of
:mod:`torchrl_coda.replay.progress` (refresh time and cause, pool log-likelihood, synthetic
fraction, lambda).

The model and the policy are held as plain references, so ``append_transform`` neither puts the
policy in eval mode nor saves either in the buffer's ``state_dict`` (which holds the pool and
the counters instead).
"""

from __future__ import annotations

import time
from typing import Callable, Mapping

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from torchrl_coda.data.keys import SYNTHETIC
from torchrl_coda.diffusion.guidance import PolicyGuidance
from torchrl_coda.diffusion.model import TrajectoryDiffusion
from torchrl_coda.replay.adaptive_scale import AdaptiveScale, resolve_guidance_scale
from torchrl_coda.replay.priorities import guard_priorities
from torchrl_coda.replay.progress import LOGGER, report_refresh, report_start
from torchrl_coda.replay.refresh import RefreshSchedule
from torchrl_coda.replay.rows import LOSS_MASK, conform_to, cut_after_terminal, valid_transitions
from torchrl_coda.replay.synthetic import SyntheticConfig, SyntheticSource, policy_fingerprint


def _check_common_shapes(batch: TensorDictBase, rows: TensorDictBase) -> None:
    """Raise a ``ValueError`` naming the key if synthetic rows do not fit the buffer's batch.

    Keys only the batch has are left to :func:`conform_to` (filled by its rules, else an error);
    a key both have must have the same per-row shape (up to broadcasting of the synthetic value).
    """
    nb, nr = batch.batch_dims, rows.batch_dims
    for key in batch.keys(True, True):
        if key not in rows.keys(True, True):
            continue
        want, got = tuple(batch.get(key).shape[nb:]), tuple(rows.get(key).shape[nr:])
        try:
            ok = tuple(torch.broadcast_shapes(got, want)) == want
        except RuntimeError:
            ok = False
        if not ok:
            raise ValueError(
                f"CODATransform: synthetic field {key!r} has per-row shape {list(got)}, the "
                f"replay buffer's data have {list(want)}; the diffusion model / synthetic source "
                "was built for another layout (agents, observation or action sizes): fit it "
                "on this buffer's data"
            )


class CODATransform(Transform):
    """Replay-buffer transform mixing policy-tilted synthetic data into sampled batches.

    Args:
        model: trained :class:`TrajectoryDiffusion` (or pass ``source=``).
        policy: the live actor for policy guidance (``None``: no policy guidance).
        ratio: fraction alpha of each batch replaced by synthetic rows, in ``[0, 1]``.
        refresh_every: regenerate the pool once it has served this many ``sample()`` calls
            (paper: every 4 epochs; PGD: every 10k updates); ``None``: no fixed period (only
            with ``stale_nats``, or a pool generated once). The first sample always generates.
        guidance_scale: lambda of :class:`PolicyGuidance`; ``"auto"`` (or an
            :class:`~torchrl_coda.replay.adaptive_scale.AdaptiveScale`) chooses lambda at every
            refresh from a probe of a log grid (likelihood peak, realism kept); the choice is in
            ``transform.source.last_round``.
        schedule: guidance schedule name (``"cosine"``).
        condition: ``() -> y`` for a CFG model instead of policy guidance.
        num_trajectories: trajectories generated per refresh.
        cfg_scale: CFG weight when ``condition`` is given.
        source: a ready :class:`SyntheticSource` (replaces the arguments above).
        generator: randomness of the row choice and of the sampler.
        stale_nats: also regenerate when the pool's mean log-likelihood per action entry under
            the current policy has fallen by more than this many nats since the pool was
            generated (needs policy guidance; ``None``: off, the fixed period only).
        stale_check_every: check staleness every this many ``sample()`` calls after a refresh;
            each check costs one forward of the actor on the probe (no sampling).
        stale_probe: windows of the pool in the probe (its first ones).
        fill: ``{key: value}`` for batch keys the model does not generate and no rule of
            :func:`~torchrl_coda.replay.synthetic.conform_to` covers (others are an error).
        logger: a TorchRL ``Logger`` (e.g. ``CSVLogger``) receiving the scalars of every refresh
            (:mod:`torchrl_coda.replay.progress`); ``None``: the ``"torchrl_coda"`` log lines only.
        snapshot_policy: guide each round with a frozen copy of the policy (safe with
            ``prefetch``; :class:`~torchrl_coda.replay.synthetic.SyntheticConfig`).
        distributed: inside a ``torch.distributed`` job, generate each pool sharded across the
            ranks and gathered on every rank (``True`` or a ``DistributedConfig``;
            :class:`~torchrl_coda.replay.synthetic.SyntheticConfig`); every rank must sample
            its buffer the same number of times, and not with ``prefetch``. On one machine,
            ``DistributedConfig(num_shards=2, shard_threads=2)`` generates each pool as two
            shards on two threads of this process (no process group needed).

    Attributes:
        num_samples, num_refreshes: ``sample()`` calls and pool generations so far.
        last_refresh: the last refresh and its cause (see
            :class:`~torchrl_coda.replay.refresh.RefreshSchedule`; ``None`` before the first).
        last_check: the last staleness check (``None`` before the first).
        last_synthetic: ``[B]`` bool, the synthetic rows of the last batch (``None`` before).
    """

    def __init__(
        self,
        model: TrajectoryDiffusion | None = None,
        policy=None,
        *,
        ratio: float = 0.5,
        refresh_every: int | None = 1000,
        guidance_scale: float | str | AdaptiveScale = 1.0,
        schedule: str = "cosine",
        condition: Callable[[], torch.Tensor] | None = None,
        num_trajectories: int = 1000,
        cfg_scale: float = 1.0,
        source: SyntheticSource | None = None,
        generator: torch.Generator | None = None,
        stale_nats: float | None = None,
        stale_check_every: int = 1,
        stale_probe: int = 64,
        fill: Mapping | None = None,
        logger=None,
        snapshot_policy: bool = True,
        distributed=False,
    ):
        super().__init__(in_keys=[], out_keys=[SYNTHETIC])
        if not 0.0 <= float(ratio) <= 1.0:
            raise ValueError(f"CODATransform ratio must be in [0, 1], got {ratio}")
        if refresh_every is not None and refresh_every < 1:
            raise ValueError(f"CODATransform refresh_every must be >= 1 or None, got {refresh_every}")
        if source is None:
            if model is None:
                raise ValueError("CODATransform needs a model (or a SyntheticSource via source=)")
            scale, adaptive = resolve_guidance_scale(guidance_scale)
            if adaptive is not None and policy is None:
                raise ValueError("guidance_scale='auto' needs a policy to guide toward (policy=)")
            guidance = PolicyGuidance(policy, scale, schedule=schedule) if policy is not None else None
            source = SyntheticSource(
                model,
                guidance=guidance,
                condition=condition,
                config=SyntheticConfig(num_trajectories=num_trajectories, cfg_scale=cfg_scale,
                                       snapshot_policy=snapshot_policy, distributed=distributed),
                generator=generator,
                adaptive=adaptive,
            )
        # plain attributes, not submodules: eval()/state_dict() of the buffer must not reach them
        self.__dict__["source"] = source
        self.__dict__["schedule"] = RefreshSchedule(source, refresh_every=refresh_every, stale_nats=stale_nats,
                                                    stale_check_every=stale_check_every, stale_probe=stale_probe)
        self.ratio = float(ratio)
        self.generator = generator
        self.num_samples = 0
        self.num_refreshes = 0
        self._windows: TensorDictBase | None = None
        self._transitions: TensorDictBase | None = None
        self.fill = dict(fill or {})
        self.__dict__["logger"] = logger
        self.last_synthetic: torch.Tensor | None = None
        self._restored_fingerprint: str | None = None  # set by set_extra_state, checked on the next sample
        self._reported = True

    def attach(self, rb):
        """Append this transform to ``rb`` and make its priority updates skip synthetic rows.

        Use instead of ``rb.append_transform(transform)`` (see the module docstring,
        "Priorities"). Returns ``rb``.
        """
        if not any(t is self for t in rb._transform):
            rb.append_transform(self)
        guard_priorities(rb)
        return rb

    @property
    def policy(self):
        return self.source.policy

    @property
    def refresh_every(self) -> int | None:
        return self.schedule.refresh_every

    @refresh_every.setter
    def refresh_every(self, value: int | None) -> None:
        if value is not None and int(value) < 1:
            raise ValueError(f"CODATransform refresh_every must be >= 1 or None, got {value}")
        self.schedule.refresh_every = None if value is None else int(value)

    @property
    def last_refresh(self) -> dict | None:
        """The last refresh: step, cause, seconds, pool log-likelihoods (``RefreshSchedule``)."""
        return self.schedule.last_refresh

    @property
    def last_check(self) -> dict | None:
        """The last staleness check (``RefreshSchedule.last_check``)."""
        return self.schedule.last_check

    # -------------------------------------------------------------- pool
    def refresh(self, cause: str | None = None) -> None:
        """Regenerate the synthetic pool for the current policy now.

        Args:
            cause: recorded in :attr:`last_refresh` (default ``"first"`` when there is no pool
                yet, else ``"manual"``).
        """
        if cause is None:
            cause = "first" if self._windows is None else "manual"
        previous = self._windows
        report_start(type(self).__name__, self.source.config.num_trajectories, cause)
        t0 = time.perf_counter()
        self._windows = self.source.generate_windows()
        seconds = time.perf_counter() - t0
        self._transitions = valid_transitions(self._windows)
        self.num_refreshes += 1
        self.schedule.refreshed(self.num_samples, cause, self._windows, seconds, self.num_refreshes, previous)
        self._restored_fingerprint = None
        self._reported = False  # reported with the synthetic fraction of the batch it serves
        if cause == "manual":
            self._report(None)

    def _report(self, fraction: float | None) -> None:
        self._reported = True
        report_refresh(type(self).__name__, self.last_refresh, self.source.last_round, logger=self.logger,
                       synthetic_fraction=fraction)

    def _restored_cause(self) -> str | None:
        """``"restored"`` when the restored pool was saved under other policy weights."""
        saved, self._restored_fingerprint = self._restored_fingerprint, None
        if saved is None or self._windows is None:
            return None
        now = policy_fingerprint(self.policy)
        if now is None or now == saved:
            return None
        LOGGER.warning(
            "CODATransform: the synthetic pool restored by set_extra_state was saved under other policy "
            "weights (fingerprint %s, now %s): regenerating it for the current policy", saved[:8], now[:8])
        return "restored"

    def _pool_for(self, batch: TensorDictBase) -> TensorDictBase:
        if batch.batch_dims == 1:
            return self._transitions
        if batch.batch_dims == 2:
            length, horizon = batch.shape[1], self._windows.shape[1]
            if length > horizon - 1:
                raise ValueError(
                    f"batches of windows of length {length} need a model horizon of at least "
                    f"{length + 1} (each synthetic step needs its successor); the model has H = {horizon}"
                )
            return cut_after_terminal(self._windows[:, :length].exclude("mask"))
        raise ValueError(f"CODATransform expects batches [B] or [B, L], got {list(batch.batch_size)}")

    # -------------------------------------------------------------- transform API
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """On ``sample()``: replace ``round(ratio * B)`` random rows by synthetic rows."""
        cause = self._restored_cause() or self.schedule.due(self.num_samples, self._windows)
        if cause is not None:
            self.refresh(cause)
        self.num_samples += 1
        b = tensordict.shape[0]
        k = int(round(self.ratio * b))
        if not self._reported:
            self._report(k / max(b, 1))
        out = tensordict.clone()
        flag_shape = (*out.batch_size, 1)
        if SYNTHETIC not in out.keys():
            out.set(SYNTHETIC, torch.zeros(flag_shape, dtype=torch.bool, device=out.device))
        if out.batch_dims == 2 and LOSS_MASK not in out.keys(True):
            out.set(LOSS_MASK, torch.ones(flag_shape, dtype=torch.bool, device=out.device))
        self.last_synthetic = torch.zeros(b, dtype=torch.bool)
        if k == 0:
            return out
        pool = self._pool_for(tensordict)
        if pool.shape[0] == 0:
            raise RuntimeError("the synthetic pool has no valid transitions; generate longer windows")
        dev = out.device if out.device is not None else out.get(SYNTHETIC).device
        pos = torch.randperm(b, generator=self.generator)[:k]
        pick = torch.randint(pool.shape[0], (k,), generator=self.generator)
        rows = pool[pick]
        if dev is not None:
            rows = rows.to(dev)
        replaced = out[pos]
        _check_common_shapes(replaced, rows)
        fill = conform_to(rows, replaced, fill=self.fill)  # the batch's keys (conform_to's rules)
        fill.get(SYNTHETIC).fill_(True)
        out[pos] = fill
        self.last_synthetic[pos] = True
        return out

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        """On ``extend()``: offline data are stored as they are."""
        return tensordict

    def _apply_transform(self, obs):  # pragma: no cover - the transform works on whole batches
        raise RuntimeError("CODATransform transforms whole batches (forward), not single keys")

    def transform_observation_spec(self, observation_spec):
        return observation_spec

    # -------------------------------------------------------------- checkpoints
    def get_extra_state(self) -> dict:
        return {
            "num_samples": self.num_samples,
            "num_refreshes": self.num_refreshes,
            "windows": self._windows,
            "generator": None if self.generator is None else self.generator.get_state(),
            "schedule": self.schedule.state_dict(),
            "policy_fingerprint": policy_fingerprint(self.policy),
        }

    def set_extra_state(self, state: dict) -> None:
        self.num_samples = int(state["num_samples"])
        self.num_refreshes = int(state["num_refreshes"])
        self._windows = state["windows"]
        self._transitions = None if self._windows is None else valid_transitions(self._windows)
        # the weights the pool was saved under: equal now (weights restored first) -> keep the pool;
        # else compared again on the next sample (the weights may be loaded after the buffer)
        saved = state.get("policy_fingerprint")
        self._restored_fingerprint = None if saved is None or saved == policy_fingerprint(self.policy) else saved
        self._reported = True
        if state.get("generator") is not None and self.generator is not None:
            self.generator.set_state(state["generator"])
        if "schedule" in state:
            self.schedule.load_state_dict(state["schedule"])
        else:  # a checkpoint from before staleness: the pool was made at the last period boundary
            every, n = self.schedule.refresh_every or 1, self.num_samples
            at = None if self._windows is None else (max(n - 1, 0) // every) * every
            self.schedule.load_state_dict({"refreshed_at": at})

    def __repr__(self) -> str:
        stale = "" if self.schedule.stale_nats is None else (
            f"stale_nats={self.schedule.stale_nats}, stale_check_every={self.schedule.stale_check_every}, ")
        return (f"{type(self).__name__}(ratio={self.ratio}, refresh_every={self.refresh_every}, {stale}"
                f"guidance={self.source.guidance!r}, adaptive={self.source.adaptive is not None}, "
                f"conditional={self.source.condition is not None})")
