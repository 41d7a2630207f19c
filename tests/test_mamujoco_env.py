"""MaMuJoCo maker: specs, dtypes, key layout, truncation vs termination, seeding."""

import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("gymnasium_robotics")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from torchrl_coda.data.keys import TransitionKeys  # noqa: E402
from torchrl_coda.envs.mamujoco import make_mamujoco_env  # noqa: E402

torch.set_num_threads(1)
SCENARIOS = [("HalfCheetah", "2x3", 2, 12, 3, 17), ("Ant", "4x2", 4, 42, 2, 105)]


@pytest.mark.parametrize("scenario,conf,n,o,a,s", SCENARIOS)
def test_specs_layout_and_float32(scenario, conf, n, o, a, s):
    env = make_mamujoco_env(scenario, conf, seed=0, max_steps=20)
    check_env_specs(env)
    keys = TransitionKeys()
    td = env.rollout(5)
    assert td[keys.observation].shape == (5, n, o) and td[keys.observation].dtype == torch.float32
    assert td["state"].shape == (5, s) and td["state"].dtype == torch.float32
    assert td[keys.action].shape == (5, n, a)
    assert td[keys.reward].shape == (5, n, 1)
    # team reward: identical for every agent
    assert torch.equal(td[keys.reward], td[keys.reward][:, :1].expand_as(td[keys.reward]))
    for flag in ("done", "terminated", "truncated"):
        assert td[keys.flag(flag)].shape == (5, 1)
        assert td[keys.flag(flag, per_agent=True)].shape == (5, n, 1)
    # info keys of step (reward components) exist and carry values, zero-filled at reset
    info = td["next", "agent", "info"]
    assert "reward_ctrl" in info.keys() and "reward_forward" in info.keys()
    assert (info["reward_ctrl"] <= 0).all() and (info["reward_ctrl"] != 0).any()
    assert (env.reset()["agent", "info", "reward_ctrl"] == 0).all()


def test_time_limit_is_truncation_not_termination():
    env = make_mamujoco_env("HalfCheetah", "2x3", seed=1, max_steps=7)
    td = env.rollout(20, break_when_any_done=False)
    trunc = td["next", "truncated"].squeeze(-1)
    assert trunc.nonzero().squeeze(-1).tolist() == [6, 13]
    assert not td["next", "terminated"].any()
    assert torch.equal(td["next", "done"], td["next", "truncated"])
    # RewardSum: the episode return at the truncated step is the sum of that episode's rewards
    ret = td["next", "agent", "episode_reward"][6, 0, 0]
    torch.testing.assert_close(ret, td["next", "agent", "reward"][:7, 0, 0].sum())


def test_seeding_reproduces_rollouts():
    def run(seed):
        env = make_mamujoco_env("HalfCheetah", "2x3", seed=seed, max_steps=10)
        torch.manual_seed(0)
        return env.rollout(10)

    a, b, c = run(3), run(3), run(4)
    assert torch.equal(a["next", "agent", "observation"], b["next", "agent", "observation"])
    assert not torch.equal(a["agent", "observation"][0], c["agent", "observation"][0])


def test_episode_seeds_counter_resumes():
    env = make_mamujoco_env("HalfCheetah", "2x3", seed=5, max_steps=3, episode_seeds=True)
    # construction's set_seed is reset 0 (seed 5); the resets below use seeds 6, 7, 8
    first = [env.reset()["agent", "observation"] for _ in range(3)]
    env2 = make_mamujoco_env("HalfCheetah", "2x3", seed=5, max_steps=3, episode_seeds=True)
    env2.base_env._env.episode = 2  # as restored from a checkpoint: the next reset uses seed 5 + 2
    assert torch.equal(env2.reset()["agent", "observation"], first[1])
    assert not torch.equal(first[0], first[1])


@pytest.mark.parametrize("scenario,conf,max_steps", [("HalfCheetah", "2x3", 15), ("Ant", "4x2", 40),
                                                      ("HalfCheetah", "6x1", 15)])
def test_team_step_equals_torchrl_step_field_for_field(scenario, conf, max_steps):
    """The wrapper's one-tensor-per-field ``_step`` against TorchRL's ``PettingZooWrapper._step``, on
    two envs stepped side by side with the same actions, through time limits and (Ant) terminations."""
    from torchrl.envs import PettingZooWrapper

    ours, ref = (make_mamujoco_env(scenario, conf, seed=3, max_steps=max_steps).base_env for _ in range(2))
    assert ours._team is not None  # MaMuJoCo: parallel, one group, no masks
    ours.reset(), ref.reset()
    gen = torch.Generator().manual_seed(0)
    ends = {"terminated": 0, "truncated": 0}
    for _ in range(120):
        action = torch.rand(ours.full_action_spec["agent", "action"].shape, generator=gen) * 2 - 1
        a = ours._step(TensorDict({("agent", "action"): action}))
        b = PettingZooWrapper._step(ref, TensorDict({("agent", "action"): action.clone()}))
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in b.keys(True, True):
            assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
            assert torch.equal(a[key], b[key]), key
        if b["done"].any():
            ends["terminated"] += int(b["terminated"].any())
            ends["truncated"] += int(b["truncated"].any())
            ours._reset(), ref._reset()
    assert ends["truncated"] > 0
    if scenario == "Ant":  # random actions topple the Ant: its episodes end by termination
        assert ends["terminated"] > 0
