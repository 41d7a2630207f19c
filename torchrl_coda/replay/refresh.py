"""When a synthetic pool is regenerated: a period, staleness under the current policy, and a record.

Staleness-aware regeneration (:class:`RefreshSchedule`, used by :class:`CODATransform` and
:class:`CODACollector`). A pool generated for the policy ``pi_r`` goes stale as the learner moves
on: each agent then best-responds to where its teammates *were*. Besides a fixed period, the pool
is regenerated when its mean log-likelihood under the *current* policy,

    l(pi) = mean_probe sum_t sum_i log pi_i(a_t^i | o_t^i) / (H N A)   (nats per action entry),

measured on a fixed probe of the pool (its first ``stale_probe`` windows) with the guidance's own
log-density (:meth:`PolicyGuidance.trajectory_log_prob`), has fallen by more than ``stale_nats``
since generation: ``l_{pi_r}(pool) - l_{pi_t}(pool) > stale_nats``. Each check costs one forward of
the actor on the probe (no sampling); each refresh and its cause (``"first"``, ``"period"``,
``"stale"``, ``"manual"``) is recorded in :attr:`RefreshSchedule.last_refresh` for a logger.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase

from torchrl_coda.diffusion.guidance import pool_log_likelihood
from torchrl_coda.diffusion.process_group import any_rank


class PoolSource(Protocol):
    """What the schedule reads of its source (a :class:`~torchrl_coda.replay.synthetic.SyntheticSource`):
    the guidance that scores a pool (``None``: unguided), the model whose layout the windows have, and
    whether generation is sharded over ranks (then every rank regenerates together)."""

    guidance: Any
    model: Any
    sharded: bool


REFRESH_CAUSES = ("first", "period", "stale", "manual", "restored")


class RefreshSchedule:
    """When a synthetic pool is regenerated, and a record of each refresh (see the module docstring).

    Shared by :class:`~torchrl_coda.replay.transforms.CODATransform` (one step = one ``sample()``)
    and :class:`~torchrl_coda.collectors.coda.CODACollector` (one step = one iteration). A pool
    made at step ``r`` serves steps ``r, r + 1, ...``; at step ``t`` it is regenerated

    * ``"first"``: when there is no pool yet;
    * ``"period"``: when ``t - r >= refresh_every`` (the pool's age; without staleness and manual
      refreshes this is every ``refresh_every`` steps from step 0, as before);
    * ``"restored"``: (set by the owner) a pool restored from a checkpoint saved under other
      policy weights than the current ones;
    * ``"stale"``: at a staleness check (``t - r`` a positive multiple of ``stale_check_every``),
      when the probe's log-likelihood per action entry under the current policy is more than
      ``stale_nats`` below its value right after generation. Each check costs one forward of the
      actor on the probe (``stale_probe`` windows).

    With policy guidance each refresh also scores the new pool and the one it replaces on their
    probes (two more actor forwards, no sampling), staleness on or off, for :attr:`last_refresh`.

    Args:
        source: the :class:`SyntheticSource` (its guidance gives the log-density).
        refresh_every: maximal age of the pool in steps (``None``: no period; then the pool is
            regenerated only when stale, or never without ``stale_nats``).
        stale_nats: staleness threshold in nats per action entry (``None``: off).
        stale_check_every: steps between staleness checks.
        stale_probe: windows of the pool in the probe (its first ones: the pool's windows are
            i.i.d. samples, so they are a fixed, unbiased subset).

    Attributes:
        refreshed_at: step of the last refresh (``None`` before the first).
        reference: the pool's probe log-likelihood per action entry right after its generation
            (under the policy it was generated for; ``None`` without policy guidance).
        last_refresh: a dict per refresh for loggers: ``"refresh"`` (1-based), ``"step"``,
            ``"cause"``, ``"seconds"`` (generation, including an adaptive-lambda probe),
            ``"log_likelihood"`` (the new pool's probe value, ``reference``), and for the pool it
            replaced ``"previous_log_likelihood"`` (its value at generation), ``"previous_log_likelihood_now"``
            (its value under the current policy), ``"drop"`` (their difference, nats per action
            entry) and ``"age"`` (steps served). Values are ``None`` where they do not apply (no
            previous pool, no policy guidance).
        last_check: the last staleness check: ``"step"``, ``"log_likelihood"`` (now),
            ``"reference"``, ``"drop"``, ``"stale"``.
    """

    def __init__(
        self,
        source: PoolSource,
        *,
        refresh_every: int | None,
        stale_nats: float | None = None,
        stale_check_every: int = 1,
        stale_probe: int = 64,
    ):
        if refresh_every is not None and int(refresh_every) < 1:
            raise ValueError(f"refresh_every must be >= 1 or None, got {refresh_every}")
        if stale_nats is not None:
            if not (math.isfinite(float(stale_nats)) and float(stale_nats) >= 0):
                raise ValueError(f"stale_nats must be a finite number >= 0 or None, got {stale_nats}")
            if source.guidance is None:
                raise ValueError("stale_nats needs policy guidance: staleness is the pool's likelihood "
                                 "under the current policy (pass policy= / guidance=)")
        if int(stale_check_every) < 1:
            raise ValueError(f"stale_check_every must be >= 1, got {stale_check_every}")
        if int(stale_probe) < 1:
            raise ValueError(f"stale_probe must be >= 1, got {stale_probe}")
        self.source = source
        self.refresh_every = None if refresh_every is None else int(refresh_every)
        self.stale_nats = None if stale_nats is None else float(stale_nats)
        self.stale_check_every = int(stale_check_every)
        self.stale_probe = int(stale_probe)
        self.refreshed_at: int | None = None
        self.reference: float | None = None
        self.last_refresh: dict | None = None
        self.last_check: dict | None = None

    @torch.no_grad()
    def pool_log_likelihood(self, windows: TensorDictBase) -> float | None:
        """Mean probe ``sum_t sum_i log pi_i / (H N A)`` of ``windows`` under the current policy.

        Uses the guidance's log-density on the first ``stale_probe`` windows (the same inputs
        as the guidance: channels read back through :meth:`PolicyGuidance.policy_inputs`).
        ``None`` without policy guidance.
        """
        guidance = self.source.guidance
        if guidance is None or windows is None:
            return None
        return pool_log_likelihood(guidance, windows[: self.stale_probe], self.source.model.layout)

    def due(self, step: int, windows: TensorDictBase | None) -> str | None:
        """The cause of a refresh due at ``step`` (``None``: keep the pool); may run a check."""
        if windows is None or self.refreshed_at is None:
            return "first"
        age = step - self.refreshed_at
        if self.refresh_every is not None and age >= self.refresh_every:
            return "period"
        if self.stale_nats is not None and age > 0 and age % self.stale_check_every == 0:
            if self.check(step, windows)["stale"]:
                return "stale"
        return None

    def check(self, step: int, windows: TensorDictBase) -> dict:
        """Measure the pool's staleness now (sets :attr:`last_check`).

        A pool restored without a reference (a checkpoint written before staleness was
        recorded) takes the value of this first check as its reference.
        """
        now = self.pool_log_likelihood(windows)
        if self.reference is None:
            self.reference = now
        drop = None if now is None or self.reference is None else self.reference - now
        stale = (self.stale_nats is not None and drop is not None and math.isfinite(drop)
                 and drop > self.stale_nats)
        if self.source.sharded:  # every rank regenerates together (the round is a collective)
            stale = any_rank(stale)
        self.last_check = {"step": int(step), "log_likelihood": now, "reference": self.reference,
                           "drop": drop, "stale": bool(stale)}
        return self.last_check

    def refreshed(self, step: int, cause: str, windows: TensorDictBase, seconds: float,
                  count: int, previous: TensorDictBase | None = None) -> dict:
        """Record a refresh at ``step`` (``count``: refreshes so far, this one included).

        Args:
            step: the step at which the pool was regenerated.
            cause: one of :data:`REFRESH_CAUSES`.
            windows: the new pool.
            seconds: its generation time.
            count: the 1-based number of this refresh.
            previous: the pool it replaced (its likelihood under the current policy is
                measured unless the staleness check of this step already did).

        Returns:
            :attr:`last_refresh`.
        """
        if cause not in REFRESH_CAUSES:
            raise ValueError(f"refresh cause must be one of {REFRESH_CAUSES}, got {cause!r}")
        prev_ref, prev_now, age = self.reference, None, None
        if previous is not None and self.refreshed_at is not None:
            age = int(step - self.refreshed_at)
            c = self.last_check
            if c is not None and c["step"] == step and c["reference"] == prev_ref:
                prev_now = c["log_likelihood"]  # measured by this step's check
            else:
                prev_now = self.pool_log_likelihood(previous)
        new_ref = self.pool_log_likelihood(windows)
        self.refreshed_at, self.reference = int(step), new_ref
        self.last_refresh = {
            "refresh": int(count),
            "step": int(step),
            "cause": cause,
            "seconds": float(seconds),
            "log_likelihood": new_ref,
            "previous_log_likelihood": prev_ref if previous is not None else None,
            "previous_log_likelihood_now": prev_now,
            "drop": None if prev_ref is None or prev_now is None else prev_ref - prev_now,
            "age": age,
        }
        return self.last_refresh

    def state_dict(self) -> dict:
        return {"refreshed_at": self.refreshed_at, "reference": self.reference,
                "last_refresh": self.last_refresh, "last_check": self.last_check}

    def load_state_dict(self, state: dict) -> None:
        self.refreshed_at = None if state.get("refreshed_at") is None else int(state["refreshed_at"])
        self.reference = None if state.get("reference") is None else float(state["reference"])
        self.last_refresh = state.get("last_refresh")
        self.last_check = state.get("last_check")
