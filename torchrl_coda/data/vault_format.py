"""The on-disk format of flashbax Vault v1.2 directories (OG-MARL datasets), without JAX: reading and
writing the tensorstore arrays and ``metadata.json``, and the errors a vault on disk can give.

This module knows vault *leaves* (``{dotted name: array (B, T, ...)}``) only; their conversion to TorchRL
transitions is :mod:`torchrl_coda.data.vault`'s (which re-exports everything here).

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

Errors. Everything wrong with a vault *on disk* (absent, not a vault, another version, a field missing or
inconsistent, files truncated or damaged) raises a :class:`VaultError` (a ``ValueError``) whose message
names the vault, the uid and the field: user input, which the example scripts print as one line.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "VaultFields",
    "VaultError",
    "VaultNotFoundError",
    "CorruptVaultError",
    "VAULT_VERSION",
    "METADATA_FILE",
    "list_vault_uids",
    "vault_uid_dir",
    "read_vault",
    "write_vault",
]

VAULT_VERSION = 1.2
TIME_AXIS_MAX_LENGTH = int(10e12)  # flashbax's declared time-axis length
METADATA_FILE = "metadata.json"
INDEX_KEY = "vault_index"
COMPRESSION_DEFAULT = {"id": "gzip", "level": 5}
#: how to get a good copy back, for the messages of unreadable vaults
REPAIR_HINT = ("re-copy the vault folder from its source, or regenerate it "
               "(python -m torchrl_coda.train.dataset_generator.collect)")


class VaultError(ValueError):
    """A vault on disk that cannot be used as it is: absent, not a vault, of another version, with a
    field missing or inconsistent, or with truncated / damaged files. The message names the vault, uid and
    field; it is a fault of the input (path or files), not of the program."""


class VaultNotFoundError(VaultError, FileNotFoundError):
    """The vault folder, or the uid inside it, is not there.

    Attributes:
        vault: the vault folder as given.
        uid: the uid asked for (``None`` when the vault folder itself is absent).
        available: the uids the vault folder holds (empty when it is absent).
    """

    def __init__(self, message: str, *, vault: str | os.PathLike, uid: str | None = None,
                 available: Sequence[str] = ()):
        super().__init__(message)
        self.vault, self.uid, self.available = os.fspath(vault), uid, list(available)


class CorruptVaultError(VaultError):
    """A vault whose files cannot be read (truncated, damaged, or an array ``metadata.json`` declares is
    missing).

    Attributes:
        vault: the vault folder.
        uid: the uid.
        field: the leaf (or ``metadata.json``) that could not be read.
    """

    def __init__(self, message: str, *, vault: str | os.PathLike, uid: str, field: str):
        super().__init__(message)
        self.vault, self.uid, self.field = os.fspath(vault), uid, field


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


def list_vault_uids(vault_dir: str | os.PathLike) -> list[str]:
    """Names of the uid sub-folders (those with a ``metadata.json``) of a vault, sorted.

    Raises:
        VaultNotFoundError: ``vault_dir`` is not a folder.
    """
    vault = Path(vault_dir)
    if not vault.is_dir():
        raise VaultNotFoundError(_vault_absent(vault), vault=vault)
    # (hidden folders are write_vault's copies in progress)
    return sorted(p.name for p in vault.iterdir() if not p.name.startswith(".") and (p / METADATA_FILE).is_file())


def _vault_absent(vault: Path) -> str:
    what = "is not a folder" if vault.exists() else "not found"
    return (f"vault {os.fspath(vault)!r} {what} (a flashbax Vault v1.x folder of datasets, e.g. "
            "../shared/datasets/mamujoco/2halfcheetah.vlt)")


def vault_uid_dir(vault_dir: str | os.PathLike, uid: str | None = None) -> Path:
    """The folder of one dataset of a vault, checked to be there (cheap: no array is opened).

    Args:
        vault_dir: the vault folder (``.../2halfcheetah.vlt``), or the uid folder itself if ``uid`` is ``None``.
        uid: the dataset, e.g. ``"Replay"``.

    Raises:
        VaultNotFoundError: the vault folder is absent (``uid`` attribute ``None``), or it holds no dataset
            ``uid`` (the message lists the ones it holds: ``no dataset 'Expert' in 2halfcheetah.vlt;
            available: Good, Medium, Poor, Replay``).
    """
    vault = Path(vault_dir)
    if uid is None:  # the dataset folder itself
        if (vault / METADATA_FILE).is_file():
            return vault
        held = list_vault_uids(vault) if vault.is_dir() else []
        if held:
            raise VaultNotFoundError(f"{vault} is a vault of datasets ({', '.join(held)}), not one: pass its uid",
                                     vault=vault, available=held)
        return vault_uid_dir(vault.parent, vault.name)  # raises, naming the dataset and the ones beside it
    if not vault.is_dir():
        raise VaultNotFoundError(_vault_absent(vault), vault=vault)
    path = vault / uid
    if (path / METADATA_FILE).is_file():
        return path
    available = list_vault_uids(vault)
    listing = ", ".join(available) if available else "none (is it a vault folder?)"
    name = vault.name or os.fspath(vault)
    if path.is_dir():
        message = (f"dataset {uid!r} of {name} is not a vault: '{METADATA_FILE}' not found (an incomplete "
                   f"copy?); available: {listing}")
    else:
        message = f"no dataset {uid!r} in {name}; available: {listing}"
    raise VaultNotFoundError(message, vault=vault, uid=uid, available=available)


_uid_dir = vault_uid_dir  # (the name this check had before it said what is there)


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
    path = uid_dir / METADATA_FILE
    try:
        meta = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise _unreadable(uid_dir, METADATA_FILE, f"not valid JSON: {err}") from err
    if not isinstance(meta, dict):
        raise _unreadable(uid_dir, METADATA_FILE, f"holds a {type(meta).__name__}, not an object")
    for key in ("version", "structure_shape", "structure_dtype"):
        if key not in meta:
            raise VaultError(f"{path}: missing field '{key}'")
    try:
        major = int(float(meta["version"]))
    except (TypeError, ValueError):
        major = None
    if major != int(VAULT_VERSION):
        raise VaultError(
            f"{path}: field 'version' is {meta['version']!r}, expected a 1.x "
            f"flashbax vault (written as {VAULT_VERSION})"
        )
    return meta


def _status(err: BaseException) -> str:
    """tensorstore's message, short: its status code and its last clause (no spec JSON), one line."""
    text = " ".join(str(err).split())
    text = text.split(" [tensorstore_spec=")[0].split(" [source locations=")[0]
    code, _, rest = text.partition(": ")
    if not (code.isupper() and rest):
        return text
    return f"{code}: {rest.rsplit(': ', 1)[-1]}"


def _unreadable(uid_dir: Path, field: str, detail: str) -> CorruptVaultError:
    uid_dir = Path(uid_dir)
    return CorruptVaultError(
        f"vault {os.fspath(uid_dir.parent)!r}, uid {uid_dir.name!r}: field {field!r} cannot be read ({detail}); "
        f"its files are truncated or damaged: {REPAIR_HINT}",
        vault=uid_dir.parent, uid=uid_dir.name, field=field,
    )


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
        VaultNotFoundError: no such vault or uid (the message lists the vault's uids).
        CorruptVaultError: a file of the vault cannot be read (truncated or damaged); the message names the
            vault, uid and field and says how to get a good copy.
        VaultError: wrong ``version``, a required field missing, or a leaf whose shape or length disagrees
            with the metadata / ``vault_index`` (the message names the field). All are ``ValueError``.
    """
    ts = _tensorstore()
    fields = fields or VaultFields()
    uid_dir = vault_uid_dir(vault_dir, uid)
    meta = _read_metadata(uid_dir)
    shapes = _flatten(meta["structure_shape"])
    for name in fields.required():
        if name not in shapes:
            raise VaultError(f"vault {uid_dir}: missing field '{name}' in {METADATA_FILE}")

    def open_leaf(key: str, name: str):
        try:
            return ts.open(_spec(uid_dir, key), open=True, read=True).result()
        except ValueError as err:  # tensorstore's errors (NOT_FOUND, OUT_OF_RANGE, DATA_LOSS, ...)
            raise _unreadable(uid_dir, name, _status(err)) from err

    def read_leaf(store, name: str, n: int | None) -> np.ndarray:
        try:
            return np.asarray((store if n is None else store[:, :n]).read().result())
        except ValueError as err:
            raise _unreadable(uid_dir, name, _status(err)) from err

    n = int(read_leaf(open_leaf(INDEX_KEY, INDEX_KEY), INDEX_KEY, None)[0])
    leaves: dict[str, np.ndarray] = {}
    batch = None
    for name, shape_str in shapes.items():
        store = open_leaf(name + ".", name)
        declared = tuple(int(s) for s in shape_str.strip("()").split(",") if s.strip())
        if store.rank < 2 or tuple(store.shape[2:]) != declared[2:] or store.shape[0] != declared[0]:
            raise VaultError(
                f"vault {uid_dir}: field '{name}' has shape {tuple(store.shape)}, metadata declares "
                f"{declared} (batch and feature dims must match)"
            )
        if store.shape[1] < n:
            raise VaultError(
                f"vault {uid_dir}: field '{name}' has {store.shape[1]} time steps, fewer than "
                f"vault_index = {n} (inconsistent lengths)"
            )
        if batch is not None and store.shape[0] != batch:
            raise VaultError(f"vault {uid_dir}: field '{name}' has batch {store.shape[0]}, others {batch}")
        batch = store.shape[0]
        leaves[name] = read_leaf(store, name, n)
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
