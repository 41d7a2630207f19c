"""Vault v1.2 reader/writer: round trip, shared vaults vs their data cards, error messages."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

ts = pytest.importorskip("tensorstore")

from torchrl_coda.data.vault import (  # noqa: E402
    EPISODE,
    NEXT_MISSING,
    CorruptVaultError,
    VaultNotFoundError,
    check_vault_specs,
    episode_returns,
    load_vault,
    read_vault,
    transitions_to_leaves,
    vault_to_transitions,
    write_vault,
)

torch.set_num_threads(1)
SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "datasets" / "mamujoco" / "2halfcheetah.vlt"


def _leaves(t=23, n=3, o=5, a=2, s=7, seed=0):
    rng = np.random.default_rng(seed)
    term = np.zeros((1, t, n), bool)
    trunc = np.zeros((1, t, n), bool)
    term[0, 4] = True  # episode 0: rows 0..4 (terminal)
    trunc[0, 12] = True  # episode 1: rows 5..12 (time limit)
    # episode 2: rows 13..22, unfinished at the end of the vault
    return {
        "observations": rng.normal(size=(1, t, n, o)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(1, t, n, a)).astype(np.float32),
        "rewards": np.repeat(rng.normal(size=(1, t, 1)), n, -1).astype(np.float32),
        "terminals": term,
        "truncations": trunc,
        "infos.state": rng.normal(size=(1, t, s)).astype(np.float32),
    }


def test_write_read_identical(tmp_path):
    leaves = _leaves()
    write_vault(tmp_path / "toy.vlt", "X", leaves)
    back = read_vault(tmp_path / "toy.vlt", "X")
    assert set(back) == set(leaves)
    for name, arr in leaves.items():
        assert back[name].dtype == arr.dtype, name
        np.testing.assert_array_equal(back[name], arr, err_msg=name)
    meta = json.loads((tmp_path / "toy.vlt" / "X" / "metadata.json").read_text())
    assert meta["version"] == 1.2
    assert meta["structure_shape"]["infos"]["state"] == "(1, 23, 7)"
    assert meta["structure_dtype"]["terminals"] == "bool"
    # flashbax layout: zarr v2, gzip, declared time axis 1e13, int32 vault_index
    base = "file://" + str((tmp_path / "toy.vlt" / "X").resolve())
    obs = ts.open({"driver": "zarr", "kvstore": {"driver": "ocdbt", "base": base, "path": "observations."}}).result()
    assert obs.shape[1] == int(10e12)
    assert obs.spec().to_json()["metadata"]["compressor"]["id"] == "gzip"
    idx = ts.open({"driver": "zarr", "kvstore": {"driver": "ocdbt", "base": base, "path": "vault_index"}}).result()
    assert idx.dtype == ts.int32 and int(idx.read().result()[0]) == 23
    with pytest.raises(FileExistsError):
        write_vault(tmp_path / "toy.vlt", "X", leaves)


def test_transition_layout_and_episode_ends():
    leaves = _leaves()
    td = vault_to_transitions(leaves)
    assert td.batch_size == (23,)
    assert td["agent", "observation"].shape == (23, 3, 5)
    assert td["next", "agent", "reward"].shape == (23, 3, 1)
    assert td["next", "done"].shape == (23, 1)
    assert td[EPISODE].shape == (23,) and td[EPISODE].dtype == torch.int64  # TorchRL's 1-D trajectory ids
    assert td[EPISODE].tolist() == [0] * 5 + [1] * 8 + [2] * 10
    assert td[NEXT_MISSING].squeeze(-1).nonzero().squeeze(-1).tolist() == [4, 12, 22]
    assert td["next", "terminated"].squeeze(-1).nonzero().squeeze(-1).tolist() == [4]
    assert td["next", "truncated"].squeeze(-1).nonzero().squeeze(-1).tolist() == [12]
    assert torch.equal(td["next", "done"], td["next", "terminated"] | td["next", "truncated"])
    obs = torch.as_tensor(leaves["observations"][0])
    state = torch.as_tensor(leaves["infos.state"][0])
    inside = ~td[NEXT_MISSING].squeeze(-1)
    assert torch.equal(td["next", "agent", "observation"][inside], obs[1:][inside[:-1]])
    assert torch.equal(td["next", "state"][inside], state[1:][inside[:-1]])
    # episode-final rows: next = copy of the row itself
    assert torch.equal(td["next", "agent", "observation"][~inside], obs[~inside])
    # returns per episode
    rew = leaves["rewards"][0, :, 0].astype(np.float64)
    np.testing.assert_allclose(episode_returns(td).numpy(), [rew[:5].sum(), rew[5:13].sum(), rew[13:].sum()])


def test_slice_sampler_on_episode_ids(tmp_path):
    """``SliceSampler(traj_key="episode")`` on ``load_vault``'s output: windows inside one episode."""
    from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

    write_vault(tmp_path, "X", _leaves())  # episodes: rows 0..4 (terminal), 5..12 (truncated), 13..22
    td = load_vault(tmp_path, "X")
    h = 4
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(td.shape[0]),
        sampler=SliceSampler(traj_key="episode", slice_len=h, strict_length=True, output_layout="batch_time"),
        batch_size=16 * h,
    )
    rb.extend(td)
    torch.manual_seed(0)
    starts, last_rows = set(), set()
    for _ in range(30):
        w = rb.sample()
        assert w.shape == (16, h)
        ep, idx = w[EPISODE], w["index"].reshape(w.shape)  # torchrl 0.15 writes "index" [B, H, 1]
        assert bool((ep == ep[:, :1]).all())  # one episode per window
        assert bool((idx[:, 1:] - idx[:, :-1] == 1).all())  # consecutive rows
        assert torch.equal(ep, td[EPISODE][idx])
        # an episode end (done, or the vault's unfinished last row) is only ever a window's last step
        assert not bool(td[NEXT_MISSING].squeeze(-1)[idx[:, :-1]].any())
        starts.update(idx[:, 0].tolist())
        last_rows.update(idx[:, -1].tolist())
    assert starts == set(range(0, 2)) | set(range(5, 10)) | set(range(13, 20))  # every window start
    assert {4, 12, 22} <= last_rows


def test_env_rollout_round_trip(tmp_path):
    pytest.importorskip("gymnasium_robotics")
    from torchrl_coda.envs.mamujoco import make_mamujoco_env

    env = make_mamujoco_env("HalfCheetah", "2x3", seed=0, max_steps=6)
    torch.manual_seed(0)
    roll = env.rollout(18, break_when_any_done=False)  # three complete episodes
    write_vault(tmp_path, "R", transitions_to_leaves(roll))
    td = load_vault(tmp_path, "R", env=env)
    for key in [("agent", "observation"), ("agent", "action"), "state", ("next", "agent", "reward"),
                ("next", "terminated"), ("next", "truncated"), ("next", "done")]:
        assert torch.equal(td[key], roll[key]), key
    keep = ~td[NEXT_MISSING].squeeze(-1)
    assert keep.sum() == 15
    assert torch.equal(td["next", "agent", "observation"][keep], roll["next", "agent", "observation"][keep])
    assert torch.equal(td["next", "state"][keep], roll["next", "state"][keep])
    # specs check: a 4Ant env does not match 2HalfCheetah data, and the error names the field
    ant = make_mamujoco_env("Ant", "4x2", max_steps=6)
    with pytest.raises(ValueError, match="observation"):
        check_vault_specs(td, ant)


def test_errors_name_the_field(tmp_path):
    leaves = _leaves()
    bad = dict(leaves)
    del bad["truncations"]
    with pytest.raises(ValueError, match="truncations"):
        write_vault(tmp_path, "A", bad)
    bad = dict(leaves, actions=leaves["actions"][:, :-3])
    with pytest.raises(ValueError, match="'actions'.*inconsistent lengths"):
        write_vault(tmp_path, "A", bad)
    with pytest.raises(ValueError, match="'rewards'.*inconsistent lengths"):
        vault_to_transitions(dict(leaves, rewards=leaves["rewards"][:, :-1]))

    uid = write_vault(tmp_path, "B", leaves)
    meta_path = uid / "metadata.json"
    meta = json.loads(meta_path.read_text())

    meta_path.write_text(json.dumps(dict(meta, version=2.0)))
    with pytest.raises(ValueError, match="'version'"):
        read_vault(tmp_path, "B")

    shapes = {k: v for k, v in meta["structure_shape"].items() if k != "observations"}
    meta_path.write_text(json.dumps(dict(meta, structure_shape=shapes)))
    with pytest.raises(ValueError, match="missing field 'observations'"):
        read_vault(tmp_path, "B")
    meta_path.write_text(json.dumps(meta))

    # a leaf stored shorter than vault_index
    base = "file://" + str(uid.resolve())
    ts.open({"driver": "zarr", "kvstore": {"driver": "ocdbt", "base": base, "path": "rewards."}},
            create=True, delete_existing=True, shape=(1, 10, 3), dtype="float32").result()
    with pytest.raises(ValueError, match="'rewards'.*inconsistent lengths"):
        read_vault(tmp_path, "B")

    with pytest.raises(ValueError, match=rf"no dataset 'does-not-exist' in {tmp_path.name}; available: B$"):
        read_vault(tmp_path, "does-not-exist")
    (tmp_path / "C").mkdir()  # a uid folder without its metadata (an incomplete copy)
    with pytest.raises(VaultNotFoundError, match="dataset 'C' .*'metadata.json' not found.*available: B$"):
        read_vault(tmp_path, "C")
    with pytest.raises(FileNotFoundError, match="vault '.*absent.vlt' not found"):
        read_vault(tmp_path / "absent.vlt", "B")


def test_truncated_file_names_vault_uid_and_field(tmp_path):
    """A vault copied only in part: the read error says which vault, uid and field, and what to do."""
    uid_dir = write_vault(tmp_path / "toy.vlt", "X", _leaves())
    chunk = max((uid_dir / "d").iterdir(), key=lambda p: p.stat().st_size)  # a tensorstore data file
    with open(chunk, "r+b") as handle:
        handle.truncate(chunk.stat().st_size // 2)
    with pytest.raises(CorruptVaultError) as info:
        read_vault(tmp_path / "toy.vlt", "X")
    err = info.value
    assert (Path(err.vault), err.uid) == (tmp_path / "toy.vlt", "X") and err.field in _leaves()
    message = str(err)
    assert f"vault '{tmp_path / 'toy.vlt'}', uid 'X': field '{err.field}' cannot be read" in message
    assert "re-copy the vault folder" in message and "regenerate" in message
    assert "\n" not in message and "tensorstore_spec" not in message
    with pytest.raises(CorruptVaultError, match="uid 'X'"):
        load_vault(tmp_path / "toy.vlt", "X")


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/datasets not available")
@pytest.mark.parametrize("uid", ["Poor", "Medium", "Good", "Replay"])
def test_shared_vaults_match_cards(uid):
    card = json.loads((SHARED / f"{uid}.json").read_text())
    td = load_vault(SHARED, uid)
    assert td.batch_size == (card["transitions"],)
    returns = episode_returns(td)
    assert returns.numel() == card["episodes"]
    np.testing.assert_allclose(returns.numpy(), card["episode_returns"], rtol=1e-6, atol=1e-3)
    # the observation is a fixed subset of the state (shared README), here and in "next"
    idx0 = [4, 13, 3, 12, 2, 11, 5, 0, 1, 8, 9, 10]
    assert torch.equal(td["agent", "observation"][:, 0], td["state"][:, idx0])
    assert torch.equal(td["next", "agent", "observation"][:, 0], td["next", "state"][:, idx0])
    assert not td["next", "terminated"].any()
    assert int(td["next", "truncated"].sum()) == card["episodes"]
