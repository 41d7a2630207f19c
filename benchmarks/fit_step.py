"""One diffusion fit step of the MaMuJoCo generator, against its FLOP floor: im2col against conv2d.

A fit step is ``TrajectoryDiffusion``'s training step on one batch: the EDM loss's forward and
backward through the default MaMuJoCo network (width 96, 25 channels, H = 21, batch 256: what
``examples/mamujoco_fit_diffusion.py`` runs 8000 times), then the gradient clip, the Adam step and the
EMA update (:func:`torchrl_coda.diffusion.fitting.apply_gradients`). Two rows, their repeats
interleaved in one process (one round = each row once, after a matmul rate measured beside it):

* ``im2col`` - the temporal convolutions as one matrix product of the stacked time shifts
  (``unet1d.CPU_TRAINING_CONV = "im2col"``, the default on the CPU);
* ``conv2d`` - the same convolutions through ``conv2d``'s channels-last kernel and its backward
  (``CPU_TRAINING_CONV = "conv2d"``, the sampling path's kernel and the fit's before).

The floor is the step's FLOPs (``FlopCounterMode``: forward + backward; the optimiser's few
element-wise passes are not counted) over the float32 matmul rate of the round. Each repeat's time
is on the wall and the process CPU clocks (on shared cores read the CPU clock); the JSON keeps every
repeat, the medians and ``conv2d / im2col`` per round.

    OMP_NUM_THREADS=1 python benchmarks/fit_step.py --out benchmarks/results/fit_step_w96.json
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from realism_ablation import _cpu_name  # noqa: E402  (the other benchmarks' helpers)
from sampler import benchmark_model, matmul_rate, timed  # noqa: E402

import torchrl_coda.diffusion.unet1d as unet1d  # noqa: E402
from torchrl_coda.diffusion.fitting import apply_gradients  # noqa: E402
from torchrl_coda.diffusion.loss import edm_loss  # noqa: E402
from torchrl_coda.checkpoint import atomic_write_json  # noqa: E402

ROWS = ("im2col", "conv2d")


def fit_steps(model, batch: torch.Tensor, steps: int):
    """A timed row: ``steps`` training steps (loss forward + backward, clip, Adam, EMA) on ``batch``."""
    def run():
        g = torch.Generator().manual_seed(0)
        for _ in range(steps):
            loss = edm_loss(model.denoiser, batch, model.config.loss, generator=g)
            model.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            apply_gradients(model)
    return run


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=256, help="windows per step (default 256, the fit's batch)")
    p.add_argument("--steps", type=int, default=3, help="fit steps per timed repeat (default 3)")
    p.add_argument("--repeats", type=int, default=5, help="interleaved rounds (default 5)")
    p.add_argument("--threads", type=int, default=1, help="intra-op threads (default 1)")
    p.add_argument("--out", default="benchmarks/results/fit_step_w96.json", help="results JSON "
                   "(default: benchmarks/results/fit_step_w96.json)")
    args = p.parse_args(argv)
    if args.batch < 1 or args.steps < 1 or args.repeats < 1:
        raise SystemExit("--batch, --steps and --repeats must be >= 1")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    layout, config, model = benchmark_model(args.batch, 21, torch.device("cpu"), "mamujoco")
    model.denoiser.train()
    batch = torch.randn(args.batch, layout.num_channels, config.horizon)

    with FlopCounterMode(display=False) as counter:
        edm_loss(model.denoiser, batch, config.loss, generator=torch.Generator().manual_seed(0)).backward()
    step_flops = counter.get_total_flops()
    model.optimizer.zero_grad(set_to_none=True)

    # the two rows take the same maths: check their gradients agree before timing them
    grads = {}
    for name in ROWS:
        unet1d.CPU_TRAINING_CONV = name
        model.denoiser.zero_grad(set_to_none=True)
        edm_loss(model.denoiser, batch, config.loss, generator=torch.Generator().manual_seed(3)).backward()
        grads[name] = torch.cat([q.grad.flatten() for q in model.denoiser.parameters()])
    grad_diff = float((grads["im2col"] - grads["conv2d"]).norm() / grads["conv2d"].norm())
    model.optimizer.zero_grad(set_to_none=True)

    load_before = os.getloadavg()
    run = fit_steps(model, batch, args.steps)
    times, rates = {k: [] for k in ROWS}, []
    try:
        for name in ROWS:  # warm-up
            unet1d.CPU_TRAINING_CONV = name
            run()
        for _ in range(args.repeats):
            rates.append(matmul_rate())
            for name in ROWS:
                unet1d.CPU_TRAINING_CONV = name
                times[name].append(timed(run, lambda: None))
    finally:
        unet1d.CPU_TRAINING_CONV = "im2col"
    floor = [step_flops * args.steps / r["wall"] for r in rates]
    floor_cpu = [step_flops * args.steps / r["cpu"] for r in rates]
    rows = {}
    for name in ROWS:
        wall = [t["wall"] / f for t, f in zip(times[name], floor)]
        cpu = [t["cpu"] / f for t, f in zip(times[name], floor_cpu)]
        rows[name] = {"seconds_per_step": statistics.median(t["wall"] for t in times[name]) / args.steps,
                      "floor_ratio_wall": statistics.median(wall), "floor_ratio_cpu": statistics.median(cpu),
                      "repeats": times[name]}
    speedup = [c["cpu"] / i["cpu"] for c, i in zip(times["conv2d"], times["im2col"])]
    out = {"network": {"width": config.unet.dim, "channels": layout.num_channels, "horizon": config.horizon,
                       "batch": args.batch},
           "step_gflop": step_flops / 1e9, "steps_per_repeat": args.steps, "threads": args.threads,
           "matmul_rates_gflops": [{k: v / 1e9 for k, v in r.items()} for r in rates],
           "gradient_relative_difference": grad_diff, "rows": rows,
           "conv2d_over_im2col_cpu": {"median": statistics.median(speedup), "per_round": speedup},
           "load_before": load_before, "load_after": os.getloadavg(), "cpu": _cpu_name()}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, out)
    for name in ROWS:
        r = rows[name]
        print(f"{name:7s} {r['seconds_per_step']:.3f} s/step  {r['floor_ratio_wall']:.2f} x floor (wall), "
              f"{r['floor_ratio_cpu']:.2f} x (CPU clock)")
    print(f"conv2d / im2col (CPU clock, median over rounds): {out['conv2d_over_im2col_cpu']['median']:.2f}; "
          f"{out['step_gflop']:.1f} GFLOP per step; gradients differ by {grad_diff:.1e} (relative)")
    return out


if __name__ == "__main__":
    main()
