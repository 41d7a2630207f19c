"""``realism_report``: one function for real and synthetic windows (real ones are its floor).

Sections (each a dict in :meth:`RealismReport.summary`):

* ``physics`` (with a simulator): one-step re-simulation, state error RMS / median / p99 and per
  dim in data std over the kinematic dimensions that vary in the data, contact forces (Ant) apart
  beside "the state stays where it is" and "an unrelated state", constant dimensions by their
  absolute error, reward error RMS and bias (mean signed error) relative to the per-step reward
  std (:mod:`torchrl_coda.realism.physics`);
* ``consistency`` (with an observation map): each agent's observation against its state entries;
* ``temporal``: lag-1 autocorrelation per state channel against the data's (pooled over windows,
  the thresholded one; and within windows, each window's mean removed), step-size ratios;
* ``marginal``: 1-D Wasserstein distance per channel (state, actions, reward), std units, and of the windows' returns Σ_t r_t (``window_return_w1``, in units of the data's window-return std);
* ``novelty``: median nearest-neighbour distance to the training windows, against the held-out
  real windows' (``ratio`` ~1 for new real-looking windows, ~0 for copies of the data);
* ``on_policy`` (with a policy): the Gaussian-surrogate log-likelihood per action entry
  (:func:`~torchrl_coda.diffusion.guidance.pool_log_likelihood`, the refresh schedule's scoring).

:class:`RealismThresholds` holds the pass marks of a generator; :meth:`RealismReport.failures`
lists the ones a report misses.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from tensordict import TensorDictBase

from torchrl_coda.diffusion.guidance import pool_log_likelihood
from torchrl_coda.realism.physics import physics_errors, scored_dims, summarise_physics
from torchrl_coda.realism.reference import RealismReference, window_features
from torchrl_coda.realism.statistics import (
    lag1_autocorrelation,
    lag1_within_windows,
    nearest_neighbour_distance,
    observation_mismatch,
    step_std,
    wasserstein_1d,
)


@dataclass
class RealismThresholds:
    """Pass marks of a generator (unguided windows; units as in the module docstring).

    The defaults are 2HalfCheetah's bar; :meth:`for_scenario` gives 4Ant's (kinematic part 0.15).

    Args:
        state_error: max one-step state error RMS over the kinematic dims (data std).
        state_error_dim: max one-step state error RMS of any one kinematic dim (data std).
        reward_error: max reward error RMS as a fraction of the per-step reward std.
        reward_bias: max |mean signed reward error| as a fraction of the per-step reward std.
        contact_error: max contact-force error RMS as a fraction of "the state stays where it
            is"'s on the same dims (scenarios with contact forces in the state).
        observation_mismatch: max observation-vs-state RMS (data std).
        lag1: max |lag-1 autocorrelation - the data's| on every state channel.
        novelty_ratio: min median-NN ratio against held-out real windows.
        guided_ratio_1: max state error of a policy-guided pool at lambda <= 1, as a multiple of the
            unguided pool's (same actors, same seed; ``examples/mamujoco_realism.py --policies``).
        guided_ratio_3: the same at 1 < lambda <= 3.
    """

    state_error: float = 0.10
    state_error_dim: float = 0.20
    reward_error: float = 0.10
    reward_bias: float = 0.02
    contact_error: float = 0.5
    observation_mismatch: float = 0.05
    lag1: float = 0.1
    novelty_ratio: float = 0.9
    guided_ratio_1: float = 1.1
    guided_ratio_3: float = 1.5

    @classmethod
    def for_scenario(cls, scenario: str) -> "RealismThresholds":
        """The bar of a named scenario (``"2halfcheetah"``, ``"4ant"``): 4Ant's kinematic state error is
        0.15 std (its 27 qpos/qvel entries under 8 actuators and contacts), every other mark as the defaults."""
        return cls(state_error=0.15) if scenario == "4ant" else cls()


@dataclass
class RealismReport:
    """The sections of a report (plain dicts of floats and lists, JSON-ready)."""

    windows: int
    physics: dict | None = None
    consistency: dict | None = None
    temporal: dict = field(default_factory=dict)
    marginal: dict = field(default_factory=dict)
    novelty: dict = field(default_factory=dict)
    on_policy: dict | None = None

    def summary(self) -> dict:
        return asdict(self)

    def headline(self) -> dict:
        """The numbers the thresholds judge, flat."""
        out = {}
        if self.physics:
            out["state_error"] = self.physics["state_error_rms"]
            out["state_error_max_dim"] = self.physics.get("state_error_max_dim")
            out["reward_error_rel"] = self.physics["reward_error_rel"]
            out["reward_bias_rel"] = self.physics.get("reward_bias_rel")
            if "contact_error_rel" in self.physics:
                out["contact_error_rel"] = self.physics["contact_error_rel"]
        if self.consistency:
            out["observation_mismatch"] = self.consistency["rms"]
        out["lag1_max_diff"] = self.temporal.get("lag1_max_abs_diff")
        out["w1_mean"] = self.marginal.get("w1_mean")
        out["window_return_w1"] = self.marginal.get("window_return_w1")
        out["novelty_ratio"] = self.novelty.get("ratio")
        if self.on_policy:
            out["log_likelihood"] = self.on_policy["log_likelihood_per_entry"]
        return out

    def failures(self, thresholds: RealismThresholds | None = None) -> list[str]:
        """The thresholds this report misses, one line each (empty: it passes)."""
        return threshold_failures(self.headline(), thresholds)


def threshold_failures(headline: dict, thresholds: RealismThresholds | None = None) -> list[str]:
    """The thresholds that headline numbers (one report's, or a mean over seeds) miss, one line each."""
    t = thresholds or RealismThresholds()
    checks = [("state_error", t.state_error, "<="), ("state_error_max_dim", t.state_error_dim, "<="),
              ("reward_error_rel", t.reward_error, "<="), ("reward_bias_rel", t.reward_bias, "|<=|"),
              ("contact_error_rel", t.contact_error, "<="),
              ("observation_mismatch", t.observation_mismatch, "<="), ("lag1_max_diff", t.lag1, "<="),
              ("novelty_ratio", t.novelty_ratio, ">=")]
    bad = []
    for name, limit, op in checks:
        value = headline.get(name)
        if value is None:
            continue
        ok = {"<=": value <= limit, ">=": value >= limit, "|<=|": abs(value) <= limit}[op]
        if not ok:
            bad.append(f"{name} = {value:.4g}, needs {op} {limit}".replace("|<=|", "|.| <="))
    return bad


def realism_report(windows: TensorDictBase, reference: RealismReference, *, simulator=None,
                   guidance=None, layout=None) -> RealismReport:
    """Judge ``[n, H]`` windows (real or synthetic) against a reference.

    Args:
        windows: transitions ``[n, H]`` in the DESIGN §3 layout (a model's ``sample`` output, or
            real windows such as ``reference.held_out_windows``); steps whose successor is
            unknown (``"mask"`` False, ``"next_missing"`` True) are left out of the physics.
        reference: the data's statistics (:class:`RealismReference`).
        simulator: a :class:`~torchrl_coda.envs.mamujoco_physics.MuJoCoSimulator` for the
            physics section (``None``: no physics).
        guidance: a :class:`~torchrl_coda.diffusion.guidance.PolicyGuidance` whose policy
            scores the windows' actions (``None``: no on-policy section); needs ``layout``.
        layout: the model's :class:`~torchrl_coda.data.trajectories.TrajectoryLayout`.

    Raises:
        KeyError: windows without a state (physics and every state statistic need it).
        ValueError: windows of another horizon than the reference's.
    """
    keys = reference.keys
    if windows.batch_dims != 2 or windows.shape[1] != reference.horizon:
        raise ValueError(f"windows must be [n, H = {reference.horizon}], got batch {list(windows.shape)}")
    if keys.state not in windows.keys():
        raise KeyError(f"the windows have no global state {keys.state!r}: the realism report needs it")
    report = RealismReport(windows=int(windows.shape[0]))
    if simulator is not None:
        kinematic_dim = getattr(simulator, "kinematic_dim", None)
        report.physics = summarise_physics(physics_errors(windows, simulator, reference.state_std, keys),
                                           reference.reward_std, reference.state_constant, kinematic_dim)
        if reference.naive_sq_error is not None:  # the scale: two guesses on the held-out windows
            dims = scored_dims(reference.state_constant, kinematic_dim)
            report.physics["naive_kinematic"] = reference.naive_errors(dims["kinematic"])
            if "contact_error_rms" in report.physics:
                naive = reference.naive_errors(dims["contact"])
                report.physics["naive_contact"] = naive
                report.physics["contact_error_rel"] = report.physics["contact_error_rms"] / max(naive["state_stays"], 1e-12)
    if reference.observation_index is not None:
        err = observation_mismatch(windows.get(keys.observation).double().cpu(),
                                   windows.get(keys.state).double().cpu(), reference.observation_index,
                                   reference.state_std)
        report.consistency = {"rms": float(err.pow(2).mean().sqrt()), "max": float(err.abs().max())}
    feats = window_features(windows, keys, reference.feature_mean, reference.feature_std)
    s = reference.state_dim
    lag1 = lag1_autocorrelation(feats)
    constant = reference.state_constant.cpu()  # no autocorrelation: left out, listed as None
    # a channel that varies in the data but not in the windows has none either: the largest miss (2)
    diff = torch.where(constant, 0.0, (lag1 - reference.data_lag1)[:s].nan_to_num(2.0))
    listed = lambda v: [None if c else float(x) for x, c in zip(v[:s], constant)]  # noqa: E731
    report.temporal = {
        "lag1": listed(lag1), "data_lag1": listed(reference.data_lag1),
        "lag1_max_abs_diff": float(diff.abs().max()), "lag1_worst_channel": reference.feature_names[int(diff.abs().argmax())],
        "lag1_within": listed(lag1_within_windows(feats)),
        "data_lag1_within": listed(reference.data_lag1_within),
        "step_std_ratio": listed(step_std(feats) / reference.data_step_std.clamp_min(1e-9)),
    }
    w1 = wasserstein_1d(feats.reshape(-1, feats.shape[-1]), reference.data_marginals)
    report.marginal = {"w1": w1.tolist(), "w1_mean": float(w1.mean()), "w1_max": float(w1.max()),
                       "channels": reference.feature_names}
    if reference.data_window_returns is not None:  # the distribution of window returns Σ_t r_t, in its data std
        returns = (feats[..., -1] * reference.feature_std[-1] + reference.feature_mean[-1]).sum(1)
        data = reference.data_window_returns
        report.marginal["window_return_w1"] = float(wasserstein_1d(returns[:, None], data[:, None])[0]
                                                    / data.std().clamp_min(1e-9))
        report.marginal["window_return_mean"] = float(returns.mean())
        report.marginal["data_window_return_mean"] = float(data.mean())
    nn = nearest_neighbour_distance(feats.flatten(1), reference.bank)
    floor = float(reference.held_out_nn.median())
    report.novelty = {"nn_median": float(nn.median()), "held_out_nn_median": floor,
                      "ratio": float(nn.median()) / max(floor, 1e-12)}
    if guidance is not None:
        if layout is None:
            raise ValueError("the on-policy section needs the model's layout (layout=model.layout)")
        report.on_policy = {"log_likelihood_per_entry": pool_log_likelihood(guidance, windows, layout)}
    return report

