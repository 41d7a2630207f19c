"""Sampler cost on 2HalfCheetah-shaped trajectories, against the machine's compute floor and k-diffusion.

Generates ``n`` trajectories of C = 17 + 2*12 + 2*3 + 1 + 1 = 49 channels and H = 20 steps with
EDM's Heun sampler (40 steps = 79 network calls) and the paper's U-Net (width 16, 2 levels), and
times, in one process, with the rows' repeats interleaved (one round = every row once, in order):

* ``bare``             - 79 forwards of the preconditioned network (``EDMPrecond`` around
                         ``TemporalUNet1D``) on one batch, no sampler;
* ``bare_reference``   - the same with the *reference network*: today's U-Net as it was before the
                         fast forward, frozen in ``benchmarks/reference_unet.py`` (same weights);
* ``unguided``         - ``TrajectoryDiffusion.sample_channels`` (sampler + network + inverse
                         normaliser: what a user calls; the network replayed from a trace,
                         ``torchrl_coda/diffusion/traced.py``);
* ``unguided_untraced`` - the same with ``DiffusionConfig(trace_sampling=False)`` (every network
                         call through the module);
* ``guided``           - the same with CODA policy guidance through the paper's actor (per-agent
                         Linear 64 -> GRU 64 -> Linear -> tanh, :class:`GRUActor`, scale 0.6);
* ``k_diffusion``      - k-diffusion's ``sample_heun`` driving the reference network with the same
                         sigmas and churn (S_churn 80, S_min 0.05, S_max 50, S_noise 1.003): the
                         reference sampler + the reference network, end to end. Skipped, and said so
                         in the JSON, when k-diffusion is not installed (it is not a dependency:
                         ``pip install --no-deps k-diffusion==0.1.1``; its optional imports that this
                         benchmark never uses - torchvision, scipy, einops, ... - are stubbed for the
                         import only when absent);
* ``unguided_bf16`` / ``guided_bf16`` (with ``--autocast bfloat16``) - the same as ``unguided`` /
                         ``guided`` with ``DiffusionConfig(autocast="bfloat16")``: the network's
                         forwards under ``torch.autocast`` (untraced; set against the fp32 floor).
                         The JSON adds how far its samples lie from fp32's for the same noise;
* ``fit_steps`` / ``fit_steps_reference`` - 5 EDM-loss forward + backward passes on a batch of
                         ``n`` windows (the paper's training batch is 1000), fast and reference
                         network (no optimiser step: the network's share of a fit step).

With ``--shards S > 1`` (default: ``--threads``), also the same work split into ``S`` shards
(:mod:`torchrl_coda.diffusion.distributed`) that run side by side on ``S`` threads of one intra-op
thread each (``DistributedConfig(num_shards=S, shard_threads=S)``), against the ``T`` intra-op
threads of the rows above (compare at ``S = T``):

* ``unguided_shards`` / ``guided_shards`` - ``sample_channels_distributed`` of the ``n``
                         trajectories, unguided and guided (``unguided_shards_untraced``: without
                         the trace);
* ``fit_shards_loop`` / ``fit_shards_threads`` - 5 steps of ``TrajectoryDiffusion.fit`` (Adam
                         and EMA included) on a global batch of ``n`` windows in ``T`` shards,
                         the shards one after the other at ``T`` intra-op threads, then on threads.

Floors. ``torch.utils.flop_counter.FlopCounterMode`` counts the network's FLOPs per forward on the
reference network (the maths: the fast network does the same multiply-adds, and its count reads
0.4 % more, a matrix-vector product for its LayerNorm variances, less the weight-only products it
caches between calls; both counts are in the JSON), the fit step's
(forward + backward) and the guidance's per step (actor forward + backward). Before every
round a float32 matmul loop (1024^2 on the CPU, 8192^2 on a GPU) measures the machine's rate *at the timing's own thread
count*, so each repeat is set against a rate measured next to it:
``floor = FLOPs / rate`` and ``ratio_i = t_i / floor_i``; the tables use medians over repeats.

Clocks. Every time is taken on the wall clock (what a user waits for) and on the process CPU
clock (``time.process_time``: on cores shared with other jobs it counts only the time this process
ran, so ratios of CPU times are steadier there). The speed targets are read on the wall
clock on free cores; on loaded cores read the CPU-clock ratios beside them.

Weights are untrained but perturbed (seeded) so that the zero-initialised output layer is not
zero: the cost does not depend on them, and the JSON records ``max |D - D_reference|`` on the
benchmark batch (the two networks compute the same function).

    python benchmarks/sampler.py --out benchmarks/results/sampler.json
    OMP_NUM_THREADS=1 python benchmarks/sampler.py --threads 1 --n 200 --repeats 3 --out /tmp/s.json
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import datetime
import importlib
import importlib.abc
import importlib.machinery
import importlib.metadata
import importlib.util
import json
import os
import platform
import statistics
import sys
import time
import types
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from reference_unet import reference_denoiser_like  # noqa: E402

from torchrl_coda import DiffusionConfig, PolicyGuidance, TrajectoryDiffusion, TrajectoryLayout  # noqa: E402
from torchrl_coda.diffusion.distributed import DistributedConfig, sample_channels_distributed  # noqa: E402
from torchrl_coda.diffusion.loss import edm_loss  # noqa: E402
from torchrl_coda.diffusion.schedule import karras_sigmas  # noqa: E402
from torchrl_coda.modules import GRUActor, GRUActorConfig  # noqa: E402

# k-diffusion's own imports that its samplers never use; stubbed only while it imports, when absent
K_DIFFUSION_OPTIONAL = ("accelerate", "clean_fid", "cleanfid", "clip", "dctorch", "einops", "jsonmerge",
                        "kornia", "safetensors", "scipy", "skimage", "torchdiffeq", "torchsde",
                        "torchvision", "wandb")
FIT_STEPS = 5  # EDM loss forward + backward steps per timed fit repeat
TARGETS = {"unguided_over_floor": 3.0, "k_diffusion_over_unguided": 2.0,
           "guided_over_unguided_over_floor_ratio": 1.1, "unguided_shards_over_floor": 3.0,
           "k_diffusion_over_unguided_shards": 2.0}


class _StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Import hook answering the listed (absent) top-level packages with empty stub modules."""

    def __init__(self, names: set[str]):
        self.names, self.used = names, set()

    def find_spec(self, fullname, path, target=None):
        if fullname.split(".")[0] in self.names:
            return importlib.machinery.ModuleSpec(fullname, self)
        return None

    def create_module(self, spec):
        class Missing:  # any name read from the stub: a placeholder that fails when used
            def __init__(self, *args, **kwargs):
                raise ImportError(f"{spec.name} is a stub: k-diffusion's samplers do not need it")

        def getattr_(attr):
            if attr.startswith("__"):
                raise AttributeError(attr)
            return Missing

        module = types.ModuleType(spec.name)
        module.__path__ = []
        module.__getattr__ = getattr_
        self.used.add(spec.name.split(".")[0])
        return module

    def exec_module(self, module):
        pass


def import_k_diffusion_sampling():
    """``(k_diffusion.sampling, note)``, or ``(None, why not)``; leaves no stub behind in ``sys.modules``."""
    if importlib.util.find_spec("k_diffusion") is None:
        return None, "k-diffusion is not installed (pip install --no-deps k-diffusion==0.1.1); row skipped"
    finder = _StubFinder({n for n in K_DIFFUSION_OPTIONAL if importlib.util.find_spec(n) is None})
    sys.meta_path.insert(0, finder)
    try:
        import k_diffusion.sampling as kds
    except Exception as err:  # an incompatible version: say so and skip the row
        return None, f"k-diffusion did not import ({err!r}); row skipped"
    finally:
        sys.meta_path.remove(finder)
        for name in [m for m in sys.modules if m.split(".")[0] in finder.names]:
            del sys.modules[name]
    version = importlib.metadata.version("k-diffusion")
    return kds, f"k-diffusion {version}, imported with stubs for {sorted(finder.used)} (never called)"


def matmul_rate(device: torch.device = torch.device("cpu"), repeats: int = 3) -> dict:
    """float32 GEMM rate in FLOP/s, best of ``repeats``, on the wall and the process CPU clocks.

    1024^2 on the CPU; on a GPU 8192^2, 10 products per repeat, synchronised (at the backend's
    fp32 setting: ``torch.backends.cuda.matmul.allow_tf32``, recorded in the JSON).
    """
    size, reps = (8192, 10) if device.type == "cuda" else (1024, 1)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    a, b = torch.randn(size, size, device=device), torch.randn(size, size, device=device)
    a @ b
    sync()
    wall = cpu = float("inf")
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        for _ in range(reps):
            a @ b
        sync()
        wall, cpu = min(wall, time.perf_counter() - t), min(cpu, time.process_time() - c)
    flops = 2 * size**3 * reps
    return {"wall": flops / wall, "cpu": flops / max(cpu, 1e-9)}


def timed(fn, sync) -> dict:
    t, c = time.perf_counter(), time.process_time()
    fn()
    sync()
    return {"wall": time.perf_counter() - t, "cpu": time.process_time() - c}


def interleaved_rounds(rows: dict, repeats: int, device: torch.device, sync) -> tuple[dict, list]:
    """Every row once as a warm-up, then ``repeats`` rounds of every row in order, each round
    after a matmul rate measured at the same thread count: ``(times per row, rates)``."""
    for fn in rows.values():  # warm-up (allocator, oneDNN primitive caches, cuDNN algorithm choice)
        fn()
        sync()
    times = {k: [] for k in rows}
    rates = []
    for _ in range(repeats):
        rates.append(matmul_rate(device))
        for name, fn in rows.items():
            times[name].append(timed(fn, sync))
    return times, rates


def bare_forwards(module, x: torch.Tensor, sigma: torch.Tensor, calls: int):
    """A timed row: ``calls`` forwards of ``module(x, sigma)`` without autograd, no sampler."""
    def run():
        with torch.no_grad():
            for _ in range(calls):
                module(x, sigma)
    return run


def k_diffusion_heun(kds, denoiser, shape: tuple, sigmas32: torch.Tensor, s, device: torch.device):
    """A timed row: k-diffusion's ``sample_heun`` driving ``denoiser`` with the sampler config ``s``'s
    churn (its churn noise comes from the global RNG, seeded here)."""
    def run():
        torch.manual_seed(0)
        latents = torch.randn(*shape, device=device) * sigmas32[0]
        kds.sample_heun(denoiser, latents, sigmas32, s_churn=s.S_churn, s_tmin=s.S_min, s_tmax=s.S_max,
                        s_noise=s.S_noise, disable=True)
    return run


def benchmark_model(n: int, horizon: int, device: torch.device, network: str = "paper"):
    """``(layout, config, model)``: the benchmark's 2HalfCheetah-shaped ``TrajectoryDiffusion``.

    ``network="paper"``: the paper's settings (``DiffusionConfig.paper``: width 16, 2 levels, N = 40,
    all 49 channels);
    ``"mamujoco"``: the MaMuJoCo generator's defaults (``MaMuJoCoTrainConfig``'s ``diffusion_*``:
    its width (96; 64 in the committed sampler_mamujoco.json), z-score normaliser, observations derived from
    the state, 25 channels).
    ``sample_batch_size = n``. Untrained, but its weights are perturbed (seeded) so that the
    zero-initialised output layer is not zero, and its normaliser is fitted on stand-in data
    (actions in bounds).
    """
    index = None
    if network == "mamujoco":
        from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, diffusion_config

        config = dataclasses.replace(diffusion_config(MaMuJoCoTrainConfig(seq_len=horizon - 1)), sample_batch_size=n)
        index = [[4, 13, 3, 12, 2, 11, 5, 0, 1, 8, 9, 10], [7, 16, 6, 15, 5, 14, 2, 0, 1, 8, 9, 10]]
    elif network == "paper":
        config = DiffusionConfig.paper(horizon=horizon, sample_batch_size=n)
    else:
        raise ValueError(f"unknown --network {network!r}: 'paper' or 'mamujoco'")
    layout = TrajectoryLayout(n_agents=2, obs_dim=12, action_dim=3, state_dim=17, observation_index=index)
    model = TrajectoryDiffusion(layout, config, device=device, seed=0).eval()
    with torch.no_grad():
        gen = torch.Generator().manual_seed(1)
        for param in model.ema.module.parameters():
            param.add_(0.05 * torch.randn(param.shape, generator=gen).to(device))
    fake = torch.randn(20_000, layout.num_channels)
    fake[:, layout.action_channels] = torch.rand(20_000, 6) * 2 - 1
    fake[:, -1] = 0.0
    model.normalizer.fit(fake.to(device))
    return layout, config, model


def main() -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=1000, help="trajectories per run")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--repeats", type=int, default=7, help="interleaved rounds")
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--shards", type=int, default=None,
                   help="shards on threads for the *_shards rows (default: --threads; 1: no such rows)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--autocast", default=None, choices=["bfloat16"],
                   help="also time unguided/guided sampling with DiffusionConfig(autocast=...) (rows *_bf16)")
    p.add_argument("--network", default="paper", choices=["paper", "mamujoco"],
                   help="paper: DiffusionConfig.paper() (width 16, 49 channels); mamujoco: the MaMuJoCo generator, "
                        "DiffusionConfig's defaults with observations derived (width 96, 25 channels)")
    p.add_argument("--out", default="benchmarks/results/sampler.json")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    load_before = os.getloadavg()

    layout, config, model = benchmark_model(args.n, args.horizon, device, args.network)
    actor = GRUActor(GRUActorConfig(n_agents=2, obs_dim=12, action_dim=3)).to(device)
    guidance = PolicyGuidance(actor, scale=0.6)
    kds, kd_note = import_k_diffusion_sampling()

    c, h, n = layout.num_channels, config.horizon, args.n
    s = config.sampler
    sigmas = karras_sigmas(s.num_steps, s.sigma_min, s.sigma_max, s.rho).to(device)
    sigmas32 = sigmas.float()  # k-diffusion's schedules are float32 (float64 would promote its state)
    calls = 2 * s.num_steps - 1
    net = model.ema.module
    ref = reference_denoiser_like(net).requires_grad_(False)
    x = torch.randn(n, c, h, device=device)
    sigma = torch.full((n,), 1.0, device=device)
    with torch.no_grad():
        max_diff = float((net(x, sigma) - ref(x, sigma)).abs().max())
        flops = {}
        for name, module in (("network", net), ("reference_network", ref)):
            with FlopCounterMode(display=False) as counter:
                module(x, sigma)
            flops[name] = counter.get_total_flops()
    # training: EDM loss forward + backward on a batch of n windows (no optimiser step)
    trainee = model.denoiser
    trainee.load_state_dict(net.state_dict())
    trainee_ref = reference_denoiser_like(trainee)
    y = torch.randn(n, c, h, device=device)

    def fit_steps(module):
        def run():
            g = torch.Generator(device=device).manual_seed(0)
            for _ in range(FIT_STEPS):
                module.zero_grad(set_to_none=True)
                edm_loss(module, y, config.loss, generator=g).backward()
        return run

    for name, module in (("fit_step", trainee), ("fit_step_reference", trainee_ref)):
        with FlopCounterMode(display=False) as counter:
            edm_loss(module, y, config.loss, generator=torch.Generator(device=device).manual_seed(0)).backward()
        flops[name] = counter.get_total_flops()
    with FlopCounterMode(display=False) as counter:  # one guided step: actor forward + backward
        guidance.step_hook(layout, model.normalizer)(x, x, sigma, 0, s.num_steps)
    flops_guidance_step = counter.get_total_flops()
    guided_steps = s.num_steps - 1  # the schedule gives the last step no guidance

    def stream():  # the noise drawn on the model's device (a CPU stream would dominate a GPU run)
        return torch.Generator(device=device).manual_seed(0)

    untraced = copy.deepcopy(model)  # the same weights, every denoiser call through the module
    untraced.config = dataclasses.replace(model.config, trace_sampling=False)
    mixed = None
    if args.autocast:  # the same weights, the network's forwards under torch.autocast
        mixed = copy.deepcopy(model)
        mixed.config = dataclasses.replace(model.config, autocast=args.autocast)

    def unguided(m=model):
        m.sample_channels(n, generator=stream())

    def guided():
        model.sample_channels(n, guidance=guidance, generator=stream())

    rows = {"bare": bare_forwards(net, x, sigma, calls), "bare_reference": bare_forwards(ref, x, sigma, calls),
            "unguided": unguided,
            "unguided_untraced": lambda: unguided(untraced), "guided": guided,
            "fit_steps": fit_steps(trainee), "fit_steps_reference": fit_steps(trainee_ref)}
    if kds is not None:  # the reference sampler + the reference network, end to end
        rows["k_diffusion"] = k_diffusion_heun(kds, ref, (n, c, h), sigmas32, s, device)
    if mixed is not None:
        rows["unguided_bf16"] = lambda: unguided(mixed)
        rows["guided_bf16"] = lambda: mixed.sample_channels(n, guidance=guidance, generator=stream())
    shards = args.shards or torch.get_num_threads()
    if shards > 1 and device.type == "cpu":  # the same work as S shards on S threads of one intra-op thread
        on_threads = DistributedConfig(seed=0, num_shards=shards, shard_threads=shards)
        in_a_loop = DistributedConfig(seed=0, num_shards=shards)
        rows["unguided_shards"] = lambda: sample_channels_distributed(model, n, seed=0, config=on_threads)
        rows["guided_shards"] = lambda: sample_channels_distributed(model, n, seed=0, config=on_threads,
                                                                    guidance=guidance)
        rows["unguided_shards_untraced"] = lambda: sample_channels_distributed(untraced, n, seed=0, config=on_threads)
        fitter = TrajectoryDiffusion(layout, dataclasses.replace(config, batch_size=n - n % shards),
                                     device=device, seed=0)
        fitter.denoiser.load_state_dict(trainee.state_dict())
        fitter.normalizer.load_state_dict(model.normalizer.state_dict())
        with torch.no_grad():  # windows in the data's units (actions in bounds) to fit on
            fitter.prepare_data(layout.from_channels(model.sample_channels(2 * n, generator=torch.Generator().manual_seed(2))))
        rows["fit_shards_loop"] = lambda: fitter.fit(steps=FIT_STEPS, distributed=in_a_loop, progress=False)
        rows["fit_shards_threads"] = lambda: fitter.fit(steps=FIT_STEPS, distributed=on_threads, progress=False)
    times, rates = interleaved_rounds(rows, args.repeats, device, sync)
    load_after = os.getloadavg()

    # floors from the maths' FLOPs, the reference network's count (the fast network does the same
    # multiply-adds, plus a 0.4 % matrix-vector product for the LayerNorm variances)
    f_net = flops["reference_network"]
    floor_flops = {"unguided": f_net * calls, "guided": f_net * calls + flops_guidance_step * guided_steps}
    floor_flops["bare"] = floor_flops["bare_reference"] = floor_flops["k_diffusion"] = floor_flops["unguided"]
    floor_flops["fit_steps"] = floor_flops["fit_steps_reference"] = flops["fit_step_reference"] * FIT_STEPS
    floor_flops["unguided_shards"], floor_flops["guided_shards"] = floor_flops["unguided"], floor_flops["guided"]
    floor_flops["unguided_untraced"] = floor_flops["unguided_shards_untraced"] = floor_flops["unguided"]
    floor_flops["fit_shards_loop"] = floor_flops["fit_shards_threads"] = floor_flops["fit_steps"]  # + Adam, EMA
    floor_flops["unguided_bf16"], floor_flops["guided_bf16"] = floor_flops["unguided"], floor_flops["guided"]  # fp32 floors

    def med(values):
        return statistics.median(values)

    clocks = ("wall", "cpu")
    seconds = {k: {cl: med([t[cl] for t in v]) for cl in clocks} for k, v in times.items()}
    rate = {cl: med([r[cl] for r in rates]) for cl in clocks}
    over_floor = {  # median over repeats of t_i / floor_i, floor_i from the rate measured before repeat i
        k: {cl: med([t[cl] * r[cl] / floor_flops[k] for t, r in zip(v, rates)]) for cl in clocks}
        for k, v in times.items()
    }

    def per_repeat_ratio(a, b):
        return {cl: med([ta[cl] / tb[cl] for ta, tb in zip(times[a], times[b])]) for cl in clocks}

    floor_ratio = floor_flops["guided"] / floor_flops["unguided"]
    ratios = {
        "unguided_over_floor": over_floor["unguided"],
        "guided_over_floor": over_floor["guided"],
        "bare_over_floor": over_floor["bare"],
        "bare_reference_over_floor": over_floor["bare_reference"],
        "bare_reference_over_bare": per_repeat_ratio("bare_reference", "bare"),
        "unguided_over_bare": per_repeat_ratio("unguided", "bare"),
        "untraced_over_traced": per_repeat_ratio("unguided_untraced", "unguided"),
        "fit_steps_reference_over_fit_steps": per_repeat_ratio("fit_steps_reference", "fit_steps"),
        "guided_over_unguided": per_repeat_ratio("guided", "unguided"),
        "floor_guided_over_floor_unguided": floor_ratio,
        "guided_over_unguided_over_floor_ratio": {
            cl: v / floor_ratio for cl, v in per_repeat_ratio("guided", "unguided").items()},
    }
    if "k_diffusion" in times:
        ratios["k_diffusion_over_unguided"] = per_repeat_ratio("k_diffusion", "unguided")
        ratios["k_diffusion_over_floor"] = over_floor["k_diffusion"]
    if mixed is not None:  # > 1: bfloat16 is faster; its samples against fp32's for the same noise
        ratios["unguided_over_unguided_bf16"] = per_repeat_ratio("unguided", "unguided_bf16")
        ratios["guided_over_guided_bf16"] = per_repeat_ratio("guided", "guided_bf16")
        if "k_diffusion" in times:
            ratios["k_diffusion_over_unguided_bf16"] = per_repeat_ratio("k_diffusion", "unguided_bf16")
        with torch.no_grad():
            a32 = model.sample_channels(n, generator=stream(), normalized=True)
            a16 = mixed.sample_channels(n, generator=stream(), normalized=True)
        bf16_vs_fp32 = {"max_abs_diff_normalised": float((a16 - a32).abs().max()),
                        "max_abs_diff_channel_mean": float((a16.mean((0, 2)) - a32.mean((0, 2))).abs().max()),
                        "max_abs_diff_channel_std": float((a16.std((0, 2)) - a32.std((0, 2))).abs().max())}
    if "unguided_shards" in times:
        ratios["unguided_shards_over_floor"] = over_floor["unguided_shards"]
        ratios["guided_shards_over_floor"] = over_floor["guided_shards"]
        ratios["unguided_over_unguided_shards"] = per_repeat_ratio("unguided", "unguided_shards")
        ratios["guided_over_guided_shards"] = per_repeat_ratio("guided", "guided_shards")
        ratios["shards_untraced_over_traced"] = per_repeat_ratio("unguided_shards_untraced", "unguided_shards")
        ratios["fit_shards_loop_over_fit_shards_threads"] = per_repeat_ratio("fit_shards_loop", "fit_shards_threads")
        ratios["guided_shards_over_unguided_shards_over_floor_ratio"] = {
            cl: v / floor_ratio for cl, v in per_repeat_ratio("guided_shards", "unguided_shards").items()}
        if "k_diffusion" in times:
            ratios["k_diffusion_over_unguided_shards"] = per_repeat_ratio("k_diffusion", "unguided_shards")

    result = {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": {"processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
                    "threads": torch.get_num_threads(), "device": str(device), "torch": torch.__version__,
                    "cuda_device": torch.cuda.get_device_name() if device.type == "cuda" else None,
                    "tf32": {"matmul": torch.backends.cuda.matmul.allow_tf32,
                             "cudnn": torch.backends.cudnn.allow_tf32} if device.type == "cuda" else None},
        "notes": {"load": {"getloadavg_before": load_before, "getloadavg_after": load_after},
                  "k_diffusion": kd_note,
                  "timing": "rows interleaved per round; an fp32 matmul rate (1024^2 CPU, 8192^2 GPU) measured before "
                            "every round at the same thread count; medians over rounds",
                  "max_abs_diff_network_vs_reference": max_diff,
                  "autocast": args.autocast,
                  "bf16_vs_fp32_samples": bf16_vs_fp32 if mixed is not None else None},
        "shape": {"network": args.network, "n": n, "channels": c, "horizon": h, "sampler_steps": s.num_steps, "network_calls": calls,
                  "guided_steps": guided_steps, "shards_on_threads": shards if "unguided_shards" in times else None,
                  "unet_dim": config.unet.dim,
                  "unet_levels": len(config.unet.dim_mults), "parameters": sum(q.numel() for q in net.parameters())},
        "flops_per_forward": flops["reference_network"],
        "flops_per_forward_fast_network_counted": flops["network"],
        "flops_per_fit_step": flops["fit_step_reference"],
        "flops_per_fit_step_fast_network_counted": flops["fit_step"],
        "flops_guidance_per_step": flops_guidance_step,
        "matmul_flops_per_s": rate,
        "seconds": seconds,
        "trajectories_per_s": {k: n / v["wall"] for k, v in seconds.items()
                               if k in ("unguided", "guided", "k_diffusion", "unguided_shards", "guided_shards",
                                        "unguided_bf16", "guided_bf16")},
        "compute_floor_seconds": {k: {cl: v / rate[cl] for cl in clocks} for k, v in floor_flops.items()},
        "ratios": ratios,
        "targets": TARGETS,
        "all_seconds": times,
        "all_matmul_flops_per_s": rates,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)

    print(f"{kd_note}\nnetwork: {f_net / 1e9:.3f} GFLOP per forward on the batch; matmul "
          f"{rate['wall'] / 1e9:.0f} GFLOP/s wall, {rate['cpu'] / 1e9:.0f} cpu ({torch.get_num_threads()} threads); "
          f"max |D - D_ref| = {max_diff:.2e}")
    print(f"{'row':>15} {'wall s':>8} {'cpu s':>8} {'wall/floor':>11} {'cpu/floor':>10}")
    for k in times:
        print(f"{k:>15} {seconds[k]['wall']:8.3f} {seconds[k]['cpu']:8.3f} {over_floor[k]['wall']:11.2f} "
              f"{over_floor[k]['cpu']:10.2f}")
    for k, v in ratios.items():
        target = f"  (target {'>=' if k.startswith('k_diffusion_over') else '<='} {TARGETS[k]})" if k in TARGETS else ""
        shown = f"wall {v['wall']:.2f}  cpu {v['cpu']:.2f}" if isinstance(v, dict) else f"{v:.2f}"
        print(f"{k:>40}: {shown}{target}")
    return result


if __name__ == "__main__":
    main()
