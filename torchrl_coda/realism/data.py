"""The data a realism report compares against: a vault's transitions, split into fit and held-out episodes."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_coda.data.datasets import DEFAULT_VAULT, open_vault


def vault_transitions(vault: str | None = None, dataset: str = "Replay") -> TensorDictBase:
    """All transitions ``[T]`` of one vault uid (default vault: the shared 2halfcheetah.vlt)."""
    data = open_vault(vault or DEFAULT_VAULT, dataset)
    return data.storage.get(torch.arange(len(data)))


def held_out_split(transitions: TensorDictBase, episodes: int = 5,
                   min_length: int = 1) -> tuple[TensorDictBase, TensorDictBase]:
    """``(fit, held_out)``: ``episodes`` episodes evenly spread over the episode ids are held out.

    Spread, not the last ones: a Replay vault is ordered by training progress, so its last
    episodes come from the best behaviour policy and would not look like the rest of the data.
    Only episodes of at least ``min_length`` steps are held out (the realism windows' horizon:
    in an env whose episodes end early, e.g. Ant when its body is unhealthy, a short episode
    would give no window).

    Raises:
        KeyError: no ``"episode"`` key; ValueError: fewer than ``episodes`` episodes of
        ``min_length`` steps, or nothing left to fit on.
    """
    if "episode" not in transitions.keys():
        raise KeyError("held_out_split needs an 'episode' id key (VaultDataset gives one)")
    ids = transitions.get("episode").reshape(-1)
    unique, counts = torch.unique(ids, return_counts=True)
    if unique.numel() <= episodes:
        raise ValueError(f"cannot hold out {episodes} episodes of {unique.numel()}: keep at least one to fit on")
    long_enough = unique[counts >= min_length]
    if long_enough.numel() < episodes:
        raise ValueError(f"cannot hold out {episodes} episodes of at least {min_length} steps: the data have "
                         f"{long_enough.numel()}")
    picks = ((torch.arange(episodes) + 0.5) * long_enough.numel() / max(episodes, 1)).long()
    held = torch.isin(ids, long_enough[picks])
    return transitions[~held], transitions[held]
