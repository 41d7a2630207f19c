"""``VaultDataset``: an OG-MARL / flashbax vault as a TorchRL offline dataset (replay buffer).

The vault is converted once (``torchrl_coda.data.vault.load_vault``) into a memory-mapped TensorDict
cache under ``root`` (default ``~/.cache/torchrl/vault``, or ``$TORCHRL_CODA_VAULT_CACHE``); a completion
marker (``.complete.json``, with the source's ``vault_index`` and manifest size/mtime) is written last, and
a cache without it, or whose marker does not match the source, is rebuilt.

Sampling:
    * transitions (default): ``sample()`` returns ``[batch_size]`` rows (layout of ``vault.py``);
    * windows: with ``slice_len=H`` a ``SliceSampler(slice_len=H, trajectories=<"episode" ids>,
      strict_length=True, output_layout="batch_time")`` draws ``batch_size`` windows of ``H`` consecutive
      steps of one episode each (never crossing an episode end; episodes shorter than ``H`` are
      skipped); ``sample()`` returns ``[batch_size, H]`` with dim names ``[None, "time"]``.

Registered with TorchRL as ``load_dataset("vault:<vault_dir>", uid="Replay", batch_size=...)``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from tensordict import TensorDict
from torchrl.data import SliceSampler
from torchrl.data.datasets import register_dataset
from torchrl.data.datasets.common import BaseDatasetExperienceReplay
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import TensorStorage
from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter, Writer

from torchrl_coda.checkpoint import atomic_write_json
from torchrl_coda.data.vault import EPISODE, load_vault
from torchrl_coda.data.vault_format import METADATA_FILE, VaultFields, vault_uid_dir

try:
    import fcntl
except ImportError:  # (not POSIX: installs are not locked)
    fcntl = None

__all__ = ["DEFAULT_VAULT", "VaultDataset", "VaultDatasetConfig", "default_vault_cache", "open_vault"]

MARKER = ".complete.json"
#: the shared 2HalfCheetah vaults beside a checkout (``../shared/datasets/mamujoco/2halfcheetah.vlt``)
DEFAULT_VAULT = str(Path(__file__).resolve().parents[2].parent / "shared" / "datasets" / "mamujoco" / "2halfcheetah.vlt")


def default_vault_cache() -> Path:
    """The cache root: ``$TORCHRL_CODA_VAULT_CACHE`` or ``~/.cache/torchrl/vault``."""
    env = os.environ.get("TORCHRL_CODA_VAULT_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "torchrl" / "vault"


@dataclass
class VaultDatasetConfig:
    """Sampling settings of a ``VaultDataset``.

    Args:
        batch_size: transitions per sample, or windows per sample when ``slice_len`` is set.
        slice_len: window length ``H`` (``None``: single transitions).
        root: cache root (``None``: ``default_vault_cache()``).
    """

    batch_size: int = 256
    slice_len: int | None = None
    root: str | None = None


class VaultDataset(BaseDatasetExperienceReplay):
    """A flashbax Vault (v1.x) as a TorchRL ``TensorDictReplayBuffer`` over a memory-mapped cache.

    Args:
        vault_dir: the vault folder, e.g. ``"../shared/datasets/mamujoco/2halfcheetah.vlt"``.
        uid: the vault uid, e.g. ``"Replay"`` (``None``: ``vault_dir`` is the uid folder itself).
        batch_size: transitions per ``sample()``; windows per ``sample()`` if ``slice_len`` is given.
        slice_len: window length ``H``; samples are then ``[batch_size, H]``, within one episode.
        root: cache root (default ``default_vault_cache()``).
        fields: vault leaf names (default OG-MARL's).
        env: optional TorchRL env; the data must match its specs (checked on conversion).
        sampler: overrides the sampler chosen from ``slice_len``.
        writer: defaults to ``ImmutableDatasetWriter``.
        transform: a TorchRL transform applied to samples.
        rebuild: ``True`` forces a fresh conversion of the cache.
        **kwargs: forwarded to ``TensorDictReplayBuffer`` (``prefetch``, ``pin_memory``, ...).

    Raises:
        VaultError: when the cache is (re)built from a vault that is absent, has no dataset ``uid`` (the
            message lists the ones it has) or has files that cannot be read (the message names the vault,
            uid and field); see :mod:`torchrl_coda.data.vault_format`.

    Examples:
        >>> data = VaultDataset("../shared/datasets/mamujoco/2halfcheetah.vlt", "Replay", batch_size=256)
        >>> data.sample()["agent", "observation"].shape
        torch.Size([256, 2, 12])
        >>> windows = VaultDataset(".../2halfcheetah.vlt", "Good", batch_size=8, slice_len=20)
        >>> windows.sample().shape
        torch.Size([8, 20])
    """

    def __init__(
        self,
        vault_dir: str | os.PathLike,
        uid: str | None = None,
        *,
        batch_size: int = 256,
        slice_len: int | None = None,
        root: str | os.PathLike | None = None,
        fields: VaultFields | None = None,
        env=None,
        sampler: Sampler | None = None,
        writer: Writer | None = None,
        collate_fn: Callable | None = None,
        transform=None,
        rebuild: bool = False,
        **kwargs,
    ):
        self.vault_dir = Path(vault_dir)
        self.uid = uid
        self.uid_dir = self.vault_dir if uid is None else self.vault_dir / uid
        self.fields = fields
        self.slice_len = slice_len
        self.root = root if root is not None else default_vault_cache()
        if rebuild or not self._is_downloaded():
            data = self._build_cache(env)
        else:
            with _install_lock(self.data_path):  # (no install swaps the copy while it is opened)
                data = _load_cache(self.data_path)
        if sampler is None and slice_len is not None:
            # the "episode" ids [T] as a static ``trajectories`` tensor: the same windows as
            # traj_key="episode", without re-reading the column at every sample
            sampler = SliceSampler(
                slice_len=slice_len,
                trajectories=data.get(EPISODE).clone(),
                cache_values=True,
                strict_length=True,
                truncated_key=None,  # keep the data's own truncation flags
                output_layout="batch_time",
            )
        rb_batch = batch_size * slice_len if slice_len is not None else batch_size
        super().__init__(
            storage=TensorStorage(data),
            sampler=sampler,
            writer=writer if writer is not None else ImmutableDatasetWriter(),
            collate_fn=collate_fn,
            batch_size=rb_batch,
            transform=transform,
            **kwargs,
        )

    @classmethod
    def from_config(cls, vault_dir: str | os.PathLike, uid: str | None, config: VaultDatasetConfig,
                    **kwargs) -> VaultDataset:
        """Builds the dataset from a ``VaultDatasetConfig`` (extra ``kwargs`` as in ``__init__``)."""
        return cls(vault_dir, uid, batch_size=config.batch_size, slice_len=config.slice_len,
                   root=config.root, **kwargs)

    # --- BaseDatasetExperienceReplay contract --------------------------------------------------------
    @property
    def data_path_root(self) -> Path:
        digest = hashlib.sha1(str(self.uid_dir.resolve()).encode()).hexdigest()[:10]
        return Path(self.root) / f"{self.uid_dir.parent.name}-{digest}"

    @property
    def data_path(self) -> Path:
        return self.data_path_root / self.uid_dir.name

    def _source_signature(self) -> dict:
        manifest = self.uid_dir / "manifest.ocdbt"
        meta = self.uid_dir / METADATA_FILE
        sig = {"source": str(self.uid_dir.resolve())}
        for p in (manifest, meta):
            if p.exists():
                st = p.stat()
                sig[p.name] = [st.st_size, st.st_mtime_ns]
        return sig

    def _is_downloaded(self) -> bool:
        marker = self.data_path / MARKER
        if not marker.is_file():
            return False
        try:
            return json.loads(marker.read_text()).get("signature") == self._source_signature()
        except (OSError, ValueError):
            return False

    def _build_cache(self, env) -> TensorDict:
        # Built in a private folder and moved into place only when complete, so that runs started
        # side by side on a fresh machine (e.g. the sweep's two jobs) never see or delete a
        # half-written cache. The install and the opening of the installed copy are one step under a
        # file lock: a copy that another process installed while this one was converting is kept and
        # loaded (this one's is dropped); only the copy that was there when this conversion started
        # (a stale one, or ``rebuild=True``'s) is replaced. Once opened, a copy's memory maps stay
        # valid even if a later rebuild replaces and deletes its files (POSIX).
        before = _folder_identity(self.data_path)
        vault_uid_dir(self.vault_dir, self.uid)  # an absent dataset: the error lists the vault's datasets
        td = load_vault(self.uid_dir, None, fields=self.fields, env=env)
        self.data_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.data_path.with_name(f".{self.data_path.name}.tmp-{os.getpid()}")
        if tmp.exists():
            shutil.rmtree(tmp)
        td.memmap_(tmp)
        marker = {"signature": self._source_signature(), "transitions": td.shape[0],
                  "episodes": int(td.get(EPISODE).max()) + 1 if td.shape[0] else 0}
        atomic_write_json(tmp / MARKER, marker, indent=None)
        old = None
        with _install_lock(self.data_path):
            now = _folder_identity(self.data_path)
            if now is not None and now != before:  # another process installed a fresh copy meanwhile
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                if now is not None:  # the copy this conversion replaces
                    old = self.data_path.with_name(f".{self.data_path.name}.old-{os.getpid()}")
                    os.replace(self.data_path, old)
                os.replace(tmp, self.data_path)
            data = _load_cache(self.data_path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return data

    # --- conveniences ------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        """Number of episodes (``"episode"`` ids are contiguous from 0)."""
        return int(self._storage._storage.get(EPISODE).max()) + 1

    def __len__(self) -> int:
        return len(self._storage)


def open_vault(vault: str | os.PathLike, uid: str, batch_size: int = 1, slice_len: int | None = None) -> "VaultDataset":
    """``VaultDataset(vault, uid, ...)``, after checking that the vault and its dataset ``uid`` are there.

    Raises:
        VaultNotFoundError: (a ``FileNotFoundError`` and a ``ValueError``) the vault folder is absent, or it
            has no dataset ``uid``; the message lists the ones it has (``no dataset 'Expert' in
            2halfcheetah.vlt; available: Good, Medium, Poor, Replay``).
        CorruptVaultError: the dataset's files cannot be read (the message names vault, uid and field).
    """
    vault_uid_dir(vault, uid)
    return VaultDataset(vault, uid, batch_size=batch_size, slice_len=slice_len)


def _folder_identity(path: Path) -> tuple | None:
    """``(device, inode)`` of a folder, ``None`` when absent: each installed copy is a new folder."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return (st.st_dev, st.st_ino)


@contextlib.contextmanager
def _install_lock(path: Path):
    """An exclusive ``flock`` on ``.<name>.lock`` beside ``path`` (POSIX; elsewhere no lock)."""
    if fcntl is None:
        yield
        return
    with open(path.with_name(f".{path.name}.lock"), "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _load_cache(path: Path) -> TensorDict:
    """The installed cache, memory-mapped (every file opened now)."""
    return _episode_ids_1d(TensorDict.load_memmap(path))


def _episode_ids_1d(td: TensorDict) -> TensorDict:
    """Caches written before ``"episode"`` became 1-D hold it as ``[T, 1]``: read it as ``[T]``."""
    ep = td.get(EPISODE, None)
    if ep is not None and ep.ndim == 2:
        td.set(EPISODE, ep.reshape(-1))
    return td


def _vault_factory(dataset_id: str, **kwargs) -> VaultDataset:
    return VaultDataset(dataset_id, **kwargs)


try:
    register_dataset("vault", _vault_factory)
except KeyError:  # already registered (module reloaded)
    pass
