"""CODATransform on TorchRL replay buffers: mixing counts, layouts, modes, checkpoints, refresh, on-policy steering."""

import pytest
import torch
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler, TensorDictReplayBuffer

from tiny_models import stateless_model, window_model
from torchrl_coda import CODATransform, PolicyGuidance
from torchrl_coda.modules import BiasActor, BiasActorConfig

H = 4
B = 16


def make_buffer(kind="td", data=None, batch_size=B, sampler=None, generator=None):
    cls = TensorDictReplayBuffer if kind == "td" else ReplayBuffer
    rb = cls(storage=LazyTensorStorage(1000), batch_size=batch_size, sampler=sampler, generator=generator)
    rb.extend(window_model(H)[1] if data is None else data)
    return rb


def transform(model=None, policy=None, seed=0, **kw):
    kw.setdefault("num_trajectories", 32)
    return CODATransform(model or window_model(H)[0], policy, generator=torch.Generator().manual_seed(seed), **kw)


def n_synthetic(batch):
    return int(batch["synthetic"].reshape(batch.shape[0], -1).any(-1).sum())


@pytest.mark.parametrize("kind", ["td", "plain"])
def test_keeps_batch_size_and_keys(kind):
    plain = make_buffer(kind).sample()
    rb = make_buffer(kind)
    rb.append_transform(transform(ratio=0.5))
    batch = rb.sample()
    assert batch.shape == plain.shape == (B,)
    assert set(batch.keys(True, True)) == set(plain.keys(True, True)) | {"synthetic"}
    for key in plain.keys(True, True):
        assert batch.get(key).shape == plain.get(key).shape and batch.get(key).dtype == plain.get(key).dtype


@pytest.mark.parametrize("ratio", [0.0, 0.25, 1.0])
def test_replaces_round_ratio_rows(ratio):
    rb = make_buffer()
    rb.append_transform(transform(ratio=ratio))
    for _ in range(3):
        assert n_synthetic(rb.sample()) == round(ratio * B)


def test_real_rows_keep_their_storage_row_and_index():
    rb = make_buffer()
    rb.append_transform(transform(ratio=0.25))
    batch = rb.sample()
    real = ~batch["synthetic"].squeeze(-1)
    stored = rb.storage.get(batch["index"][real])
    torch.testing.assert_close(batch["agent", "action"][real], stored["agent", "action"])
    torch.testing.assert_close(batch["state"][real], stored["state"])
    # synthetic rows are not storage rows: TensorDictReplayBuffer writes "index" *after* the
    # transforms (torchrl 0.15), so they carry the slot of the row they replaced; filter
    # ~batch["synthetic"] before using "index" (e.g. priority updates)
    syn = ~real
    assert not torch.allclose(batch["agent", "action"][syn], rb.storage.get(batch["index"][syn])["agent", "action"])


def test_index_minus_one_where_the_batch_has_it_before_the_transform():
    # a plain ReplayBuffer whose data carry their own "index" column: the transform marks the
    # synthetic rows -1 and leaves the real ones alone
    data = window_model(H)[1].clone()
    data.set("index", torch.arange(data.shape[0]))
    rb = make_buffer("plain", data=data)
    rb.append_transform(transform(ratio=0.5))
    batch = rb.sample()
    syn = batch["synthetic"].squeeze(-1)
    assert bool((batch["index"][syn] == -1).all()) and bool((batch["index"][~syn] >= 0).all())
    torch.testing.assert_close(batch["state"][~syn], data["state"][batch["index"][~syn]])


def windowed_buffer(length):
    data = window_model(H)[1].clone()
    data.set("episode", data["episode"].squeeze(-1))
    sampler = SliceSampler(slice_len=length, traj_key="episode", strict_length=True, output_layout="batch_time")
    return make_buffer(data=data, batch_size=8 * length, sampler=sampler)


@pytest.mark.parametrize("length", [1, H - 1])
def test_windowed_batches_get_synthetic_windows(length):
    rb = windowed_buffer(length)
    t = transform(ratio=0.5)
    rb.append_transform(t)
    batch = rb.sample()
    assert batch.shape == (8, length)
    syn = batch["synthetic"]  # [8, L, 1]: whole windows are synthetic or real
    assert bool((syn == syn[:, :1]).all()) and n_synthetic(batch) == 4
    rows = batch[syn[:, 0, 0]]["agent", "action"]  # [4, L, N, A]
    # each synthetic window is the first L steps of one generated H-step trajectory
    pool = t._windows["agent", "action"][:, :length]  # [n, L, N, A]
    match = (rows[:, None] == pool[None]).flatten(2).all(-1)  # [4, n]
    assert bool(match.any(-1).all())


def test_windows_longer_than_horizon_minus_one_raise():
    rb = windowed_buffer(H)
    rb.append_transform(transform(ratio=0.5))
    with pytest.raises(ValueError, match=f"length {H} need a model horizon of at least {H + 1}"):
        rb.sample()


def test_policy_stays_in_train_mode_and_out_of_the_state_dict():
    model, _ = stateless_model()
    actor = BiasActor()
    actor.train()
    model.train()
    data = stateless_model()[1]
    rb = make_buffer(data=data)
    rb.append_transform(transform(model, actor, ratio=0.5))
    assert actor.training and model.training
    rb.sample()
    assert actor.training
    keys = list(rb.state_dict()["_transforms"].keys())
    assert keys == ["transforms.0._extra_state"], keys  # pool and counters only: no weights
    flat = str(rb.state_dict()["_transforms"])
    assert "bias" not in flat and "denoiser" not in flat


def test_pool_round_trips_through_the_buffer_state_dict():
    rb = make_buffer(generator=torch.Generator().manual_seed(0))
    t = transform(ratio=0.5, refresh_every=100)
    rb.append_transform(t)
    for _ in range(3):
        rb.sample()
    state = rb.state_dict()
    expected = [rb.sample() for _ in range(2)]
    rb2 = make_buffer(generator=torch.Generator().manual_seed(99))
    t2 = transform(ratio=0.5, refresh_every=100, seed=123)
    rb2.append_transform(t2)
    rb2.load_state_dict(state)
    assert (t2.num_samples, t2.num_refreshes) == (3, 1)
    got = [rb2.sample() for _ in range(2)]
    assert t2.num_refreshes == 1  # resumed with the saved pool, not regenerated
    for a, b in zip(expected, got):
        assert torch.equal(a["synthetic"], b["synthetic"])
        assert torch.equal(a["agent", "action"], b["agent", "action"])
        assert torch.equal(a["state"], b["state"])


@pytest.mark.parametrize("every", [1, 3])
def test_refresh_every(every):
    rb = make_buffer()
    t = transform(ratio=0.5, refresh_every=every)
    rb.append_transform(t)
    pools = []
    for k in range(1, 8):
        rb.sample()
        assert t.num_refreshes == -(-k // every)  # ceil(k / every): the first sample generates
        pools.append(t._windows)
    changed = [pools[i] is not pools[i - 1] for i in range(1, len(pools))]
    assert changed == [(i % every) == 0 for i in range(1, len(pools))]


def test_synthetic_rows_follow_the_current_policy():
    model, data = stateless_model()
    actor = BiasActor(BiasActorConfig(init=(-0.5, -0.5)))  # on a data mode
    rb = make_buffer(data=data, batch_size=256)
    rb.append_transform(transform(model, actor, ratio=0.5, refresh_every=2, num_trajectories=400,
                                  guidance_scale=0.5))

    def synthetic_loglik(batch):
        rows = batch[batch["synthetic"].squeeze(-1)]
        return PolicyGuidance(actor, 1.0).trajectory_log_prob(rows.unsqueeze(1), model.layout).mean().item()

    rb.sample()  # pool for the old policy
    with torch.no_grad():  # the learner moves the policy off the data's modes
        actor.module.bias.copy_(torch.tensor([[0.5], [-0.5]]))
    before = synthetic_loglik(rb.sample())  # same pool, old policy
    after = synthetic_loglik(rb.sample())  # refreshed for the new policy
    assert after > before + 0.05, (before, after)


def test_bad_arguments():
    model, _ = window_model(H)
    with pytest.raises(ValueError, match="ratio"):
        CODATransform(model, ratio=1.5)
    with pytest.raises(ValueError, match="refresh_every"):
        CODATransform(model, refresh_every=0)
    with pytest.raises(ValueError, match="needs a model"):
        CODATransform()
    assert "ratio=0.5" in repr(CODATransform(model))
    assert not isinstance(CODATransform(model).__dict__.get("source"), nn.Module)
