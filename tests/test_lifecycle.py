"""Lifecycle traps of CODATransform / CODACollector: priorities, replacing the synthetic
set, restored pools, unknown keys, synthetic terminals, prefetch, refresh logs."""

import logging
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, OfflineToOnlineReplayBuffer, ReplayBuffer, SliceSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import PrioritizedSampler

from tiny_models import mamujoco_model, stateless_model, window_model
from torchrl_coda import CODACollector, CODATransform
from torchrl_coda.modules import BiasActor, BiasActorConfig
from torchrl_coda.replay.synthetic import conform_to, valid_transitions

H = 4
B = 16
VAULT = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "mamujoco" / "2halfcheetah.vlt"


def make_transform(model=None, policy=None, seed=0, **kw):
    kw.setdefault("num_trajectories", 32)
    return CODATransform(model or window_model(H)[0], policy, generator=torch.Generator().manual_seed(seed), **kw)


def buffer(data=None, sampler=None, batch_size=B):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), sampler=sampler, batch_size=batch_size,
                                generator=torch.Generator().manual_seed(0))
    rb.extend(window_model(H)[1] if data is None else data)
    return rb


# ---------------------------------------------------------------- 1. priorities


class RecordingSampler(PrioritizedSampler):
    """A prioritised sampler that records ``update_priority`` calls (no segment trees: they need
    torchrl's C++ extension, which does not load here)."""

    reduction = "max"

    def __init__(self):  # noqa: D107 - deliberately no PrioritizedSampler.__init__
        self.calls = []
        self.gen = torch.Generator().manual_seed(0)

    def sample(self, storage, batch_size):
        return torch.randint(len(storage), (batch_size,), generator=self.gen), {}

    def add(self, index):
        pass

    def extend(self, index):
        pass

    def update_priority(self, index, priority, *, storage=None):
        self.calls.append((torch.as_tensor(index).clone(), torch.as_tensor(priority).clone()))

    def _empty(self):
        pass

    def state_dict(self):
        return {}

    def load_state_dict(self, state_dict):
        pass


def test_synthetic_rows_never_reach_a_prioritised_samplers_update():
    sampler = RecordingSampler()
    rb = buffer(sampler=sampler)
    t = make_transform(ratio=0.5)
    assert t.attach(rb) is rb
    t.attach(rb)  # idempotent: one transform, one guard
    assert len(rb._transform) == 1
    sampler.calls.clear()  # the buffer's default priorities of the offline data
    batch = rb.sample()
    syn = batch["synthetic"].squeeze(-1)
    assert int(syn.sum()) == B // 2 and torch.equal(t.last_synthetic, syn)
    assert bool((batch["index"][syn] == -1).all()) and bool((batch["index"][~syn] >= 0).all())
    batch.set("td_error", torch.where(syn, 100.0, 1.0))  # synthetic TD errors are huge
    rb.update_tensordict_priority(batch)
    rb.update_priority(batch["index"], batch["td_error"])
    assert len(sampler.calls) == 2
    for index, priority in sampler.calls:
        assert bool((index >= 0).all()) and index.numel() == B // 2
        assert bool((priority == 1.0).all()), "a real row got a synthetic priority"
        assert set(index.tolist()) == set(batch["index"][~syn].tolist())


class RecordingSlices(RecordingSampler):
    """The recording sampler drawing ``SliceSampler`` windows (a prioritised slice sampler's layout)."""

    def __init__(self):
        super().__init__()
        self.inner = SliceSampler(slice_len=H - 1, traj_key="episode", strict_length=True, output_layout="batch_time")

    def sample(self, storage, batch_size):
        return self.inner.sample(storage, batch_size)

    def _set_sample_names(self, data):
        return self.inner._set_sample_names(data)


def test_synthetic_windows_never_reach_a_prioritised_samplers_update():
    data = window_model(H)[1].clone()
    sampler = RecordingSlices()
    rb = make_transform(ratio=0.5).attach(buffer(data=data, sampler=sampler, batch_size=8 * (H - 1)))
    sampler.calls.clear()
    batch = rb.sample()
    syn = batch["synthetic"][:, 0, 0]
    assert batch.shape == (8, H - 1) and bool((batch["index"][syn] == -1).all())
    batch.set("td_error", torch.where(syn[:, None], 100.0, 1.0).expand(8, H - 1))
    rb.update_tensordict_priority(batch)
    (index, priority), = sampler.calls
    assert index.numel() == 4 and bool((index >= 0).all()) and bool((priority == 1.0).all())


def test_all_synthetic_batch_updates_nothing():
    sampler = RecordingSampler()
    rb = make_transform(ratio=1.0).attach(buffer(sampler=sampler))
    sampler.calls.clear()
    batch = rb.sample()
    batch.set("td_error", torch.ones(B))
    rb.update_tensordict_priority(batch)
    assert sampler.calls == []


# ---------------------------------------------------------------- 2. the collector replaces the synthetic set


def test_collector_replaces_the_online_part_by_default_and_accumulates_on_request():
    _, data = window_model(H)
    real = data.exclude("episode")
    real.set("synthetic", torch.zeros(real.shape[0], 1, dtype=torch.bool))
    real.set(("collector", "traj_ids"), torch.full((real.shape[0],), -1))
    for accumulate in (False, True):
        offline = ReplayBuffer(storage=LazyTensorStorage(real.shape[0]))
        offline.extend(real)
        rb = OfflineToOnlineReplayBuffer(offline, online_capacity=1000, offline_fraction=0.5, batch_size=20)
        c = CODACollector(window_model(H)[0], frames_per_batch=10, total_frames=30, seed=0, replay_buffer=rb,
                          accumulate=accumulate)
        list(c)
        ids = rb.online_buffer[: len(rb.online_buffer)]["collector", "traj_ids"].unique()
        assert len(rb.offline_buffer) == real.shape[0]
        if accumulate:
            assert ids.tolist() == list(range(9))
        else:  # only the last round's windows (ids 6, 7, 8): paper Algorithm 2
            assert ids.tolist() == [6, 7, 8]


def test_collector_refuses_to_empty_a_buffer_with_other_data():
    rb = ReplayBuffer(storage=LazyTensorStorage(1000))
    rb.extend(window_model(H)[1].exclude("episode"))
    c = CODACollector(window_model(H)[0], frames_per_batch=10, total_frames=30, seed=0, replay_buffer=rb)
    with pytest.raises(ValueError, match="already holds .* accumulate=True"):
        list(c)


# ---------------------------------------------------------------- 3. restored pools and policy weights


def stateless_buffer(policy, seed=0):
    model, data = stateless_model()
    rb = buffer(data=data)
    t = make_transform(model, policy, seed=seed, ratio=0.5, refresh_every=100, guidance_scale=0.5)
    t.attach(rb)
    return t, rb


def test_pool_saved_under_other_weights_is_regenerated_with_a_warning(caplog):
    actor = BiasActor(BiasActorConfig(init=(-0.5, -0.5)))
    t, rb = stateless_buffer(actor)
    rb.sample()
    state = rb.state_dict()
    other = BiasActor(BiasActorConfig(init=(0.5, 0.5)))
    t2, rb2 = stateless_buffer(other, seed=1)
    rb2.load_state_dict(state)
    assert t2.num_refreshes == 1
    with caplog.at_level(logging.WARNING, logger="torchrl_coda"):
        rb2.sample()
    assert t2.num_refreshes == 2 and t2.last_refresh["cause"] == "restored"
    assert "saved under other policy weights" in caplog.text


@pytest.mark.parametrize("weights_first", [True, False])
def test_pool_restored_with_its_own_weights_is_kept(weights_first):
    actor = BiasActor(BiasActorConfig(init=(-0.5, -0.5)))
    t, rb = stateless_buffer(actor)
    rb.sample()
    state, weights = rb.state_dict(), {k: v.clone() for k, v in actor.state_dict().items()}
    other = BiasActor(BiasActorConfig(init=(0.5, 0.5)))
    t2, rb2 = stateless_buffer(other, seed=1)
    if weights_first:
        other.load_state_dict(weights)
    rb2.load_state_dict(state)
    if not weights_first:  # the buffer restored before the weights: checked on the next sample
        other.load_state_dict(weights)
    rb2.sample()
    assert t2.num_refreshes == 1 and torch.equal(t2._windows["agent", "action"], t._windows["agent", "action"])


# ---------------------------------------------------------------- 4. unknown keys


def test_unknown_key_is_an_error_naming_it_unless_filled():
    data = window_model(H)[1].clone()
    data.set(("next", "reward"), torch.ones(data.shape[0], 1))  # a root reward the model does not generate
    rb = make_transform(ratio=0.5).attach(buffer(data=data))
    with pytest.raises(ValueError, match=r"\('next', 'reward'\)"):
        rb.sample()
    rb = make_transform(ratio=0.5, fill={("next", "reward"): -3.0}).attach(buffer(data=data))
    batch = rb.sample()
    syn = batch["synthetic"].squeeze(-1)
    assert bool((batch["next", "reward"][syn] == -3.0).all()) and bool((batch["next", "reward"][~syn] == 1).all())


def test_bookkeeping_keys_are_known():
    model, _ = window_model(H)
    windows = model.sample(3, generator=torch.Generator().manual_seed(0))
    rows = valid_transitions(windows)
    m = rows.shape[0]
    like = TensorDict({
        "state": torch.zeros(1, 4), ("agent", "observation"): torch.zeros(1, 2, 3),
        ("agent", "action"): torch.zeros(1, 2, 2), ("next", "agent", "reward"): torch.zeros(1, 2, 1),
        ("next", "done"): torch.ones(1, 1, dtype=torch.bool), ("next", "terminated"): torch.zeros(1, 1, dtype=torch.bool),
        ("next", "truncated"): torch.zeros(1, 1, dtype=torch.bool),
        ("next", "agent", "done"): torch.ones(1, 2, 1, dtype=torch.bool),
        "episode": torch.full((1, 1), 5), "index": torch.full((1, 1), 5), "next_missing": torch.ones(1, 1, dtype=torch.bool),
        "is_init": torch.ones(1, 1, dtype=torch.bool), "done": torch.ones(1, 1, dtype=torch.bool),
        ("collector", "traj_ids"): torch.full((1,), 5), ("collector", "mask"): torch.zeros(1, 1, dtype=torch.bool),
        "priority_weight": torch.full((1,), 0.3),
    }, [1])
    out = conform_to(rows, like)
    assert out.shape == (m,)
    assert bool((out["episode"] == -1).all()) and bool((out["index"] == -1).all())
    assert not out["next_missing"].any() and not out["is_init"].any() and not out["done"].any()
    assert bool((out["collector", "traj_ids"] == -1).all()) and bool(out["collector", "mask"].all())
    assert bool((out["priority_weight"] == 1).all())
    torch.testing.assert_close(out["next", "done"], rows["next", "done"])
    torch.testing.assert_close(out["next", "agent", "done"], rows["next", "done"].unsqueeze(-2).expand(m, 2, 1))


@pytest.mark.skipif(not VAULT.exists(), reason="../shared/datasets/mamujoco/2halfcheetah.vlt is not present")
def test_vault_batch_needs_no_fill():
    from torchrl_coda.data import VaultDataset

    data = VaultDataset(str(VAULT), "Replay", batch_size=4, slice_len=20)
    keys = set(data.sample().keys(True, True))
    assert {"episode", "next_missing", "index", ("collector", "slice_end"), ("next", "state"),
            ("next", "agent", "observation"), ("next", "agent", "done")} <= keys
    short = VaultDataset(str(VAULT), "Replay", batch_size=4, slice_len=5)  # the H = 6 tiny model's windows
    assert set(short.sample().keys(True, True)) == keys
    t = make_transform(mamujoco_model()[0], ratio=0.5)
    batch = t.attach(short).sample()
    syn = batch["synthetic"][:, 0, 0]
    assert batch.shape == (4, 5) and int(syn.sum()) == 2
    assert bool((batch["episode"][syn] == -1).all()) and not batch["next_missing"][syn].any()


# ---------------------------------------------------------------- 5. synthetic terminals


def test_steps_after_a_synthetic_terminal_are_cut():
    data = window_model(H)[1].clone()
    data.set("is_init", torch.zeros(data.shape[0], 1, dtype=torch.bool))
    sampler = SliceSampler(slice_len=H - 1, traj_key="episode", strict_length=True, output_layout="batch_time")
    rb = buffer(data=data, sampler=sampler, batch_size=8 * (H - 1))
    t = make_transform(ratio=0.5)
    t.attach(rb)
    t.refresh()
    term = torch.zeros(t._windows.shape[0], H, 1, dtype=torch.bool)
    term[:, 0] = True  # every synthetic window terminates at its first step
    t._windows.set(("next", "terminated"), term)
    t._transitions = valid_transitions(t._windows)
    assert t._transitions.shape[0] == t._windows.shape[0]  # flat pool: no step after a terminal
    batch = rb.sample()
    syn = batch["synthetic"][:, 0, 0]
    mask = batch["collector", "mask"][..., 0]  # TorchRL's validity mask
    assert bool(mask[~syn].all())
    assert bool(mask[syn][:, 0].all()) and not mask[syn][:, 1:].any()
    assert bool(batch["is_init"][syn][:, 1].all()) and not batch["is_init"][syn][:, 2:].any()
    # stock TorchRL losses reduce over the mask (loss_mask_key="auto"): the cut steps weigh nothing
    from torchrl.objectives import LossModule

    per_step = torch.where(mask, 1.0, 1e6)
    assert LossModule()._reduce_loss(per_step, tensordict=batch, reduction="mean").item() == 1.0


def test_collector_windows_are_cut_after_a_terminal_and_its_buffer_never_sees_those_steps():
    model, _ = window_model(H)
    c = CODACollector(model, frames_per_batch=12, total_frames=12, seed=0)
    generate = c.source.generate_windows

    def terminating(n=None):
        w = generate(n)
        term = torch.zeros(*w.shape, 1, dtype=torch.bool)
        term[:, 1] = True
        w.set(("next", "terminated"), term)
        return w

    c.source.generate_windows = terminating
    batch = next(iter(c))
    assert batch["collector", "mask"][..., 0].tolist() == [[True, True, False, False]] * 3
    assert batch["is_init"][..., 0].tolist() == [[False, False, True, False]] * 3
    rb = ReplayBuffer(storage=LazyTensorStorage(100))
    d = CODACollector(model, frames_per_batch=12, total_frames=12, seed=0, replay_buffer=rb)
    d.source.generate_windows = terminating
    list(d)
    assert len(rb) == 3 * 2  # steps 0 and 1 of each window; nothing after the terminal


def test_collector_batch_restored_under_other_weights_is_regenerated():
    model, _ = stateless_model()
    actor = BiasActor(BiasActorConfig(init=(-0.5, -0.5)))
    c = CODACollector(model, actor, frames_per_batch=8, total_frames=-1, seed=0, refresh_every=10)
    next(iter(c))
    state = c.state_dict()
    other = BiasActor(BiasActorConfig(init=(0.5, 0.5)))
    d = CODACollector(model, other, frames_per_batch=8, total_frames=-1, seed=0, refresh_every=10)
    d.load_state_dict(state)
    next(iter(d))
    assert d.num_refreshes == 2 and d.last_refresh["cause"] == "restored"
    e = CODACollector(model, actor, frames_per_batch=8, total_frames=-1, seed=0, refresh_every=10)
    e.load_state_dict(state)
    next(iter(e))
    assert e.num_refreshes == 1


def test_maddpg_bc_leaves_cut_steps_out():
    from helpers import mamujoco_batch
    from torchrl_coda.modules import GRUActor, GRUActorConfig, TwinCritic, TwinCriticConfig
    from torchrl_coda.objectives import MADDPGBCLoss

    batch = mamujoco_batch(b=4, t=6)
    loss = MADDPGBCLoss(GRUActor(GRUActorConfig(2, 12, 3)), TwinCritic(TwinCriticConfig(17, 2, 3)))
    _, valid = loss.bellman_targets(batch)
    assert bool(valid.all())
    mask = torch.ones(4, 6, 1, dtype=torch.bool)
    mask[0, 3:] = False
    batch.set(("collector", "mask"), mask)
    _, valid = loss.bellman_targets(batch)
    assert valid[0].tolist() == [True, True, False, False, False] and bool(valid[1:].all())
    out = loss(batch)
    assert torch.isfinite(out["loss_actor"]) and torch.isfinite(out["loss_qvalue"])


# ---------------------------------------------------------------- 6. prefetch


def test_generation_runs_no_autograd_through_the_live_actor():
    actor = BiasActor(BiasActorConfig(init=(-0.5, -0.5)))
    grad_calls = []
    actor.register_forward_pre_hook(lambda m, args: grad_calls.append(torch.is_grad_enabled()))
    model, data = stateless_model()
    t = make_transform(model, actor, ratio=0.5, guidance_scale="auto")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(4000), batch_size=B, prefetch=2)
    rb.extend(data)
    t.attach(rb)
    batch = rb.sample()
    assert t.num_refreshes >= 1 and batch.shape == (B,)
    assert not any(grad_calls), "a refresh ran autograd through the live actor"
    with pytest.raises(RuntimeError, match="snapshot_policy=False"):
        class Locked(BiasActor):
            def __deepcopy__(self, memo):
                raise TypeError("no copies")

        make_transform(model, Locked(), ratio=0.5).attach(buffer(data=data)).sample()


# ---------------------------------------------------------------- 7. progress and logs


def read_csv(path):
    return [tuple(float(v) for v in line.split(",")) for line in path.read_text().splitlines() if line.strip()]


def test_every_refresh_is_logged_to_python_logging_and_a_torchrl_logger(tmp_path, caplog):
    from torchrl.record.loggers import CSVLogger

    actor = BiasActor(BiasActorConfig(init=(-0.5, -0.5)))
    model, data = stateless_model()
    logger = CSVLogger("coda", log_dir=str(tmp_path))
    t = make_transform(model, actor, ratio=0.25, refresh_every=2, guidance_scale=0.5, logger=logger)
    rb = t.attach(buffer(data=data))
    with caplog.at_level(logging.INFO, logger="torchrl_coda"):
        for _ in range(3):
            rb.sample()
    assert t.num_refreshes == 2
    lines = [r.getMessage() for r in caplog.records if r.name == "torchrl_coda" and "refresh" in r.getMessage()]
    assert len(lines) == 2 and "cause first" in lines[0] and "cause period" in lines[1]
    scalars = tmp_path / "coda" / "scalars"
    assert [s for s, _ in read_csv(scalars / "coda_refresh_seconds.csv")] == [0, 2]
    assert read_csv(scalars / "coda_synthetic_fraction.csv") == [(0, 0.25), (2, 0.25)]
    assert read_csv(scalars / "coda_guidance_scale.csv") == [(0, 0.5), (2, 0.5)]
    assert read_csv(scalars / "coda_refresh_cause_first.csv") == [(0, 1.0)]
    ll = read_csv(scalars / "coda_pool_log_likelihood.csv")
    assert len(ll) == 2 and ll[-1][1] == pytest.approx(t.last_refresh["log_likelihood"])

    clog = CSVLogger("collector", log_dir=str(tmp_path))
    c = CODACollector(model, actor, frames_per_batch=8, total_frames=24, seed=0, guidance_scale="auto", logger=clog)
    list(c)
    lam = read_csv(tmp_path / "collector" / "scalars" / "coda_guidance_scale.csv")
    assert [s for s, _ in lam] == [0, 1, 2] and lam[-1][1] == c.source.last_round["guidance_scale"]
    assert read_csv(tmp_path / "collector" / "scalars" / "coda_synthetic_fraction.csv")[0] == (0, 1.0)
