"""The data a realism report compares against: a vault's transitions, split into fit and held-out episodes."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_coda.data.datasets import DEFAULT_VAULT, open_vault


def vault_transitions(vault: str | None = None, dataset: str = "Replay") -> TensorDictBase:
    """All transitions ``[T]`` of one vault uid (default vault: the shared 2halfcheetah.vlt)."""
    data = open_vault(vault or DEFAULT_VAULT, dataset)
    return data.storage.get(torch.arange(len(data)))


def held_out_split(transitions: TensorDictBase, episodes: int = 5) -> tuple[TensorDictBase, TensorDictBase]:
    """``(fit, held_out)``: ``episodes`` episodes evenly spread over the episode ids are held out.

    Spread, not the last ones: a Replay vault is ordered by training progress, so its last
    episodes come from the best behaviour policy and would not look like the rest of the data.

    Raises:
        KeyError: no ``"episode"`` key; ValueError: fewer than ``episodes + 1`` episodes.
    """
    if "episode" not in transitions.keys():
        raise KeyError("held_out_split needs an 'episode' id key (VaultDataset gives one)")
    ids = transitions.get("episode").reshape(-1)
    unique = torch.unique(ids)
    if unique.numel() <= episodes:
        raise ValueError(f"cannot hold out {episodes} episodes of {unique.numel()}: keep at least one to fit on")
    picks = ((torch.arange(episodes) + 0.5) * unique.numel() / max(episodes, 1)).long()
    held = torch.isin(ids, unique[picks])
    return transitions[~held], transitions[held]
