"""Sampler cost on 2HalfCheetah-shaped trajectories, against the machine's compute floor.

Generates ``n`` trajectories of C = 17 + 2*12 + 2*3 + 1 + 1 = 49 channels and H = 20 steps with
EDM's Heun sampler (40 steps = 79 network calls) and the paper's U-Net (width 16, 2 levels):

* ``unguided``  - ``TrajectoryDiffusion.sample_channels``;
* ``guided``    - the same with CODA policy guidance through the paper's actor
                  (per-agent Linear 64 -> GRU 64 -> Linear -> tanh, :class:`GRUActor`);
* ``bare``      - 79 plain forwards of the preconditioned network on the same batch.

It also counts the network's FLOPs per forward (``torch.utils.flop_counter``) and measures the
float32 matmul rate, so that each time is printed beside the compute floor
``total FLOPs / matmul rate``. Weights are untrained: the cost does not depend on them.

    python benchmarks/sampler.py --out benchmarks/results/sampler.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from torchrl_coda import DiffusionConfig, PolicyGuidance, TrajectoryDiffusion, TrajectoryLayout
from torchrl_coda.modules import GRUActor, GRUActorConfig


def matmul_rate(size: int = 2048, repeats: int = 10) -> float:
    """Measured float32 GEMM rate in FLOP/s (best of ``repeats``)."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * size**3 / best


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=1000, help="trajectories per run")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--out", default="benchmarks/results/sampler.json")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    layout = TrajectoryLayout(n_agents=2, obs_dim=12, action_dim=3, state_dim=17)
    config = DiffusionConfig(horizon=20, sample_batch_size=args.n)  # paper: width 16, 2 levels, N = 40
    model = TrajectoryDiffusion(layout, config).eval()
    # a normaliser fitted on stand-in data (uniform actions, Gaussian observations)
    fake = torch.randn(20_000, layout.num_channels)
    fake[:, layout.action_channels] = torch.rand(20_000, 6) * 2 - 1
    fake[:, -1] = 0.0
    model.normalizer.fit(fake)
    actor = GRUActor(GRUActorConfig(n_agents=2, obs_dim=12, action_dim=3))
    guidance = PolicyGuidance(actor, scale=0.6)

    c, h, n = layout.num_channels, config.horizon, args.n
    net = model.ema.module
    x = torch.randn(n, c, h)
    sigma = torch.full((n,), 1.0)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        net(x, sigma)
    flops_forward = counter.get_total_flops()
    calls = 2 * config.sampler.num_steps - 1

    def bare():
        with torch.no_grad():
            for i in range(calls):
                net(x, sigma)

    def unguided():
        model.sample_channels(n, generator=torch.Generator().manual_seed(0))

    def guided():
        model.sample_channels(n, guidance=guidance, generator=torch.Generator().manual_seed(0))

    # guidance cost alone: one actor forward + backward through the inverse normaliser per step
    with FlopCounterMode(display=False) as counter:
        hook = guidance.step_hook(layout, model.normalizer)
        hook(x, x, sigma, 0, config.sampler.num_steps)
    flops_guidance_step = counter.get_total_flops()

    unguided()  # warm-up
    # interleaved repeats, best of each: slow phases of a shared machine hit all three alike
    times = {"bare": [], "unguided": [], "guided": []}
    for _ in range(args.repeats):
        for name, fn in (("bare", bare), ("unguided", unguided), ("guided", guided)):
            times[name].append(best_of(fn, 1))
    t_bare, t_unguided, t_guided = (min(times[k]) for k in ("bare", "unguided", "guided"))
    rate = matmul_rate()
    floor_unguided = flops_forward * calls / rate
    floor_guided = (flops_forward * calls + flops_guidance_step * (config.sampler.num_steps - 1)) / rate

    result = {
        "machine": {"processor": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
                    "torch": torch.__version__},
        "shape": {"n": n, "channels": c, "horizon": h, "sampler_steps": config.sampler.num_steps,
                  "network_calls": calls, "unet_dim": config.unet.dim, "unet_levels": len(config.unet.dim_mults),
                  "parameters": sum(p.numel() for p in net.parameters())},
        "flops_per_forward": flops_forward,
        "flops_guidance_per_step": flops_guidance_step,
        "matmul_flops_per_s": rate,
        "seconds": {"bare_forwards": t_bare, "unguided": t_unguided, "guided": t_guided},
        "all_seconds": times,
        "compute_floor_seconds": {"unguided": floor_unguided, "guided": floor_guided},
        "ratios": {
            "sampler_over_bare": t_unguided / t_bare,
            "guided_over_unguided": t_guided / t_unguided,
            "unguided_over_floor": t_unguided / floor_unguided,
        },
        "targets": {"sampler_over_bare": 1.1, "guided_over_unguided": 1.3, "unguided_over_floor": 5.0},
        "reference_not_rerun_here": {
            "note": "figures quoted in the issue for these 2 cores; not re-measured here because "
                    "k-diffusion and denoising-diffusion-pytorch import torchvision, which does not "
                    "import beside the torch 2.13 CPU wheel",
            "lucidrains_ElucidatedDiffusion_Unet1D_dim16_seconds": 24.0,
            "k_diffusion_sample_heun_width16_seconds": 3.1,
            "their_compute_floor_seconds": 0.35,
        },
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"network: {flops_forward / 1e9:.3f} GFLOP per forward on the batch, matmul {rate / 1e9:.0f} GFLOP/s")
    for k in ("bare_forwards", "unguided", "guided"):
        floor = floor_guided if k == "guided" else floor_unguided
        print(f"{k:>14}: {result['seconds'][k]:.3f} s   (compute floor {floor:.3f} s)")
    for k, v in result["ratios"].items():
        print(f"{k:>22}: {v:.2f}  (target <= {result['targets'][k]})")
    return result


if __name__ == "__main__":
    main()
