"""Environments: polynomial games and MaMuJoCo, as TorchRL envs."""

from torchrl_coda.envs.polynomial import (  # noqa: E402
    PolynomialGame,
    PolynomialGameConfig,
    PolynomialGameEnv,
    make_game,
    make_polynomial_dataset,
    make_polynomial_env,
    multiplication_reward,
    twin_peaks_reward,
)
from torchrl_coda.envs.polynomial_theory import (  # noqa: E402
    brud_field_multiplication,
    brud_fixed_point_twin_peaks,
    brud_gradient,
    joint_gradient,
)
from torchrl_coda.envs.mamujoco import (  # noqa: E402
    SCENARIOS,
    ConsistentInfoWrapper,
    EpisodeSeedWrapper,
    MaMuJoCoConfig,
    make_mamujoco_env,
)
from torchrl_coda.envs.mamujoco_physics import MuJoCoSimulator, mamujoco_observation_index  # noqa: E402

__all__ = [
    "ConsistentInfoWrapper",
    "EpisodeSeedWrapper",
    "MaMuJoCoConfig",
    "MuJoCoSimulator",
    "PolynomialGame",
    "PolynomialGameConfig",
    "PolynomialGameEnv",
    "SCENARIOS",
    "brud_field_multiplication",
    "brud_fixed_point_twin_peaks",
    "brud_gradient",
    "joint_gradient",
    "make_game",
    "make_mamujoco_env",
    "mamujoco_observation_index",
    "make_polynomial_dataset",
    "make_polynomial_env",
    "multiplication_reward",
    "twin_peaks_reward",
]
