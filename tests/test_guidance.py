"""Policy log-likelihood used by guidance, and the guidance schedule."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Bounded
from torchrl.modules import AdditiveGaussianModule

from torchrl_coda.diffusion.guidance import guidance_schedule, policy_log_prob


class Constant(torch.nn.Module):
    def forward(self, obs):
        return torch.full((*obs.shape[:-1], 1), 0.25)


def test_exploration_noise_is_off_when_scoring():
    actor = TensorDictModule(Constant(), in_keys=[("agent", "observation")], out_keys=[("agent", "action")])
    noisy = TensorDictSequential(actor, AdditiveGaussianModule(
        Bounded(-1, 1, shape=(2, 1)), sigma_init=1.0, sigma_end=1.0, action_key=("agent", "action")))
    a = torch.zeros(4, 3, 2, 1)
    td = TensorDict({("agent", "observation"): torch.zeros(4, 3, 2, 1), ("agent", "action"): a}, [4, 3])
    lp = policy_log_prob(noisy, td, ("agent", "action"))
    # Gaussian surrogate at mu = 0.25 for both agents: -0.5 * 2 * 0.25^2, every step
    assert lp.shape == (4, 3)
    assert torch.allclose(lp, torch.full((4, 3), -0.0625))


def test_cosine_schedule_values():
    w = guidance_schedule("cosine", 40)
    n = torch.arange(40, dtype=torch.float64)
    ref = (1 - n / 40) + 0.3 * torch.sin(math.pi * (n + 1) / 40)
    assert torch.allclose(w[:-1], ref[:-1]) and w[-1] == 0
    assert guidance_schedule("constant", 5).tolist() == [1, 1, 1, 1, 0]
    with pytest.raises(ValueError, match="unknown guidance schedule"):
        guidance_schedule("cosin", 5)
