import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from torchrl_coda.modules import GRUActor, GRUActorConfig


def _windows(b=4, t=20, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, t, 2, 12, generator=g)


def test_window_mode_is_one_fused_gru_and_resets_inside_a_window():
    torch.manual_seed(0)
    actor = GRUActor(GRUActorConfig(n_agents=2, obs_dim=12, action_dim=3))
    obs = _windows()
    is_init = torch.zeros(4, 20, 1, dtype=torch.bool)
    is_init[:, 7] = True
    with set_recurrent_mode(True):
        act = actor(TensorDict({("agent", "observation"): obs, "is_init": is_init}, [4, 20]))["agent", "action"]
        assert act.shape == (4, 20, 2, 3) and act.abs().max() <= 1
        # a reset at t = 7 makes the rest of the window independent of the steps before it
        obs2 = obs.clone()
        obs2[:, :7] = torch.randn(4, 7, 2, 12)
        act2 = actor(TensorDict({("agent", "observation"): obs2, "is_init": is_init}, [4, 20]))["agent", "action"]
        torch.testing.assert_close(act2[:, 7:], act[:, 7:])
        assert not torch.allclose(act2[:, :7], act[:, :7])
        # ... and equals a fresh window started at t = 7
        fresh = actor(TensorDict({("agent", "observation"): obs[:, 7:]}, [4, 13]))["agent", "action"]
        torch.testing.assert_close(act[:, 7:], fresh, atol=1e-6, rtol=0)
    # step mode (the default) carries ("agent", "rhs") and gives the same actions; its first step has no
    # hidden state, so it must say it is an episode start (a window starts from a zero state)
    outs, h = [], None
    for t in range(20):
        step = TensorDict({("agent", "observation"): obs[:, t], "is_init": is_init[:, t] | (t == 0)}, [4])
        if h is not None:
            step["agent", "rhs"] = h
        actor(step)
        h = step["next", "agent", "rhs"]
        outs.append(step["agent", "action"])
    torch.testing.assert_close(torch.stack(outs, 1), act, atol=1e-6, rtol=0)


def test_shared_parameters_by_default_and_per_agent_option():
    shared = GRUActor(GRUActorConfig(2, 12, 3))
    per = GRUActor(GRUActorConfig(2, 12, 3, share_params=False))
    assert len(shared.nets) == 1 and len(per.nets) == 2
    assert sum(p.numel() for p in per.parameters()) == 2 * sum(p.numel() for p in shared.parameters())
    # the one-hot agent id: one network, different actions for agents with equal observations
    obs = torch.zeros(1, 5, 2, 12)
    a, _ = shared.forward_sequence(obs)
    assert not torch.allclose(a[..., 0, :], a[..., 1, :])
    # per-agent weights: agent 1's output does not depend on agent 0's network
    b, _ = per.forward_sequence(obs)
    with torch.no_grad():
        per.nets[0].fc_out.bias.add_(1.0)
    b2, _ = per.forward_sequence(obs)
    torch.testing.assert_close(b[..., 1, :], b2[..., 1, :])
    assert not torch.allclose(b[..., 0, :], b2[..., 0, :])


def test_observation_size_mismatch_is_a_clear_error():
    actor = GRUActor(GRUActorConfig(2, 12, 3))
    with pytest.raises(ValueError, match="obs_dim=12"):
        actor.forward_sequence(torch.zeros(1, 4, 2, 11))
    with pytest.raises(ValueError, match="n_agents=2"):
        actor.forward_sequence(torch.zeros(1, 4, 3, 12))
    with pytest.raises(ValueError, match="hidden_size"):
        GRUActorConfig(2, 12, 3, hidden_size=0)


def test_env_rollout_with_primer_equals_window_mode_over_an_episode():
    pytest.importorskip("gymnasium_robotics")
    from torchrl_coda.envs import make_mamujoco_env

    torch.manual_seed(0)
    actor = GRUActor(GRUActorConfig(2, 12, 3))
    env = make_mamujoco_env(seed=0, max_steps=100)
    env.append_transform(actor.make_tensordict_primer())
    with torch.no_grad():
        ro = env.rollout(1000, actor, break_when_any_done=True)  # one whole episode (time limit 100)
        assert ro.shape == (100,) and bool(ro["next", "truncated"][-1])
        assert ro["agent", "rhs"][0].abs().max() == 0 and ro["agent", "rhs"][1].abs().max() > 0
        with set_recurrent_mode(True):
            window = actor(ro.select(("agent", "observation")).clone())["agent", "action"]
    torch.testing.assert_close(window, ro["agent", "action"], atol=1e-5, rtol=0)
    # without the primer the hidden state would be dropped at every step: the actions would differ
    with torch.no_grad():
        stateless = torch.stack([actor.forward_step(o)[0] for o in ro["agent", "observation"]])
    assert (stateless - ro["agent", "action"]).abs().max() > 1e-3
