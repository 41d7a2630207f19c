"""The vaults' behaviour actors (``policies/<uid>_actor_<i>.pt``) as one TorchRL actor."""

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_coda.modules import AgentMLP
from torchrl_coda.modules.behaviour_actors import load_behaviour_actors


def test_per_agent_mlps_load_as_one_actor_and_missing_files_are_named(tmp_path):
    torch.manual_seed(0)
    nets = [nn.Sequential(nn.Linear(5, 8), nn.ReLU(), nn.Linear(8, 8), nn.ReLU(), nn.Linear(8, 2), nn.Tanh())
            for _ in range(3)]
    for i, net in enumerate(nets):
        torch.save(net.state_dict(), tmp_path / f"Good_actor_{i}.pt")
    actor = load_behaviour_actors(tmp_path, "Good")
    obs = torch.randn(4, 3, 5)
    out = actor(TensorDict({("agent", "observation"): obs}, [4]))["agent", "action"]
    assert out.shape == (4, 3, 2)
    for i, net in enumerate(nets):
        torch.testing.assert_close(out[:, i], net(obs[:, i]))
    with pytest.raises(FileNotFoundError, match=r"no behaviour actors 'Poor'.*found: \['Good_actor_0.pt'"):
        load_behaviour_actors(tmp_path, "Poor")
    (tmp_path / "Bad_actor_0.pt").write_bytes(b"not a state dict")
    with pytest.raises(ValueError, match="is not a behaviour actor"):
        load_behaviour_actors(tmp_path, "Bad")
    assert isinstance(actor.module, AgentMLP)  # one shape for all agents: batched
    with pytest.raises(ValueError, match="has 2 agents, the MLPs are for 3"):
        actor(TensorDict({("agent", "observation"): torch.randn(4, 2, 5)}, [4]))
