"""Key layout of multi-agent transitions (DESIGN §3), shared by every module.

TorchRL's PettingZoo convention, group ``"agent"``::

    state                               [*B, S]
    ("agent", "observation")            [*B, N, O]
    ("agent", "action")                 [*B, N, A]
    ("next", "state")                   [*B, S]
    ("next", "agent", "observation")    [*B, N, O]
    ("next", "agent", "reward")         [*B, N, 1]   team reward copied per agent
    ("next", "done" | "terminated" | "truncated")            [*B, 1]
    ("next", "agent", "done" | "terminated" | "truncated")   [*B, N, 1]

Synthetic rows produced by CODA carry ``SYNTHETIC = "synthetic"`` ``[*B, 1]`` (bool).
"""

from __future__ import annotations

from dataclasses import dataclass

GROUP = "agent"
STATE = "state"
SYNTHETIC = "synthetic"


@dataclass(frozen=True)
class TransitionKeys:
    """Names of the transition fields for one agent group.

    Args:
        group: the agent group name (PettingZoo wrapper default ``"agent"``).
        state: the global state key (``None`` for stateless envs).
    """

    group: str = GROUP
    state: str | None = STATE

    @property
    def observation(self) -> tuple[str, str]:
        return (self.group, "observation")

    @property
    def action(self) -> tuple[str, str]:
        return (self.group, "action")

    @property
    def reward(self) -> tuple[str, str, str]:
        return ("next", self.group, "reward")

    @property
    def next_observation(self) -> tuple[str, str, str]:
        return ("next", self.group, "observation")

    @property
    def next_state(self) -> tuple[str, str] | None:
        return None if self.state is None else ("next", self.state)

    def flag(self, name: str, per_agent: bool = False) -> tuple[str, ...]:
        """Key of a done flag (``"done"``, ``"terminated"`` or ``"truncated"``)."""
        return ("next", self.group, name) if per_agent else ("next", name)
