"""The GPU path: the pipeline on a CUDA device, against the CPU where it can be.

Skipped without CUDA (CI has none). On a GPU machine, ``python -m pytest -q tests/test_cuda.py``
(or ``bash benchmarks/device_check.sh``, which runs this file and the GPU benchmarks). TF32 is
switched off for the comparisons with the CPU, so both sides compute in fp32.
"""

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from helpers import mamujoco_batch
from test_unet import CASES, _random_pair
from tiny_models import mamujoco_model
from torchrl_coda import CODATransform, PolicyGuidance, TrajectoryDiffusion
from torchrl_coda.diffusion.distributed import DistributedConfig, sample_channels_distributed
from torchrl_coda.modules import GRUActor, GRUActorConfig, TwinCritic, TwinCriticConfig
from torchrl_coda.objectives import MADDPGBCLoss, make_target_updater

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
CUDA = torch.device("cuda")


@pytest.fixture(autouse=True)
def _fp32():
    """Plain fp32 matmuls and convolutions (no TF32) while a test compares with the CPU."""
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


def _actor(device="cpu"):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return GRUActor(GRUActorConfig(n_agents=2, obs_dim=12, action_dim=3)).to(device)


def _on_cuda(model: TrajectoryDiffusion, tmp_path) -> TrajectoryDiffusion:
    model.save(tmp_path / "m.pt")
    moved = TrajectoryDiffusion.load(tmp_path / "m.pt", device=CUDA)
    assert moved.device.type == "cuda"
    return moved


@pytest.mark.parametrize("case", CASES[:3])
def test_fast_unet_equals_the_reference_network_on_cuda(case):
    """As ``test_unet.py`` on the CPU: forward and loss gradients equal the reference network's."""
    new, ref = (m.to(CUDA) for m in _random_pair(*case))
    channels, horizon, cond_dim, _ = case
    g = torch.Generator().manual_seed(0)
    x = torch.randn(64, channels, horizon, generator=g).to(CUDA)
    sigma = torch.rand(64, generator=g).mul(10).add(0.01).to(CUDA)
    cond = torch.randn(64, cond_dim, generator=g).to(CUDA) if cond_dim else None
    with torch.no_grad():
        torch.testing.assert_close(new(x, sigma, cond), ref(x, sigma, cond), rtol=1e-5, atol=1e-5)
    grads = []
    for model in (new, ref):
        xg = x.clone().requires_grad_(True)
        (model(xg, sigma, cond) - x.flip(0)).square().mean().backward()
        grads.append([xg.grad] + [p.grad for p in model.parameters()])
    for g_new, g_ref in zip(*grads):
        torch.testing.assert_close(g_new, g_ref, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("guided", [False, True])
def test_samples_on_cuda_match_the_cpu_for_the_same_noise(tmp_path, guided):
    cpu, _ = mamujoco_model()
    gpu = _on_cuda(cpu, tmp_path)
    kw_cpu = {"guidance": PolicyGuidance(_actor(), scale=0.5)} if guided else {}
    kw_gpu = {"guidance": PolicyGuidance(_actor(CUDA), scale=0.5)} if guided else {}
    a = cpu.sample_channels(32, generator=torch.Generator().manual_seed(3), normalized=True, **kw_cpu)
    b = gpu.sample_channels(32, generator=torch.Generator().manual_seed(3), normalized=True, **kw_gpu)
    assert b.device.type == "cuda" and torch.isfinite(b).all()
    torch.testing.assert_close(b.cpu(), a, rtol=1e-3, atol=1e-3)  # the same CPU-drawn noise


def test_fit_on_cuda_follows_the_cpu_fit(tmp_path):
    cpu, data = mamujoco_model()
    gpu = _on_cuda(cpu, tmp_path)
    cpu = TrajectoryDiffusion.load(tmp_path / "m.pt")  # a copy: the cached model stays as it is
    la = cpu.fit(data, steps=5, generator=torch.Generator().manual_seed(4), progress=False)
    lb = gpu.fit(data, steps=5, generator=torch.Generator().manual_seed(4), progress=False)
    torch.testing.assert_close(torch.tensor(lb), torch.tensor(la), rtol=1e-3, atol=1e-4)


def test_bf16_autocast_on_cuda_matches_fp32_moments_and_fits(tmp_path):
    """``DiffusionConfig.autocast="bfloat16"`` on CUDA: bf16 forwards, fp32 samples close to fp32's."""
    import dataclasses

    gpu, data = mamujoco_model()
    gpu = _on_cuda(gpu, tmp_path)
    bf16 = TrajectoryDiffusion.load(tmp_path / "m.pt", device=CUDA)
    bf16.config = dataclasses.replace(bf16.config, autocast="bfloat16")
    a, b = (m.sample_channels(2048, generator=torch.Generator().manual_seed(3), normalized=True) for m in (gpu, bf16))
    assert b.dtype == torch.float32 and b.device.type == "cuda" and not torch.equal(a, b)
    torch.testing.assert_close(b.mean((0, 2)), a.mean((0, 2)), rtol=0, atol=0.02)
    torch.testing.assert_close(b.std((0, 2)), a.std((0, 2)), rtol=0.02, atol=0.01)
    losses = bf16.fit(data, steps=5, generator=torch.Generator().manual_seed(4), progress=False)
    assert all(torch.isfinite(torch.tensor(losses))) and next(bf16.denoiser.parameters()).dtype == torch.float32


def test_sharded_generation_on_cuda_is_deterministic(tmp_path):
    gpu = _on_cuda(mamujoco_model()[0], tmp_path)
    cfg = DistributedConfig(num_shards=2, generator_device="cuda")
    x = sample_channels_distributed(gpu, 9, seed=1, config=cfg)
    assert x.shape[0] == 9 and x.device.type == "cuda"
    assert torch.equal(x, sample_channels_distributed(gpu, 9, seed=1, config=cfg))
    with pytest.raises(ValueError, match="runs shards on CPU threads"):
        sample_channels_distributed(gpu, 9, seed=1, config=DistributedConfig(num_shards=2, shard_threads=2))


def test_transform_with_a_cuda_model_feeds_a_cpu_buffer(tmp_path):
    model, data = mamujoco_model()
    gpu = _on_cuda(model, tmp_path)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), batch_size=16)
    rb.extend(data)
    CODATransform(gpu, _actor(CUDA), ratio=0.5, num_trajectories=8,
                  generator=torch.Generator().manual_seed(0)).attach(rb)
    batch = rb.sample()
    assert batch.shape == (16,) and batch.device == torch.device("cpu")
    assert int(batch["synthetic"].sum()) == 8 and torch.isfinite(batch["state"]).all()


def test_maddpg_bc_update_on_cuda():
    actor = _actor(CUDA)
    loss = MADDPGBCLoss(actor, TwinCritic(TwinCriticConfig(state_dim=17, n_agents=2, action_dim=3)).to(CUDA))
    opt = torch.optim.Adam([*loss.actor_network_params.values(True, True),
                            *loss.qvalue_network_params.values(True, True)], lr=3e-4)
    updater = make_target_updater(loss)
    before = [p.detach().clone() for p in actor.parameters()]
    for seed in range(3):
        out = loss(mamujoco_batch(b=4, t=20, seed=seed).to(CUDA))
        total = out["loss_actor"] + out["loss_qvalue"]
        assert total.device.type == "cuda" and torch.isfinite(total)
        opt.zero_grad()
        total.backward()
        opt.step()
        updater.step()
    assert any(not torch.equal(p, q) for p, q in zip(actor.parameters(), before))
