"""Reader and writer of flashbax Vault v1.2 directories (OG-MARL datasets), without JAX.

On-disk format (``shared/datasets/README.md``)::

    <vault_dir>/<uid>/metadata.json      {"version": 1.2, "structure_shape": {...}, "structure_dtype": {...}}
    <vault_dir>/<uid>/manifest.ocdbt, d/  one OCDBT key-value store holding one zarr (v2) array per leaf:
        "observations."   (B, T, N, O)  float32      per-agent observation o_t
        "actions."        (B, T, N, A)  float32      executed action a_t
        "rewards."        (B, T, N)     float32      team reward r_t copied per agent
        "terminals."      (B, T, N)     bool         step t ended the episode (terminal state)
        "truncations."    (B, T, N)     bool         step t ended the episode (time limit)
        "infos.state."    (B, T, S)     float32      global state s_t
        "vault_index"     (1,)          int32        number of valid time steps T

The time axis is declared with length 10**13; only ``[:vault_index]`` is ever read.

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

import json
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_coda.data.keys import GROUP, STATE

__all__ = [
    "VaultFields",
    "VAULT_VERSION",
    "EPISODE",
    "NEXT_MISSING",
    "list_vault_uids",
    "read_vault",
    "write_vault",
    "vault_to_transitions",
    "transitions_to_leaves",
    "load_vault",
    "check_vault_specs",
    "episode_returns",
]

VAULT_VERSION = 1.2
TIME_AXIS_MAX_LENGTH = int(10e12)  # flashbax's declared time-axis length
METADATA_FILE = "metadata.json"
INDEX_KEY = "vault_index"
EPISODE = "episode"
NEXT_MISSING = "next_missing"
COMPRESSION_DEFAULT = {"id": "gzip", "level": 5}


@dataclass(frozen=True)
class VaultFields:
    """Dotted leaf names of the experience tree (OG-MARL's names by default).

    Args:
        observations: per-agent observations ``(B, T, N, O)``.
        actions: per-agent actions ``(B, T, N, A)``.
        rewards: rewards ``(B, T, N)`` (or ``(B, T)``, then copied per agent).
        terminals: terminal flags ``(B, T, N)`` (or ``(B, T)``).
        truncations: truncation flags ``(B, T, N)`` (or ``(B, T)``).
        state: global state ``(B, T, S)``; ``None`` if the vault has no state.
    """

    observations: str = "observations"
    actions: str = "actions"
    rewards: str = "rewards"
    terminals: str = "terminals"
    truncations: str = "truncations"
    state: str | None = "infos.state"

    def required(self) -> list[str]:
        names = [self.observations, self.actions, self.rewards, self.terminals, self.truncations]
        return names + ([self.state] if self.state is not None else [])


def _tensorstore():
    try:
        import tensorstore as ts
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError(
            "Reading/writing vaults needs tensorstore: pip install 'torchrl_coda[vault]' "
            "(or pip install tensorstore)."
        ) from err
    return ts


def _spec(uid_dir: Path, key: str) -> dict:
    base = "file://" + str(Path(uid_dir).resolve())
    return {"driver": "zarr", "kvstore": {"driver": "ocdbt", "base": base, "path": key}}


def _uid_dir(vault_dir: str | os.PathLike, uid: str | None) -> Path:
    path = Path(vault_dir) if uid is None else Path(vault_dir) / uid
    if not (path / METADATA_FILE).is_file():
        raise ValueError(f"{path} is not a vault: '{METADATA_FILE}' not found")
    return path


def list_vault_uids(vault_dir: str | os.PathLike) -> list[str]:
    """Names of the uid sub-folders (those with a ``metadata.json``) of a vault, sorted."""
    return sorted(p.name for p in Path(vault_dir).iterdir() if (p / METADATA_FILE).is_file())


def _flatten(tree: Mapping, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(_flatten(value, prefix + key + "."))
        else:
            out[prefix + key] = value
    return out


def _nest(flat: Mapping[str, Any]) -> dict:
    tree: dict = {}
    for name, value in flat.items():
        node = tree
        *parents, leaf = name.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


def _read_metadata(uid_dir: Path) -> dict:
    meta = json.loads((uid_dir / METADATA_FILE).read_text())
    for key in ("version", "structure_shape", "structure_dtype"):
        if key not in meta:
            raise ValueError(f"{uid_dir / METADATA_FILE}: missing field '{key}'")
    try:
        major = int(float(meta["version"]))
    except (TypeError, ValueError):
        major = None
    if major != int(VAULT_VERSION):
        raise ValueError(
            f"{uid_dir / METADATA_FILE}: field 'version' is {meta['version']!r}, expected a 1.x "
            f"flashbax vault (written as {VAULT_VERSION})"
        )
    return meta


def read_vault(
    vault_dir: str | os.PathLike,
    uid: str | None = None,
    *,
    fields: VaultFields | None = None,
) -> dict[str, np.ndarray]:
    """Reads every leaf of a vault, up to ``vault_index``.

    Args:
        vault_dir: the vault folder (``.../2halfcheetah.vlt``), or the uid folder itself if ``uid`` is
            ``None``.
        uid: the vault uid (e.g. ``"Replay"``).
        fields: leaf names that must be present (default ``VaultFields()``).

    Returns:
        ``{dotted leaf name: array (B, T, ...)}`` with ``T = vault_index``, in the stored dtypes.

    Raises:
        ValueError: not a vault, wrong ``version``, a required field missing, or a leaf whose shape or
            length disagrees with the metadata / ``vault_index`` (the message names the field).
    """
    ts = _tensorstore()
    fields = fields or VaultFields()
    uid_dir = _uid_dir(vault_dir, uid)
    meta = _read_metadata(uid_dir)
    shapes = _flatten(meta["structure_shape"])
    for name in fields.required():
        if name not in shapes:
            raise ValueError(f"vault {uid_dir}: missing field '{name}' in {METADATA_FILE}")

    def open_leaf(key: str, name: str):
        try:
            return ts.open(_spec(uid_dir, key), open=True, read=True).result()
        except ValueError as err:
            raise ValueError(f"vault {uid_dir}: cannot open field '{name}' ({err})") from err

    n = int(open_leaf(INDEX_KEY, INDEX_KEY).read().result()[0])
    leaves: dict[str, np.ndarray] = {}
    batch = None
    for name, shape_str in shapes.items():
        store = open_leaf(name + ".", name)
        declared = tuple(int(s) for s in shape_str.strip("()").split(",") if s.strip())
        if store.rank < 2 or tuple(store.shape[2:]) != declared[2:] or store.shape[0] != declared[0]:
            raise ValueError(
                f"vault {uid_dir}: field '{name}' has shape {tuple(store.shape)}, metadata declares "
                f"{declared} (batch and feature dims must match)"
            )
        if store.shape[1] < n:
            raise ValueError(
                f"vault {uid_dir}: field '{name}' has {store.shape[1]} time steps, fewer than "
                f"vault_index = {n} (inconsistent lengths)"
            )
        if batch is not None and store.shape[0] != batch:
            raise ValueError(f"vault {uid_dir}: field '{name}' has batch {store.shape[0]}, others {batch}")
        batch = store.shape[0]
        leaves[name] = np.asarray(store[:, :n].read().result())
    return leaves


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


def write_vault(
    vault_dir: str | os.PathLike,
    uid: str,
    leaves: Mapping[str, np.ndarray],
    *,
    fields: VaultFields | None = None,
    compression: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Writes leaves as a flashbax Vault v1.2 (readable by flashbax / OG-MARL and by ``read_vault``).

    Each leaf becomes a zarr v2 array (gzip level 5 by default) over one OCDBT store, with the time axis
    declared as flashbax does (10**13) and filled to ``T``; ``vault_index`` is an int32 ``(1,)`` array;
    ``metadata.json`` holds ``version`` 1.2 and ``structure_shape`` / ``structure_dtype``. The vault is
    written to a temporary sibling folder and moved into place with ``os.replace``.

    Args:
        vault_dir: the vault folder (created if needed).
        uid: the vault uid (sub-folder name).
        leaves: ``{dotted leaf name: array (B, T, ...)}``, all with the same ``B`` and ``T``.
        fields: leaf names that must be present.
        compression: zarr compressor (default ``{"id": "gzip", "level": 5}``).
        overwrite: replace an existing ``<vault_dir>/<uid>``.

    Returns:
        The uid folder.

    Raises:
        ValueError: a required field is missing, or fields disagree in batch/length (named).
        FileExistsError: the uid folder exists and ``overwrite`` is ``False``.
    """
    ts = _tensorstore()
    fields = fields or VaultFields()
    arrays = {name: np.ascontiguousarray(np.asarray(a)) for name, a in leaves.items()}
    for name in fields.required():
        if name not in arrays:
            raise ValueError(f"missing field '{name}'")
    ref_name = fields.observations
    b, t = arrays[ref_name].shape[:2]
    for name, arr in arrays.items():
        if arr.ndim < 2 or arr.shape[:2] != (b, t):
            raise ValueError(
                f"field '{name}' has leading shape {arr.shape[:2]}, but '{ref_name}' has {(b, t)} "
                "(inconsistent lengths)"
            )
    final = Path(vault_dir) / uid
    if final.exists() and not overwrite:
        raise FileExistsError(f"{final} exists (pass overwrite=True)")
    tmp = Path(vault_dir) / f".{uid}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)

    meta = {
        "version": VAULT_VERSION,
        "structure_shape": _nest({k: str(tuple(int(s) for s in a.shape)) for k, a in arrays.items()}),
        "structure_dtype": _nest({k: np.dtype(a.dtype).name for k, a in arrays.items()}),
    }
    (tmp / METADATA_FILE).write_text(json.dumps(meta))
    futures = []
    for name, arr in arrays.items():
        spec = _spec(tmp, name + ".")
        spec["metadata"] = {"compressor": dict(compression or COMPRESSION_DEFAULT)}
        store = ts.open(
            spec, create=True, shape=(b, TIME_AXIS_MAX_LENGTH, *arr.shape[2:]), dtype=np.dtype(arr.dtype).name
        ).result()
        futures.append(store[:, :t].write(arr))
    index = ts.open(_spec(tmp, INDEX_KEY), create=True, shape=(1,), dtype="int32").result()
    futures.append(index.write(np.asarray([t], dtype=np.int32)))
    for f in futures:
        f.result()
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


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
