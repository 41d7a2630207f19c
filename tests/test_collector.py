"""CODACollector: iteration, layout, live-policy weights, seeding, checkpoints, replay-buffer modes."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import BaseCollector
from torchrl.data import LazyTensorStorage, OfflineToOnlineReplayBuffer, ReplayBuffer, SliceSampler, TensorDictReplayBuffer

from tiny_models import stateless_model, window_model
from torchrl_coda import CODACollector, PolicyGuidance, SyntheticSource
from torchrl_coda.modules import BiasActor, BiasActorConfig

H = 4


def collector(**kw):
    model, _ = window_model(H)
    kw.setdefault("frames_per_batch", 10)
    kw.setdefault("seed", 0)
    return CODACollector(model, **kw)


def mean_loglik(batch, actor, layout):
    """Mean Gaussian-surrogate log-likelihood of a batch's actions under ``actor`` (per trajectory)."""
    return PolicyGuidance(actor, 1.0).trajectory_log_prob(batch, layout).mean().item()


@pytest.mark.parametrize("fpb,total", [(10, 35), (10, 30), (7, 50), (1, 3)])
def test_iteration_count_and_len(fpb, total):
    c = collector(frames_per_batch=fpb, total_frames=total)
    assert isinstance(c, BaseCollector)
    batches = list(c)
    assert len(batches) == math.ceil(total / fpb) == len(c)
    n = math.ceil(fpb / H)
    assert c.windows_per_batch == n and c.frames_per_batch == n * H >= fpb
    assert all(b.shape == (n, H) for b in batches)
    assert "frames_per_batch=" in repr(c) and f"horizon={H}" in repr(c)


def test_endless_collector_has_no_len_and_stops_on_shutdown():
    c = collector(total_frames=-1)
    with pytest.raises(RuntimeError, match="Non-terminating"):
        len(c)
    count = 0
    for _ in c:
        count += 1
        if count == 3:
            c.shutdown()
    assert count == 3


def test_batch_layout_keys_and_synthetic_flag():
    model, data = window_model(H)
    b = next(iter(collector(total_frames=10)))
    assert b.names == [None, "time"]
    for key in [("agent", "observation"), ("agent", "action"), ("next", "agent", "observation"),
                ("next", "agent", "reward"), ("next", "done"), ("next", "terminated"),
                ("next", "truncated"), "state", ("next", "state"), "mask", "synthetic",
                ("collector", "traj_ids")]:
        assert key in b.keys(True), key
    assert b["agent", "observation"].shape == (3, H, 2, 3)
    assert b["agent", "action"].shape == (3, H, 2, 2)
    assert bool(b["synthetic"].all())
    assert b["mask"][:, :-1].all() and not b["mask"][:, -1].any()
    # next observation at t is the observation at t + 1 (one window is one trajectory)
    torch.testing.assert_close(b["next", "agent", "observation"][:, :-1], b["agent", "observation"][:, 1:])
    # one id per window, fresh ids on the next batch
    ids = b["collector", "traj_ids"]
    assert (ids == ids[:, :1]).all() and ids[:, 0].tolist() == [0, 1, 2]


def test_same_seed_same_batches():
    a = list(collector(total_frames=20))
    c = collector(total_frames=20)
    c.set_seed(0)
    b = list(c)
    c.set_seed(1)
    c._frames = 0
    d = list(c)
    for x, y in zip(a, b):
        assert torch.equal(x["agent", "action"], y["agent", "action"])
        assert torch.equal(x["state"], y["state"])
    assert not torch.equal(a[0]["agent", "action"], d[0]["agent", "action"])


def test_state_dict_round_trip_resumes_identically():
    c1 = collector(total_frames=50)
    it = iter(c1)
    next(it), next(it)
    state = c1.state_dict()
    third = next(it)
    c2 = collector(total_frames=50, seed=123)
    c2.load_state_dict(state)
    assert c2._frames == 20 and c2.state_dict()["traj_count"] == 6
    rest = list(c2)
    assert len(rest) == len(c1) - 2
    assert torch.equal(rest[0]["agent", "action"], third["agent", "action"])
    assert torch.equal(rest[0]["collector", "traj_ids"], third["collector", "traj_ids"])


# ---------------------------------------------------------------- the live policy


def bias_actor(init):
    return BiasActor(BiasActorConfig(init=tuple(init)))


@pytest.mark.parametrize("form", ["module", "tensordict", "state_dict", "keyword"])
def test_weight_update_reaches_the_sampler(form):
    model, _ = stateless_model()
    own = bias_actor((-0.5, -0.5))  # the collector's own copy of the policy
    trained = bias_actor((0.5, -0.5))  # the learner's actor, off the data's modes
    c = CODACollector(model, own, frames_per_batch=400, total_frames=-1, guidance_scale=0.5, seed=0)
    before = next(iter(c))
    if form == "module":
        c.update_policy_weights_(trained)
    elif form == "tensordict":
        c.update_policy_weights_(TensorDict.from_module(trained))
    elif form == "state_dict":
        c.update_policy_weights_(trained.state_dict())
    else:
        c.update_policy_weights_(policy=trained)
    assert c.policy is own  # weights copied, the object kept
    torch.testing.assert_close(own.theta, trained.theta)
    c.set_seed(0)  # same noise: only the policy differs
    after = next(iter(c))
    lb, la = mean_loglik(before, trained, model.layout), mean_loglik(after, trained, model.layout)
    assert la > lb + 0.05, (lb, la)


def test_live_reference_needs_no_update():
    model, _ = stateless_model()
    actor = bias_actor((-0.5, -0.5))
    c = CODACollector(model, actor, frames_per_batch=400, guidance_scale=0.5, seed=0)
    before = next(iter(c))
    with torch.no_grad():
        actor.module.bias.copy_(torch.tensor([[0.5], [-0.5]]))
    c.update_policy_weights_()  # no-op
    c.update_policy_weights_(actor)  # no-op (same object)
    c.set_seed(0)
    after = next(iter(c))
    assert mean_loglik(after, actor, model.layout) > mean_loglik(before, actor, model.layout) + 0.05


def test_weight_update_errors():
    model, _ = stateless_model()
    c = CODACollector(model, bias_actor((0.0, 0.0)), frames_per_batch=4)
    with pytest.raises(ValueError, match="one of"):
        c.update_policy_weights_(bias_actor((0, 0)), policy=bias_actor((0, 0)))
    with pytest.raises(ValueError, match="model_id"):
        c.update_policy_weights_(bias_actor((0, 0)), model_id="critic")
    unguided = CODACollector(model, frames_per_batch=4)
    with pytest.raises(RuntimeError, match="no policy"):
        unguided.update_policy_weights_(bias_actor((0, 0)))


def test_source_argument_shares_the_routine():
    model, _ = window_model(H)
    actor = bias_actor((0.0, 0.0))
    source = SyntheticSource(model)
    c = CODACollector(source=source, frames_per_batch=8, total_frames=8, seed=5)
    assert c.source is source and source.generator is c.generator
    list(c)
    assert source.num_generated == 2
    with pytest.raises(ValueError, match="differs"):
        CODACollector(source=source, policy=actor, frames_per_batch=8)


# ---------------------------------------------------------------- replay buffers


@pytest.mark.parametrize("accumulate", [False, True])
def test_replay_buffer_mode_extends_with_valid_transitions_and_yields_none(accumulate):
    model, _ = window_model(H)
    rb = ReplayBuffer(storage=LazyTensorStorage(1000))
    c = collector(total_frames=30, replay_buffer=rb, accumulate=accumulate)
    sizes = []
    for out in c:
        assert out is None
        sizes.append(len(rb))
    assert len(sizes) == 3
    if accumulate:  # every batch kept: data from all past policies
        assert len(rb) == c.num_transitions and sizes == sorted(sizes) and sizes[0] < sizes[-1]
    else:  # Algorithm 2: each batch replaces the synthetic set
        assert len(rb) == sizes[-1] < c.num_transitions
    stored = rb[: len(rb)]
    assert stored.batch_dims == 1 and "mask" not in stored.keys()
    assert bool(stored["synthetic"].all())
    # windows come back from the buffer by their ids
    assert stored["collector", "traj_ids"].unique().numel() == (9 if accumulate else 3)


def test_windows_recoverable_with_slice_sampler():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000),
                                sampler=SliceSampler(slice_len=H - 1, traj_key=("collector", "traj_ids"),
                                                     strict_length=True),
                                batch_size=4 * (H - 1))
    list(collector(total_frames=40, replay_buffer=rb))
    s = rb.sample().reshape(4, H - 1)
    ids = s["collector", "traj_ids"]
    assert (ids == ids[:, :1]).all()
    torch.testing.assert_close(s["next", "agent", "observation"][:, :-1], s["agent", "observation"][:, 1:])


@pytest.mark.parametrize("offline_kind", ["ReplayBuffer", "TensorDictReplayBuffer"])
def test_offline_to_online_mixing(offline_kind):
    _, data = window_model(H)
    real = data.exclude("episode")
    real.set("synthetic", torch.zeros(real.shape[0], 1, dtype=torch.bool))  # keeps the flag through cat
    cls = ReplayBuffer if offline_kind == "ReplayBuffer" else TensorDictReplayBuffer
    offline = cls(storage=LazyTensorStorage(real.shape[0]))
    offline.extend(real)
    rb = OfflineToOnlineReplayBuffer(offline, online_capacity=1000, offline_fraction=0.25, batch_size=40)
    c = collector(total_frames=40, replay_buffer=rb)
    assert set(c.like.keys(True, True)) == set(offline.sample(1).keys(True, True))
    list(c)
    assert len(rb.offline_buffer) == real.shape[0]  # the offline data are never modified
    assert 0 < len(rb.online_buffer) < c.num_transitions  # the last batch only (Algorithm 2)
    batch = rb.sample()
    assert batch.shape == (40,)
    assert int(batch["synthetic"].sum()) == 40 - round(0.25 * 40)
    if offline_kind == "TensorDictReplayBuffer":
        assert bool((batch["index"][batch["synthetic"].squeeze(-1)] == -1).all())
        assert bool((batch["index"][~batch["synthetic"].squeeze(-1)] >= 0).all())
