"""GRUActor in env rollouts: InitTracker's ``is_init``, the primer, and the clear error without it."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from torchrl_coda.modules import GRUActor, GRUActorConfig

torch.set_num_threads(1)
FIX = r"env\.append_transform\(actor\.make_tensordict_primer\(\)\)"


def _actor(**kw):
    torch.manual_seed(0)
    return GRUActor(GRUActorConfig(2, 12, 3, **kw))


def _env(max_steps=30, primer_of=None):
    pytest.importorskip("gymnasium_robotics")
    from torchrl_coda.envs import make_mamujoco_env

    env = make_mamujoco_env(seed=0, max_steps=max_steps)
    if primer_of is not None:
        env.append_transform(primer_of.make_tensordict_primer())
    return env


def _window_actions(actor, ro):
    with set_recurrent_mode(True):
        td = ro.select(("agent", "observation"), "is_init").clone()
        return actor(td)["agent", "action"]


def test_env_marks_the_first_step_of_each_episode():
    from torchrl.envs.utils import check_env_specs

    env = _env(max_steps=7)
    check_env_specs(env)
    assert env.reset()["is_init"].tolist() == [True]
    ro = env.rollout(20, break_when_any_done=False)  # episodes of 7 steps, reset after steps 6 and 13
    assert ro["is_init"].shape == (20, 1) and ro["is_init"].dtype == torch.bool
    assert ro["is_init"].squeeze(-1).nonzero().squeeze(-1).tolist() == [0, 7, 14]
    assert not ro["next", "is_init"].any()
    # only the root flag: no per-agent copy
    assert ("agent", "is_init") not in ro.keys(True, True)
    env.close()


@pytest.mark.parametrize("share_params", [True, False])
def test_rollout_with_primer_equals_window_mode(share_params):
    actor = _actor(share_params=share_params)
    env = _env(max_steps=25, primer_of=actor)
    with torch.no_grad():
        ro = env.rollout(60, actor, break_when_any_done=False)  # crosses two resets (steps 25 and 50)
        assert ro["is_init"].squeeze(-1).nonzero().squeeze(-1).tolist() == [0, 25, 50]
        # the primer zeroes the hidden state at every reset, is_init restarts the window there too
        assert (ro["agent", "rhs"][[0, 25, 50]] == 0).all() and (ro["agent", "rhs"][1] != 0).any()
        window = _window_actions(actor, ro)
    torch.testing.assert_close(window, ro["agent", "action"], atol=1e-5, rtol=0)
    env.close()


def test_rollout_without_primer_is_a_clear_error():
    actor = _actor()
    env = _env()
    with torch.no_grad(), pytest.raises(RuntimeError, match=FIX) as err:
        env.rollout(10, actor)
    assert '"is_init" is False' in str(err.value)
    env.close()


def test_one_step_call_at_an_episode_start_needs_no_hidden_state():
    actor = _actor()
    obs = torch.randn(4, 5, 2, 12, generator=torch.Generator().manual_seed(1))
    with torch.no_grad(), set_recurrent_mode(True):
        window = actor(TensorDict({("agent", "observation"): obs}, [4, 5]))["agent", "action"]
    with torch.no_grad():
        first = TensorDict({("agent", "observation"): obs[:, 0], "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
        td = actor(first)
        torch.testing.assert_close(td["agent", "action"], window[:, 0], atol=1e-6, rtol=0)
        assert td["next", "agent", "rhs"].shape == (4, 2, 64)
        # unbatched (as an env's reset TensorDict)
        reset = TensorDict({("agent", "observation"): obs[0, 0], "is_init": torch.ones(1, dtype=torch.bool)}, [])
        one = actor(reset)
        torch.testing.assert_close(one["agent", "action"], window[0, 0], atol=1e-6, rtol=0)
        # with a hidden state, no is_init is needed (the caller carries the state)
        step = TensorDict({("agent", "observation"): obs[:, 1], ("agent", "rhs"): td["next", "agent", "rhs"]}, [4])
        torch.testing.assert_close(actor(step)["agent", "action"], window[:, 1], atol=1e-6, rtol=0)


def test_step_mode_without_hidden_state_and_not_an_episode_start_raises():
    actor = _actor()
    obs = torch.zeros(3, 2, 12)
    with pytest.raises(RuntimeError, match=FIX) as err:  # no is_init at all
        actor(TensorDict({("agent", "observation"): obs}, [3]))
    assert 'no "is_init"' in str(err.value)
    init = torch.tensor([[True], [False], [True]])
    with pytest.raises(RuntimeError, match="False for 1 of 3 row"):  # one row in mid-episode
        actor(TensorDict({("agent", "observation"): obs, "is_init": init}, [3]))
    # window mode and the plain-tensor API are unaffected (a window starts from a zero state)
    with set_recurrent_mode(True):
        window = actor(TensorDict({("agent", "observation"): obs[None]}, [1, 3]))
        assert window["agent", "action"].shape == (1, 3, 2, 3)
    assert actor.forward_step(obs)[0].shape == (3, 2, 3)
