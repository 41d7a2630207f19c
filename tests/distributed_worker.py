"""Worker of ``tests/test_distributed.py``, launched on CPU with gloo by::

    python -m torch.distributed.run --standalone --nproc_per_node 2 tests/distributed_worker.py --out DIR

Every rank fits the tiny model data-parallel (``--mode all``) or loads the fitted checkpoint
(``--mode generate --checkpoint PATH``), generates sharded trajectories, and writes what it saw
to ``DIR/rank{r}.pt``. The model, data, actor and seeds are defined here once, for the workers
and for the single-process references of the tests.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch
import torch.distributed as dist
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from helpers import random_episodes
from tiny_models import tiny_config
from torchrl_coda import CODACollector, CODATransform, PolicyGuidance, SyntheticConfig, SyntheticSource
from torchrl_coda.diffusion.distributed import DistributedConfig, sample_channels_distributed
from torchrl_coda.diffusion.model import TrajectoryDiffusion
from torchrl_coda.diffusion.unet1d import UNet1DConfig
from torchrl_coda.modules import GRUActor, GRUActorConfig

FIT = DistributedConfig(seed=7)          # S = the world size (2 under the test's torchrun)
FIT_STEPS = 6
CHECKPOINT_EVERY = 3
GEN_N = 9                                # odd: shards of 5 and 4
GEN_SEED = 11
SOURCE_SEED = 100                        # + rank: the ranks' generators differ on purpose
COLLECTOR_FRAMES = 24                    # 6 windows of H = 4


def build_data():
    return random_episodes(8, 12, generator=torch.Generator().manual_seed(1))


def build_model() -> TrajectoryDiffusion:
    config = tiny_config(4, batch_size=32, unet=UNet1DConfig(dim=16))
    return TrajectoryDiffusion.from_data(build_data(), config, seed=0)


def build_actor() -> GRUActor:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return GRUActor(GRUActorConfig(n_agents=2, obs_dim=3, action_dim=2, linear_width=8, hidden_size=8))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", required=True)
    p.add_argument("--mode", choices=("all", "generate"), default="all")
    p.add_argument("--checkpoint")
    args = p.parse_args()
    torch.set_num_threads(1)
    dist.init_process_group("gloo")
    rank = dist.get_rank()
    out = Path(args.out)
    result: dict = {"world_size": dist.get_world_size()}
    if args.mode == "all":
        model = build_model()
        result["losses"] = model.fit(steps=FIT_STEPS, distributed=FIT, progress=False,
                                     checkpoint_path=out / "fit.pt", checkpoint_every=CHECKPOINT_EVERY)
        result["state"] = {k: v.clone() for k, v in model.state_dict().items()}
    else:
        model = TrajectoryDiffusion.load(args.checkpoint)
    actor = build_actor()
    guidance = PolicyGuidance(actor, scale=1.0)
    result["unguided"] = sample_channels_distributed(model, GEN_N, seed=GEN_SEED)
    result["guided"] = sample_channels_distributed(model, GEN_N, seed=GEN_SEED, guidance=guidance)
    if args.mode == "all":
        # 4 shards, each rank its 2 on 2 threads; and a threaded fit, which DDP does not allow
        result["guided_threads"] = sample_channels_distributed(
            model, GEN_N, seed=GEN_SEED, guidance=guidance, config=DistributedConfig(num_shards=4, shard_threads=2))
        try:
            build_model().fit(steps=1, distributed=DistributedConfig(num_shards=4, shard_threads=2), progress=False)
            result["threaded_fit_error"] = None
        except ValueError as err:
            result["threaded_fit_error"] = str(err)
        source = SyntheticSource(model, guidance=guidance,
                                 config=SyntheticConfig(num_trajectories=GEN_N, distributed=True),
                                 generator=torch.Generator().manual_seed(SOURCE_SEED + rank))
        result["source"] = source.generate_windows()
        collector = CODACollector(model, actor, frames_per_batch=COLLECTOR_FRAMES, total_frames=COLLECTOR_FRAMES,
                                  seed=SOURCE_SEED + rank, distributed=True)
        result["collector"] = next(iter(collector))
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200), batch_size=16)
        rb.extend(build_data())
        transform = CODATransform(model, actor, ratio=0.5, num_trajectories=GEN_N, distributed=True,
                                  generator=torch.Generator().manual_seed(SOURCE_SEED + rank))
        rb.append_transform(transform)
        result["transform_batch"] = rb.sample()
        result["transform_pool"] = transform._windows
    torch.save(result, out / f"rank{rank}.pt")
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
