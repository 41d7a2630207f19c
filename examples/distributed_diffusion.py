"""Fit the diffusion model and generate synthetic windows on several processes (torchrun).

    OMP_NUM_THREADS=1 torchrun --standalone --nproc_per_node 2 examples/distributed_diffusion.py --steps 200
    torchrun --standalone --nproc_per_node 8 examples/distributed_diffusion.py --device cuda --steps 10000 --num-windows 65536
    torchrun --standalone --nproc_per_node 8 examples/distributed_diffusion.py --device cuda --autocast bfloat16 ...
    torchrun --nnodes 2 --nproc_per_node 8 --rdzv-backend c10d --rdzv-endpoint host0:29500 --rdzv-id coda \
        examples/distributed_diffusion.py --device cuda ...                       # on each of 2 hosts

Every rank runs this script. It joins the process group (NCCL with ``--device cuda``, gloo on CPU),
builds the same model from the same vault on every rank (``DiffusionConfig``'s defaults, observations
derived from the state by MaMuJoCo's map), fits it with ``DistributedDataParallel``
(``fit(..., distributed=DistributedConfig(seed))``: the global batch of ``--batch-size`` windows is
sharded into one seeded stream per rank; rank 0 writes the checkpoint), then generates ``--n``
windows sharded across the ranks and gathered on every rank (``sample_distributed``), guided by an
(untrained, for the demo) ``GRUActor`` when ``--guidance-scale`` > 0. Rank 0 writes
``<out>.json`` with the fit's losses and the generation's throughput. Without the shared vault it
fits on random-rollout data of the real 2HalfCheetah env.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import torch
import torch.distributed as dist

from torchrl_coda import DiffusionConfig, PolicyGuidance, TrajectoryDiffusion
from torchrl_coda.checkpoint import atomic_write_json
from torchrl_coda.cli import ArgumentParser, check_vault, user_errors
from torchrl_coda.diffusion.distributed import DistributedConfig, sample_distributed
from torchrl_coda.envs.mamujoco_physics import mamujoco_observation_index
from torchrl_coda.modules import GRUActor, GRUActorConfig
from torchrl_coda.utils import resolve_device

VAULT = "../shared/datasets/mamujoco/2halfcheetah.vlt"


def offline_data(vault: str, uid: str, seed: int):
    if Path(vault).exists():
        from torchrl_coda.data import load_vault

        return load_vault(vault, uid)
    from torchrl_coda.envs import make_mamujoco_env

    env = make_mamujoco_env("HalfCheetah", "2x3", seed=seed, max_steps=200)
    data = torch.cat([env.rollout(200, break_when_any_done=True) for _ in range(5)])
    data.set("episode", torch.arange(5).repeat_interleave(200)[: data.shape[0]])
    env.close()
    return data


def main(argv=None) -> dict:
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vault", default=VAULT,
                   help="the vault folder; when it is absent, random-rollout data of the env (default: %(default)s)")
    p.add_argument("--uid", default="Replay", help="the vault's dataset the model is fitted on (default: %(default)s)")
    p.add_argument("--steps", type=int, default=200, help="fit steps (global) (default: %(default)s)")
    p.add_argument("--batch-size", type=int, default=256,
                   help="global batch of windows, sharded across the ranks (default: %(default)s)")
    p.add_argument("--num-windows", type=int, default=1024,
                   help="windows to generate (global; not --n: torchrun would take it as one of its own options) "
                        "(default: %(default)s)")
    p.add_argument("--guidance-scale", type=float, default=0.6,
                   help="λ of the guidance by an untrained GRUActor (0: unguided) (default: %(default)s)")
    p.add_argument("--device", default="cpu",
                   help="cpu (gloo), cuda (NCCL, one GPU per local rank) or auto (default: %(default)s)")
    p.add_argument("--autocast", default=None, choices=["bfloat16"],
                   help="the network's forwards under torch.autocast (DiffusionConfig.autocast; for GPUs) "
                        "(default: none, float32)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the model, the fit's batch streams and the generation (default: %(default)s)")
    p.add_argument("--out", default="runs/distributed_diffusion",
                   help="path prefix of rank 0's <out>.pt checkpoint and <out>.json results (default: %(default)s)")
    a = p.parse_args(argv)
    try:
        if Path(a.vault).exists():  # (an absent vault is the fallback to random rollouts)
            check_vault(a.vault, a.uid, uid_flag="--uid")
        device = resolve_device(a.device)
    except ValueError as err:
        p.error(str(err))
    if device.type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
        device = torch.device("cuda", torch.cuda.current_device())
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    try:
        data = offline_data(a.vault, a.uid, a.seed)  # every rank: the same data
        config = DiffusionConfig(horizon=21, batch_size=a.batch_size, autocast=a.autocast)  # the realistic defaults
        model = TrajectoryDiffusion.from_data(data, config, seed=a.seed, device=device,
                                              observation_index=mamujoco_observation_index())  # derived observations
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        losses = model.fit(steps=a.steps, distributed=DistributedConfig(seed=a.seed), progress=rank == 0,
                           checkpoint_path=f"{a.out}.pt")
        fit_s = time.perf_counter() - t0
        guidance = None
        if a.guidance_scale > 0:
            torch.manual_seed(a.seed)  # the same actor on every rank
            n_agents, obs_dim = data["agent", "observation"].shape[-2:]
            actor = GRUActor(GRUActorConfig(n_agents, obs_dim, data["agent", "action"].shape[-1])).to(device)
            guidance = PolicyGuidance(actor, a.guidance_scale)
        dist.barrier()
        t0 = time.perf_counter()
        windows = sample_distributed(model, a.num_windows, seed=a.seed + 1, guidance=guidance)
        gen_s = time.perf_counter() - t0
        out = {"world_size": world, "device": str(device), "autocast": a.autocast, "fit_steps": a.steps,
               "global_batch": a.batch_size,
               "fit_seconds": fit_s, "losses": losses, "generated": list(windows.batch_size),
               "generation_seconds": gen_s, "windows_per_s": a.num_windows / gen_s}
        if rank == 0:
            atomic_write_json(f"{a.out}.json", out)
            print(f"world {world}: fit {a.steps} steps in {fit_s:.1f} s (last loss {losses[-1]:.4f}); "
                  f"{a.num_windows} windows {list(windows.batch_size)} in {gen_s:.1f} s = {a.num_windows / gen_s:.0f}/s")
        return out
    finally:
        dist.destroy_process_group()


if __name__ == "__main__":
    with user_errors():  # a vault with truncated files: one line, not a traceback
        main()
