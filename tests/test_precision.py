"""bfloat16 autocast of the denoiser's forwards (``DiffusionConfig.autocast``): windows, fitting, errors."""

import copy
import dataclasses

import pytest
import torch

from tiny_models import window_model
from torchrl_coda.diffusion.config import DiffusionConfig
from torchrl_coda.diffusion.precision import AutocastDenoiser, network_autocast
from torchrl_coda.diffusion.traced import sampling_denoiser


def _bf16(model):
    other = copy.deepcopy(model)
    other.config = dataclasses.replace(model.config, autocast="bfloat16")
    return other


def test_windows_sample_in_bf16_with_fp32_moments():
    model, _ = window_model()
    bf16 = _bf16(model)
    x32, x16 = (m.sample_channels(512, generator=torch.Generator().manual_seed(3)) for m in (model, bf16))
    assert x16.dtype == torch.float32 and x16.shape == x32.shape and not torch.equal(x32, x16)
    # the same noise through a bfloat16 network: close samples (bf16 keeps ~3 significant digits)
    scale = x32.std((0, 2)).clamp_min(1e-3)
    assert ((x16 - x32).abs().amax((0, 2)) / scale).max() < 0.1
    assert torch.allclose(x16.mean((0, 2)), x32.mean((0, 2)), atol=0.01)
    assert torch.allclose(x16.std((0, 2)), x32.std((0, 2)), rtol=0.01, atol=1e-3)


def test_bf16_fit_keeps_fp32_weights_and_tracks_the_fp32_loss():
    model, _ = window_model()
    losses, seen = {}, []
    for name, m in (("fp32", copy.deepcopy(model)), ("bf16", _bf16(model))):
        hook = m.denoiser.net.inp.register_forward_hook(lambda mod, inp, out, name=name: seen.append((name, out.dtype)))
        losses[name] = m.fit(steps=30, generator=torch.Generator().manual_seed(0), progress=False)
        hook.remove()
        assert all(p.dtype == torch.float32 for p in m.denoiser.parameters())
        assert all(p.dtype == torch.float32 for p in m.ema.module.parameters())
    assert {dtype for name, dtype in seen if name == "bf16"} == {torch.bfloat16}
    assert {dtype for name, dtype in seen if name == "fp32"} == {torch.float32} and len(seen) == 60
    a, b = (torch.tensor(losses[k]) for k in ("fp32", "bf16"))
    assert torch.isfinite(b).all() and not torch.equal(a, b)
    # the same batches, noise levels and noise: the bf16 losses track the fp32 ones. Step by step they
    # mostly agree to 1e-4, but how oneDNN rounds bf16 on a CPU without bf16 units varies between
    # processes, and a low-noise window (EDM weight ~ 1 / sigma^2) can then move one step's loss by up
    # to ~10 % and the steps after it by a few %: judge the typical step and the curve, not the worst step
    ratio = (b / a - 1).abs()
    assert ratio.median() < 0.01 and abs(float(b.mean() / a.mean()) - 1) < 0.03, (a, b)


def test_the_network_runs_in_bf16_and_returns_fp32():
    model, _ = window_model()
    net = model.ema.module
    seen = []
    hook = net.net.inp.register_forward_hook(lambda mod, inp, out: seen.append(out.dtype))
    try:
        x, sigma = torch.randn(300, model.layout.num_channels, model.config.horizon), torch.full((300,), 0.5)
        with torch.no_grad():
            out = AutocastDenoiser(sampling_denoiser(net, 256), "bfloat16", "cpu")(x, sigma)
    finally:
        hook.remove()
    assert seen == [torch.bfloat16] and out.dtype == torch.float32  # eager under autocast, not traced


def test_bad_autocast_settings_are_named():
    with pytest.raises(ValueError, match="autocast must be None or one of"):
        DiffusionConfig(autocast="float16")
    with pytest.raises(TypeError, match="autocast must be str"):
        DiffusionConfig.from_dict({"autocast": 16})
    with pytest.raises(ValueError, match="bfloat16"):
        network_autocast("fp8", torch.device("cpu"))
    assert DiffusionConfig.from_dict(DiffusionConfig(autocast="bfloat16").to_dict()).autocast == "bfloat16"


def test_bf16_shards_on_threads_fit_and_sample_as_the_shard_loop():
    """Autocast is thread-local: each shard's thread enters it, so threads equal the loop in bf16 too."""
    from torchrl_coda.diffusion.distributed import DistributedConfig, sample_channels_distributed
    from torchrl_coda.diffusion.shards import one_intra_op_thread

    model, _ = window_model()
    loop, threaded, fp32 = _bf16(model), _bf16(model), copy.deepcopy(model)
    with one_intra_op_thread():
        la = loop.fit(steps=3, distributed=DistributedConfig(seed=5, num_shards=2), progress=False)
        lf = fp32.fit(steps=3, distributed=DistributedConfig(seed=5, num_shards=2), progress=False)
        xa = sample_channels_distributed(loop, 9, seed=3, config=DistributedConfig(num_shards=2))
    lb = threaded.fit(steps=3, distributed=DistributedConfig(seed=5, num_shards=2, shard_threads=2), progress=False)
    xb = sample_channels_distributed(threaded, 9, seed=3, config=DistributedConfig(num_shards=2, shard_threads=2))
    assert la == lb and la != lf  # bf16 on the threads, and not the fp32 fit
    assert torch.equal(xa, xb)
