"""What other λ rules would have chosen, replayed on the adaptive rounds' recorded probes.

Every adaptive round records its probe: the λ grid, the mean on-policy log-likelihood of each λ's
probe batch and each λ's realism reading (calibrated, in data std of one-step state error), see
:class:`~torchrl_coda.replay.adaptive_scale.AdaptiveScale`. The choice is a pure function of these, so
a rule can be judged on the pilot's rounds without sampling again: :func:`replay_rule` gives the λ a
rule picks in one round, :func:`rule_replay` the λ each rule of :data:`RULES` picks in every round.
What it cannot say is how a run *would have gone* under that rule (its later policies, hence probes,
would differ); it says which λ the same evidence points to, to set beside the fixed-λ arms' returns.

Two families:

* ``max`` (``guidance_scale="auto"``, :func:`~torchrl_coda.replay.adaptive_scale.choose_scale`): the
  admissible λ of highest probe likelihood, admissible when the realism reading is at most
  ``1 + tolerance`` times λ = 0's and at most ``realism_max``. Today ``tolerance = 0.25``,
  ``realism_max = 0.25``.
* ``knee`` (``"auto-knee"`` at fraction 0.5): the *smallest* admissible λ whose likelihood gain over
  λ = 0 reaches ``fraction`` of the best admissible gain: once the likelihood saturates (the pool's
  actions sit on the policy's mean), a larger λ buys no on-policyness and costs realism.

Both are :func:`~torchrl_coda.replay.adaptive_scale.choose_scale`, the function the runs choose with.
"""

from __future__ import annotations

from collections.abc import Sequence

from torchrl_coda.replay.adaptive_scale import choose_scale
from torchrl_coda.train.mamujoco.diffusion import ADAPTIVE_REALISM_MAX as CAP
from torchrl_coda.train.mamujoco.diffusion import ADAPTIVE_REALISM_TOLERANCE as TOL

__all__ = ["IN_FORCE", "KNEE", "RULES", "replay_rule", "rule_replay"]

#: the rule of ``guidance_scale="auto"`` (:func:`~torchrl_coda.train.mamujoco.diffusion.adaptive_scale`)
IN_FORCE = f"max, tolerance {TOL:g} (auto)"
#: the rule of ``guidance_scale="auto-knee"``
KNEE = f"knee 0.5, tolerance {TOL:g} (auto-knee)"
#: the rules replayed by :func:`rule_replay`: name -> (family, tolerance, realism_max, fraction)
RULES = {
    IN_FORCE: ("max", TOL, CAP, None),
    "max, tolerance 0.1": ("max", 0.10, CAP, None),
    "max, tolerance 0.05": ("max", 0.05, CAP, None),
    f"knee 0.9, tolerance {TOL:g}": ("knee", TOL, CAP, 0.9),
    f"knee 0.75, tolerance {TOL:g}": ("knee", TOL, CAP, 0.75),
    KNEE: ("knee", TOL, CAP, 0.5),
}
#: ``AdaptiveScale.rule`` recorded in a round -> the entry of :data:`RULES` it ran under
_RECORDED_RULE = {"max": IN_FORCE, "knee": KNEE}


def replay_rule(refresh: dict, family: str, tolerance: float, realism_max: float | None,
                fraction: float | None = None) -> float | None:
    """The λ that a rule picks from one round's recorded probe (``None`` for a round without one).

    Args:
        refresh: a run summary's ``refreshes`` entry (``grid``, ``log_likelihood``, ``realism``).
        family: ``"max"`` or ``"knee"`` (module docstring).
        tolerance, realism_max: the admissibility bounds.
        fraction: ``knee``'s share of the best likelihood gain, in ``(0, 1]``.
    """
    grid, ll, realism = refresh.get("grid"), refresh.get("log_likelihood"), refresh.get("realism")
    if not grid or not ll:
        return None
    n = min(len(grid), len(ll), len(realism) if realism else len(ll))  # probing may stop at a collapse
    grid, ll = list(grid[:n]), list(ll[:n])
    realism = list(realism[:n]) if realism else None
    best, _ = choose_scale(grid, ll, realism, tolerance, realism_max, family, fraction)  # validates both
    return float(grid[best])


def rule_replay(refreshes: Sequence[dict], rules: dict | None = None) -> dict | None:
    """Per rule, the λ chosen in every adaptive round (in order) and how often each λ was chosen.

    ``refreshes``: the rounds of one or more runs (``None`` when none has a probe). The in-force
    rule's replay should reproduce the rounds' own choices (``_recorded.matches_recorded``: a check on
    the replay: each round replayed under the rule it recorded, ``"max"`` when it records none).
    """
    rounds = [r for r in refreshes if r.get("grid") and r.get("log_likelihood")]
    if not rounds:
        return None
    out = {}
    for name, (family, tolerance, realism_max, fraction) in (rules or RULES).items():
        chosen = [replay_rule(r, family, tolerance, realism_max, fraction) for r in rounds]
        counts: dict[str, int] = {}
        for v in chosen:
            counts[f"{v:g}"] = counts.get(f"{v:g}", 0) + 1
        out[name] = {"chosen": chosen, "counts": counts,
                     "median": sorted(chosen)[len(chosen) // 2]}
    recorded = [float(r["guidance_scale"]) for r in rounds]
    own = []
    for r in rounds:
        name = _RECORDED_RULE.get(r.get("rule") or "max")
        own.append(replay_rule(r, *RULES[name]) if name else None)
    out["_recorded"] = {"chosen": recorded, "matches_recorded": own == recorded}
    return out
