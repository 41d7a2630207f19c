"""Adaptive guidance scale for CODA's policy guidance: a lambda per generation round.

Adaptive guidance scale (``adaptive=AdaptiveScale()``, or ``guidance_scale="auto"`` in
:class:`CODATransform` / :class:`CODACollector`). The paper fixes lambda per environment and names
choosing it adaptively as future work; its steering experiment shows the on-policy likelihood
rising with lambda and collapsing past a peak whose place depends on the policy and the data.
Each generation round therefore first samples a small *probe* batch for every lambda of a log
grid (same noise for every lambda), scores it, and generates the round's trajectories with

    lambda* = argmax_{lambda admissible} mean_probe sum_t sum_i log pi_i(a_t^i | o_t^i)

(the log-density of the guidance itself; ``rule="max"``, the default). With a deterministic actor
the guidance's surrogate ``N(a; mu(o), sigma^2)`` has its maximum, 0, where every action sits on
``mu(o)``, which a large lambda reaches: the likelihood saturates and ``"max"`` then takes a lambda that
puts the pool on the policy's mean. ``rule="knee"`` takes the *smallest* admissible lambda that reaches
``knee_fraction`` of the best admissible gain,

    lambda* = min { lambda admissible : L(lambda) - L(0) >= knee_fraction (L_best - L(0)) },

so that at the default 0.5 the pool's mean squared distance to the policy's actions is about halved
relative to the unguided samples, not driven to 0. A lambda is admissible when the probe stays as realistic
as the unguided one: its realism mismatch (the check's batch score) is at most
``(1 + realism_tolerance)`` times lambda = 0's. The default realism check,
:class:`ObservationStateConsistency`, uses the fact that in MaMuJoCo each agent's observation is
an exact slice of the global state: the map "observation channel -> equal state channel" is
learned from the training data, and a sample's mismatch is the mean absolute difference over
those pairs (in units of the channel's data std). Layouts without such a map (no global state,
e.g. the polynomial games, or no observation channel equal to a state channel) fall back to
likelihood only. Probing stops at the collapse: once a lambda's
likelihood has fallen back by more than ``collapse_fraction`` of the best gain over lambda = 0,
larger lambdas are not probed. The guidance object stays stateless (DESIGN §10): the choice is
made per round by the source and recorded in :attr:`SyntheticSource.last_round` (chosen lambda,
the grid's likelihoods and realism, the probe's seconds) for a logger hook.

:class:`~torchrl_coda.replay.synthetic.SyntheticSource` runs the probe
(:meth:`~torchrl_coda.replay.synthetic.SyntheticSource.probe_scales`); this module holds its
settings (:class:`AdaptiveScale`), the choice rule (:func:`choose_scale`) and the default realism
check (:class:`ObservationStateConsistency`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from torchrl_coda.data.trajectories import TrajectoryLayout
from torchrl_coda.diffusion.model import TrajectoryDiffusion

Realism = Callable[[torch.Tensor], torch.Tensor]  # channels [B, C, H] (original units) -> [B]
#: the per-round choice rules of :func:`choose_scale`
SCALE_RULES = ("max", "knee")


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
        realism_tolerance: admissible if the probe's realism mismatch is at most
            ``(1 + realism_tolerance)`` times lambda = 0's (plus ``1e-3``, for a model whose
            unguided samples match exactly).
        collapse_fraction: stop probing once a lambda's likelihood is below
            ``L_0 + (1 - collapse_fraction) (L_best - L_0)``, i.e. it gave back more than this
            fraction of the best gain over lambda = 0 (``None``: probe the whole grid).
        realism: ``"auto"`` (an :class:`ObservationStateConsistency` learned from the model's
            training data, likelihood only when there is no such map), ``None`` (likelihood
            only), or a callable ``channels [B, C, H] -> [B]`` mismatch (lower is more realistic),
            e.g. the simulator's :class:`~torchrl_coda.realism.physics.PhysicsRealism`. A probe's
            mismatch is the callable's ``batch(x)`` where it has one (physics: the batch's RMS, the
            realism report's number), else the mean of its ``[B]`` scores.
        realism_max: an absolute bound on the probe's mismatch on top of the relative one
            (``None``: none); e.g. 0.25 data std of one-step state error with physics realism.
        realism_unguided: the unguided model's mismatch measured once on many windows (e.g. the fit
            record's 1000-window state error), or ``None``. Then each lambda's reading is its probe's
            ratio to the unguided probe (the same noise: a ratio estimator whose sampling error
            largely cancels) times this number, so the unguided reading is the same every round
            and ``realism_max`` is judged on a steady scale; the relative bound is unchanged.
        rule: ``"max"`` (the admissible lambda of highest likelihood) or ``"knee"`` (the smallest
            admissible lambda reaching ``knee_fraction`` of the best admissible likelihood gain), see
            the module docstring and :func:`choose_scale`.
        knee_fraction: ``"knee"``'s share of the best gain, in ``(0, 1]`` (1: the smallest lambda
            as likely as the best one).
    """

    grid: tuple[float, ...] = (0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)
    probe_trajectories: int = 64
    realism_tolerance: float = 0.25
    collapse_fraction: float | None = 0.5
    realism: str | Realism | None = "auto"
    realism_max: float | None = None
    realism_unguided: float | None = None
    rule: str = "max"
    knee_fraction: float = 0.5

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
        if self.realism_max is not None and not self.realism_max > 0:
            raise ValueError(f"AdaptiveScale.realism_max must be > 0 or None, got {self.realism_max}")
        if self.realism_unguided is not None and not (math.isfinite(self.realism_unguided) and self.realism_unguided > 0):
            raise ValueError(f"AdaptiveScale.realism_unguided must be finite and > 0 or None, got {self.realism_unguided}")
        if self.rule not in SCALE_RULES:
            raise ValueError(f"AdaptiveScale.rule must be one of {SCALE_RULES}, got {self.rule!r}")
        if not 0 < self.knee_fraction <= 1:
            raise ValueError(f"AdaptiveScale.knee_fraction must be in (0, 1], got {self.knee_fraction}")
        if isinstance(self.realism, str) and self.realism != "auto":
            raise ValueError(f"AdaptiveScale.realism must be 'auto', None or a callable, got {self.realism!r}")


def calibrated(mismatch: list[float], unguided: float | None) -> list[float]:
    """Probe readings on the scale of a precise unguided measurement: ``m_i * unguided / m_0``
    (unchanged without one, or when the unguided probe reads 0 or non-finite)."""
    if unguided is None or not mismatch or not (math.isfinite(mismatch[0]) and mismatch[0] > 0):
        return list(mismatch)
    return [m * unguided / mismatch[0] for m in mismatch]


def choose_scale(grid, log_likelihood, realism=None, tolerance: float = 0.25,
                 realism_max: float | None = None, rule: str = "max",
                 knee_fraction: float = 0.5) -> tuple[int, list[bool]]:
    """The grid index of the admissible lambda that ``rule`` picks: the largest-likelihood one
    (``"max"``) or the smallest one reaching ``knee_fraction`` of its gain over lambda = 0 (``"knee"``).

    Args:
        grid: the probed lambdas, ``grid[0] == 0``.
        log_likelihood: mean probe log-likelihood per lambda.
        realism: probe realism mismatch per lambda (``None``: likelihood only).
        tolerance: admissible iff ``realism[i] <= (1 + tolerance) realism[0] + 1e-3``.
        realism_max: and ``realism[i] <= realism_max`` (``None``: no absolute bound; lambda = 0
            stays admissible either way: it is the unguided fallback).
        rule: ``"max"`` or ``"knee"`` (:class:`AdaptiveScale`).
        knee_fraction: ``"knee"``'s share of the best admissible gain, in ``(0, 1]``.

    Returns:
        ``(index, admissible)``; ties go to the smaller lambda, non-finite likelihoods never win.
    """
    n = len(grid)
    if realism is None:
        admissible = [True] * n
    else:
        bound = (1 + tolerance) * realism[0] + 1e-3
        if realism_max is not None:
            bound = min(bound, realism_max)
        admissible = [i == 0 or (math.isfinite(r) and r <= bound) for i, r in enumerate(realism)]
    ll = [v if math.isfinite(v) else -math.inf for v in log_likelihood]
    if rule not in SCALE_RULES:
        raise ValueError(f"unknown lambda rule {rule!r}: one of {SCALE_RULES}")
    if rule == "knee" and not (isinstance(knee_fraction, (int, float)) and 0 < knee_fraction <= 1):
        raise ValueError(f"knee_fraction must be in (0, 1], got {knee_fraction}")
    best = 0
    for i in range(1, n):
        if admissible[i] and ll[i] > ll[best]:
            best = i
    if rule == "knee" and best > 0:
        # L(0) + f (L_best - L(0)); an unscorable unguided probe: the smallest scorable lambda
        reach = ll[0] + knee_fraction * (ll[best] - ll[0]) if math.isfinite(ll[0]) else -math.inf
        best = next(i for i in range(1, n) if admissible[i] and math.isfinite(ll[i]) and ll[i] >= reach)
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
