"""Updates/s of a MADDPG+BC training step with and without ``CODATransform`` (2HalfCheetah shapes).

Step: sample a batch of 256 windows of 20 steps from a ``TensorDictReplayBuffer``
(``SliceSampler``), ``MADDPGBCLoss`` (per-agent GRU actor 64/64, twin centralised critics
256x256, BRUD actor update), backward, two Adam steps, ``SoftUpdate``. Data: random
2HalfCheetah-shaped transitions (state 17, 2 agents x obs 12, act 3; 20 episodes of 1000 steps).

With CODA, the buffer has ``CODATransform(ratio=0.5)`` appended: every batch gets 128 synthetic
windows from the pool, and the pool (the default 1000 trajectories, policy-guided toward the
live GRU actor) is regenerated every ``refresh_every`` samples (the transform's default, 1000).
The diffusion model has the paper's MaMuJoCo size (width 16, 2 levels, 40 Heun steps) and horizon
21 so that 20-step windows fit; it is **not trained** (a few steps only): sampling cost does not
depend on training.

Rates: ``baseline`` (mean of a run before and one after the CODA arm) and ``coda_step`` are
measured over ``--updates`` steps each (the CODA pool built beforehand); one pool refresh is timed separately and amortised over ``refresh_every`` steps:
``coda_amortised = 1 / (t_coda_step + t_refresh / refresh_every)``.

    python benchmarks/training_step.py                     # writes benchmarks/results/training_step.json
    python benchmarks/training_step.py --updates 20 --threads 2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from torchrl_coda import CODATransform, DiffusionConfig, TrajectoryDiffusion
from torchrl_coda.diffusion.unet1d import UNet1DConfig
from torchrl_coda.modules import CentralisedCritic, CentralisedCriticConfig, GRUActor, GRUActorConfig
from torchrl_coda.objectives import MADDPGBCLoss

S, N, O, A = 17, 2, 12, 3
HERE = Path(__file__).resolve().parent


def halfcheetah_like(episodes: int, length: int, seed: int = 0) -> TensorDict:
    """Random flat transitions with 2HalfCheetah's shapes and time-limit truncation."""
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


def make_buffer(data: TensorDict, batch: int, seq_len: int) -> TensorDictReplayBuffer:
    sampler = SliceSampler(slice_len=seq_len, traj_key="episode", strict_length=True, output_layout="batch_time")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]), sampler=sampler, batch_size=batch * seq_len)
    rb.extend(data)
    return rb


def make_learner(seed: int):
    torch.manual_seed(seed)
    actor = GRUActor(GRUActorConfig(N, O, A))
    critic = CentralisedCritic(CentralisedCriticConfig(S, N, A))
    loss = MADDPGBCLoss(actor, critic)
    opts = (torch.optim.Adam(list(loss.qvalue_network_params.values(True, True)), 3e-4),
            torch.optim.Adam(actor.parameters(), 3e-4))
    return actor, loss, opts, SoftUpdate(loss, tau=0.005)


def time_steps(rb, loss, opts, updater, n: int, warmup: int = 2) -> float:
    """Seconds per training step (mean over ``n`` after ``warmup``)."""
    def step():
        out = loss(rb.sample())
        for o in opts:
            o.zero_grad(set_to_none=True)
        (out["loss_qvalue"] + out["loss_actor"]).backward()
        for o in opts:
            o.step()
        updater.step()

    for _ in range(warmup):
        step()
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    return (time.perf_counter() - t0) / n


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--updates", type=int, default=30, help="timed steps per arm")
    p.add_argument("--batch", type=int, default=256, help="windows per batch")
    p.add_argument("--seq-len", type=int, default=20)
    p.add_argument("--refresh-every", type=int, default=1000)
    p.add_argument("--num-trajectories", type=int, default=1000)
    p.add_argument("--ratio", type=float, default=0.5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=str(HERE / "results" / "training_step.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    data = halfcheetah_like(20, 1000)
    # baseline
    rb = make_buffer(data, args.batch, args.seq_len)
    _, loss, opts, upd = make_learner(0)
    t_base = time_steps(rb, loss, opts, upd, args.updates)

    # CODA: the same step on an augmented buffer
    model = TrajectoryDiffusion.from_data(data, DiffusionConfig(horizon=args.seq_len + 1, unet=UNet1DConfig(dim=16),
                                                                batch_size=64))
    model.fit(steps=5, progress=False)
    rb = make_buffer(data, args.batch, args.seq_len)
    actor, loss, opts, upd = make_learner(0)
    transform = CODATransform(model, actor, ratio=args.ratio, refresh_every=args.refresh_every,
                              num_trajectories=args.num_trajectories, guidance_scale=0.6,
                              generator=torch.Generator().manual_seed(0))
    rb.append_transform(transform)
    t0 = time.perf_counter()
    transform.refresh()
    t_refresh = time.perf_counter() - t0
    transform.num_samples = 1  # the pool is fresh: no refresh inside the timed steps
    t_coda = time_steps(rb, loss, opts, upd, args.updates)
    assert transform.num_refreshes == 1
    t_amort = t_coda + t_refresh / args.refresh_every
    # baseline again after the CODA arm (order effects, shared CPU): report both, use the mean
    rb = make_buffer(data, args.batch, args.seq_len)
    _, loss, opts, upd = make_learner(0)
    t_base_after = time_steps(rb, loss, opts, upd, args.updates)
    t_base_runs = [t_base, t_base_after]
    t_base = sum(t_base_runs) / 2

    result = {
        "benchmark": "MADDPG+BC training step, with vs without CODATransform",
        "shapes": {"state": S, "agents": N, "obs": O, "act": A, "batch_windows": args.batch,
                   "seq_len": args.seq_len},
        "learner": "GRUActor 64/64 per agent, twin CentralisedCritic 256x256, BRUD MADDPGBCLoss, Adam, SoftUpdate",
        "diffusion": {"horizon": args.seq_len + 1, "width": 16, "levels": 2, "sampler_steps": model.config.sampler.num_steps,
                      "trained": False,
                      "note": "paper-size model, trained only 5 steps: a timing benchmark (sampling cost does not depend on training)"},
        "coda": {"ratio": args.ratio, "refresh_every": args.refresh_every, "num_trajectories": args.num_trajectories,
                 "guidance": "PolicyGuidance(GRU actor, scale 0.6, cosine)"},
        "updates_timed": args.updates,
        "threads": args.threads,
        "seconds_per_step": {"baseline": t_base, "baseline_runs": t_base_runs, "coda_step": t_coda,
                             "refresh": t_refresh},
        "updates_per_s": {"baseline": 1 / t_base, "coda_step_only": 1 / t_coda, "coda_amortised": 1 / t_amort},
        "ratio_coda_over_baseline": t_base / t_amort,
        "target_ratio": 0.7,
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "torch": torch.__version__,
                    "cpu_count": os.cpu_count()},
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps({k: result[k] for k in ("seconds_per_step", "updates_per_s", "ratio_coda_over_baseline")}, indent=1))
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
