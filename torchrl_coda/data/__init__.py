"""Trajectory data: TorchRL transitions <-> diffusion channels, normalisation, datasets."""

from torchrl_coda.data.polynomial import (  # noqa: E402
    PolynomialDatasetConfig,
    make_polynomial_dataset,
    sample_behaviour_actions,
    transitions_from_actions,
    uniform_batch_sampler,
)
from torchrl_coda.data.vault import (  # noqa: E402
    EPISODE,
    NEXT_MISSING,
    VaultFields,
    check_vault_specs,
    episode_returns,
    list_vault_uids,
    load_vault,
    read_vault,
    transitions_to_leaves,
    vault_to_transitions,
    write_vault,
)
from torchrl_coda.data.datasets import VaultDataset, VaultDatasetConfig  # noqa: E402

__all__ = [
    "EPISODE",
    "NEXT_MISSING",
    "PolynomialDatasetConfig",
    "VaultDataset",
    "VaultDatasetConfig",
    "VaultFields",
    "check_vault_specs",
    "episode_returns",
    "list_vault_uids",
    "load_vault",
    "make_polynomial_dataset",
    "read_vault",
    "sample_behaviour_actions",
    "transitions_from_actions",
    "transitions_to_leaves",
    "uniform_batch_sampler",
    "vault_to_transitions",
    "write_vault",
]
