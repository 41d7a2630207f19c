"""CODA policy guidance (paper Algorithm 1), and the on-policy likelihood of a pool it scores.

:class:`PolicyGuidance` becomes a sampler *step hook* (see
:func:`torchrl_coda.diffusion.sampler.heun_sampler`); classifier-free guidance, the other method,
wraps the denoiser instead (:class:`~torchrl_coda.diffusion.cfg.CFGDenoiser`, re-exported here).
Neither touches the sampler's random stream, so scale 0 reproduces unguided sampling bit for bit.

Where the policy score is taken (paper Algorithm 1 and eq. "coda_guided_score"). The paper's
denoised trajectory is "converted to constrained space" and the per-agent score is
``g_t = sum_i grad_{a_bar_t^i} log pi_i(a_bar_t^i | o_bar_t^i)``: a gradient with respect to the
denoised actions ``a_bar`` *in the original action box*, which is then normalised per trajectory
and added to the noised actions of the diffusion (normalised) space. This module does exactly
that: ``a_bar = normalizer.inverse(x_bar)`` is read without grad and ``g`` is taken with respect
to ``a_bar`` itself. It does *not* differentiate through the CDF normaliser: the normaliser's
inverse is flat wherever the data pile up at a bound (in the 2HalfCheetah vaults 39 % of the
action entries are exactly +-1, which map to a flat segment of the inverse CDF), so a gradient
taken through it is exactly zero on those entries and guidance could never pull a saturated
action inward. The score w.r.t. ``a_bar`` is still an ascent direction in the normalised space:
the normaliser is monotone per channel, so ``grad_z = J grad_a`` with ``J`` diagonal and
``>= 0`` and ``<grad_z, grad_a> = sum_j J_jj (grad_a)_j^2 >= 0``; each entry of ``g_hat`` moves
its normalised action in the direction that raises ``log pi``. One departure, for the box: an
entry whose action sits at a bound and whose score points out of the box is set to zero (the
projected gradient onto ``[low, high]``), since it cannot move there and would otherwise take a
share of the per-trajectory unit step; saturated entries whose score points inward are kept.

Scoring at the bounds. TanhNormal-type policies have an open support: actions are scored at
``a`` clamped just inside ``[low, high]`` with a straight-through clamp (the value is clamped,
the gradient is passed to ``a`` unchanged), so a saturated action gets the policy's score at the
edge of the box rather than the zero slope of a clamp.

Non-finite scores. A NaN/inf policy score is never silently zeroed: the hook counts the
non-finite entries, emits a :class:`GuidanceWarning` (a ``RuntimeWarning``) with the count,
the number of trajectories affected and the denoising step, and gives *those trajectories* no
guidance at that step (the others are guided as usual). Turn the warning into an error with
``warnings.simplefilter("error", GuidanceWarning)``.
"""

from __future__ import annotations

import copy
import math
import warnings
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from torchrl_coda.data.normalization import CDFNormalizer
from torchrl_coda.data.trajectories import MASK, TrajectoryLayout
from torchrl_coda.diffusion.cfg import CFGDenoiser  # noqa: F401 - re-exported (it lived here)


class GuidanceWarning(RuntimeWarning):
    """Policy guidance met a non-finite policy score (see the module docstring)."""


# ------------------------------------------------------------------------ schedules


def guidance_schedule(name: str, num_steps: int) -> torch.Tensor:
    """Per-step multipliers ``lambda_n / lambda`` for ``n = 0 .. N-1``.

    * ``"cosine"`` (default; policy-guided diffusion's schedule, used by CODA):
      ``(1 - n/N) + 0.3 sin(pi (n+1)/N)``, and 0 on the last step;
    * ``"constant"``: 1 on every step but the last, which gets 0;
    * ``"linear"``: ``1 - n/N``, 0 on the last step.

    Args:
        name: schedule name.
        num_steps: N, the sampler's number of steps.

    Returns:
        ``[N]`` float64 multipliers.
    """
    n = torch.arange(num_steps, dtype=torch.float64)
    if name == "cosine":
        w = (1 - n / num_steps) + 0.3 * torch.sin(math.pi * (n + 1) / num_steps)
    elif name == "constant":
        w = torch.ones(num_steps, dtype=torch.float64)
    elif name == "linear":
        w = 1 - n / num_steps
    else:
        raise ValueError(f"unknown guidance schedule {name!r}; use 'cosine', 'constant' or 'linear'")
    w[-1] = 0.0
    return w


# ------------------------------------------------------------------------ policy log-likelihood


def _is_probabilistic(policy) -> bool:
    return hasattr(policy, "get_dist")


def _clamp_straight_through(x: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """``x`` clamped to ``[low, high]`` in value, with the identity as its gradient."""
    return x + (x.clamp(low, high) - x).detach()


def policy_log_prob(
    policy: TensorDictModuleBase,
    td: TensorDictBase,
    action_key,
    *,
    surrogate_std: float = 1.0,
    low: float = -1.0,
    high: float = 1.0,
) -> torch.Tensor:
    """``sum_i log pi_i(a^i | o^i)`` per time step, ``[B, H]``.

    Deterministic actors (any module that writes ``action_key``; run under TorchRL's
    ``ExplorationType.DETERMINISTIC`` so exploration modules add no noise) use the Gaussian
    surrogate ``N(a; mu(o), surrogate_std^2)`` up to its constant; TorchRL ``ProbabilisticActor``s use
    ``get_dist(td).log_prob(a)`` with ``a`` clamped just inside ``[low, high]`` (TanhNormal's
    support is open; the clamp is straight-through, so ``d log pi / d a`` at a saturated action
    is the score at the edge of the box, not zero). The policy's own outputs are computed
    without grad: only the dependence on the action in ``td`` is differentiated.

    The policy runs inside ``torchrl.modules.set_recurrent_mode(True)``: each ``[B, H]`` window
    is one sequence for recurrent (GRU) actors that follow TorchRL's convention of step mode by
    default; the context manager has no effect on other policies.

    Args:
        policy: the live policy (deterministic actor or ``ProbabilisticActor``).
        td: ``[B, H]`` transitions holding observations and the actions to score.
        action_key: nested key of the actions, ``[B, H, N, A]``.
        surrogate_std: std of the Gaussian surrogate.
        low, high: the action box.

    Returns:
        ``[B, H]`` log-likelihoods, differentiable w.r.t. ``td[action_key]``.
    """
    action = td.get(action_key)
    inputs = td.exclude(action_key)
    batch = td.batch_dims
    if _is_probabilistic(policy):
        with torch.no_grad(), set_recurrent_mode(True):
            dist = policy.get_dist(inputs)
        dist_shape = tuple(dist.batch_shape + dist.event_shape)
        try:
            # leading (batch, time) dims may broadcast; the per-step [N, A] block must match
            ok = (torch.broadcast_shapes(dist_shape, action.shape) == action.shape
                  and dist_shape[-2:] == tuple(action.shape[-2:]))
        except RuntimeError:
            ok = False
        if not ok:
            raise ValueError(
                f"policy distribution over {action_key!r} has shape {list(dist_shape)}, the "
                f"trajectories' action channels give {list(action.shape)}; the policy must "
                "output one action per agent of the model's layout"
            )
        eps = 1e-5 * (high - low)
        lp = dist.log_prob(_clamp_straight_through(action, low + eps, high - eps))
        # TanhNormal / Independent give [B, H, N]; elementwise distributions give [B, H, N, A]
        return lp.reshape(*td.batch_size, -1).sum(-1)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(True):
        mean = policy(inputs.clone(False)).get(action_key)  # exploration noise off: mu(o)
    if mean.shape != action.shape:
        raise ValueError(
            f"policy output {action_key!r} has shape {list(mean.shape)}, the trajectories' "
            f"action channels give {list(action.shape)}; the policy must output one action "
            "per agent of the model's layout"
        )
    sq = (action - mean).pow(2).flatten(batch).sum(-1)
    return -0.5 * sq / surrogate_std**2


def _module_device(module) -> torch.device | None:
    """Device of a module's first parameter or buffer (``None`` if it has neither)."""
    for getter in ("parameters", "buffers"):
        fn = getattr(module, getter, None)
        if fn is not None:
            t = next(iter(fn()), None)
            if t is not None:
                return t.device
    return None


class PolicyGuidance:
    """CODA classifier guidance toward the current joint policy (paper Algorithm 1).

    At each denoising step n (after the churn and the denoiser call)::

        x_bar  -> (a_bar, o_bar)  through the inverse normaliser (no grad)
        g      = grad_{a_bar} sum_t sum_i log pi_i(a_bar_t^i | o_bar_t^i)   (constrained actions)
        g_hat  = g / ||g||_2           (per trajectory, over its whole action block)
        x_hat[action channels] += lambda_n g_hat

    The samples then target ``p(tau) exp(lambda sum_t log pi(a_t | o_t))`` (paper eq. 10). The
    score is taken w.r.t. the actions in the action box, as in Algorithm 1, not through the
    normaliser (see the module docstring for why, and for non-finite scores).

    Args:
        policy: the live joint policy (held by reference; never copied or put in eval mode).
            It may live on another device than the model: its inputs are moved to the device
            of its first parameter and the log-likelihood (with its gradient) moved back.
        scale: lambda >= 0 (paper: 0.6 to 1.0 on MaMuJoCo).
        schedule: per-step shape of lambda_n (:func:`guidance_schedule`), default ``"cosine"``.
        surrogate_std: std of the Gaussian surrogate for deterministic actors.
        log_prob: optional custom ``f(policy, td [B, H]) -> [B, H]`` replacing
            :func:`policy_log_prob`.
        recurrent: add an ``"is_init"`` ``[B, H, 1]`` key (True at t = 0) so that TorchRL
            recurrent modules (GRU actors) treat each window as one sequence.
    """

    def __init__(
        self,
        policy,
        scale: float = 1.0,
        *,
        schedule: str = "cosine",
        surrogate_std: float = 1.0,
        log_prob: Callable[[object, TensorDictBase], torch.Tensor] | None = None,
        recurrent: bool = True,
    ):
        scale = float(scale)
        if not math.isfinite(scale) or scale < 0:
            raise ValueError(f"guidance scale must be finite and >= 0, got {scale}")
        if not surrogate_std > 0:
            raise ValueError(f"surrogate_std must be > 0, got {surrogate_std}")
        guidance_schedule(schedule, 2)  # validate the name early
        self.policy = policy
        self.scale = scale
        self.schedule = schedule
        self.surrogate_std = surrogate_std
        self.log_prob = log_prob
        self.recurrent = recurrent

    def __repr__(self) -> str:
        return f"{type(self).__name__}(scale={self.scale}, schedule={self.schedule!r})"

    def with_scale(self, scale: float) -> "PolicyGuidance":
        """A copy with another lambda (same policy reference, schedule and log-density).

        Used by per-round scale selection (:class:`torchrl_coda.replay.adaptive_scale.AdaptiveScale`),
        which keeps this object stateless.
        """
        scale = float(scale)
        if not math.isfinite(scale) or scale < 0:
            raise ValueError(f"guidance scale must be finite and >= 0, got {scale}")
        out = copy.copy(self)
        out.scale = scale
        return out

    def trajectory_log_prob(self, td: TensorDictBase, layout: TrajectoryLayout) -> torch.Tensor:
        """``[B]`` sum over horizon and agents of the policy log-likelihood of ``td``'s actions."""
        dev = _module_device(self.policy)
        if dev is not None and td.device is not None and dev != td.device:
            # a policy on another device than the model: score there (grads flow through .to)
            return self.trajectory_log_prob(td.to(dev), layout).to(td.device)
        if self.log_prob is not None:
            lp = self.log_prob(self.policy, td)
        else:
            lp = policy_log_prob(
                self.policy,
                td,
                layout.keys.action,
                surrogate_std=self.surrogate_std,
                low=layout.action_low,
                high=layout.action_high,
            )
        return lp.reshape(td.shape[0], -1).sum(-1)

    def policy_inputs(self, x: torch.Tensor, layout: TrajectoryLayout) -> TensorDict:
        """Transitions ``[B, H]`` (observations, state, actions) from channels ``[B, C, H]``."""
        state = x[:, layout.slice("state")] if layout.state_dim else None
        return self._inputs(layout.observation_channels(x), x[:, layout.action_channels], state, layout)

    def _inputs(self, obs, act, state, layout: TrajectoryLayout) -> TensorDict:
        b, _, h = obs.shape
        k = layout.keys
        td = TensorDict(
            {
                k.observation: obs.transpose(1, 2).reshape(b, h, layout.n_agents, layout.obs_dim),
                k.action: act.transpose(1, 2).reshape(b, h, layout.n_agents, layout.action_dim),
            },
            batch_size=[b, h],
            device=obs.device,
        )
        if state is not None:
            td.set(k.state, state.transpose(1, 2))
        if self.recurrent:
            is_init = torch.zeros(b, h, 1, dtype=torch.bool, device=obs.device)
            is_init[:, 0] = True
            td.set("is_init", is_init)
        return td

    def _reads_state(self, layout: TrajectoryLayout) -> bool:
        """Whether the policy needs the global state (a custom ``log_prob`` always gets it)."""
        if not layout.state_dim:
            return False
        in_keys = getattr(self.policy, "in_keys", None)
        return self.log_prob is not None or in_keys is None or layout.keys.state in in_keys

    def gradient(self, denoised: torch.Tensor, layout: TrajectoryLayout, normalizer: CDFNormalizer) -> torch.Tensor:
        """``g = grad_{a_bar} sum_t sum_i log pi_i(a_bar | o_bar)`` at the denoised estimate.

        Actions, observations (and the state, when the policy reads it) are read from
        ``denoised`` through the inverse normaliser without grad; ``g`` is the gradient with
        respect to the constrained actions ``a_bar`` themselves (paper Algorithm 1), laid out
        like the action channels, and projected onto the action box: an entry whose action sits
        at a bound and whose score points out of the box is zero (the action cannot move
        there, and it would otherwise take a share of the per-trajectory unit step). Entries at
        a bound whose score points inward are kept: that is what moves saturated actions.
        Non-finite entries are returned as they are (the step hook counts and reports them).

        Args:
            denoised: the denoiser's estimate ``x_bar`` ``[B, C, H]`` (normalised space).
            layout: the model's channel layout.
            normalizer: the model's CDF normaliser.

        Returns:
            ``[B, A_all, H]`` with ``A_all = N * A`` (the action channels' layout).
        """
        acts, obs_sl, st_sl = layout.action_channels, layout.slice("observation"), layout.slice("state")
        z = denoised.detach()
        if layout.derives_observations:  # observations are the state's entries under the env's map
            state = normalizer.inverse(z[:, st_sl], st_sl)
            obs = layout.derive_observations(state)
            state = state if self._reads_state(layout) else None
        else:
            obs = normalizer.inverse(z[:, obs_sl], obs_sl)
            state = normalizer.inverse(z[:, st_sl], st_sl) if self._reads_state(layout) else None
        act_bar = normalizer.inverse(z[:, acts], acts)
        with torch.enable_grad():
            act_bar = act_bar.detach().requires_grad_(True)
            logp = self.trajectory_log_prob(self._inputs(obs, act_bar, state, layout), layout)
            (g,) = torch.autograd.grad(logp.sum(), act_bar)
        # projection onto the box: a saturated action cannot move further out
        tol = 1e-6 * (layout.action_high - layout.action_low)
        outward = ((act_bar >= layout.action_high - tol) & (g > 0)) | ((act_bar <= layout.action_low + tol) & (g < 0))
        return g.masked_fill(outward, 0.0)

    def step_hook(self, layout: TrajectoryLayout, normalizer: CDFNormalizer):
        """Bind to a model's layout and normaliser; returns the sampler step hook."""
        acts = layout.action_channels
        cache: dict[int, list[float]] = {}

        def hook(x_hat, denoised, sigma_hat, step, num_steps):
            if num_steps not in cache:
                cache[num_steps] = (self.scale * guidance_schedule(self.schedule, num_steps)).tolist()
            lam = cache[num_steps][step]
            if lam == 0.0:
                return x_hat
            g = _finite_or_reported(self.gradient(denoised, layout, normalizer), step, num_steps)
            g_hat = unit_per_trajectory(g)
            out = x_hat.clone()
            out[:, acts] += lam * g_hat
            return out

        return hook


@torch.no_grad()
def pool_log_likelihood(guidance: PolicyGuidance, windows: TensorDictBase, layout: TrajectoryLayout,
                        steps: int | None = None) -> float:
    """Mean over windows of ``sum_t sum_i log pi_i(a_t^i | o_t^i) / (H N A)``: nats per action entry.

    The one on-policy statistic of a pool: the guidance's own log-density (Gaussian surrogate
    ``N(a; mu_i(o_i), 1)`` for deterministic actors, the real ``log_prob`` of stochastic ones) on
    the policy inputs the guidance itself reads (:meth:`PolicyGuidance.policy_inputs`, so
    derived observations too). Used by the refresh schedule's staleness scoring, the training
    loop's pool diagnostics and the realism report.

    Args:
        guidance: whose policy scores the windows.
        windows: ``[n, H]`` transitions (synthetic or real) in the model's layout.
        layout: the model's channel layout.
        steps: score only the first ``steps`` steps of each window (``None``: all ``H``).
    """
    w = windows if steps is None else windows[:, :steps]
    x = layout.to_channels(w.exclude(MASK))
    ll = guidance.trajectory_log_prob(guidance.policy_inputs(x, layout), layout)
    return float(ll.mean()) / (w.shape[1] * layout.n_agents * layout.action_dim)


def unit_per_trajectory(g: torch.Tensor) -> torch.Tensor:
    """``g / ||g||_2`` per trajectory (over all its other dims); all-zero rows stay zero.

    Each row is first divided by its largest absolute entry, so scores as large as a
    TanhNormal's at the edge of the box (``~1e6`` per entry) or as small as ``1e-30`` neither
    overflow nor underflow the norm.

    Args:
        g: ``[B, ...]`` finite scores.

    Returns:
        ``[B, ...]`` rows of unit Euclidean norm (or zero).
    """
    shape = (-1, *([1] * (g.ndim - 1)))
    peak = g.flatten(1).abs().amax(dim=1).view(shape)
    u = g / torch.where(peak > 0, peak, torch.ones_like(peak))
    return u / u.flatten(1).norm(dim=1).clamp_min(1e-12).view(shape)


def _finite_or_reported(g: torch.Tensor, step: int, num_steps: int) -> torch.Tensor:
    """Zero the guidance of trajectories whose score has NaN/inf entries, with a warning.

    Args:
        g: policy scores ``[B, A_all, H]``.
        step: the denoising step n (0-based).
        num_steps: N.

    Returns:
        ``g`` unchanged when finite; otherwise a copy in which every trajectory with a
        non-finite entry is all zeros (no guidance for it at this step).
    """
    finite = torch.isfinite(g)
    bad = ~finite.flatten(1).all(1)  # [B]
    if not bool(bad.any()):
        return g
    warnings.warn(
        f"policy guidance: {int((~finite).sum())} non-finite entries of the policy score in "
        f"{int(bad.sum())} of {g.shape[0]} trajectories at denoising step {step} of {num_steps}; "
        "those trajectories get no guidance at this step",
        GuidanceWarning,
        stacklevel=3,
    )
    return torch.where(bad.view(-1, *([1] * (g.ndim - 1))), torch.zeros_like(g), g)
