"""ContextLimitedPolicy: the GRU's context cut to the last k steps, on the real 2HalfCheetah env."""

import pytest
import torch

pytest.importorskip("gymnasium_robotics")

from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402
from torchrl.modules import set_recurrent_mode  # noqa: E402

from torchrl_coda.envs.mamujoco import make_mamujoco_env  # noqa: E402
from torchrl_coda.modules import GRUActor, GRUActorConfig  # noqa: E402
from torchrl_coda.train.mamujoco.diagnostics import ContextLimitedPolicy, rollout_returns  # noqa: E402

torch.set_num_threads(1)
STEPS = 12


def _actor():
    torch.manual_seed(0)
    return GRUActor(GRUActorConfig(2, 12, 3)).eval()


def _rollout(policy, primer_of=None):
    env = make_mamujoco_env("HalfCheetah", "2x3", seed=5, episode_seeds=True, max_steps=STEPS)
    if primer_of is not None:
        env.append_transform(primer_of.make_tensordict_primer())
    with set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(False):
        returns, ros = rollout_returns(env, policy, 1)
    env.close()
    return returns[0], ros[0]


def test_full_context_equals_the_carried_hidden_state():
    actor = _actor()
    r_carried, carried = _rollout(actor, primer_of=actor)
    r_full, full = _rollout(ContextLimitedPolicy(actor, STEPS))
    assert carried.shape == full.shape == (STEPS,)
    torch.testing.assert_close(full["agent", "action"], carried["agent", "action"], rtol=1e-5, atol=1e-5)
    assert r_full == pytest.approx(r_carried, rel=1e-5)


def test_short_context_is_a_window_from_a_zero_state():
    actor = _actor()
    k = 3
    _, ro = _rollout(ContextLimitedPolicy(actor, k))
    obs = ro["agent", "observation"]
    for t in (0, 1, 5, STEPS - 1):
        window = obs[max(0, t - k + 1): t + 1]
        expected, _ = actor.forward_sequence(window)
        torch.testing.assert_close(ro["agent", "action"][t], expected[-1])
    # memoryless (k = 1) differs from the carried policy: the GRU uses its history
    _, carried = _rollout(actor, primer_of=actor)
    _, nomem = _rollout(ContextLimitedPolicy(actor, 1))
    assert not torch.allclose(nomem["agent", "action"][2:], carried["agent", "action"][2:])
    with pytest.raises(ValueError, match="context"):
        ContextLimitedPolicy(actor, 0)


def test_handoff_policy_switches_actors_at_its_step():
    from torchrl_coda.train.mamujoco.stalls import HandoffPolicy

    actor = _actor()
    torch.manual_seed(1)
    lead = GRUActor(GRUActorConfig(2, 12, 3)).eval()
    _, own = _rollout(actor, primer_of=actor)
    _, led = _rollout(lead, primer_of=lead)
    _, h0 = _rollout(HandoffPolicy(lead, actor, 0))  # no handoff: the actor as the run evaluates it
    torch.testing.assert_close(h0["agent", "action"], own["agent", "action"], rtol=1e-5, atol=1e-5)
    _, h_all = _rollout(HandoffPolicy(lead, actor, STEPS))  # the lead throughout
    torch.testing.assert_close(h_all["agent", "action"], led["agent", "action"], rtol=1e-5, atol=1e-5)
    k = 4
    _, ro = _rollout(HandoffPolicy(lead, actor, k))
    torch.testing.assert_close(ro["agent", "action"][:k], led["agent", "action"][:k], rtol=1e-5, atol=1e-5)
    # after the handoff the actor acts with the hidden state of having watched every step from the start
    expected, _ = actor.forward_sequence(ro["agent", "observation"])
    torch.testing.assert_close(ro["agent", "action"][k:], expected[k:], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="steps"):
        HandoffPolicy(lead, actor, -1)
