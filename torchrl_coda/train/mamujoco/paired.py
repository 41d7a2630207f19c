"""Paired differences between two arms of a comparison, over the seeds both ran, with a t interval.

Every arm of the MaMuJoCo comparison runs the same seeds (same initialisation, same batches for the
real part), so the difference of two arms' final returns on seed ``k`` removes the seed's own luck.
:func:`paired_difference` reports the mean of those differences, its standard error and the 95 %
confidence interval ``mean ± t_{0.975, n-1} · s.e.`` of Student's t distribution (:func:`t_quantile`,
computed here from the t density: no SciPy dependency).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

__all__ = ["t_cdf", "t_quantile", "paired_difference", "seeds_to_finals"]


def _t_density(x: float, df: float) -> float:
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    return math.exp(log_c - (df + 1) / 2 * math.log1p(x * x / df))


def t_cdf(x: float, df: float, intervals: int = 4000) -> float:
    """``P(T <= x)`` for Student's t with ``df`` degrees of freedom (Simpson's rule on ``[0, |x|]``)."""
    if df <= 0:
        raise ValueError(f"df must be > 0, got {df}")
    a = abs(x)
    if a == 0:
        return 0.5
    h = a / intervals
    s = _t_density(0.0, df) + _t_density(a, df)
    s += sum((4 if i % 2 else 2) * _t_density(i * h, df) for i in range(1, intervals))
    half = s * h / 3
    return 0.5 + half if x > 0 else 0.5 - half


def t_quantile(p: float, df: float) -> float:
    """The ``p``-quantile of Student's t with ``df`` degrees of freedom (``t_quantile(0.975, 4)`` = 2.776)."""
    if not 0 < p < 1:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if p == 0.5:
        return 0.0
    if p < 0.5:
        return -t_quantile(1 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        lo, hi = hi, 2 * hi
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if t_cdf(mid, df) < p else (lo, mid)
    return (lo + hi) / 2


def paired_difference(a: Mapping[int, float], b: Mapping[int, float], level: float = 0.95) -> dict:
    """``a − b`` over the seeds both hold.

    Args:
        a, b: seed → final return of each arm.
        level: confidence level of the interval.

    Returns:
        ``{"seeds", "n", "differences", "mean", "se", "ci_low", "ci_high", "t"}``; with one seed the
        s.e. and interval are ``nan``, with none the mean is too.
    """
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    seeds = sorted(set(a) & set(b))
    diffs = [float(a[s]) - float(b[s]) for s in seeds]
    n = len(diffs)
    out = {"seeds": seeds, "n": n, "differences": diffs, "mean": math.nan, "se": math.nan,
           "ci_low": math.nan, "ci_high": math.nan, "t": math.nan}
    if n == 0:
        return out
    mean = sum(diffs) / n
    out["mean"] = mean
    if n < 2:
        return out
    se = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1) / n)
    t = t_quantile(0.5 + level / 2, n - 1)
    out.update(se=se, t=t, ci_low=mean - t * se, ci_high=mean + t * se)
    return out


def seeds_to_finals(seeds: Sequence[int], finals: Sequence[float]) -> dict[int, float]:
    """``{seed: final}`` from an arm's parallel lists (a seed run twice is an error)."""
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"a seed appears twice in one arm: {sorted(seeds)}")
    return dict(zip(seeds, finals))
