"""The sampler's traced denoiser replays the module's ops: bit-equal outputs, traces keyed right."""

import copy

import pytest
import torch

from tiny_models import mamujoco_model
from torchrl_coda import DiffusionConfig, PolicyGuidance, TrajectoryDiffusion
from torchrl_coda.diffusion.distributed import DistributedConfig, one_intra_op_thread, sample_channels_distributed
from torchrl_coda.diffusion.precond import EDMPrecond
from torchrl_coda.diffusion.traced import SamplingDenoiser, sampling_denoiser
from torchrl_coda.diffusion.unet1d import TemporalUNet1D, UNet1DConfig
from torchrl_coda.modules import GRUActor, GRUActorConfig


def _denoiser(cond_dim=0):
    torch.manual_seed(0)
    den = EDMPrecond(TemporalUNet1D(7, 6, cond_dim, UNet1DConfig(dim=8)), 1.3)
    with torch.no_grad():
        for p in den.parameters():
            p.normal_(0.0, 0.3)
    return den.requires_grad_(False)


def test_replays_are_bit_equal_and_retraced_when_shapes_or_weights_change(generator):
    den = _denoiser(cond_dim=2)
    traced = SamplingDenoiser(den, min_batch=4)
    x = torch.randn(8, 7, 6, generator=generator)
    with torch.no_grad():
        for _ in range(3):  # noise levels and conditions differ between calls of one trace
            sigma = torch.rand(8, generator=generator) * 20 + 0.002
            cond, mask = torch.randn(8, 2, generator=generator), torch.rand(8, generator=generator) > 0.5
            assert torch.equal(traced(x, sigma), den(x, sigma))
            assert torch.equal(traced(x, sigma, cond, mask), den(x, sigma, cond, mask))
        assert traced.num_traced == 2  # one trace per set of given inputs
        assert torch.equal(traced(x[:5], sigma[:5]), den(x[:5], sigma[:5]))  # another batch: another trace
        assert traced.num_traced == 3
        for p in den.parameters():  # an in-place update (an optimiser / EMA step): a new trace
            p.mul_(0.9)
        assert torch.equal(traced(x, sigma), den(x, sigma))
        assert traced.num_traced == 4
        traced(x[:3], sigma[:3])  # under min_batch: the module is called
    assert traced.num_traced == 4
    assert torch.equal(traced(x, sigma), den(x, sigma))  # autograd on: the module too
    assert traced.num_traced == 4


def test_no_trace_under_a_dispatch_mode_and_flops_are_counted(generator):
    """A trace recorded under ``FlopCounterMode`` would hold the mode's results as constants."""
    from torch.utils.flop_counter import FlopCounterMode

    den = _denoiser()
    traced = SamplingDenoiser(den, min_batch=1)
    x, sigma = torch.randn(4, 7, 6, generator=generator), torch.ones(4)
    counts = []
    with torch.no_grad():
        den(x, sigma)  # the U-Net's fold cache filled first: its first call also computes the folded weights
        for fn in (den, traced):
            with FlopCounterMode(display=False) as counter:
                fn(x, sigma)
            counts.append(counter.get_total_flops())
        assert counts[0] == counts[1] > 0 and traced.num_traced == 0
        x2, s2 = torch.randn(4, 7, 6, generator=generator), torch.rand(4, generator=generator) * 5
        assert torch.equal(traced(x2, s2), den(x2, s2)) and traced.num_traced == 1


def test_copies_of_a_module_start_without_traces():
    den = _denoiser()
    first = sampling_denoiser(den, min_batch=1)
    assert sampling_denoiser(den, min_batch=1) is first  # kept with the module
    with torch.no_grad():
        first(torch.randn(2, 7, 6), torch.ones(2))
    copied = copy.deepcopy(den)
    other = sampling_denoiser(copied, min_batch=1)
    assert other is not first and other.module is copied and other.num_traced == 0


def _model(trace: bool) -> TrajectoryDiffusion:
    model, _ = mamujoco_model()
    clone = TrajectoryDiffusion(model.layout, DiffusionConfig(**{
        **{f: getattr(model.config, f) for f in model.config.__dataclass_fields__},
        "trace_sampling": trace, "trace_min_batch": 4}))
    clone.load_state(model.state())
    return clone


@pytest.mark.parametrize("guided", [False, True])
def test_traced_sampling_equals_the_module_sampling(guided):
    plain, traced = _model(False), _model(True)
    kw = {}
    if guided:
        torch.manual_seed(0)
        kw["guidance"] = PolicyGuidance(GRUActor(GRUActorConfig(n_agents=2, obs_dim=12, action_dim=3)), scale=0.5)
    a = plain.sample_channels(9, generator=torch.Generator().manual_seed(1), **kw)
    b = traced.sample_channels(9, generator=torch.Generator().manual_seed(1), **kw)
    assert torch.equal(a, b)
    assert sampling_denoiser(traced.ema.module, 4).num_traced == 1
    # and two shards on two threads replay one trace each, bit-equal to the loop
    cfg = DistributedConfig(num_shards=2, shard_threads=2)
    with one_intra_op_thread():  # the loop at the threads' own intra-op count
        loop = sample_channels_distributed(plain, 10, seed=2, config=DistributedConfig(num_shards=2), **kw)
    assert torch.equal(sample_channels_distributed(traced, 10, seed=2, config=cfg, **kw), loop)


def test_trace_min_batch_must_be_positive():
    with pytest.raises(ValueError, match="trace_min_batch must be > 0"):
        DiffusionConfig(trace_min_batch=0)
