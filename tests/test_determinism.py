"""Determinism: the same seeds give bit-identical samples, fits, example curves and
CODATransform batches. (The collector's determinism test lives in tests/test_collector.py.)"""

import importlib
import json
import sys
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from helpers import random_episodes, stateless_pairs
from torchrl_coda import CODATransform, PolicyGuidance
from torchrl_coda.diffusion.model import DiffusionConfig, TrajectoryDiffusion
from torchrl_coda.diffusion.sampler import HeunSamplerConfig, heun_sampler
from torchrl_coda.diffusion.schedule import karras_sigmas
from torchrl_coda.diffusion.unet1d import UNet1DConfig

REPO = Path(__file__).resolve().parents[1]
OBS, ACT = ("agent", "observation"), ("agent", "action")


def config(**kw):
    base = dict(horizon=1, unet=UNet1DConfig(dim=8), lr=1e-2, batch_size=64, num_knots=64,
                sampler=HeunSamplerConfig(num_steps=6))
    base.update(kw)
    return DiffusionConfig(**base)


def pairs(n=256):
    g = torch.Generator().manual_seed(0)
    return stateless_pairs((torch.rand(n, 2, generator=g) * 2 - 1))


def fitted(seed=0, **kw):
    torch.manual_seed(seed)  # initial weights
    model = TrajectoryDiffusion.from_data(pairs(), config(**kw))
    cond = None
    if kw.get("cond_dim"):
        def cond(w, g):
            return w[ACT][:, 0, :, 0] + 0.1 * torch.randn(w.shape[0], 2, generator=g)
    losses = model.fit(steps=20, generator=torch.Generator().manual_seed(seed), progress=False,
                       condition=cond)
    return model, losses


def policy(mean=(0.5, -0.5)):
    class Const(torch.nn.Module):
        def forward(self, obs):
            return torch.tensor(mean).view(1, 2, 1).expand(*obs.shape[:-2], 2, 1).clone()

    return TensorDictModule(Const(), in_keys=[OBS], out_keys=[ACT])


def test_sampler_same_seed_same_samples():
    def denoiser(x, sigma):  # optimal denoiser of N(0.3, 0.5^2)
        s2 = sigma.view(-1, 1, 1) ** 2
        return (0.25 * x + s2 * 0.3) / (0.25 + s2)

    sigmas = karras_sigmas(10)
    def run(seed):
        g = torch.Generator().manual_seed(seed)
        return heun_sampler(denoiser, torch.randn(16, 3, 2, generator=g), sigmas, generator=g)

    assert torch.equal(run(0), run(0)) and not torch.equal(run(0), run(1))


def test_fit_and_sample_same_seed_bitwise():
    (a, la), (b, lb) = fitted(0), fitted(0)
    assert la == lb
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    _, lc = fitted(1)
    assert la != lc
    g = lambda s: torch.Generator().manual_seed(s)  # noqa: E731
    guide = PolicyGuidance(policy(), scale=1.0)
    assert torch.equal(a.sample_channels(32, generator=g(3)), b.sample_channels(32, generator=g(3)))
    assert torch.equal(a.sample_channels(32, guidance=guide, generator=g(3)),
                       b.sample_channels(32, guidance=guide, generator=g(3)))
    assert not torch.equal(a.sample_channels(32, generator=g(3)), a.sample_channels(32, generator=g(4)))
    # whole TensorDicts, stateful H > 1 layout
    torch.manual_seed(0)
    m = TrajectoryDiffusion.from_data(random_episodes(4, 6), config(horizon=3))
    s1, s2 = m.sample(8, generator=g(5)), m.sample(8, generator=g(5))
    assert all(torch.equal(s1[k], s2[k]) for k in s1.keys(True, True))


def test_cfg_fit_and_sample_same_seed_bitwise():
    (a, la), (b, lb) = fitted(0, cond_dim=2), fitted(0, cond_dim=2)
    assert la == lb
    y = torch.tensor([0.5, 0.5])
    g = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    assert torch.equal(a.sample_channels(16, cond=y, generator=g()), b.sample_channels(16, cond=y, generator=g()))


def _buffer_batches(model, seed, n=6):
    torch.manual_seed(seed)  # the buffer's sampler draws from torch's global RNG
    data = pairs()
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]), batch_size=32)
    rb.extend(data)
    rb.append_transform(CODATransform(model, policy(), ratio=0.5, refresh_every=2, num_trajectories=16,
                                      generator=torch.Generator().manual_seed(seed)))
    return [rb.sample() for _ in range(n)]


def test_coda_transform_same_seeds_same_batches():
    model, _ = fitted(0)
    a, b, c = _buffer_batches(model, 11), _buffer_batches(model, 11), _buffer_batches(model, 12)
    for x, y in zip(a, b):
        assert sorted(map(str, x.keys(True, True))) == sorted(map(str, y.keys(True, True)))
        for k in x.keys(True, True):
            assert torch.equal(x[k], y[k]), k
    assert any(not torch.equal(x[ACT], z[ACT]) for x, z in zip(a, c))
    assert all(int(x["synthetic"].sum()) == 16 for x in a)


def test_polynomial_example_learning_curves_are_reproducible(tmp_path):
    if str(REPO / "examples") not in sys.path:
        sys.path.insert(0, str(REPO / "examples"))
    ex = importlib.import_module("polynomial_games")
    threads = torch.get_num_threads()
    try:
        runs = []
        for name in ("a", "b"):
            ex.main(ex.Config(quick=True, workers=1, out=str(tmp_path / name)))
            runs.append(json.loads((tmp_path / name / "results.json").read_text()))
    finally:
        torch.set_num_threads(threads)  # the example pins one thread per game
    for game in ("multiplication", "twin_peaks"):
        ma, mb = runs[0]["games"][game]["methods"], runs[1]["games"][game]["methods"]
        assert ma.keys() == mb.keys() and len(ma) == len(ex.METHODS)
        for method in ma:
            for sa, sb in zip(ma[method]["seeds"], mb[method]["seeds"]):
                assert sa["thetas"] == sb["thetas"], (game, method)  # exact float equality
                assert sa["returns"] == sb["returns"], (game, method)
    assert runs[0]["games"]["twin_peaks"]["methods"]["coda_cfg"]["seeds"][0]["thetas"] != \
        runs[0]["games"]["twin_peaks"]["methods"]["none"]["seeds"][0]["thetas"]


def test_example_seed_changes_the_curves(tmp_path):
    if str(REPO / "examples") not in sys.path:
        sys.path.insert(0, str(REPO / "examples"))
    ex = importlib.import_module("polynomial_games")
    threads = torch.get_num_threads()
    paths = []
    try:
        for seed in (0, 3):
            out = tmp_path / str(seed)
            ex.main(ex.Config(quick=True, workers=1, games=("twin_peaks",), methods=("coda_guidance",),
                              seed=seed, out=str(out)))
            res = json.loads((out / "results.json").read_text())
            paths.append(res["games"]["twin_peaks"]["methods"]["coda_guidance"]["seeds"][0]["thetas"])
    finally:
        torch.set_num_threads(threads)
    assert paths[0] != paths[1]


def test_from_data_seed_initialises_weights_without_touching_the_global_rng():
    from helpers import random_episodes
    from tiny_models import tiny_config

    from torchrl_coda.diffusion import TrajectoryDiffusion

    data = random_episodes(4, 10, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a = TrajectoryDiffusion.from_data(data, tiny_config(5), seed=7)
    assert torch.equal(torch.get_rng_state(), before)
    b = TrajectoryDiffusion.from_data(data, tiny_config(5), seed=7)
    c = TrajectoryDiffusion.from_data(data, tiny_config(5), seed=8)
    for (k, pa), pb, pc in zip(a.denoiser.state_dict().items(), b.denoiser.state_dict().values(),
                               c.denoiser.state_dict().values()):
        assert torch.equal(pa, pb), k
    assert any(not torch.equal(pa, pc) for pa, pc in zip(a.denoiser.parameters(), c.denoiser.parameters()))
