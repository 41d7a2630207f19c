"""Staleness-aware regeneration: CODATransform and CODACollector refresh a pool
whose likelihood under the current policy has fallen, keep the fixed period, and checkpoint it."""

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tiny_models import stateless_model, window_model
from torchrl_coda import CODACollector, CODATransform, PolicyGuidance
from torchrl_coda.modules import BiasActor, BiasActorConfig
from torchrl_coda.replay.synthetic import RefreshSchedule, SyntheticConfig, SyntheticSource


def buffer(data, batch_size=64):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]), batch_size=batch_size)
    rb.extend(data)
    return rb


def actor_at(theta):
    return BiasActor(BiasActorConfig(init=tuple(theta)))


def move(actor, theta):
    with torch.no_grad():
        actor.module.bias.copy_(torch.tensor(theta, dtype=torch.float32).view(-1, 1))


def make(actor, seed=0, **kw):
    model, data = stateless_model()
    kw.setdefault("refresh_every", 1000)
    t = CODATransform(model, actor, ratio=0.5, num_trajectories=128, guidance_scale=1.0,
                      generator=torch.Generator().manual_seed(seed), **kw)
    rb = buffer(data)
    rb.append_transform(t)
    return t, rb


def test_policy_change_past_the_threshold_refreshes_with_cause_stale():
    actor = actor_at((-0.5, -0.5))  # on a data mode: the pool gathers there
    t, rb = make(actor, stale_nats=0.05)
    rb.sample()
    assert t.num_refreshes == 1 and t.last_refresh["cause"] == "first" and t.last_refresh["step"] == 0
    ref = t.last_refresh["log_likelihood"]
    assert ref == t.schedule.reference and ref > -0.25  # the pool sits near the policy
    move(actor, (0.5, 0.5))  # the learner jumps to the other mode
    old_pool = t._windows
    rb.sample()
    assert t.num_refreshes == 2 and t._windows is not old_pool
    r = t.last_refresh
    assert r["cause"] == "stale" and r["step"] == 1 and r["age"] == 1
    assert r["previous_log_likelihood"] == ref
    # Gaussian surrogate: a shift of 1 per entry costs up to 1/2 nat per entry (less: λ = 1 keeps some of the other mode)
    assert 0.1 < r["drop"] < 0.75 and r["drop"] == pytest.approx(ref - r["previous_log_likelihood_now"])
    assert t.last_check["stale"] and t.last_check["drop"] == pytest.approx(r["drop"])
    assert r["log_likelihood"] > r["previous_log_likelihood_now"] + 0.1  # fresh pool for the new policy
    # the staleness is the guidance's own log-density, per action entry, on the probe
    probe = old_pool[:64]
    direct = PolicyGuidance(actor, 1.0).trajectory_log_prob(probe.exclude("mask"), t.source.model.layout)
    assert r["previous_log_likelihood_now"] == pytest.approx(float(direct.mean()) / 2, abs=1e-5)


def test_unchanged_or_slightly_moved_policy_does_not_refresh():
    actor = actor_at((-0.5, -0.5))
    t, rb = make(actor, stale_nats=0.05)
    for _ in range(5):
        rb.sample()
    assert t.num_refreshes == 1
    assert t.last_check == {"step": 4, "log_likelihood": t.schedule.reference, "reference": t.schedule.reference,
                            "drop": 0.0, "stale": False}
    move(actor, (-0.45, -0.5))  # 0.05 on one entry: far below 0.05 nats per entry
    rb.sample()
    assert t.num_refreshes == 1 and 0 < abs(t.last_check["drop"]) < 0.05


def test_checks_run_every_stale_check_every_samples():
    actor = actor_at((-0.5, -0.5))
    t, rb = make(actor, stale_nats=0.05, stale_check_every=3)
    rb.sample()
    move(actor, (0.5, 0.5))
    rb.sample(), rb.sample()
    assert t.num_refreshes == 1 and t.last_check is None  # ages 1 and 2: no check yet
    rb.sample()  # age 3: checked, stale
    assert t.num_refreshes == 2 and t.last_refresh["cause"] == "stale" and t.last_refresh["step"] == 3


@pytest.mark.parametrize("stale_nats", [None, 0.05])
def test_fixed_period_still_works(stale_nats):
    actor = actor_at((-0.5, -0.5))
    t, rb = make(actor, refresh_every=3, stale_nats=stale_nats)
    causes = []
    for _ in range(7):
        rb.sample()
        causes.append(t.last_refresh["cause"] if t.last_refresh["step"] == t.num_samples - 1 else None)
    assert causes == ["first", None, None, "period", None, None, "period"]
    assert t.num_refreshes == 3
    r = t.last_refresh
    assert r["age"] == 3 and r["drop"] == pytest.approx(0.0, abs=1e-6)  # the policy did not move


def test_off_by_default_and_checks_need_policy_guidance():
    model, _ = stateless_model()
    t, rb = make(actor_at((-0.5, -0.5)), refresh_every=2)
    for _ in range(3):
        rb.sample()
    assert t.schedule.stale_nats is None and t.last_check is None
    assert [t.num_refreshes, t.last_refresh["cause"]] == [2, "period"]
    with pytest.raises(ValueError, match="needs policy guidance"):
        CODATransform(model, None, stale_nats=0.1)
    with pytest.raises(ValueError, match="stale_nats"):
        CODATransform(model, actor_at((0, 0)), stale_nats=-1.0)
    with pytest.raises(ValueError, match="stale_check_every"):
        CODATransform(model, actor_at((0, 0)), stale_nats=0.1, stale_check_every=0)
    assert "stale_nats=0.1" in repr(CODATransform(model, actor_at((0, 0)), stale_nats=0.1))


def test_only_staleness_without_a_period():
    actor = actor_at((-0.5, -0.5))
    t, rb = make(actor, refresh_every=None, stale_nats=0.05)
    for _ in range(20):
        rb.sample()
    assert t.num_refreshes == 1
    move(actor, (0.5, 0.5))
    rb.sample()
    assert t.num_refreshes == 2 and t.last_refresh["cause"] == "stale"


def test_state_dict_round_trip_keeps_the_reference_likelihood():
    actor = actor_at((-0.5, -0.5))
    t, rb = make(actor, stale_nats=0.05)
    rb.sample(), rb.sample()
    state = rb.state_dict()
    ref = t.schedule.reference
    t2, rb2 = make(actor, seed=7, stale_nats=0.05)
    rb2.load_state_dict(state)
    assert t2.schedule.reference == ref and t2.schedule.refreshed_at == 0
    assert t2.last_refresh == t.last_refresh and t2.num_refreshes == 1 and t2.num_samples == 2
    assert torch.equal(t2._windows["agent", "action"], t._windows["agent", "action"])
    # the restored reference is the one of the policy the pool was generated for
    move(actor, (0.5, 0.5))
    rb2.sample()
    assert t2.last_refresh["cause"] == "stale" and t2.last_refresh["previous_log_likelihood"] == ref


def test_checkpoint_without_schedule_state_still_loads():
    actor = actor_at((-0.5, -0.5))
    t, rb = make(actor, refresh_every=2, stale_nats=0.05)
    for _ in range(3):
        rb.sample()
    old = t.get_extra_state()
    del old["schedule"]  # as written before staleness-aware regeneration
    t2, _ = make(actor, refresh_every=2, stale_nats=0.05)
    t2.set_extra_state(old)
    assert (t2.num_samples, t2.num_refreshes, t2.schedule.refreshed_at) == (3, 2, 2)
    assert t2.schedule.reference is None
    assert t2.schedule.due(3, t2._windows) is None  # the first check takes the reference
    assert t2.schedule.reference == pytest.approx(t.schedule.reference)


def test_schedule_on_windows_of_a_recurrent_layout():
    model, _ = window_model(4)
    theta = torch.zeros(2, 2)

    def log_prob(policy, td):  # a custom log-density is used by the check as by the guidance
        return -0.5 * (td["agent", "action"] - theta).pow(2).flatten(2).sum(-1)

    src = SyntheticSource(model, guidance=PolicyGuidance(actor_at((0, 0)), 1.0, log_prob=log_prob),
                          config=SyntheticConfig(num_trajectories=8), generator=torch.Generator().manual_seed(0))
    sched = RefreshSchedule(src, refresh_every=None, stale_nats=0.05, stale_probe=4)
    pool = src.generate_windows()
    sched.refreshed(0, "first", pool, 0.0, 1)
    a = pool[:4]["agent", "action"]
    assert sched.reference == pytest.approx(float((-0.5 * a.pow(2)).mean()), abs=1e-6)
    assert sched.due(1, pool) is None
    theta = torch.full((2, 2), 0.5)
    assert sched.due(2, pool) == "stale"


# ---------------------------------------------------------------- collector


def test_collector_reuses_a_fresh_batch_and_regenerates_a_stale_one():
    model, _ = stateless_model()
    actor = actor_at((-0.5, -0.5))
    c = CODACollector(model, actor, frames_per_batch=64, total_frames=-1, guidance_scale=1.0, seed=0,
                      refresh_every=None, stale_nats=0.05)
    it = iter(c)
    first = next(it)
    assert c.num_refreshes == 1 and c.last_refresh["cause"] == "first"
    again = next(it)
    assert c.num_refreshes == 1 and torch.equal(again["agent", "action"], first["agent", "action"])
    assert again is not first and not c.last_check["stale"]
    move(actor, (0.5, 0.5))
    new = next(it)
    assert c.num_refreshes == 2 and c.last_refresh["cause"] == "stale" and c.last_refresh["step"] == 2
    assert new["agent", "action"].mean() > 0.2 > first["agent", "action"].mean()
    assert new["collector", "traj_ids"].min() > first["collector", "traj_ids"].max()
    state = c.state_dict()
    assert state["schedule"]["reference"] == c.schedule.reference and state["windows"] is not None
    c2 = CODACollector(model, actor, frames_per_batch=64, total_frames=-1, guidance_scale=1.0, seed=5,
                       refresh_every=None, stale_nats=0.05)
    c2.load_state_dict(state)
    resumed = next(iter(c2))
    assert c2.num_refreshes == 2 and torch.equal(resumed["agent", "action"], new["agent", "action"])


def test_collector_with_a_buffer_writes_only_new_batches_and_default_generates_every_time():
    model, _ = stateless_model()
    actor = actor_at((-0.5, -0.5))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=8)
    c = CODACollector(model, actor, frames_per_batch=32, total_frames=32 * 4, guidance_scale=1.0, seed=0,
                      replay_buffer=rb, refresh_every=3)
    out = list(c)
    # each new batch replaces the synthetic set (Algorithm 2)
    assert out == [None] * 4 and c.num_refreshes == 2 and len(rb) == 32 and c.num_transitions == 64
    assert c.last_refresh["cause"] == "period" and c.last_refresh["step"] == 3
    d = CODACollector(model, actor, frames_per_batch=32, total_frames=32 * 3, guidance_scale=1.0, seed=0)
    assert len(list(d)) == 3 and d.num_refreshes == 3 and d.last_refresh["cause"] == "period"
    assert d.state_dict()["windows"] is None  # nothing to reuse: the checkpoint stays small
