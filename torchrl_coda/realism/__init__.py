"""Realism of synthetic windows, judged against the data and, where it can, the simulator.

It depends on the env (the simulator, the observation map), so it sits above ``envs/`` and
beside ``train/``; ``replay/`` and ``diffusion/`` never import it: the transform receives a
realism check as a callable.
"""

from torchrl_coda.realism.data import held_out_split, vault_transitions
from torchrl_coda.realism.physics import known_successor, physics_errors, summarise_physics
from torchrl_coda.realism.reference import RealismReference, cut_windows
from torchrl_coda.realism.report import RealismReport, RealismThresholds, realism_report, threshold_failures

__all__ = [
    "RealismReference",
    "RealismReport",
    "RealismThresholds",
    "cut_windows",
    "held_out_split",
    "known_successor",
    "physics_errors",
    "realism_report",
    "summarise_physics",
    "threshold_failures",
    "vault_transitions",
]
