"""Updates/s of the MaMuJoCo MADDPG+BC learner against its FLOP floor, and with CODA.

One *update* is what ``torchrl_coda/train/mamujoco/run.py`` (``_Run.update``) does: ``rb.sample()`` from a
TorchRL ``TensorDictReplayBuffer`` (``SliceSampler``, windows of 20 steps), ``loss(batch)``, one backward
of ``loss_actor + loss_qvalue``, Adam steps for actor and critics (lr 3e-4), ``SoftUpdate.step()``
(τ 0.005). Data: random 2HalfCheetah-shaped transitions (state 17, 2 agents x obs 12, action 3;
20 episodes of 1000 steps); weights are untrained: the cost does not depend on them.

The learner (``new``): ``MADDPGBCLoss`` (window loss, targets from t+1 inside the window, BRUD on
min(Q1, Q2)), one ``GRUActor`` shared by the agents (Linear 64 -> fused ``nn.GRU`` 64 -> Linear ->
tanh), ``TwinCritic`` 128x128 (K = 2 critics batched). The learner it replaced was compared here
until it was retired; its figures (``baseline`` in ``benchmarks/results/learner.json``) were measured
by this script at commit 279da24 (``git show 279da24:benchmarks/baseline_learner.py``).

Arms (``--threads 1,2`` by default):

1. ``configs``: the learner at 32 x 20 and 256 x 20 windows on each thread count. A float32
   1024x1024 matmul loop measures the machine's rate *between* the timed repeats at the same thread
   count. Each configuration also gets its FLOP count per update
   (``torch.utils.flop_counter.FlopCounterMode`` on one forward + backward; the Adam steps and
   ``SoftUpdate`` are elementwise and count 0), so ``floor = FLOPs / rate`` and
   ``ratio = measured seconds per update / floor``.
2. ``side_by_side``: two processes started together (``multiprocessing``, spawn), each with
   ``torch.set_num_threads(1)``, timing ``new`` at 32 x 20; a barrier lines up their matmul loops and
   their timed repeats, so each one's rate is measured while the other runs. This is how the sweep
   uses the two cores (one thread per run, two runs at a time).
3. ``coda``: ``new`` at 32 x 20 on one thread, with and without a ``CODATransform`` appended to the
   same kind of buffer (ratio 0.5, pool 1000 windows, refresh every 2000 updates, guidance scale 0.6;
   an untrained paper-size ``TrajectoryDiffusion`` of horizon 21, width 16, 40 Heun steps, built by
   ``TrajectoryDiffusion.from_data`` with ``torchrl_coda.train.mamujoco.diffusion_config``). A few
   generation rounds (``transform.refresh()``) are timed, then ``none`` and ``coda`` repeats alternate
   with the pool fresh (no refresh inside a timed repeat), and generation is amortised over
   ``refresh_every``: ``coda_amortised = 1 / (t_coda_update + t_round / refresh_every)``.

Every repeat is in the JSON; the tables use medians. The machine's load (``os.getloadavg()``) before
and after goes in ``notes``: on a shared machine the repeats vary.

    OMP_NUM_THREADS=1 python benchmarks/learner.py --out benchmarks/results/learner.json
    python benchmarks/learner.py --quick --out /tmp/learner.json      # smoke test (tiny repeats)
"""

from __future__ import annotations

import argparse
import datetime
import json
import multiprocessing as mp
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import tensordict
import torch
import torchrl
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate
from tqdm.auto import tqdm

HERE = Path(__file__).resolve().parent

from torchrl_coda import CODATransform, TrajectoryDiffusion  # noqa: E402
from torchrl_coda.modules import GRUActor, GRUActorConfig, TwinCritic, TwinCriticConfig  # noqa: E402
from torchrl_coda.objectives import MADDPGBCConfig, MADDPGBCLoss  # noqa: E402
from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, diffusion_config  # noqa: E402

S, N, O, A = 17, 2, 12, 3
SEQ_LEN = 20
BATCHES = (32, 256)
LR = 3e-4
TAU = 0.005
MATMUL_SIZE = 1024
# the CODA arm's settings (the first defaults of examples/mamujoco_train.py), spelled out here
CODA = dict(ratio=0.5, pool_size=1000, refresh_every=2000, guidance_scale=0.6, diffusion_width=16,
            sampler_steps=40, batch=32, seed=0)
TARGETS = {"new_256x20_2threads_updates_per_s": 12.0, "new_256x20_2threads_ratio_max": 2.0,
           "new_32x20_1thread_updates_per_s": 50.0, "coda_over_none_min": 0.7}


# ------------------------------------------------------------------ data


def halfcheetah_like(episodes: int = 20, length: int = 1000, seed: int = 0) -> TensorDict:
    """Random flat transitions with 2HalfCheetah's shapes, time-limit truncation every ``length`` steps.

    Carries the keys of both learners: the new loss reads ``("next", "done"|"terminated")``, the old
    ``TD3BCLoss`` the per-agent ``("next", "agent", ...)`` flags and the next observations/state.
    """
    g = torch.Generator().manual_seed(seed)
    t = episodes * length
    done = torch.zeros(t, 1, dtype=torch.bool)
    done[length - 1 :: length] = True
    obs, state = torch.randn(t, N, O, generator=g), torch.randn(t, S, generator=g)
    nxt = lambda x: torch.cat([x[1:], x[-1:]])  # noqa: E731
    agent = lambda x: x[:, None].expand(t, N, 1).clone()  # noqa: E731
    return TensorDict({
        "state": state, ("agent", "observation"): obs,
        ("agent", "action"): torch.rand(t, N, A, generator=g) * 2 - 1,
        ("next", "state"): nxt(state), ("next", "agent", "observation"): nxt(obs),
        ("next", "agent", "reward"): agent(torch.randn(t, 1, generator=g)),
        ("next", "agent", "done"): agent(done), ("next", "agent", "terminated"): agent(torch.zeros_like(done)),
        ("next", "agent", "truncated"): agent(done),
        ("next", "done"): done.clone(), ("next", "terminated"): torch.zeros_like(done),
        ("next", "truncated"): done.clone(), "episode": torch.arange(t) // length,
    }, [t])


def make_buffer(data: TensorDict, batch: int, seq_len: int = SEQ_LEN) -> TensorDictReplayBuffer:
    """``batch`` windows of ``seq_len`` steps per ``sample()`` (``[batch, seq_len]``, within one episode)."""
    sampler = SliceSampler(slice_len=seq_len, traj_key="episode", strict_length=True, output_layout="batch_time")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]), sampler=sampler,
                                batch_size=batch * seq_len)
    rb.extend(data)
    return rb


# ------------------------------------------------------------------ learners


class Learner:
    """A loss, its optimisers and its target updater; ``update(batch)`` is one training update."""

    def __init__(self, name: str, loss, optimisers, updater, actor):
        self.name, self.loss, self.optimisers, self.updater, self.actor = name, loss, optimisers, updater, actor

    def backward(self, batch) -> None:
        out = self.loss(batch)
        for o in self.optimisers:
            o.zero_grad(set_to_none=True)
        (out["loss_actor"] + out["loss_qvalue"]).backward()

    def update(self, batch) -> None:
        self.backward(batch)
        for o in self.optimisers:
            o.step()
        self.updater.step()


def make_new(seed: int = 0) -> Learner:
    """Today's learner, built as ``torchrl_coda/train/mamujoco/run.py`` builds it."""
    torch.manual_seed(seed)
    actor = GRUActor(GRUActorConfig(N, O, A))
    loss = MADDPGBCLoss(actor, TwinCritic(TwinCriticConfig(S, N, A)), MADDPGBCConfig(tau=TAU))
    opts = (torch.optim.Adam(list(loss.actor_network_params.values(True, True)), lr=LR),
            torch.optim.Adam(list(loss.qvalue_network_params.values(True, True)), lr=LR))
    return Learner("new", loss, opts, SoftUpdate(loss, tau=TAU), actor)


MAKERS = {"new": make_new}


class _GlobalOnly:
    """Stands in for ``FlopCounterMode``'s per-module tracker, which only the per-module table needs.

    The tracker keys modules in a ``WeakKeyDictionary``; TorchRL losses hold ``TensorDictParams``
    (a module *and* a TensorDict), whose ``==`` / ``bool`` raise there. The global count is unchanged.
    """

    parents = {"Global"}

    def __enter__(self):
        return self

    def __exit__(self, *args):
        return None


def count_flops(learner: Learner, batch) -> int:
    """FLOPs of one forward + backward (``FlopCounterMode``: matmuls; elementwise ops count 0)."""
    counter = FlopCounterMode(display=False)
    counter.mod_tracker = _GlobalOnly()
    with counter:
        learner.backward(batch)
    for o in learner.optimisers:
        o.zero_grad(set_to_none=True)
    return int(counter.get_total_flops())


# ------------------------------------------------------------------ timing


def matmul_rate(iters: int, size: int = MATMUL_SIZE) -> dict:
    """float32 ``size x size`` matmul loop at the current thread count: ``{"rate", "best"}`` in FLOP/s."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    flops = 2 * size**3
    return {"rate": flops * len(times) / sum(times), "best": flops / min(times)}


def time_updates(learner: Learner, rb, n: int) -> float:
    """Seconds per update (mean over ``n`` updates, sampling included)."""
    t0 = time.perf_counter()
    for _ in range(n):
        learner.update(rb.sample())
    return (time.perf_counter() - t0) / n


def calibrate(learner: Learner, rb, target_s: float, warmup: int, min_n: int) -> int:
    """Warm up, then the number of updates that takes about ``target_s``."""
    t = time_updates(learner, rb, warmup)
    return max(min_n, round(target_s / t))


def med(xs) -> float:
    return float(statistics.median(xs))


def summarise(seconds: list[float], n: int, flops: int, rate: float) -> dict:
    floor = flops / rate
    s = med(seconds)
    return {"updates_per_repeat": n, "seconds_per_update": seconds, "updates_per_s": [1 / x for x in seconds],
            "median_seconds_per_update": s, "median_updates_per_s": 1 / s, "flops_per_update": flops,
            "floor_s": floor, "ratio": s / floor}


# ------------------------------------------------------------------ arm 1: learners x batch x threads


def run_config(learners: dict, buffers: dict, flops: dict, batch: int, threads: int, a, bar) -> dict:
    torch.set_num_threads(threads)
    rb = buffers[batch]
    n = {k: calibrate(lr, rb, a.target_s, a.warmup, a.min_updates) for k, lr in learners.items()}
    seconds = {k: [] for k in learners}
    rates = []
    order = list(learners)
    for r in range(a.repeats):
        for k in (order if r % 2 == 0 else order[::-1]):
            rates.append(matmul_rate(a.matmul_iters))
            seconds[k].append(time_updates(learners[k], rb, n[k]))
            bar.set_postfix_str(f"{k} {batch}x{SEQ_LEN} {threads}t {1 / seconds[k][-1]:.1f} upd/s")
            bar.update(1)
    rate = med([x["rate"] for x in rates])
    out = {"batch": batch, "seq_len": SEQ_LEN, "threads": threads,
           "matmul": {"size": MATMUL_SIZE, "iters": a.matmul_iters, "repeats": rates, "median_rate": rate},
           **{k: summarise(seconds[k], n[k], flops[(k, batch)], rate) for k in learners}}
    return out


# ------------------------------------------------------------------ arm 2: two single-thread runs side by side


def _side_worker(rank: int, barrier, queue, batch: int, n: int, repeats: int, warmup: int, matmul_iters: int):
    torch.set_num_threads(1)
    rb = make_buffer(halfcheetah_like(seed=rank), batch)
    learner = make_new(seed=rank)
    time_updates(learner, rb, warmup)
    seconds, rates = [], []
    for _ in range(repeats):
        barrier.wait()
        rates.append(matmul_rate(matmul_iters))
        barrier.wait()
        seconds.append(time_updates(learner, rb, n))
        queue.put(("progress", rank, seconds[-1]))
    queue.put(("done", rank, {"seconds": seconds, "matmul": rates, "threads": torch.get_num_threads()}))


def run_side_by_side(n: int, flops: int, a, bar, processes: int = 2) -> dict:
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(processes), ctx.Queue()
    procs = [ctx.Process(target=_side_worker, args=(i, barrier, queue, CODA["batch"], n, a.repeats, a.warmup,
                                                    a.matmul_iters)) for i in range(processes)]
    t0 = time.perf_counter()
    for p in procs:
        p.start()
    results = {}
    while len(results) < processes:
        kind, rank, payload = queue.get(timeout=600)
        if kind == "progress":
            bar.set_postfix_str(f"side-by-side #{rank} {1 / payload:.1f} upd/s")
            bar.update(1 / processes)
        else:
            results[rank] = payload
    for p in procs:
        p.join(timeout=60)
        if p.exitcode != 0:
            raise RuntimeError(f"side-by-side worker exited with {p.exitcode}")
    per = []
    for rank in range(processes):
        r = results[rank]
        rate = med([x["rate"] for x in r["matmul"]])
        per.append({"rank": rank, "threads": r["threads"],
                    "matmul": {"size": MATMUL_SIZE, "iters": a.matmul_iters, "repeats": r["matmul"], "median_rate": rate},
                    "new": summarise(r["seconds"], n, flops, rate)})
    return {"processes": processes, "threads_each": 1, "batch": CODA["batch"], "seq_len": SEQ_LEN,
            "learner": "new", "start": "multiprocessing spawn; a barrier before each matmul loop and each timed repeat",
            "wall_s": time.perf_counter() - t0, "per_process": per,
            "aggregate_updates_per_s": sum(p["new"]["median_updates_per_s"] for p in per)}


# ------------------------------------------------------------------ arm 3: CODA vs none


def run_coda(data: TensorDict, threads: int, a, bar) -> dict:
    torch.set_num_threads(threads)
    cfg = MaMuJoCoTrainConfig(seq_len=SEQ_LEN, diffusion_width=CODA["diffusion_width"],
                              sampler_steps=CODA["sampler_steps"], ratio=CODA["ratio"],
                              refresh_every=CODA["refresh_every"], pool_size=a.pool,
                              guidance_scale=str(CODA["guidance_scale"]))
    dcfg = diffusion_config(cfg)
    torch.manual_seed(12345)
    t0 = time.perf_counter()
    model = TrajectoryDiffusion.from_data(data, dcfg)
    t_build = time.perf_counter() - t0
    none, coda = make_new(CODA["seed"]), make_new(CODA["seed"])
    rb_none, rb_coda = make_buffer(data, CODA["batch"]), make_buffer(data, CODA["batch"])
    transform = CODATransform(model, coda.actor, ratio=cfg.ratio, refresh_every=cfg.refresh_every,
                              num_trajectories=cfg.pool_size, guidance_scale=float(cfg.guidance_scale),
                              generator=torch.Generator().manual_seed(CODA["seed"]))
    rb_coda.append_transform(transform)
    rounds, rates = [], []
    for _ in range(a.rounds):
        rates.append(matmul_rate(a.matmul_iters))
        t0 = time.perf_counter()
        transform.refresh()
        rounds.append(time.perf_counter() - t0)
        bar.set_postfix_str(f"generation round {rounds[-1]:.1f} s")
        bar.update(1)
    pool = transform._windows
    # the pool is fresh: the first sample() must not regenerate it (a count of 0 means "generate"),
    # and the timed updates stay far below refresh_every (checked with num_refreshes below)
    transform.num_samples = max(transform.num_samples, 1)
    n = {"none": calibrate(none, rb_none, a.target_s, a.warmup, a.min_updates),
         "coda": calibrate(coda, rb_coda, a.target_s, a.warmup, a.min_updates)}
    if a.warmup + n["coda"] * a.repeats >= cfg.refresh_every - 1:
        raise ValueError("the timed CODA updates would reach refresh_every; lower --target-s or --repeats")
    arms = {"none": (none, rb_none), "coda": (coda, rb_coda)}
    seconds = {"none": [], "coda": []}
    for r in range(a.repeats):
        for k in (("none", "coda") if r % 2 == 0 else ("coda", "none")):
            rates.append(matmul_rate(a.matmul_iters))
            seconds[k].append(time_updates(*arms[k], n[k]))
            bar.set_postfix_str(f"{k} {1 / seconds[k][-1]:.1f} upd/s")
            bar.update(1)
    if transform.num_refreshes != a.rounds:
        raise RuntimeError("a generation round ran inside the timed updates")
    t_round = med(rounds)
    t_none, t_coda = med(seconds["none"]), med(seconds["coda"])
    t_amort = t_coda + t_round / cfg.refresh_every
    return {
        "threads": threads, "batch": CODA["batch"], "seq_len": SEQ_LEN, "learner": "new",
        "transform": {"ratio": cfg.ratio, "pool_windows": cfg.pool_size, "refresh_every": cfg.refresh_every,
                      "guidance_scale": float(cfg.guidance_scale), "guidance": "PolicyGuidance(GRUActor, cosine)",
                      "synthetic_windows_per_batch": round(cfg.ratio * CODA["batch"])},
        "diffusion": {"horizon": dcfg.horizon, "width": dcfg.unet.dim, "heun_steps": dcfg.sampler.num_steps,
                      "trained": False, "built_by": "TrajectoryDiffusion.from_data(random data, diffusion_config)",
                      "build_s": t_build, "pool_shape": list(pool.shape)},
        "buffer": "TensorDictReplayBuffer(LazyTensorStorage, SliceSampler) + CODATransform",
        "matmul": {"size": MATMUL_SIZE, "iters": a.matmul_iters, "repeats": rates,
                   "median_rate": med([x["rate"] for x in rates])},
        "generation_round_s": rounds, "median_generation_round_s": t_round,
        "updates_per_repeat": n,
        "seconds_per_update": seconds,
        "updates_per_s": {k: [1 / x for x in v] for k, v in seconds.items()},
        "median_updates_per_s": {"none": 1 / t_none, "coda_step_only": 1 / t_coda, "coda_amortised": 1 / t_amort},
        "generation_fraction_of_coda_time": (t_round / cfg.refresh_every) / t_amort,
        "ratio_coda_over_none": t_none / t_amort,
        "target_ratio": TARGETS["coda_over_none_min"],
        "formula": "coda_amortised = 1 / (median coda update + median round / refresh_every)",
    }


# ------------------------------------------------------------------ main


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny repeats and a 64-window pool (smoke test)")
    p.add_argument("--threads", default="1,2", help="comma-separated thread counts for the learner configs")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats per learner and configuration")
    p.add_argument("--target-s", type=float, default=None, help="seconds per timed repeat (sets the update count)")
    p.add_argument("--rounds", type=int, default=None, help="timed CODA generation rounds")
    p.add_argument("--out", default=str(HERE / "results" / "learner.json"))
    a = p.parse_args(argv)
    a.threads = [int(x) for x in a.threads.split(",") if x]
    if not a.threads or min(a.threads) < 1:
        p.error("--threads needs positive thread counts, e.g. 1,2")
    d = dict(repeats=1, target_s=0.05, rounds=1, warmup=1, min_updates=1, matmul_iters=2, pool=64) if a.quick \
        else dict(repeats=5, target_s=1.5, rounds=3, warmup=3, min_updates=3, matmul_iters=10, pool=CODA["pool_size"])
    for k, v in d.items():
        if getattr(a, k, None) is None:
            setattr(a, k, v)
    return a


def main(argv=None) -> dict:
    a = parse_args(argv)
    load_before = os.getloadavg()
    t_start = time.perf_counter()
    data = halfcheetah_like()
    buffers = {b: make_buffer(data, b) for b in BATCHES}
    learners = {b: {k: make(0) for k, make in MAKERS.items()} for b in BATCHES}
    torch.set_num_threads(1)
    flops = {(k, b): count_flops(learners[b][k], buffers[b].sample()) for b in BATCHES for k in MAKERS}

    steps = len(BATCHES) * len(a.threads) * len(MAKERS) * a.repeats + a.repeats + a.rounds + 2 * a.repeats
    bar = tqdm(total=steps, desc="learner benchmark", unit="repeat", file=sys.stderr, mininterval=0.5)
    configs = [run_config(learners[b], buffers, flops, b, t, a, bar) for t in a.threads for b in BATCHES]
    # the side-by-side runs time as many updates per repeat as the single-process run at 32 x 20
    small_cfg = [c for c in configs if c["batch"] == CODA["batch"]]
    n_side = min(small_cfg, key=lambda c: c["threads"])["new"]["updates_per_repeat"]
    side = run_side_by_side(n_side, flops[("new", CODA["batch"])], a, bar)
    coda = run_coda(data, min(a.threads), a, bar)
    bar.close()
    load_after = os.getloadavg()

    table = []
    for c in configs:
        for k in MAKERS:
            r = c[k]
            table.append({"learner": k, "batch": f"{c['batch']}x{SEQ_LEN}", "threads": c["threads"],
                          "updates_per_s": r["median_updates_per_s"], "ms_per_update": 1e3 * r["median_seconds_per_update"],
                          "gflop_per_update": r["flops_per_update"] / 1e9, "matmul_gflop_s": c["matmul"]["median_rate"] / 1e9,
                          "floor_ms": 1e3 * r["floor_s"], "ratio": r["ratio"]})
    for p in side["per_process"]:
        r = p["new"]
        table.append({"learner": f"new (side by side #{p['rank']})", "batch": f"{side['batch']}x{SEQ_LEN}", "threads": 1,
                      "updates_per_s": r["median_updates_per_s"], "ms_per_update": 1e3 * r["median_seconds_per_update"],
                      "gflop_per_update": r["flops_per_update"] / 1e9, "matmul_gflop_s": p["matmul"]["median_rate"] / 1e9,
                      "floor_ms": 1e3 * r["floor_s"], "ratio": r["ratio"]})

    def find(batch, threads):
        return next((c["new"] for c in configs if c["batch"] == batch and c["threads"] == threads), None)

    big, small = find(256, 2), find(32, 1)
    targets = {"targets": TARGETS,
               "new_256x20_2threads": None if big is None else {
                   "updates_per_s": big["median_updates_per_s"], "ratio": big["ratio"],
                   "met": big["median_updates_per_s"] >= TARGETS["new_256x20_2threads_updates_per_s"]
                   and big["ratio"] <= TARGETS["new_256x20_2threads_ratio_max"]},
               "new_32x20_1thread": None if small is None else {
                   "updates_per_s": small["median_updates_per_s"],
                   "met": small["median_updates_per_s"] >= TARGETS["new_32x20_1thread_updates_per_s"]},
               "coda_over_none": {"ratio": coda["ratio_coda_over_none"],
                                  "met": coda["ratio_coda_over_none"] >= TARGETS["coda_over_none_min"]}}
    result = {
        "benchmark": "MaMuJoCo MADDPG+BC learner: updates/s, FLOP floor, CODA vs none",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([os.path.relpath(sys.argv[0]) if argv is None else "benchmarks/learner.py",
                             *(sys.argv[1:] if argv is None else argv)]),
        "quick": a.quick,
        "settings": {"repeats": a.repeats, "target_repeat_s": a.target_s, "warmup": a.warmup, "threads": a.threads,
                     "generation_rounds": a.rounds, "matmul": f"float32 {MATMUL_SIZE}x{MATMUL_SIZE}, {a.matmul_iters} per measurement",
                     "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")},
        "shapes": {"state": S, "agents": N, "obs": O, "action": A, "seq_len": SEQ_LEN, "batches": list(BATCHES),
                   "data": "random, 20 episodes x 1000 steps"},
        "learners": {
            "new": "torchrl_coda MADDPGBCLoss (window loss, t+1 targets, BRUD on min(Q1,Q2)), GRUActor 64/64 shared "
                   "(fused nn.GRU), TwinCritic 128x128 K=2, Adam 3e-4 x2, SoftUpdate 0.005",
            "update": "rb.sample() + loss + one backward of loss_actor + loss_qvalue + 2 Adam steps + SoftUpdate",
        },
        "flops": "FlopCounterMode over one forward + backward (matmuls only); floor = FLOPs / median matmul rate "
                 "measured between the repeats at the same thread count (mean over its loop); ratio = median time / floor",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
                    "python": platform.python_version(), "torch": torch.__version__, "torchrl": torchrl.__version__,
                    "tensordict": tensordict.__version__},
        "notes": {"load": {"getloadavg_before": list(load_before), "getloadavg_after": list(load_after),
                           "comment": "1/5/15-minute load averages; anything above the machine's cpu_count means "
                                      "the timed processes shared the cores with other work"},
                  "wall_s": time.perf_counter() - t_start},
        "table": table,
        "configs": configs,
        "side_by_side": side,
        "coda": coda,
        "targets": targets,
    }
    os.makedirs(os.path.dirname(os.path.abspath(a.out)) or ".", exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(result, f, indent=1)
    print_table(result)
    print(f"wrote {a.out}")
    return result


def print_table(result: dict) -> None:
    print(f"{'learner':<26}{'batch':>8}{'thr':>5}{'upd/s':>9}{'ms':>9}{'GFLOP':>8}{'GFLOP/s':>9}{'floor ms':>10}{'ratio':>7}")
    for r in result["table"]:
        print(f"{r['learner']:<26}{r['batch']:>8}{r['threads']:>5}{r['updates_per_s']:>9.1f}{r['ms_per_update']:>9.1f}"
              f"{r['gflop_per_update']:>8.2f}{r['matmul_gflop_s']:>9.1f}{r['floor_ms']:>10.2f}{r['ratio']:>7.1f}")
    c = result["coda"]
    m = c["median_updates_per_s"]
    print(f"side by side: {result['side_by_side']['aggregate_updates_per_s']:.1f} updates/s in all")
    print(f"CODA ({c['threads']} thread): round {c['median_generation_round_s']:.2f} s "
          f"({c['transform']['pool_windows']} windows); none {m['none']:.1f}, coda step {m['coda_step_only']:.1f}, "
          f"amortised over {c['transform']['refresh_every']} {m['coda_amortised']:.1f} updates/s; "
          f"coda/none {c['ratio_coda_over_none']:.2f} (target >= {c['target_ratio']})")


if __name__ == "__main__":
    main()
