"""The cosine learning-rate schedule follows the fit's step, so a resumed fit follows it too."""

import math

import pytest
import torch

from helpers import random_episodes
from torchrl_coda import DiffusionConfig, TrajectoryDiffusion
from tiny_models import tiny_config


def test_cosine_schedule_decays_to_zero_over_the_fit_and_survives_a_resume(tmp_path, generator):
    td = random_episodes(3, 10, generator=generator)
    model = TrajectoryDiffusion.from_data(td, tiny_config(4, lr_schedule="cosine", lr=1e-2), seed=0)
    seen = []
    model.fit(steps=8, generator=torch.Generator().manual_seed(0), progress=False,
              callback=lambda step, loss: seen.append(model.optimizer.param_groups[0]["lr"]))
    expect = [1e-2 * 0.5 * (1 + math.cos(math.pi * k / 8)) for k in range(8)]
    assert seen == pytest.approx(expect)
    # interrupted after 4 steps, resumed: the same weights as the uninterrupted fit
    path = tmp_path / "m.pt"
    half = TrajectoryDiffusion.from_data(td, tiny_config(4, lr_schedule="cosine", lr=1e-2), seed=0)
    gen = torch.Generator().manual_seed(0)

    def stop(step, loss):
        if step == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        half.fit(steps=8, generator=gen, progress=False, checkpoint_path=path, callback=stop)
    resumed = TrajectoryDiffusion.load(path)
    resumed.fit(td, resume_from=path, progress=False)
    for a, b in zip(model.denoiser.parameters(), resumed.denoiser.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    constant = TrajectoryDiffusion.from_data(td, tiny_config(4), seed=0)
    assert constant.learning_rate() == constant.config.lr
    with pytest.raises(ValueError, match="lr_schedule"):
        DiffusionConfig(lr_schedule="linear")
