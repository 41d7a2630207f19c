"""Generation throughput on 1 vs several processes under ``torchrun`` (sharded generation).

Samples ``n`` 2HalfCheetah-shaped trajectories (C = 17 + 2*12 + 2*3 + 1 + 1 = 49 channels,
H = 21 steps, EDM Heun with 40 steps = 79 network calls, the project's width-16 U-Net) with
:func:`torchrl_coda.diffusion.distributed.sample_channels_distributed`: each of the ``W``
processes samples its ``n / W`` trajectories with its own seeded stream, then the shards are
all-gathered so that every process holds all ``n``. Unguided, and guided by the paper's actor
(per-agent Linear 64 -> GRU 64 -> Linear -> tanh, lambda 0.6).

Run without arguments, the script is the driver: for every repeat it launches, one after the
other (interleaved, so that a slow phase of a shared machine hits every arm alike),
``python -m torch.distributed.run --standalone --nproc_per_node W`` of itself for each ``W`` of
``--processes``, with ``--threads-total / W`` threads per process (the same cores for every
``W``), or for each ``PROCESSESxTHREADS`` arm of ``--arms`` (e.g. ``1x2,2x1,1x1``: the last one
separates the processes' effect from the threads'). Each launch times one warm generation per
kind, wall-clock from a barrier before to a barrier after the gather (the slowest rank). Every
repeat is written::

    python benchmarks/distributed_generation.py --n 4096 --repeats 5 --arms 1x2,2x1,1x1 \\
        --out benchmarks/results/distributed_generation.json

Multi-threaded arms suffer badly on cores that other jobs load (each parallel region waits for
its descheduled threads): compare arms on free cores only.

On GPUs: ``--device cuda`` (NCCL, one GPU per process, ``--threads-total`` then only sets the
CPU threads). Weights are untrained: the cost does not depend on them.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import torch


def _args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=4096, help="trajectories per generation (all ranks together)")
    p.add_argument("--repeats", type=int, default=5, help="interleaved launches per process count")
    p.add_argument("--processes", default="1,2", help="comma-separated process counts")
    p.add_argument("--threads-total", type=int, default=os.cpu_count() or 1,
                   help="CPU threads over all processes (each process gets threads_total / W)")
    p.add_argument("--arms", default=None,
                   help="comma-separated PROCESSESxTHREADS arms (e.g. 1x2,2x1,1x1); replaces "
                        "--processes/--threads-total")
    p.add_argument("--horizon", type=int, default=21)
    p.add_argument("--steps", type=int, default=40, help="Heun steps (2 steps - 1 network calls)")
    p.add_argument("--device", default="cpu", help="cpu (gloo) or cuda (NCCL, one GPU per process)")
    p.add_argument("--out", default="benchmarks/results/distributed_generation.json")
    return p.parse_args(argv)


WORKER_ENV = "TORCHRL_CODA_BENCH_WORKER"  # the driver's settings for a worker (JSON), set by launch()


# ------------------------------------------------------------------------ worker (one rank)


def worker(args) -> None:
    import torch.distributed as dist

    from torchrl_coda import DiffusionConfig, PolicyGuidance, TrajectoryDiffusion, TrajectoryLayout
    from torchrl_coda.diffusion.distributed import sample_channels_distributed
    from torchrl_coda.modules import GRUActor, GRUActorConfig

    torch.set_num_threads(args.threads)
    cuda = args.device.startswith("cuda")
    local = int(os.environ.get("LOCAL_RANK", 0))
    if cuda:
        torch.cuda.set_device(local)
    dist.init_process_group("nccl" if cuda else "gloo")
    rank, size = dist.get_rank(), dist.get_world_size()
    device = torch.device("cuda", local) if cuda else torch.device("cpu")

    layout = TrajectoryLayout(n_agents=2, obs_dim=12, action_dim=3, state_dim=17)
    # the paper's network (width 16): the committed throughput was measured with it
    config = DiffusionConfig.paper(horizon=args.horizon, sample_batch_size=max(args.n, 1),
                                   sampler={"num_steps": args.steps})
    model = TrajectoryDiffusion(layout, config, seed=0, device=device).eval()
    g = torch.Generator().manual_seed(0)  # a normaliser fitted on stand-in data, the same on every rank
    fake = torch.randn(20_000, layout.num_channels, generator=g)
    fake[:, layout.action_channels] = torch.rand(20_000, 6, generator=g) * 2 - 1
    fake[:, -1] = 0.0
    model.normalizer.fit(fake.to(device))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        actor = GRUActor(GRUActorConfig(n_agents=2, obs_dim=12, action_dim=3)).to(device)
    kinds = {"unguided": None, "guided": PolicyGuidance(actor, scale=0.6)}

    def run(kind, n, seed):
        dist.barrier()
        if cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        x = sample_channels_distributed(model, n, seed=seed, guidance=kinds[kind])
        if cuda:
            torch.cuda.synchronize()
        dist.barrier()
        seconds = torch.tensor([time.perf_counter() - t0], dtype=torch.float64,
                               device=device if cuda else "cpu")
        dist.all_reduce(seconds, op=dist.ReduceOp.MAX)  # the slowest rank's wall time
        assert x.shape == (n, layout.num_channels, args.horizon)
        return float(seconds.item())

    for kind in kinds:  # warm-up (allocator, first-call costs) at a small batch
        run(kind, 2 * size, args.seed + 1)
    seconds = {kind: run(kind, args.n, args.seed) for kind in kinds}
    if rank == 0:
        with open(args.out, "w") as f:
            json.dump({"world_size": size, "threads_per_process": torch.get_num_threads(),
                       "seconds": seconds}, f)
    dist.destroy_process_group()


# ------------------------------------------------------------------------ driver


def launch(args, processes: int, threads: int, seed: int) -> dict:
    fd, tmp = tempfile.mkstemp(suffix=".json")
    os.close(fd)
    env = {k: v for k, v in os.environ.items()
           if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")}
    env["OMP_NUM_THREADS"] = str(threads)
    # settings go by environment: torchrun would take options after the script that prefix its own
    env[WORKER_ENV] = json.dumps({"threads": threads, "n": args.n, "horizon": args.horizon, "steps": args.steps,
                                  "device": args.device, "seed": seed, "out": tmp})
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(processes),
           os.path.abspath(__file__)]
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"torchrun with {processes} processes failed:\n{proc.stderr[-4000:]}")
        with open(tmp) as f:
            return json.load(f)
    finally:
        os.unlink(tmp)


def main(argv=None) -> dict:
    if WORKER_ENV in os.environ:
        worker(argparse.Namespace(**json.loads(os.environ[WORKER_ENV])))
        return {}
    args = _args(argv)
    if args.arms:
        pairs = [tuple(int(v) for v in a.lower().split("x")) for a in args.arms.split(",")]
    else:
        pairs = [(w, max(1, args.threads_total // w)) for w in (int(v) for v in args.processes.split(","))]
    names = [f"{w}x{t}" for w, t in pairs]
    kinds = ("unguided", "guided")
    runs = {name: [] for name in names}
    load_before = list(os.getloadavg())
    for rep in range(args.repeats):
        for name, (w, t) in zip(names, pairs):
            r = launch(args, w, t, seed=rep)
            runs[name].append(r)
            line = ", ".join(f"{k} {args.n / r['seconds'][k]:.0f} traj/s" for k in kinds)
            print(f"repeat {rep + 1}/{args.repeats}, {w} process(es) x {t} threads: {line}", flush=True)
    arms = {}
    for name, (w, t) in zip(names, pairs):
        arms[name] = {"processes": w, "threads_per_process": runs[name][0]["threads_per_process"]}
        for k in kinds:
            secs = [r["seconds"][k] for r in runs[name]]
            arms[name][k] = {"seconds": secs, "trajectories_per_s": [args.n / s for s in secs],
                             "median_trajectories_per_s": args.n / statistics.median(secs)}
    base = names[0]
    result = {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": {"processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
                    "torch": torch.__version__, "device": args.device,
                    "getloadavg_before": load_before, "getloadavg_after": list(os.getloadavg())},
        "settings": {"arms": names, "n": args.n, "channels": 49, "horizon": args.horizon, "sampler_steps": args.steps,
                     "network_calls": 2 * args.steps - 1, "unet_dim": 16, "guidance": "GRUActor 64/64, lambda 0.6",
                     "repeats": args.repeats,
                     "timing": "one warm generation per launch, barrier to barrier incl. the all_gather, "
                               "slowest rank; launches interleaved over process counts"},
        "arms": arms,
        "speedup_over_first": {name: {k: arms[name][k]["median_trajectories_per_s"]
                                      / arms[base][k]["median_trajectories_per_s"] for k in kinds}
                               for name in names},
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    for name in names:
        print(f"{name} (processes x threads): " + ", ".join(
            f"{k} median {arms[name][k]['median_trajectories_per_s']:.0f} traj/s "
            f"(x{result['speedup_over_first'][name][k]:.2f} over {base})" for k in kinds))
    return result


if __name__ == "__main__":
    main()
