"""Vault leaves <-> TorchRL transitions: ``vault_to_transitions`` / ``transitions_to_leaves``, ``load_vault``
(read + convert), ``check_vault_specs`` and ``episode_returns``.

The on-disk format (tensorstore arrays, ``metadata.json``, ``read_vault`` / ``write_vault`` and the
:class:`~torchrl_coda.data.vault_format.VaultError` family) is :mod:`torchrl_coda.data.vault_format`'s;
its names are re-exported here, so ``from torchrl_coda.data.vault import read_vault`` keeps working.

Conversion to TorchRL transitions (DESIGN §3), one row per stored step, batch ``[B*T]``::

    state [S], ("agent","observation") [N,O], ("agent","action") [N,A],
    ("next","state") [S], ("next","agent","observation") [N,O], ("next","agent","reward") [N,1],
    ("next","agent","done"|"terminated"|"truncated") [N,1], ("next","done"|"terminated"|"truncated") [1],
    "episode" (int64 episode id per row, contiguous, starting at 0; no trailing dim, as TorchRL's
    trajectory ids, so ``SliceSampler(traj_key="episode")`` reads it), "next_missing" [1] (bool)

**Last row of an episode.** The vault does not store the observation reached after the last step of an
episode (as in OG-MARL). That row is *kept* (so its reward and done flags survive and the number of
transitions equals ``vault_index``); its ``("next", ...)`` observation and state are a copy of the row's
own and ``"next_missing"`` is ``True``. Terminal rows never bootstrap, so this only matters for
truncated rows (and the unflagged last row of a batch row): mask them with ``next_missing`` where a
next-state value is needed. ``MADDPGBCLoss`` does (flat batches leave them out; a window's last step
has no Bellman target, and windows never cross an episode end); TorchRL's stock losses
(``TD3BCLoss``, ``IQLLoss``) read no such key, so drop those rows before they reach a buffer::

    td = td[~(td["next_missing"] & ~td["next", "terminated"]).squeeze(-1)]

The global flags are
``terminated = terminals.any(agents)``, ``truncated = truncations.any(agents)`` and ``done`` their or;
an episode also ends at the last stored row of each batch row (flagged or not).
"""

from __future__ import annotations

# json, shutil, dataclass, Path, Any: unused here since the split, kept importable from this module
import json  # noqa: F401
import os
import shutil  # noqa: F401
from collections.abc import Mapping
from dataclasses import dataclass  # noqa: F401
from pathlib import Path  # noqa: F401
from typing import Any  # noqa: F401

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_coda.data.keys import GROUP, STATE
from torchrl_coda.data.vault_format import (  # noqa: F401 (re-exported: the on-disk format)
    COMPRESSION_DEFAULT,
    INDEX_KEY,
    METADATA_FILE,
    TIME_AXIS_MAX_LENGTH,
    VAULT_VERSION,
    CorruptVaultError,
    VaultError,
    VaultFields,
    VaultNotFoundError,
    _flatten,
    _nest,
    _read_metadata,
    _spec,
    _tensorstore,
    _uid_dir,
    list_vault_uids,
    read_vault,
    vault_uid_dir,
    write_vault,
)

__all__ = [
    "VaultFields",
    "VaultError",
    "VaultNotFoundError",
    "CorruptVaultError",
    "VAULT_VERSION",
    "EPISODE",
    "NEXT_MISSING",
    "list_vault_uids",
    "vault_uid_dir",
    "read_vault",
    "write_vault",
    "vault_to_transitions",
    "transitions_to_leaves",
    "load_vault",
    "check_vault_specs",
    "episode_returns",
]

EPISODE = "episode"
NEXT_MISSING = "next_missing"


def _per_agent(arr: np.ndarray, name: str, n_agents: int) -> np.ndarray:
    """``(B, T)`` or ``(B, T, N)`` -> ``(B, T, N)``."""
    if arr.ndim == 2:
        return np.repeat(arr[..., None], n_agents, axis=-1)
    if arr.ndim != 3 or arr.shape[-1] != n_agents:
        raise ValueError(f"field '{name}' has shape {arr.shape}, expected (B, T) or (B, T, {n_agents})")
    return arr


def vault_to_transitions(
    leaves: Mapping[str, np.ndarray], *, fields: VaultFields | None = None
) -> TensorDict:
    """Turns vault leaves into TorchRL transitions (layout in the module docstring).

    Args:
        leaves: ``read_vault`` output, each ``(B, T, ...)``.
        fields: leaf names.

    Returns:
        A ``TensorDict`` of batch ``[B*T]``; batch rows are concatenated in order.

    Raises:
        ValueError: a field is missing, or fields disagree in batch, length or number of agents.
    """
    fields = fields or VaultFields()
    for name in fields.required():
        if name not in leaves:
            raise ValueError(f"missing field '{name}'")
    obs = np.asarray(leaves[fields.observations])
    if obs.ndim != 4:
        raise ValueError(f"field '{fields.observations}' has shape {obs.shape}, expected (B, T, N, O)")
    b, t, n_agents = obs.shape[:3]
    for name in fields.required():
        arr = leaves[name]
        if arr.shape[:2] != (b, t):
            raise ValueError(
                f"field '{name}' has leading shape {arr.shape[:2]}, but '{fields.observations}' has "
                f"{(b, t)} (inconsistent lengths)"
            )
    act = np.asarray(leaves[fields.actions])
    if act.ndim != 4 or act.shape[2] != n_agents:
        raise ValueError(f"field '{fields.actions}' has shape {act.shape}, expected (B, T, {n_agents}, A)")
    rew = _per_agent(np.asarray(leaves[fields.rewards]), fields.rewards, n_agents)
    term = _per_agent(np.asarray(leaves[fields.terminals]).astype(bool), fields.terminals, n_agents)
    trunc = _per_agent(np.asarray(leaves[fields.truncations]).astype(bool), fields.truncations, n_agents)

    ends = term.any(-1) | trunc.any(-1)  # (B, T)
    series_end = ends.copy()
    series_end[:, -1] = True
    ep_flat = series_end.reshape(-1)
    episode = np.concatenate([[0], np.cumsum(ep_flat)[:-1]]).astype(np.int64)

    def shift(x: np.ndarray) -> np.ndarray:
        """Row t -> row t+1 within a batch row; row kept where the episode ended."""
        nxt = np.concatenate([x[:, 1:], x[:, -1:]], axis=1)
        mask = series_end.reshape(b, t, *([1] * (x.ndim - 2)))
        return np.where(mask, x, nxt)

    def flat(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(x.reshape(b * t, *x.shape[2:])))

    agent_flags = {
        "terminated": flat(term)[..., None],
        "truncated": flat(trunc)[..., None],
        "done": flat(term | trunc)[..., None],
    }
    nxt = {
        GROUP: {
            "observation": flat(shift(obs)).float(),
            "reward": flat(rew).float()[..., None],
            **agent_flags,
        },
        "terminated": flat(term.any(-1))[..., None],
        "truncated": flat(trunc.any(-1))[..., None],
        "done": flat(ends)[..., None],
    }
    data = {
        GROUP: {"observation": flat(obs).float(), "action": flat(act).float()},
        "next": nxt,
        EPISODE: torch.as_tensor(episode),  # [B*T]: SliceSampler wants 1-D trajectory ids
        NEXT_MISSING: torch.as_tensor(ep_flat.copy())[..., None],
    }
    if fields.state is not None:
        state = np.asarray(leaves[fields.state])
        data[STATE] = flat(state).float()
        nxt[STATE] = flat(shift(state)).float()
    td = TensorDict(data, batch_size=[b * t])
    td.get("next").get(GROUP).batch_size = torch.Size([b * t, n_agents])
    td.get(GROUP).batch_size = torch.Size([b * t, n_agents])
    return td


def transitions_to_leaves(td: TensorDict, *, fields: VaultFields | None = None) -> dict[str, np.ndarray]:
    """The inverse of ``vault_to_transitions`` for one batch row: TorchRL rows -> vault leaves.

    Args:
        td: transitions ``[T]`` in DESIGN §3's layout, contiguous episodes in time order (e.g. a
            rollout or a replay buffer's storage).
        fields: leaf names.

    Returns:
        ``{leaf name: array (1, T, ...)}`` (float32 data, bool flags), ready for ``write_vault``.
    """
    fields = fields or VaultFields()

    def np_(key, dtype):
        return td.get(key).detach().cpu().numpy().astype(dtype)[None]

    leaves = {
        fields.observations: np_((GROUP, "observation"), np.float32),
        fields.actions: np_((GROUP, "action"), np.float32),
        fields.rewards: np_(("next", GROUP, "reward"), np.float32)[..., 0],
        fields.terminals: np_(("next", GROUP, "terminated"), bool)[..., 0],
        fields.truncations: np_(("next", GROUP, "truncated"), bool)[..., 0],
    }
    if fields.state is not None:
        leaves[fields.state] = np_(STATE, np.float32)
    return leaves


def load_vault(
    vault_dir: str | os.PathLike,
    uid: str | None = None,
    *,
    fields: VaultFields | None = None,
    env=None,
) -> TensorDict:
    """``read_vault`` + ``vault_to_transitions`` (+ ``check_vault_specs`` if an env is given).

    Args:
        vault_dir: the vault folder, or the uid folder if ``uid`` is ``None``.
        uid: the vault uid.
        fields: leaf names.
        env: optional TorchRL env whose specs the data must match.

    Returns:
        Transitions ``[B*T]`` (module docstring).
    """
    td = vault_to_transitions(read_vault(vault_dir, uid, fields=fields), fields=fields)
    if env is not None:
        check_vault_specs(td, env)
    return td


def check_vault_specs(td: TensorDict, env) -> None:
    """Checks that transitions match an env's observation/state/action shapes.

    Raises:
        ValueError: naming the first key whose per-row shape differs from the env's spec.
    """
    specs = {
        (GROUP, "observation"): env.full_observation_spec,
        STATE: env.full_observation_spec,
        (GROUP, "action"): env.full_action_spec,
        ("next", GROUP, "reward"): env.full_reward_spec,
    }
    for key, composite in specs.items():
        spec_key = key[1:] if key[0] == "next" else key
        if spec_key not in composite.keys(True, True):
            continue
        if key not in td.keys(True, True):
            raise ValueError(f"field {key!r} is required by the env specs but missing from the data")
        want = tuple(composite[spec_key].shape)
        got = tuple(td.get(key).shape[td.batch_dims:])
        if got != want:
            raise ValueError(f"field {key!r} has per-step shape {got}, the env spec says {want}")


def episode_returns(td: TensorDict) -> torch.Tensor:
    """Sum of the team reward (agent 0's copy) per episode.

    Args:
        td: transitions ``[T]`` with ``"episode"`` and ``("next", "agent", "reward")``.

    Returns:
        ``[E]`` float64 returns, in episode-id order.
    """
    ep = td.get(EPISODE).reshape(-1)
    rew = td.get(("next", GROUP, "reward"))[..., 0, 0].double()
    n = int(ep.max()) + 1 if ep.numel() else 0
    return torch.zeros(n, dtype=torch.float64).index_add_(0, ep, rew)
