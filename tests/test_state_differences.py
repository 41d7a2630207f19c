"""Window coordinates of one-step state differences, and constant channels reproduced exactly."""

import pytest
import torch

from tiny_models import mamujoco_data, tiny_config
from torchrl_coda import DiffusionConfig, TrajectoryDiffusion
from torchrl_coda.data.normalization import StandardNormalizer
from torchrl_coda.data.state_differences import StateDifferences, WindowCodec
from torchrl_coda.diffusion.unet1d import UNet1DConfig


def test_coordinates_are_first_state_and_scaled_differences():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(40, 7, 6, generator=g).cumsum(-1)
    coords = StateDifferences(slice(1, 4)).fit(z)
    d = coords(z)
    sd = (z[:, 1:4, 1:] - z[:, 1:4, :-1]).transpose(0, 1).reshape(3, -1).std(1, correction=0)
    torch.testing.assert_close(coords.diff_std.float(), sd)
    torch.testing.assert_close(d[:, 1:4, 0], z[:, 1:4, 0])  # the first state as it is
    torch.testing.assert_close(d[:, 1:4, 1:], (z[:, 1:4, 1:] - z[:, 1:4, :-1]) / sd.view(1, 3, 1))
    assert torch.equal(d[:, [0, 4, 5, 6]], z[:, [0, 4, 5, 6]])  # other channels pass through
    torch.testing.assert_close(coords.inverse(d), z)
    # a slice of the channels, as policy guidance reads them
    torch.testing.assert_close(coords.inverse(d[:, 2:6], slice(2, 6)), z[:, 2:6])
    assert torch.equal(coords.inverse(d[:, 4:], slice(4, 7)), z[:, 4:])


def test_fit_needs_two_steps():
    with pytest.raises(ValueError, match="H >= 2"):
        StateDifferences(slice(0, 2)).fit(torch.zeros(3, 4, 1))


def test_model_with_state_differences_fits_samples_and_reloads(tmp_path):
    data = mamujoco_data()
    cfg = tiny_config(6, unet=UNet1DConfig(dim=16), batch_size=32, normalizer="standard", state_differences=True)
    model = TrajectoryDiffusion.from_data(data, cfg, seed=0)
    assert isinstance(model.codec, WindowCodec) and bool(model.coords.fitted)
    model.fit(steps=5, generator=torch.Generator().manual_seed(0), progress=False,
              checkpoint_path=tmp_path / "m.pt")
    a = model.sample(8, generator=torch.Generator().manual_seed(1))
    again = TrajectoryDiffusion.load(tmp_path / "m.pt")
    torch.testing.assert_close(again.coords.diff_std, model.coords.diff_std)
    b = again.sample(8, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a["state"], b["state"])
    # the codec's inverse of the network's coordinates is the sampled state
    z = model.sample_channels(8, generator=torch.Generator().manual_seed(1), normalized=True)
    torch.testing.assert_close(model.codec.inverse(z)[:, model.layout.slice("state")], a["state"].transpose(1, 2))


def test_without_state_differences_nothing_changes():
    assert DiffusionConfig().state_differences is False
    model = TrajectoryDiffusion.from_data(mamujoco_data(), tiny_config(6, unet=UNet1DConfig(dim=16)), seed=0)
    assert model.coords is None and model.codec is model.normalizer


def test_constant_channels_come_back_exactly():
    x = torch.randn(200, 4, generator=torch.Generator().manual_seed(0))
    x[:, 2] = 0.0  # a contact force of a body that never touches anything
    norm = StandardNormalizer(4).fit(x)
    assert norm.constant.tolist() == [False, False, True, False]
    out = norm.inverse(torch.randn(5, 4, 3) * 10)
    assert bool((out[:, 2] == 0).all()) and bool((out[:, 0] != 0).all())
    assert bool((norm.inverse(torch.randn(5, 2, 3), slice(2, 4))[:, 0] == 0).all())
    # a normaliser saved before constant channels were recorded still loads (none constant)
    old = {k: v for k, v in norm.state_dict().items() if k != "constant"}
    fresh = StandardNormalizer(4)
    fresh.load_state_dict(old)
    assert not bool(fresh.constant.any())
