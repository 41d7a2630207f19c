"""The offline data a diffusion model fits on, as channels: accepted inputs, their checks, and where
the training windows start.

A model fits on flat ``[T]`` transitions (windows of ``H`` consecutive steps inside one episode,
found from the episode ends) or on ready ``[B, H]`` windows (used as they are); a TorchRL replay
buffer is read through its storage. :func:`channel_windows` returns the ``[T, C]`` channels and the
window starts; the model normalises them (``TrajectoryDiffusion.prepare_data``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_coda.data.trajectories import TrajectoryLayout, episode_ends, window_starts

__all__ = ["flat_transitions", "validate_values", "channel_windows"]


def flat_transitions(data) -> TensorDictBase:
    """Offline data as a flat ``[T]`` TensorDict: accepts TensorDicts and TorchRL replay buffers."""
    if hasattr(data, "storage") and hasattr(data, "sample"):  # a TorchRL ReplayBuffer / dataset
        n = len(data)
        if n == 0:
            raise ValueError("the dataset is empty: the replay buffer holds no transitions; extend() it first")
        data = data.storage.get(torch.arange(n)) if hasattr(data.storage, "get") else data[:n]
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"expected a TensorDict or a TorchRL replay buffer, got {type(data).__name__}")
    return data


def validate_values(td: TensorDictBase, layout: TrajectoryLayout) -> None:
    """Refuse NaN/inf in the modelled fields and actions outside the layout's bounds, naming the field."""
    k = layout.keys
    for key in [k.observation, k.action, k.reward] + ([k.state] if layout.state_dim else []):
        v = td.get(key)
        if v.is_floating_point() and not torch.isfinite(v).all():
            n_bad = int((~torch.isfinite(v)).sum())
            raise ValueError(f"field {key!r} has {n_bad} NaN/inf values; clean the dataset first")
    act = td.get(k.action)
    lo, hi = float(act.min()), float(act.max())
    if lo < layout.action_low or hi > layout.action_high:
        raise ValueError(
            f"field {k.action!r} has values in [{lo:.4g}, {hi:.4g}], outside the action bounds "
            f"[{layout.action_low}, {layout.action_high}]; clip the data or pass the right bounds"
        )


def channel_windows(data, layout: TrajectoryLayout, h: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(channels [T, C], window starts [n])`` of offline data for windows of length ``h``.

    Raises:
        ValueError / KeyError naming the field for bad data (docs/bad_inputs.md).
    """
    td = flat_transitions(data)
    if td.batch_size.numel() == 0:
        raise ValueError("the dataset is empty (no transitions); pass a non-empty dataset")
    if td.batch_dims not in (1, 2):
        raise ValueError(
            f"data must have batch [T] (transitions) or [B, H] (windows), got "
            f"{list(td.batch_size)}; reshape(-1) flat transitions first"
        )
    layout.check(td)
    validate_values(td, layout)
    if td.batch_dims == 2:
        if td.shape[1] != h:
            raise ValueError(
                f"windowed data have H = {td.shape[1]}, the model has horizon {h}; pass "
                f"windows of length {h} or flat [T] transitions"
            )
        flat = layout.to_channels(td).transpose(1, 2).reshape(-1, layout.num_channels)
        starts = torch.arange(td.shape[0]) * h
    else:
        ends = episode_ends(td)
        if not bool(ends.any()) and h > 1:
            raise ValueError(
                "the dataset has no episode ends (('next','done') is never True): mark "
                "episode ends or give an 'episode' id key"
            )
        flat = layout.to_channels(td)
        starts = window_starts(ends, h)
        if starts.numel() == 0:
            raise ValueError(
                f"horizon H = {h} is longer than every episode in the dataset; use a "
                "smaller horizon"
            )
    return flat, starts
