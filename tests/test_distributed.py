"""Scale-out on torch.distributed: a DDP fit and sharded generation on 2 CPU
processes (``torchrun`` with gloo), against the single-process computations they must equal.

Two ``torchrun --standalone --nproc_per_node 2`` jobs of ``tests/distributed_worker.py`` are
launched once per module: the first fits, checkpoints and generates; the second loads the
checkpoint and generates again. The rest of the tests run in this process.

Tolerance of the fit comparison: the DDP fit and the single-process reference draw the same
global batch (the concatenation of the two shards, each from its own stream) and take the mean
of the two shards' gradients, so they are the same computation in exact arithmetic; in fp32 they
may differ only by the order of reductions (the gradient all-reduce, and a loss reduction whose
vectorised summation can depend on memory alignment): a few ulps per step, growing slowly over
6 Adam steps. We allow ``rtol = 1e-5`` / ``atol = 1e-6`` (about 100 fp32 ulps at the loss's
magnitude ~1), far below the gap to a fit with another batch composition (> 1e-3, checked).
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed

import distributed_worker as worker
from helpers import timeout
from torchrl_coda import SyntheticConfig, SyntheticSource
from torchrl_coda.diffusion.distributed import (
    DistributedConfig,
    broadcast_seed,
    fit_distributed,
    map_shards,
    one_intra_op_thread,
    sample_channels_distributed,
    sample_distributed,
    shard_generator,
    shard_seed,
    shard_sizes,
)
from torchrl_coda.diffusion.guidance import PolicyGuidance
from torchrl_coda.diffusion.model import TrajectoryDiffusion

TESTS = Path(__file__).resolve().parent
RTOL, ATOL = 1e-5, 1e-6
TWO_SHARDS = DistributedConfig(seed=worker.FIT.seed, num_shards=2)


def torchrun(out: Path, *args: str) -> list[dict]:
    """Run the worker on 2 gloo processes; returns each rank's result."""
    out.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items()
           if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")}
    env["OMP_NUM_THREADS"] = "1"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(TESTS / "distributed_worker.py"), "--out", str(out), *args]
    proc = subprocess.run(cmd, cwd=TESTS.parent, env=env, capture_output=True, text=True, timeout=timeout(600))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    return [torch.load(out / f"rank{r}.pt", weights_only=False) for r in range(2)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    if not (torch.distributed.is_available() and torch.distributed.is_gloo_available()):
        pytest.skip("torch.distributed with gloo is not available in this torch build")
    root = tmp_path_factory.mktemp("torchrun")
    first = torchrun(root / "fit")
    second = torchrun(root / "generate", "--mode", "generate", "--checkpoint", str(root / "fit" / "fit.pt"))
    return {"first": first, "second": second, "checkpoint": root / "fit" / "fit.pt"}


@pytest.fixture(scope="module")
def reference():
    """The single-process fit with the same two shards (no process group)."""
    model = worker.build_model()
    losses = model.fit(steps=worker.FIT_STEPS, distributed=TWO_SHARDS, progress=False)
    return model, losses


def _assert_states_equal(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


# ---------------------------------------------------------------- torchrun: the DDP fit


def test_ddp_fit_loss_curve_equals_the_single_process_fit_at_the_same_global_batch(runs, reference):
    r0, r1 = runs["first"]
    assert r0["world_size"] == r1["world_size"] == 2
    assert r0["losses"] == r1["losses"]  # the global batch's loss, all-reduced: one curve
    model, ref = reference
    assert len(r0["losses"]) == worker.FIT_STEPS
    torch.testing.assert_close(torch.tensor(r0["losses"]), torch.tensor(ref), rtol=RTOL, atol=ATOL)
    for k, v in model.state_dict().items():  # weights, EMA, normaliser after the fit
        torch.testing.assert_close(r0["state"][k], v, rtol=RTOL, atol=ATOL, msg=k)
    # the comparison is not vacuous: another batch composition (one shard of 32) differs by far more
    other = worker.build_model().fit(steps=worker.FIT_STEPS, distributed=DistributedConfig(seed=worker.FIT.seed),
                                     progress=False)
    assert max(abs(a - b) for a, b in zip(other, ref)) > 1e-3


def test_ddp_fit_keeps_the_ranks_equal_and_rank0_checkpoint_resumes(runs, reference):
    r0, r1 = runs["first"]
    _assert_states_equal(r0["state"], r1["state"])  # weights, EMA, normaliser: bit for bit on both ranks
    state = torch.load(runs["checkpoint"], weights_only=False)
    assert state["step"] == worker.FIT_STEPS and state["fit_target"] == worker.FIT_STEPS
    shards = state["shards"]
    assert shards["num_shards"] == 2 and shards["seed"] == worker.FIT.seed and len(shards["generators"]) == 2
    assert not torch.equal(shards["generators"][0], shards["generators"][1])  # both ranks' streams, gathered
    loaded = TrajectoryDiffusion.load(runs["checkpoint"])
    _assert_states_equal(loaded.state_dict(), r0["state"])
    # resuming the 2-rank checkpoint here continues both shard streams: as the reference going on
    model, _ = reference
    cont = TrajectoryDiffusion.load(runs["checkpoint"])
    more = fit_distributed(cont, worker.build_data(), 2, config=TWO_SHARDS, progress=False,
                           resume_from=runs["checkpoint"])
    ref_more = model.fit(steps=2, distributed=TWO_SHARDS, progress=False)
    torch.testing.assert_close(torch.tensor(more), torch.tensor(ref_more), rtol=RTOL, atol=ATOL)


# ---------------------------------------------------------------- torchrun: sharded generation


@pytest.mark.parametrize("kind", ["unguided", "guided"])
def test_sharded_generation_is_deterministic_gathered_and_differs_across_ranks(runs, kind):
    (a0, a1), (b0, b1) = runs["first"], runs["second"]
    x = a0[kind]
    c, h = worker.build_model().layout.num_channels, 4
    assert x.shape == (worker.GEN_N, c, h) and torch.isfinite(x).all()
    assert torch.equal(a1[kind], x)  # every rank holds the whole set, in shard order
    assert torch.equal(b0[kind], x) and torch.equal(b1[kind], x)  # a second run: bit for bit
    sizes = shard_sizes(worker.GEN_N, 2)  # [5, 4]: rank 0's share, then rank 1's
    assert not torch.equal(x[: sizes[1]], x[sizes[0]:])  # the ranks' streams differ
    # the same shards sampled one after the other in one process
    model = TrajectoryDiffusion.load(runs["checkpoint"])
    kw = {"guidance": _guidance()} if kind == "guided" else {}
    here = sample_channels_distributed(model, worker.GEN_N, seed=worker.GEN_SEED,
                                       config=DistributedConfig(num_shards=2), **kw)
    torch.testing.assert_close(here, x, rtol=RTOL, atol=ATOL)
    if kind == "guided":
        assert not torch.allclose(a0["guided"], a0["unguided"], atol=1e-3)  # guidance acted


def test_threads_shard_each_ranks_share_and_a_threaded_fit_needs_no_ddp(runs):
    r0, r1 = runs["first"]
    assert torch.equal(r0["guided_threads"], r1["guided_threads"])
    model = TrajectoryDiffusion.load(runs["checkpoint"])
    here = sample_channels_distributed(model, worker.GEN_N, seed=worker.GEN_SEED, guidance=_guidance(),
                                       config=DistributedConfig(num_shards=4))  # the 4 shards in a loop
    torch.testing.assert_close(here, r0["guided_threads"], rtol=RTOL, atol=ATOL)
    for r in (r0, r1):
        assert "fits without DistributedDataParallel" in r["threaded_fit_error"]


def _guidance():
    from torchrl_coda import PolicyGuidance

    return PolicyGuidance(worker.build_actor(), scale=1.0)


def test_synthetic_source_and_collector_generate_one_round_across_ranks(runs):
    r0, r1 = runs["first"]
    for key in ("source", "collector"):
        a, b = r0[key], r1[key]
        assert sorted(a.keys(True, True), key=str) == sorted(b.keys(True, True), key=str)
        for k in a.keys(True, True):
            assert torch.equal(a[k], b[k]), (key, k)  # the ranks' generators differ: rank 0's seed won
    assert r0["source"].shape == (worker.GEN_N, 4)
    assert r0["collector"].shape == (worker.COLLECTOR_FRAMES // 4, 4)
    # CODATransform: one pool on every rank; each rank's own generator picks its batch's rows
    p0, p1 = r0["transform_pool"], r1["transform_pool"]
    assert p0.shape == (worker.GEN_N, 4)
    for k in p0.keys(True, True):
        assert torch.equal(p0[k], p1[k]), k
    b0, b1 = r0["transform_batch"], r1["transform_batch"]
    assert int(b0["synthetic"].sum()) == int(b1["synthetic"].sum()) == 8  # ratio 0.5 of 16
    assert not torch.equal(b0["synthetic"], b1["synthetic"])  # different rows replaced on each rank
    # the round seed is rank 0's first draw; the round is then the sharded sample of that seed
    model = TrajectoryDiffusion.load(runs["checkpoint"])
    seed = broadcast_seed(torch.Generator().manual_seed(worker.SOURCE_SEED))  # no group: the draw
    expected = sample_distributed(model, worker.GEN_N, seed=seed, config=DistributedConfig(num_shards=2),
                                  guidance=_guidance())
    for k in expected.keys(True, True):
        torch.testing.assert_close(r0["source"][k], expected[k], rtol=RTOL, atol=ATOL, msg=str(k))


# ---------------------------------------------------------------- one process, no process group


def test_single_process_paths_are_unchanged():
    a, b = worker.build_model(), worker.build_model()
    la = a.fit(steps=3, generator=shard_generator(5, 0), progress=False)
    lb = b.fit(steps=3, distributed=DistributedConfig(seed=5), progress=False)  # one shard: a plain fit
    assert la == lb
    _assert_states_equal(a.state_dict(), b.state_dict())
    x = sample_channels_distributed(a, 6, seed=9)
    assert torch.equal(x, a.sample_channels(6, generator=shard_generator(9, 0)))
    plain = SyntheticSource(a, config=SyntheticConfig(num_trajectories=6), generator=torch.Generator().manual_seed(1))
    flagged = SyntheticSource(a, config=SyntheticConfig(num_trajectories=6, distributed=True),
                              generator=torch.Generator().manual_seed(1))
    assert not flagged.sharded  # no process group: the flag changes nothing
    wa, wb = plain.generate_windows(), flagged.generate_windows()
    wc = a.sample(6, generator=torch.Generator().manual_seed(1))
    for k in wa.keys(True, True):
        assert torch.equal(wa[k], wb[k]) and torch.equal(wa[k], wc[k]), k


def test_shard_streams_continue_across_calls_and_resume(tmp_path):
    whole = worker.build_model()
    ref = whole.fit(steps=4, distributed=TWO_SHARDS, progress=False)
    split = worker.build_model()
    first = split.fit(steps=2, distributed=TWO_SHARDS, progress=False, checkpoint_path=tmp_path / "c.pt")
    assert first + split.fit(steps=2, distributed=TWO_SHARDS, progress=False) == ref  # the streams go on
    _assert_states_equal(split.state_dict(), whole.state_dict())
    # a 4-step fit that dies after its checkpoint at step 2, resumed from that checkpoint
    def die_at_3(step, loss):
        if step == 3:
            raise KeyboardInterrupt

    crashed = worker.build_model()
    with pytest.raises(KeyboardInterrupt):
        crashed.fit(steps=4, distributed=TWO_SHARDS, progress=False, checkpoint_path=tmp_path / "d.pt",
                    checkpoint_every=2, callback=die_at_3)
    resumed = TrajectoryDiffusion.load(tmp_path / "d.pt")
    assert resumed.step == 2
    rest = fit_distributed(resumed, worker.build_data(), config=TWO_SHARDS, progress=False,
                           resume_from=tmp_path / "d.pt")  # steps=None: the 2 steps left
    assert first + rest == ref
    _assert_states_equal(resumed.state_dict(), whole.state_dict())


def test_shards_split_evenly_with_unrelated_seeds():
    for n, s in [(9, 2), (10, 3), (2, 4), (1000, 8)]:
        sizes = shard_sizes(n, s)
        assert len(sizes) == s and sum(sizes) == n and max(sizes) - min(sizes) <= 1
        assert sizes == sorted(sizes, reverse=True)
    seeds = {shard_seed(seed, shard) for seed in range(4) for shard in range(4)}
    assert len(seeds) == 16 and all(0 <= v < 2**63 for v in seeds)
    assert shard_seed(0, 1) == shard_seed(0, 1)
    m = worker.build_model()
    x3 = sample_channels_distributed(m, 5, seed=2, config=DistributedConfig(num_shards=3))
    assert x3.shape[0] == 5
    assert torch.equal(x3[:2], m.sample_channels(2, generator=shard_generator(2, 0)))
    assert torch.equal(x3[4:], m.sample_channels(1, generator=shard_generator(2, 2)))
    assert not torch.equal(sample_channels_distributed(m, 5, seed=2), sample_channels_distributed(m, 5, seed=3))


# ---------------------------------------------------------------- one process, shards on threads

THREADED = DistributedConfig(seed=5, num_shards=2, shard_threads=2)


def test_shards_on_threads_fit_as_the_shard_loop():
    """Two shards on two threads (one intra-op thread each) fit exactly as the loop over them."""
    loop, threaded = worker.build_model(), worker.build_model()
    with one_intra_op_thread():  # the loop at the threads' own intra-op count: then bit-equal
        la = loop.fit(steps=3, distributed=DistributedConfig(seed=5, num_shards=2), progress=False)
        lb = threaded.fit(steps=3, distributed=THREADED, progress=False)
    assert la == lb and len(la) == 3
    _assert_states_equal(loop.state_dict(), threaded.state_dict())
    # not vacuous: another shard seed fits differently
    other = worker.build_model()
    assert other.fit(steps=3, distributed=DistributedConfig(seed=6, num_shards=2, shard_threads=2),
                     progress=False) != la


@pytest.mark.parametrize("kind", ["unguided", "guided"])
def test_shards_on_threads_sample_as_the_shard_loop(kind):
    m = worker.build_model()
    kw = {"guidance": PolicyGuidance(worker.build_actor(), scale=0.5)} if kind == "guided" else {}
    before = torch.get_num_threads()
    with one_intra_op_thread():
        loop = sample_channels_distributed(m, 9, seed=3, config=DistributedConfig(num_shards=2), **kw)
    threaded = sample_channels_distributed(m, 9, seed=3, config=DistributedConfig(num_shards=2, shard_threads=2), **kw)
    assert torch.get_num_threads() == before  # the intra-op count is restored
    assert threaded.shape == (9, m.layout.num_channels, m.config.horizon)
    assert torch.equal(threaded, loop)
    assert torch.equal(threaded[5:], m.sample_channels(4, generator=shard_generator(3, 1), **kw))  # shard 1


def test_synthetic_source_shards_rounds_on_threads_without_a_process_group():
    m = worker.build_model()
    source = SyntheticSource(m, config=SyntheticConfig(num_trajectories=7, distributed=THREADED),
                             generator=torch.Generator().manual_seed(1))
    assert source.sharded  # no process group: the threads shard the round
    windows = source.generate_windows()
    seed = broadcast_seed(torch.Generator().manual_seed(1))  # the round's seed: the source's first draw
    with one_intra_op_thread():
        expected = sample_distributed(m, 7, seed=seed, config=DistributedConfig(num_shards=2))
    for k in expected.keys(True, True):
        assert torch.equal(windows[k], expected[k]), k


def test_map_shards_keeps_order_and_refuses_threads_off_the_cpu():
    assert map_shards(lambda s: s * s, range(5), threads=3) == [0, 1, 4, 9, 16]
    with pytest.raises(ValueError, match="shard_threads > 1 runs shards on CPU threads"):
        map_shards(lambda s: s, range(2), threads=2, device="cuda")
    with pytest.raises(ValueError, match="shard_threads must be >= 1"):
        DistributedConfig(shard_threads=0)


def test_bad_distributed_arguments_raise(tmp_path):
    m = worker.build_model()
    with pytest.raises(ValueError, match="multiple of num_shards"):
        m.fit(steps=1, distributed=DistributedConfig(num_shards=3), progress=False)  # batch 32
    with pytest.raises(ValueError, match="pass no generator"):
        m.fit(steps=1, distributed=DistributedConfig(), generator=torch.Generator(), progress=False)
    with pytest.raises(ValueError, match="num_shards must be >= 1"):
        DistributedConfig(num_shards=0)
    with pytest.raises(ValueError, match="n must be >= 1"):
        sample_channels_distributed(m, 0, seed=0)
    with pytest.raises(TypeError, match="SyntheticConfig.distributed"):
        SyntheticConfig(distributed="yes")
    m.fit(steps=1, generator=torch.Generator().manual_seed(0), progress=False, checkpoint_path=tmp_path / "p.pt")
    with pytest.raises(ValueError, match="not a distributed fit"):
        fit_distributed(m, steps=1, progress=False, resume_from=tmp_path / "p.pt")
    two = worker.build_model()
    two.fit(steps=1, distributed=TWO_SHARDS, progress=False, checkpoint_path=tmp_path / "d.pt")
    with pytest.raises(ValueError, match="holds the streams of 2 shards"):
        fit_distributed(two, steps=1, config=DistributedConfig(num_shards=4), progress=False,
                        resume_from=tmp_path / "d.pt")
