"""Actors and critics used by the learners."""

from torchrl_coda.modules.actors import BiasActor, BiasActorConfig  # noqa: E402
from torchrl_coda.modules.ensemble import AgentMLP, EnsembleLinear  # noqa: E402
from torchrl_coda.modules.gru_actor import GRUActor, GRUActorConfig, GRUPolicyNet  # noqa: E402
from torchrl_coda.modules.critics import (  # noqa: E402
    CentralisedCritic,
    CentralisedCriticConfig,
    CentralisedStateValue,
    KnownRewardCritic,
    TwinCritic,
    TwinCriticConfig,
)

__all__ = [
    "AgentMLP",
    "EnsembleLinear",
    "BiasActor",
    "BiasActorConfig",
    "CentralisedCritic",
    "CentralisedCriticConfig",
    "CentralisedStateValue",
    "GRUActor",
    "GRUActorConfig",
    "GRUPolicyNet",
    "KnownRewardCritic",
    "TwinCritic",
    "TwinCriticConfig",
]
