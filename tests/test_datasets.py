"""VaultDataset: transitions, H-step windows within episodes, memmap cache with completion marker."""

import json

import numpy as np
import pytest
import torch

pytest.importorskip("tensorstore")

from torchrl.data.datasets import BaseDatasetExperienceReplay, load_dataset  # noqa: E402

from helpers import timeout  # noqa: E402
from torchrl_coda.data.datasets import MARKER, VaultDataset, VaultDatasetConfig  # noqa: E402
from torchrl_coda.data.vault import write_vault  # noqa: E402

torch.set_num_threads(1)
LENGTHS = [3, 7, 12, 5, 9]  # episode lengths; the first is shorter than the window


def _toy_vault(path, lengths=LENGTHS, n=2, seed=0):
    t = sum(lengths)
    rng = np.random.default_rng(seed)
    ends = np.cumsum(lengths) - 1
    trunc = np.zeros((1, t, n), bool)
    trunc[0, ends] = True
    step = np.concatenate([np.arange(k) for k in lengths]).astype(np.float32)
    obs = np.repeat(np.arange(t, dtype=np.float32)[:, None, None], n, 1).repeat(4, 2)[None]  # obs = row id
    leaves = {
        "observations": obs,
        "actions": rng.uniform(-1, 1, (1, t, n, 2)).astype(np.float32),
        "rewards": np.repeat(step[None, :, None], n, -1),
        "terminals": np.zeros((1, t, n), bool),
        "truncations": trunc,
        "infos.state": np.repeat(step[:, None], 3, 1)[None],
    }
    write_vault(path, "toy", leaves, overwrite=True)
    return leaves


def test_transitions(tmp_path):
    _toy_vault(tmp_path / "v.vlt")
    data = VaultDataset(tmp_path / "v.vlt", "toy", batch_size=16, root=tmp_path / "cache")
    assert isinstance(data, BaseDatasetExperienceReplay)
    assert len(data) == sum(LENGTHS) and data.num_episodes == len(LENGTHS)
    s = data.sample()
    assert s.batch_size == (16,)
    assert s["agent", "observation"].shape == (16, 2, 4)
    assert s["next", "agent", "reward"].shape == (16, 2, 1)
    # observation encodes the row id: next observation is row + 1 unless the row ends its episode
    row = s["agent", "observation"][:, 0, 0]
    nxt = s["next", "agent", "observation"][:, 0, 0]
    end = s["next", "done"].squeeze(-1)
    assert torch.equal(nxt, torch.where(end, row, row + 1))
    # TorchRL's dataset registry
    reg = load_dataset(f"vault:{tmp_path / 'v.vlt'}", uid="toy", batch_size=4, root=tmp_path / "cache")
    assert reg.sample().batch_size == (4,)


def test_windows_never_cross_episode_ends(tmp_path):
    _toy_vault(tmp_path / "v.vlt")
    h = 4
    cfg = VaultDatasetConfig(batch_size=64, slice_len=h, root=str(tmp_path / "cache"))
    data = VaultDataset.from_config(tmp_path / "v.vlt", "toy", cfg)
    torch.manual_seed(0)
    seen_ends = 0
    for _ in range(20):
        w = data.sample()
        assert w.batch_size == (64, h) and w.names == [None, "time"]
        ep = w["episode"].squeeze(-1)
        assert (ep == ep[:, :1]).all()  # one episode per window
        assert (ep != 0).all()  # the 3-step episode is shorter than H: never sampled
        row = w["agent", "observation"][..., 0, 0]
        assert (row[:, 1:] - row[:, :-1] == 1).all()  # consecutive steps
        done = w["next", "done"].squeeze(-1)
        assert not done[:, :-1].any()  # an episode end can only be the window's last step
        seen_ends += int(done[:, -1].sum())
        # reward = step index within the episode: consecutive too
        r = w["next", "agent", "reward"][..., 0, 0]
        assert (r[:, 1:] - r[:, :-1] == 1).all()
    assert seen_ends > 0  # windows that end exactly at an episode end are sampled


def test_cache_rebuilt_if_incomplete_or_stale(tmp_path):
    leaves = _toy_vault(tmp_path / "v.vlt")
    cache = tmp_path / "cache"
    data = VaultDataset(tmp_path / "v.vlt", "toy", batch_size=4, root=cache)
    marker = data.data_path / MARKER
    assert json.loads(marker.read_text())["transitions"] == sum(LENGTHS)

    # simulate a crash mid-conversion: marker missing and data garbage
    marker.unlink()
    storage = data._storage._storage
    storage["agent", "observation"].fill_(-7.0)  # writes through to the memmap files
    del data, storage
    again = VaultDataset(tmp_path / "v.vlt", "toy", batch_size=4, root=cache)
    assert marker.is_file()
    obs = again._storage._storage["agent", "observation"]
    assert torch.equal(obs, torch.as_tensor(leaves["observations"][0]))

    # a complete cache is reused as is (no conversion): corrupt data survives a reopen
    again._storage._storage["agent", "observation"][0].fill_(-1.0)
    reused = VaultDataset(tmp_path / "v.vlt", "toy", batch_size=4, root=cache)
    assert (reused._storage._storage["agent", "observation"][0] == -1.0).all()

    # the source vault changed: stale cache rebuilt
    _toy_vault(tmp_path / "v.vlt", lengths=[6, 6])
    fresh = VaultDataset(tmp_path / "v.vlt", "toy", batch_size=4, root=cache)
    assert len(fresh) == 12 and fresh.num_episodes == 2


def test_cache_with_two_dim_episode_ids_still_loads(tmp_path):
    """A cache written when ``"episode"`` was ``[T, 1]`` is read with 1-D ids (no rebuild needed)."""
    import shutil

    from tensordict import TensorDict

    _toy_vault(tmp_path / "v.vlt")
    cache = tmp_path / "cache"
    data = VaultDataset(tmp_path / "v.vlt", "toy", batch_size=4, root=cache)
    path, marker = data.data_path, (data.data_path / MARKER).read_text()
    old = TensorDict.load_memmap(path).clone()
    old.set("episode", old["episode"][:, None].clone())
    del data
    shutil.rmtree(path)
    old.memmap_(path)
    (path / MARKER).write_text(marker)
    assert TensorDict.load_memmap(path)["episode"].shape == (sum(LENGTHS), 1)
    again = VaultDataset(tmp_path / "v.vlt", "toy", batch_size=8, slice_len=4, root=cache)
    assert again._storage._storage["episode"].shape == (sum(LENGTHS),)
    torch.manual_seed(0)
    w = again.sample()
    assert w["episode"].shape == (8, 4) and bool((w["episode"] == w["episode"][:, :1]).all())


def test_a_copy_installed_during_a_conversion_is_kept_and_a_stale_one_replaced(tmp_path, monkeypatch):
    """The race behind a concurrent build's "No such file" (deterministic here): while one process
    converts, another installs a fresh copy; the first keeps that copy instead of deleting it under
    the other's feet. The copy that was there when a conversion started is replaced."""
    import shutil

    import torchrl_coda.data.datasets as datasets
    from tensordict import TensorDict

    _toy_vault(tmp_path / "v.vlt")
    cache = tmp_path / "cache"
    first = VaultDataset(tmp_path / "v.vlt", "toy", batch_size=4, root=cache)
    path = first.data_path
    stale = path.stat().st_ino
    again = VaultDataset(tmp_path / "v.vlt", "toy", batch_size=4, root=cache, rebuild=True)
    assert path.stat().st_ino != stale and len(again) == sum(LENGTHS)  # rebuild replaced it
    # the replaced copy's files are gone, but the dataset that opened them still reads them
    old = first._storage._storage
    assert torch.equal(old["agent", "observation"], again._storage._storage["agent", "observation"])
    assert first.sample()["agent", "observation"].shape[0] == 4

    installed = []
    real = datasets.load_vault

    def converting_while_another_installs(*args, **kwargs):
        td = real(*args, **kwargs)
        other = path.with_name(".other")  # another process's complete copy, installed now
        TensorDict.load_memmap(path).clone().memmap_(other)
        shutil.copy(path / MARKER, other / MARKER)
        shutil.rmtree(path)
        other.rename(path)
        installed.append(path.stat().st_ino)
        return td

    monkeypatch.setattr(datasets, "load_vault", converting_while_another_installs)
    third = VaultDataset(tmp_path / "v.vlt", "toy", batch_size=4, root=cache, rebuild=True)
    assert installed and path.stat().st_ino == installed[0]  # the other's copy stays installed
    assert len(third) == sum(LENGTHS) and (path / MARKER).is_file()
    assert not [p for p in cache.rglob(".*tmp-*")] and not [p for p in cache.rglob(".*old-*")]


def _build_in_child(vault, cache, barrier, out):
    torch.set_num_threads(1)
    barrier.wait()  # both children convert at the same moment
    try:
        data = VaultDataset(vault, "toy", batch_size=4, root=cache, rebuild=True)
        out.put(("ok", len(data)))
    except Exception as err:  # noqa: BLE001 - reported to the parent
        out.put(("error", repr(err)))


def test_concurrent_builds_of_one_cache(tmp_path):
    """Two runs started side by side on a fresh machine both convert the vault: neither may delete the
    other's half-written copy (the sweep's second job used to die in ``rmtree``)."""
    import multiprocessing as mp

    _toy_vault(tmp_path / "v.vlt")
    ctx = mp.get_context("spawn")
    barrier, out = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_build_in_child, args=(tmp_path / "v.vlt", tmp_path / "cache", barrier, out))
             for _ in range(2)]
    for p in procs:
        p.start()
    results = [out.get(timeout=timeout(120)) for _ in procs]
    for p in procs:
        p.join(timeout=timeout(60))
    assert results == [("ok", sum(LENGTHS))] * 2
    data = VaultDataset(tmp_path / "v.vlt", "toy", batch_size=4, root=tmp_path / "cache")
    assert len(data) == sum(LENGTHS)
    assert not [p for p in (tmp_path / "cache").rglob(".*tmp-*")]  # no leftovers


def test_an_absent_dataset_lists_the_available_ones(tmp_path, monkeypatch):
    from torchrl_coda.data.datasets import open_vault
    from torchrl_coda.data.vault import VaultNotFoundError

    monkeypatch.setenv("TORCHRL_CODA_VAULT_CACHE", str(tmp_path / "cache"))
    _toy_vault(tmp_path / "v.vlt")
    with pytest.raises(VaultNotFoundError, match=r"^no dataset 'Expert' in v.vlt; available: toy$") as info:
        open_vault(tmp_path / "v.vlt", "Expert")
    assert (info.value.uid, info.value.available) == ("Expert", ["toy"])
    with pytest.raises(FileNotFoundError, match="vault '.*absent.vlt' not found"):
        open_vault(tmp_path / "absent.vlt", "toy")
    with pytest.raises(VaultNotFoundError, match="no dataset 'Expert'"):  # the dataset class too
        VaultDataset(tmp_path / "v.vlt", "Expert", root=tmp_path / "cache")
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").rglob(".complete.json"))
