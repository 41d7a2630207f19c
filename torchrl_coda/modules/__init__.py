"""Actors and critics used by the learners."""

from torchrl_coda.modules.actors import (  # noqa: E402
    AgentGRUCell,
    AgentLinear,
    BiasActor,
    BiasActorConfig,
    GRUActor,
    GRUActorConfig,
)
from torchrl_coda.modules.critics import (  # noqa: E402
    CentralisedCritic,
    CentralisedCriticConfig,
    CentralisedStateValue,
    KnownRewardCritic,
)

__all__ = [
    "AgentGRUCell",
    "AgentLinear",
    "BiasActor",
    "BiasActorConfig",
    "CentralisedCritic",
    "CentralisedCriticConfig",
    "CentralisedStateValue",
    "GRUActor",
    "GRUActorConfig",
    "KnownRewardCritic",
]
