"""The paper's MaMuJoCo table (Table 1: mean ± s.e. over 16 seeds of 10 episodes each) and our
direction against it.

The paper's datasets are OG-MARL's and ours are other datasets of the same tasks, so levels differ;
what is compared is the *direction* of each difference between methods on each vault.
:func:`direction` reads one of our paired differences (its 95 % seed-level t interval) against the
sign of the paper's.
"""

from __future__ import annotations

import math

__all__ = ["PAPER_TABLE", "PAPER_ARMS", "paper_difference", "direction"]

#: the paper's arms, in its columns' order, and ours that correspond (CODA: the paper's λ, 0.6 here)
PAPER_ARMS = {"maddpg_bc-none": "MADDPG + BC", "maddpg_bc-diffusion": "MADDPG + BC + Diffusion",
              "maddpg_bc-coda-0.6": "CODA"}

#: ``"<scenario>/<dataset>" -> {arm: (mean, s.e.)}``, from the paper's Table 1
PAPER_TABLE: dict[str, dict[str, tuple[float, float]]] = {
    "2halfcheetah/Replay": {"maddpg_bc-none": (6854.97, 79.74), "maddpg_bc-diffusion": (6438.85, 135.27),
                            "maddpg_bc-coda-0.6": (6925.02, 72.94)},
    "2halfcheetah/Good": {"maddpg_bc-none": (7187.77, 22.94), "maddpg_bc-diffusion": (7185.59, 20.96),
                          "maddpg_bc-coda-0.6": (7208.19, 25.35)},
    "2halfcheetah/Medium": {"maddpg_bc-none": (4515.81, 8.91), "maddpg_bc-diffusion": (4554.11, 10.28),
                            "maddpg_bc-coda-0.6": (4530.19, 9.41)},
    "2halfcheetah/Poor": {"maddpg_bc-none": (-64.79, 106.92), "maddpg_bc-diffusion": (2713.69, 92.70),
                          "maddpg_bc-coda-0.6": (715.90, 196.56)},
    "4ant/Replay": {"maddpg_bc-none": (1858.39, 60.19), "maddpg_bc-diffusion": (1742.14, 89.28),
                    "maddpg_bc-coda-0.6": (1875.51, 80.90)},
}


def paper_difference(group: str, a: str, b: str) -> float | None:
    """The paper's mean of arm ``a`` minus arm ``b`` on ``group``, relative to ``|b|`` (``None`` if absent)."""
    row = PAPER_TABLE.get(group, {})
    if a not in row or b not in row or row[b][0] == 0:
        return None
    return (row[a][0] - row[b][0]) / abs(row[b][0])


def direction(ci_low: float, ci_high: float, paper: float | None) -> str:
    """Our paired interval against the paper's sign: ``"the paper's"`` / ``"opposite"`` when the interval
    excludes 0 on that side, ``"within noise (…)"`` when it holds 0, ``"–"`` without one of the two."""
    if paper is None or ci_low is None or math.isnan(ci_low) or math.isnan(ci_high):
        return "–"
    ours = 1 if ci_low > 0 else -1 if ci_high < 0 else 0
    theirs = 1 if paper > 0 else -1 if paper < 0 else 0
    if ours == 0:
        return "within noise (the paper's side)" if (ci_low + ci_high) / 2 * theirs > 0 else "within noise (opposite side)"
    return "the paper's" if ours == theirs else "opposite"
