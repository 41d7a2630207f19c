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
:class:`CODATransform` / :class:`CODACollector`). The paper fixes lambda per environment and names
choosing it adaptively as future work; its steering experiment shows the on-policy likelihood
rising with lambda and collapsing past a peak whose place depends on the policy and the data.
Each generation round therefore first samples a small *probe* batch for every lambda of a log
grid (same noise for every lambda), scores it, and generates the round's trajectories with

    lambda* = argmax_{lambda admissible} mean_probe sum_t sum_i log pi_i(a_t^i | o_t^i)

(the log-density of the guidance itself). A lambda is admissible when the probe stays as realistic
as the unguided one: its mean realism mismatch is at most ``(1 + realism_tolerance)`` times
lambda = 0's. The default realism check, :class:`ObservationStateConsistency`, uses the fact that
in MaMuJoCo each agent's observation is an exact slice of the global state: the map "observation
channel -> equal state channel" is learned from the training data, and a sample's mismatch is the
mean absolute difference over those pairs (in units of the channel's data std). Layouts without
such a map (no global state, e.g. the polynomial games, or no observation channel equal to a
state channel) fall back to likelihood only. Probing stops at the collapse: once a lambda's
likelihood has fallen back by more than ``collapse_fraction`` of the best gain over lambda = 0,
larger lambdas are not probed. The guidance object stays stateless (DESIGN §10): the choice is
made here, per round, and recorded in :attr:`SyntheticSource.last_round` (chosen lambda, the grid's
likelihoods and realism, the probe's seconds) for a logger hook.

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

from torchrl_coda.data.trajectories import MASK, TrajectoryLayout
from torchrl_coda.diffusion.distributed import (
    DistributedConfig,
    any_rank,
    broadcast_float,
    broadcast_seed,
    process_group_initialized,
    sample_channels_distributed,
)
from torchrl_coda.diffusion.guidance import PolicyGuidance
from torchrl_coda.diffusion.model import TrajectoryDiffusion
from torchrl_coda.replay.rows import (  # noqa: F401 - re-exported: the shaping of synthetic rows
    IS_INIT,
    LOSS_MASK,
    after_terminal,
    conform_to,
    cut_after_terminal,
    valid_transitions,
)
from torchrl_coda.utils import randint

Realism = Callable[[torch.Tensor], torch.Tensor]  # channels [B, C, H] (original units) -> [B]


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


class ObservationStateConsistency:
    """Realism score: mismatch between agents' observations and the global state they slice.

    The channel map is learned from training data: observation channel ``j`` is paired with
    the state channel ``k`` that equals it on every training row (up to ``atol`` relative to
    the channel's magnitude), if there is one; constant channels are left out. A trajectory's
    score is the mean over steps and pairs of ``|o_j - s_k| / std_j`` (``std_j`` of the data),
    0 on the data themselves.

    Args:
        obs_index: ``[M]`` paired observation channels (indices into the full channel axis).
        state_index: ``[M]`` their state channels.
        scale: ``[M]`` data std of each paired observation channel.
    """

    def __init__(self, obs_index: torch.Tensor, state_index: torch.Tensor, scale: torch.Tensor):
        if not (obs_index.shape == state_index.shape == scale.shape) or obs_index.ndim != 1:
            raise ValueError("obs_index, state_index and scale must be 1-D tensors of one length")
        self.obs_index, self.state_index, self.scale = obs_index, state_index, scale

    def __len__(self) -> int:
        return int(self.obs_index.numel())

    @classmethod
    def fit(cls, channels: torch.Tensor, layout: TrajectoryLayout, *, atol: float = 1e-6,
            screen_rows: int = 4096, chunk: int = 16384) -> "ObservationStateConsistency | None":
        """Learn the map from flat training channels.

        Args:
            channels: ``[T, C]`` training data in original units (``layout.to_channels``).
            layout: their channel layout.
            atol: equality tolerance, relative to ``1 + max |o_j|``.
            screen_rows: candidate pairs are found on this many evenly spaced rows, then
                checked on all ``T`` rows.
            chunk: rows per verification chunk.

        Returns:
            The scorer, or ``None`` when the layout has no state or no observation channel
            equals a state channel.
        """
        if not layout.state_dim or channels.ndim != 2 or channels.shape[0] == 0:
            return None
        obs_sl, st_sl = layout.slice("observation"), layout.slice("state")
        obs, state = channels[:, obs_sl].double(), channels[:, st_sl].double()
        t = obs.shape[0]
        tol = atol * (1 + obs.abs().amax(0))  # [NO]
        rows = torch.linspace(0, t - 1, min(t, screen_rows), device=obs.device).long()
        diff = (obs[rows, :, None] - state[rows, None, :]).abs().amax(0)  # [NO, S]
        std = obs.std(0) if t > 1 else torch.zeros(obs.shape[1], dtype=obs.dtype, device=obs.device)
        pairs = []
        for j in range(obs.shape[1]):
            if not std[j] > 0 or not bool((diff[j] <= tol[j]).any()):
                continue
            k = int(diff[j].argmin())
            worst = max(float((obs[lo:lo + chunk, j] - state[lo:lo + chunk, k]).abs().max())
                        for lo in range(0, t, chunk))
            if worst <= float(tol[j]):
                pairs.append((obs_sl.start + j, st_sl.start + k, float(std[j])))
        if not pairs:
            return None
        o, s_, sd = zip(*pairs)
        dev = channels.device
        return cls(torch.tensor(o, device=dev), torch.tensor(s_, device=dev),
                   torch.tensor(sd, dtype=torch.float32, device=dev))

    @classmethod
    def from_model(cls, model: TrajectoryDiffusion) -> "ObservationStateConsistency | None":
        """Learn the map from the data a model was fitted on (``None`` if it holds none, e.g.
        right after ``TrajectoryDiffusion.load``: then pass ``fit(channels, layout)`` yourself)."""
        data = getattr(model, "_data", None)  # the model's prepared training channels
        if data is None:
            return None
        return cls.fit(data["raw"], model.layout)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``[B]`` mean ``|o_j - s_k| / std_j`` of trajectories ``[B, C, H]`` (original units)."""
        idx_o, idx_s = self.obs_index.to(x.device), self.state_index.to(x.device)
        gap = (x[:, idx_o] - x[:, idx_s]).abs() / self.scale.to(x.device, x.dtype)[:, None]
        return gap.flatten(1).mean(1)


@dataclass
class AdaptiveScale:
    """Per-round choice of the guidance scale lambda (see the module docstring).

    Attributes:
        grid: candidate lambdas, increasing, starting with 0 (unguided: the reference).
        probe_trajectories: trajectories sampled per lambda (the same noise for every lambda).
        realism_tolerance: admissible if the probe's mean realism mismatch is at most
            ``(1 + realism_tolerance)`` times lambda = 0's (plus ``1e-3``, for a model whose
            unguided samples match exactly).
        collapse_fraction: stop probing once a lambda's likelihood is below
            ``L_0 + (1 - collapse_fraction) (L_best - L_0)``, i.e. it gave back more than this
            fraction of the best gain over lambda = 0 (``None``: probe the whole grid).
        realism: ``"auto"`` (an :class:`ObservationStateConsistency` learned from the model's
            training data, likelihood only when there is no such map), ``None`` (likelihood
            only), or a callable ``channels [B, C, H] -> [B]`` mismatch (lower is more realistic).
    """

    grid: tuple[float, ...] = (0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)
    probe_trajectories: int = 64
    realism_tolerance: float = 0.25
    collapse_fraction: float | None = 0.5
    realism: str | Realism | None = "auto"

    def __post_init__(self):
        grid = tuple(float(v) for v in self.grid)
        if len(grid) < 2 or grid[0] != 0.0 or any(b <= a for a, b in zip(grid, grid[1:])):
            raise ValueError(f"AdaptiveScale.grid must be increasing, start at 0 and have >= 2 values, got {grid}")
        if not all(math.isfinite(v) for v in grid):
            raise ValueError(f"AdaptiveScale.grid must be finite, got {grid}")
        self.grid = grid
        if self.probe_trajectories < 1:
            raise ValueError(f"AdaptiveScale.probe_trajectories must be >= 1, got {self.probe_trajectories}")
        if not self.realism_tolerance >= 0:
            raise ValueError(f"AdaptiveScale.realism_tolerance must be >= 0, got {self.realism_tolerance}")
        if self.collapse_fraction is not None and not 0 < self.collapse_fraction <= 1:
            raise ValueError(f"AdaptiveScale.collapse_fraction must be in (0, 1] or None, got {self.collapse_fraction}")
        if isinstance(self.realism, str) and self.realism != "auto":
            raise ValueError(f"AdaptiveScale.realism must be 'auto', None or a callable, got {self.realism!r}")


def choose_scale(grid, log_likelihood, realism=None, tolerance: float = 0.25) -> tuple[int, list[bool]]:
    """The grid index of the largest-likelihood admissible lambda.

    Args:
        grid: the probed lambdas, ``grid[0] == 0``.
        log_likelihood: mean probe log-likelihood per lambda.
        realism: mean probe realism mismatch per lambda (``None``: likelihood only).
        tolerance: admissible iff ``realism[i] <= (1 + tolerance) realism[0] + 1e-3``.

    Returns:
        ``(index, admissible)``; ties go to the smaller lambda, non-finite likelihoods never win.
    """
    n = len(grid)
    if realism is None:
        admissible = [True] * n
    else:
        bound = (1 + tolerance) * realism[0] + 1e-3
        admissible = [i == 0 or (math.isfinite(r) and r <= bound) for i, r in enumerate(realism)]
    ll = [v if math.isfinite(v) else -math.inf for v in log_likelihood]
    best = 0
    for i in range(1, n):
        if admissible[i] and ll[i] > ll[best]:
            best = i
    return best, admissible


def resolve_guidance_scale(scale) -> tuple[float, AdaptiveScale | None]:
    """``guidance_scale`` of the transform / collector: a number, ``"auto"`` or an :class:`AdaptiveScale`.

    Returns:
        ``(lambda, adaptive)``: the fixed lambda and ``None``, or ``(1.0, AdaptiveScale)`` (the
        guidance's own scale is then unused: each round picks its lambda).
    """
    if isinstance(scale, AdaptiveScale):
        return 1.0, scale
    if isinstance(scale, str):
        if scale != "auto":
            raise ValueError(f"guidance_scale must be a number, 'auto' or an AdaptiveScale, got {scale!r}")
        return 1.0, AdaptiveScale()
    return float(scale), None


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
            probe mismatch, or ``None``), ``"admissible"``, ``"realism_check"``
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
            if realism is not None:
                mismatch.append(float(realism(x).mean()))
            ll0, best = lls[0], max(v if math.isfinite(v) else -math.inf for v in lls)
            if (a.collapse_fraction is not None and math.isfinite(ll0) and best > ll0
                    and not lls[-1] >= ll0 + (1 - a.collapse_fraction) * (best - ll0)):
                stopped = True
                break
        index, admissible = choose_scale(grid, lls, mismatch if realism is not None else None,
                                         a.realism_tolerance)
        chosen = broadcast_float(grid[index]) if self.sharded else grid[index]  # rank 0's choice
        return {
            "guidance_scale": chosen,
            "grid": grid,
            "log_likelihood": lls,
            "realism": mismatch if realism is not None else None,
            "admissible": admissible,
            "realism_check": kind,
            "stopped_at_collapse": stopped,
            "probe_trajectories": a.probe_trajectories,
            "probe_seconds": time.perf_counter() - t0,
        }

    def generate(self, n: int | None = None) -> TensorDictBase:
        """Synthetic transitions ``[M]`` for the current policy (valid rows of ``n`` windows)."""
        return valid_transitions(self.generate_windows(n))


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
        source: SyntheticSource,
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
        layout = self.source.model.layout
        probe = windows[: self.stale_probe]
        x = layout.to_channels(probe.exclude(MASK))
        ll = guidance.trajectory_log_prob(guidance.policy_inputs(x, layout), layout)
        entries = probe.shape[1] * layout.n_agents * layout.action_dim
        return float(ll.mean()) / entries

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
