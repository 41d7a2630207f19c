"""The one synthetic-sampling routine shared by :class:`CODATransform` and :class:`CODACollector`.

``SyntheticSource.generate()`` draws trajectories from a :class:`TrajectoryDiffusion` for the
*current* policy (paper Algorithm 2, line "D_syn <- {tau ~ F(. | pi_phi, D_theta; lambda)}"):

* policy guidance (``guidance=PolicyGuidance(actor, scale)``): classifier guidance toward the
  live actor's log-likelihood (CODA, MaMuJoCo variant);
* classifier-free guidance (``condition=callable``): the callable returns the current
  condition ``y`` (CODA's policy descriptor, e.g. the polynomial-game actor's joint action, or a
  fixed high return for the return-conditioned baseline);
* neither: unconditional diffusion (the SynthER-style baseline).

Adaptive guidance scale (``adaptive=AdaptiveScale()``, or ``guidance_scale="auto"`` in
:class:`CODATransform` / :class:`CODACollector`): each round first probes a log grid of lambdas
and guides with the best admissible one (:mod:`torchrl_coda.replay.adaptive_scale`).
Staleness-aware regeneration: :class:`~torchrl_coda.replay.refresh.RefreshSchedule` decides when
the transform and the collector regenerate their pool (:mod:`torchrl_coda.replay.refresh`).

Across processes (``SyntheticConfig(distributed=True)`` inside a ``torch.distributed`` job, e.g.
launched with ``torchrun``): each round draws one seed from the source's generator (rank 0's
value is broadcast) and generates its trajectories sharded over the ranks, every rank the
trajectories of its own shards with its own stream, all gathered so that every rank holds the
whole round (:func:`~torchrl_coda.diffusion.distributed.sample_channels_distributed`). The
adaptive probe runs on every rank with the broadcast probe seed and rank 0's choice of lambda is
used everywhere; a staleness check regenerates on every rank when it is stale on any rank. Every
rank must call the source (or its transform / collector) the same number of times; with no
process group the flag changes nothing, unless it is a ``DistributedConfig`` with
``shard_threads > 1``: then the round's shards run side by side on this process's threads (the
same trajectories as that config would give one rank of a process group of one).
"""

from __future__ import annotations

import copy
import hashlib
import math
import time
from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDictBase

from torchrl_coda.diffusion.distributed import DistributedConfig, sample_channels_distributed
from torchrl_coda.diffusion.guidance import PolicyGuidance
from torchrl_coda.diffusion.model import TrajectoryDiffusion
from torchrl_coda.diffusion.process_group import broadcast_float, broadcast_seed, process_group_initialized
from torchrl_coda.replay.adaptive_scale import (  # noqa: F401 - re-exported: this module's names before the split
    AdaptiveScale,
    ObservationStateConsistency,
    Realism,
    calibrated,
    choose_scale,
    resolve_guidance_scale,
)
from torchrl_coda.replay.refresh import REFRESH_CAUSES, RefreshSchedule  # noqa: F401 - re-exported
from torchrl_coda.replay.rows import (  # noqa: F401 - re-exported: the shaping of synthetic rows
    IS_INIT,
    LOSS_MASK,
    after_terminal,
    conform_to,
    cut_after_terminal,
    valid_transitions,
)
from torchrl_coda.utils import randint


@dataclass
class SyntheticConfig:
    """How much to generate per refresh.

    Attributes:
        num_trajectories: trajectories per refresh (paper: 1000 generated samples).
        cfg_scale: CFG weight ``w`` when a condition is used (paper: 1.0).
        use_ema: sample with the EMA weights.
        snapshot_policy: guide each round with a frozen copy of the policy taken when the round
            starts (``copy.deepcopy``), never with the live actor: generation then runs no
            autograd through the parameters the learner is updating, which makes a buffer with
            ``prefetch`` (generation in a background thread) safe. ``False``: guide with the live
            actor (saves one copy of the actor per round; then do not use ``prefetch``).
        distributed: inside a ``torch.distributed`` process group, generate each round sharded
            across the ranks and gathered on every rank (``True``, or a
            :class:`~torchrl_coda.diffusion.distributed.DistributedConfig` for its
            ``num_shards`` / ``generator_device`` / ``shard_threads``; see the module docstring).
            ``False`` (default), or no process group: this process generates alone, except that
            a ``DistributedConfig(shard_threads=T)`` with ``T > 1`` generates each round as
            ``num_shards`` shards on ``T`` threads of this process (CPU; faster than ``T``
            intra-op threads for the small U-Net). Do not combine with a buffer's ``prefetch``
            (collectives, or the thread count, changed from a background thread).
    """

    num_trajectories: int = 1000
    cfg_scale: float = 1.0
    use_ema: bool = True
    snapshot_policy: bool = True
    distributed: bool | DistributedConfig = False

    def __post_init__(self):
        if self.num_trajectories < 1:
            raise ValueError(f"SyntheticConfig.num_trajectories must be >= 1, got {self.num_trajectories}")
        if not isinstance(self.distributed, (bool, DistributedConfig)):
            raise TypeError("SyntheticConfig.distributed must be a bool or a DistributedConfig, got "
                            f"{type(self.distributed).__name__}")


def policy_fingerprint(policy) -> str | None:
    """A short hash of a policy's parameters and buffers (``None`` for a non-module policy).

    Equal for bit-identical weights (e.g. after ``load_state_dict`` of a checkpoint), different
    after any update. Costs one pass over the weights (a device-to-host copy on GPU).
    """
    if not isinstance(policy, torch.nn.Module):
        return None
    h = hashlib.blake2b(digest_size=16)
    for name, t in policy.state_dict(keep_vars=False).items():
        if not isinstance(t, torch.Tensor):
            continue
        t = t.detach()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class SyntheticSource:
    """Generates synthetic windows for the live policy from a trained diffusion model.

    Args:
        model: the trained :class:`TrajectoryDiffusion` (held by reference).
        guidance: policy guidance (holds the live actor by reference), or ``None``.
        condition: ``() -> y`` returning the current CFG condition ``[Y]`` or ``[n, Y]``, or
            ``None``. Exclusive with ``guidance``.
        config: sizes and CFG weight.
        generator: source of randomness (the sampler's noise, and one probe seed per adaptive
            round).
        adaptive: choose lambda per round (needs ``guidance``; its own scale is then unused).

    Attributes:
        last_round: after each :meth:`generate_windows`, a dict for loggers: ``"round"``
            (1-based), ``"num_trajectories"``, ``"guidance_scale"`` (lambda used, ``None``
            without policy guidance), ``"adaptive"``, ``"seconds"`` (generation, without the
            probe); for adaptive rounds also ``"grid"`` (the lambdas probed), ``"log_likelihood"``
            (mean probe ``sum_t sum_i log pi``, the guidance's log-density), ``"realism"`` (mean
            probe mismatch, or ``None``), ``"admissible"``, ``"rule"`` (``AdaptiveScale.rule``), ``"realism_check"``
            (``"observation_state"``, ``"custom"`` or ``"none"``), ``"stopped_at_collapse"``,
            ``"probe_trajectories"`` and ``"probe_seconds"``. ``None`` before the first round.
    """

    def __init__(
        self,
        model: TrajectoryDiffusion,
        *,
        guidance: PolicyGuidance | None = None,
        condition: Callable[[], torch.Tensor] | None = None,
        config: SyntheticConfig | None = None,
        generator: torch.Generator | None = None,
        adaptive: AdaptiveScale | None = None,
    ):
        if adaptive is not None and guidance is None:
            raise ValueError("adaptive guidance scale needs policy guidance (guidance=PolicyGuidance(actor))")
        if guidance is not None and condition is not None:
            raise ValueError("give either guidance (policy guidance) or condition (CFG), not both")
        if condition is not None and model.config.cond_dim == 0:
            raise ValueError("condition= needs a conditional model (DiffusionConfig.cond_dim > 0)")
        if condition is None and model.config.cond_dim > 0:
            raise ValueError("this model is conditional (cond_dim > 0): pass condition=")
        self.model = model
        self.guidance = guidance
        self.condition = condition
        self.config = config or SyntheticConfig()
        self.generator = generator
        self.adaptive = adaptive
        self.num_generated = 0
        self.num_rounds = 0
        self.last_round: dict | None = None
        self._realism: Realism | None = None
        self._realism_kind: str | None = None  # resolved on the first adaptive round

    @property
    def policy(self):
        """The live policy that guidance follows (``None`` without policy guidance)."""
        return None if self.guidance is None else self.guidance.policy

    @property
    def sharded(self) -> bool:
        """Whether rounds are generated in shards: across the ranks (``distributed`` set and a
        process group up), or on this process's threads (a ``DistributedConfig`` with
        ``shard_threads > 1``)."""
        d = self.config.distributed
        threaded = isinstance(d, DistributedConfig) and d.shard_threads > 1
        return d is not False and (process_group_initialized() or threaded)

    def _distributed_config(self) -> DistributedConfig:
        d = self.config.distributed
        return d if isinstance(d, DistributedConfig) else DistributedConfig()

    @torch.no_grad()
    def generate_windows(self, n: int | None = None) -> TensorDictBase:
        """``[n, H]`` synthetic windows for the current policy (``"synthetic"`` True).

        With ``adaptive``, first probes the lambda grid and guides with the chosen lambda;
        :attr:`last_round` records the round either way.
        """
        n = n or self.config.num_trajectories
        cond = None
        if self.condition is not None:
            cond = torch.as_tensor(self.condition(), dtype=torch.float32).detach()
        guidance, record = self._round_guidance(), {}
        if self.adaptive is not None:
            record = self.probe_scales(guidance)
            guidance = guidance.with_scale(record["guidance_scale"])
        t0 = time.perf_counter()
        kwargs = dict(guidance=guidance, cond=cond, cfg_scale=self.config.cfg_scale, use_ema=self.config.use_ema)
        if self.sharded:
            seed = broadcast_seed(self.generator)
            windows = self.model.layout.from_channels(sample_channels_distributed(
                self.model, n, seed=seed, config=self._distributed_config(), **kwargs))
        else:
            windows = self.model.sample(n, generator=self.generator, **kwargs)
        self.num_generated += n
        self.num_rounds += 1
        self.last_round = {
            "round": self.num_rounds,
            "num_trajectories": n,
            "guidance_scale": None if guidance is None else guidance.scale,
            "adaptive": self.adaptive is not None,
            "seconds": time.perf_counter() - t0,
            **record,
        }
        return windows

    def _round_guidance(self) -> PolicyGuidance | None:
        """This round's guidance: over a frozen copy of the policy (``snapshot_policy``) or the live one."""
        if self.guidance is None or not self.config.snapshot_policy:
            return self.guidance
        try:
            frozen = copy.deepcopy(self.guidance.policy)
        except Exception as err:  # noqa: BLE001 - any object may refuse deepcopy
            raise RuntimeError(
                f"could not snapshot the policy ({type(self.guidance.policy).__name__}) for a generation "
                "round with copy.deepcopy; set SyntheticConfig(snapshot_policy=False) to guide with the live "
                "actor (then do not sample the buffer with prefetch)"
            ) from err
        for p in frozen.parameters():
            p.requires_grad_(False)
        out = copy.copy(self.guidance)
        out.policy = frozen
        return out

    def _realism_check(self) -> tuple[Realism | None, str]:
        if self._realism_kind is None:
            spec = self.adaptive.realism
            if spec == "auto":
                self._realism = ObservationStateConsistency.from_model(self.model)
                self._realism_kind = "none" if self._realism is None else "observation_state"
            elif spec is None:
                self._realism, self._realism_kind = None, "none"
            else:
                self._realism, self._realism_kind = spec, "custom"
        return self._realism, self._realism_kind

    @torch.no_grad()
    def probe_scales(self, guidance: PolicyGuidance | None = None) -> dict:
        """Probe the adaptive grid for the current policy and choose lambda (no pool change).

        Draws one seed from :attr:`generator`; every lambda's probe uses that seed (common
        random numbers, so the grid's differences come from lambda, not from the noise).

        Args:
            guidance: the guidance to probe with (default :attr:`guidance`; a round passes its
                policy snapshot).

        Returns:
            The adaptive entries of :attr:`last_round`, with ``"guidance_scale"`` the choice.
        """
        if self.adaptive is None or self.guidance is None:
            raise RuntimeError("probe_scales needs adaptive= and policy guidance")
        a, layout = self.adaptive, self.model.layout
        base = self.guidance if guidance is None else guidance
        realism, kind = self._realism_check()
        t0 = time.perf_counter()
        gen_device = self.generator.device if self.generator is not None else torch.device("cpu")
        seed = broadcast_seed(self.generator) if self.sharded else int(randint(2**62, (1,), self.generator))
        grid, lls, mismatch = [], [], []
        stopped = False
        for lam in a.grid:
            probe_gen = torch.Generator(device=gen_device).manual_seed(seed)
            guided = base.with_scale(lam) if lam > 0 else None
            x = self.model.sample_channels(a.probe_trajectories, guidance=guided, generator=probe_gen,
                                           use_ema=self.config.use_ema)
            ll = base.trajectory_log_prob(base.policy_inputs(x, layout), layout)
            grid.append(lam)
            lls.append(float(ll.mean()))
            if realism is not None:  # the check's own batch score where it has one (physics: the report's RMS)
                mismatch.append(float(realism.batch(x)) if hasattr(realism, "batch") else float(realism(x).mean()))
            ll0, best = lls[0], max(v if math.isfinite(v) else -math.inf for v in lls)
            if (a.collapse_fraction is not None and math.isfinite(ll0) and best > ll0
                    and not lls[-1] >= ll0 + (1 - a.collapse_fraction) * (best - ll0)):
                stopped = True
                break
        raw = mismatch
        mismatch = calibrated(raw, a.realism_unguided)  # the fit's precise unguided reading, where given
        index, admissible = choose_scale(grid, lls, mismatch if realism is not None else None,
                                         a.realism_tolerance, a.realism_max, a.rule, a.knee_fraction)
        chosen = broadcast_float(grid[index]) if self.sharded else grid[index]  # rank 0's choice
        return {
            "guidance_scale": chosen,
            "grid": grid,
            "log_likelihood": lls,
            "realism": mismatch if realism is not None else None,
            "realism_probe": raw if realism is not None and a.realism_unguided is not None else None,
            "admissible": admissible,
            "rule": a.rule,
            "realism_check": kind,
            "stopped_at_collapse": stopped,
            "probe_trajectories": a.probe_trajectories,
            "probe_seconds": time.perf_counter() - t0,
        }

    def generate(self, n: int | None = None) -> TensorDictBase:
        """Synthetic transitions ``[M]`` for the current policy (valid rows of ``n`` windows)."""
        return valid_transitions(self.generate_windows(n))
