import torch
from tensordict import TensorDict

from torchrl_coda.modules import AgentGRUCell, GRUActor, GRUActorConfig


def test_gru_cell_matches_torch():
    torch.manual_seed(0)
    cell = AgentGRUCell(2, 5, 4)
    ref = torch.nn.GRUCell(5, 4)
    with torch.no_grad():
        ref.weight_ih.copy_(cell.ih.weight[1].T)
        ref.weight_hh.copy_(cell.hh.weight[1].T)
        ref.bias_ih.copy_(cell.ih.bias[1])
        ref.bias_hh.copy_(cell.hh.bias[1])
    x, h = torch.randn(3, 2, 5), torch.randn(3, 2, 4)
    torch.testing.assert_close(cell(x, h)[:, 1], ref(x[:, 1], h[:, 1]))


def test_gru_actor_sequence_equals_steps_and_resets():
    torch.manual_seed(0)
    actor = GRUActor(GRUActorConfig(n_agents=2, obs_dim=12, action_dim=3))
    obs = torch.randn(4, 20, 2, 12)
    is_init = torch.zeros(4, 20, 1, dtype=torch.bool)
    is_init[:, 7] = True
    td = actor(TensorDict({("agent", "observation"): obs, "is_init": is_init}, [4, 20]))
    act = td["agent", "action"]
    assert act.shape == (4, 20, 2, 3) and act.abs().max() <= 1
    # a reset at t=7 makes the rest of the window independent of t < 7
    obs2 = obs.clone()
    obs2[:, :7] = torch.randn(4, 7, 2, 12)
    act2 = actor(TensorDict({("agent", "observation"): obs2, "is_init": is_init}, [4, 20]))["agent", "action"]
    torch.testing.assert_close(act2[:, 7:], act[:, 7:])
    actor.set_recurrent_mode(False)
    outs, h = [], None
    for t in range(20):
        step = TensorDict({("agent", "observation"): obs[:, t], "is_init": is_init[:, t]}, [4])
        if h is not None:
            step["agent", "rhs"] = h
        actor(step)
        h = step["next", "agent", "rhs"]
        outs.append(step["agent", "action"])
    torch.testing.assert_close(torch.stack(outs, 1), act)


def test_per_agent_vs_shared_parameters():
    per = GRUActor(GRUActorConfig(2, 12, 3))
    shared = GRUActor(GRUActorConfig(2, 12, 3, share_params=True))
    n_per = sum(p.numel() for p in per.parameters())
    n_shared = sum(p.numel() for p in shared.parameters())
    assert n_per == 2 * n_shared
    # agent-id one-hot: shared params still give different actions to agents with equal observations
    obs = torch.zeros(1, 5, 2, 12)
    a = shared(TensorDict({("agent", "observation"): obs}, [1, 5]))["agent", "action"]
    assert not torch.allclose(a[..., 0, :], a[..., 1, :])
