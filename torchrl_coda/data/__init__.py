"""Trajectory data: TorchRL transitions <-> diffusion channels, normalisation, datasets."""

from torchrl_coda.data.polynomial import (  # noqa: E402
    PolynomialDatasetConfig,
    sample_behaviour_actions,
    transitions_from_actions,
    uniform_batch_sampler,
)
from torchrl_coda.data.vault import (  # noqa: E402
    EPISODE,
    NEXT_MISSING,
    CorruptVaultError,
    VaultError,
    VaultFields,
    VaultNotFoundError,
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
    "CorruptVaultError",
    "VaultError",
    "VaultNotFoundError",
    "PolynomialDatasetConfig",
    "VaultDataset",
    "VaultDatasetConfig",
    "VaultFields",
    "check_vault_specs",
    "episode_returns",
    "list_vault_uids",
    "load_vault",
    "make_polynomial_dataset",  # moved to torchrl_coda.envs; re-exported below for one release
    "read_vault",
    "sample_behaviour_actions",
    "transitions_from_actions",
    "transitions_to_leaves",
    "uniform_batch_sampler",
    "vault_to_transitions",
    "write_vault",
]


def __getattr__(name):
    # make_polynomial_dataset needs the game (an env concept) and moved to torchrl_coda.envs; this lazy
    # re-export keeps ``from torchrl_coda.data import make_polynomial_dataset`` working for one release
    if name == "make_polynomial_dataset":
        import warnings

        from torchrl_coda.envs.polynomial import make_polynomial_dataset

        warnings.warn("torchrl_coda.data.make_polynomial_dataset moved to torchrl_coda.envs.make_polynomial_dataset; "
                      "the old name goes in the next release", DeprecationWarning, stacklevel=2)
        return make_polynomial_dataset
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
