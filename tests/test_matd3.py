"""The dataset generator's MATD3 learner: batched agents and critics, checked against a per-network reference."""

import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded

from torchrl_coda.modules import AgentMLP
from torchrl_coda.modules.behaviour_actors import _mlp_from_state_dict
from torchrl_coda.train.dataset_generator.behaviour import MATD3, TEAM_REWARD, MATD3Config, adam_step

N, O, A, S, B = 4, 7, 2, 11, 16


def _spec():
    return Bounded(low=-torch.ones(N, A), high=torch.ones(N, A), shape=(N, A))


def _batch(terminated_rows=(3,)):
    g = torch.Generator().manual_seed(1)
    term = torch.zeros(B, 1, dtype=torch.bool)
    term[list(terminated_rows)] = True
    return TensorDict({
        "agent": {"observation": torch.randn(B, N, O, generator=g),
                  "action": torch.rand(B, N, A, generator=g) * 2 - 1},
        "state": torch.randn(B, S, generator=g),
        "next": {"agent": {"observation": torch.randn(B, N, O, generator=g)}, "state": torch.randn(B, S, generator=g),
                 TEAM_REWARD: torch.randn(B, 1, generator=g), "terminated": term},
    }, batch_size=[B])


def _critic_nets(critic):
    """Critic k of a TwinCritic as a plain nn.Sequential (the reference)."""
    nets = []
    for k in range(critic.config.num_critics):
        layers = []
        for j, layer in enumerate(critic.layers):
            lin = nn.Linear(*layer.weight.shape[1:])
            with torch.no_grad():
                lin.weight.copy_(layer.weight[k].t())
                lin.bias.copy_(layer.bias[k, 0])
            layers += [lin] + ([nn.ReLU()] if j < len(critic.layers) - 1 else [])
        nets.append(nn.Sequential(*layers))
    return nets


def test_agent_mlp_is_one_mlp_per_agent_and_round_trips():
    torch.manual_seed(0)
    net = AgentMLP(N, O, A, (8, 8))
    x = torch.randn(5, 3, N, O)
    per_agent = [_mlp_from_state_dict(net.agent_state_dict(i)) for i in range(N)]
    ref = torch.stack([per_agent[i](x[..., i, :]) for i in range(N)], -2)
    torch.testing.assert_close(net(x), ref)
    again = AgentMLP.from_agent_state_dicts([net.agent_state_dict(i) for i in range(N)])
    torch.testing.assert_close(again(x), net(x))
    assert net(x[0, 0]).shape == (N, A)  # unbatched [N, O]
    with pytest.raises(ValueError, match=r"has 2 agents, the MLPs are for 4 \(expected \[\*B, 4, 7\]"):
        net(torch.randn(3, 2, O))


def test_update_equals_the_td3_reference_computed_network_by_network():
    torch.manual_seed(0)
    cfg = MATD3Config(width=16)
    learner = MATD3(_spec(), O, S, cfg)
    batch = _batch()
    # the reference, before the update: per-agent target actors, per-critic target critics
    t_actors = [_mlp_from_state_dict(learner.target_actor.agent_state_dict(i)) for i in range(N)]
    t_critics, critics = _critic_nets(learner.target_critic), _critic_nets(learner.critic)
    torch.manual_seed(5)
    noise = (torch.randn(B, N, A) * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
    with torch.no_grad():
        nobs = batch["next", "agent", "observation"]
        na = (torch.stack([t_actors[i](nobs[:, i]) for i in range(N)], 1) + noise).clamp(-1, 1)
        xin = torch.cat([batch["next", "state"], na.flatten(-2)], -1)
        q_next = torch.minimum(t_critics[0](xin), t_critics[1](xin)).squeeze(-1)
        not_term = (~batch["next", "terminated"].squeeze(-1)).float()
        y = batch["next", TEAM_REWARD].squeeze(-1) + cfg.gamma * not_term * q_next
        x = torch.cat([batch["state"], batch["agent", "action"].flatten(-2)], -1)
        ref_loss = sum(((c(x).squeeze(-1) - y) ** 2) for c in critics).mean()
    torch.manual_seed(5)
    out = learner.update(batch)
    assert out["loss_qvalue"] == pytest.approx(float(ref_loss), rel=1e-5)
    assert "loss_actor" not in out  # policy_delay = 2: the first update moves the critics only
    # the second update moves the critics, then the actors by -Q_1(s, mu(o)) under the moved critic 1,
    # then the targets by tau
    actor_before = [p.detach().clone() for p in learner.actor_net.parameters()]
    target_before = [p.detach().clone() for p in learner.target_actor.parameters()]
    per_agent = [_mlp_from_state_dict(learner.actor_net.agent_state_dict(i)) for i in range(N)]
    out = learner.update(batch)
    critic_1 = _critic_nets(learner.critic)[0]  # (the actor step leaves the critics alone)
    with torch.no_grad():
        obs = batch["agent", "observation"]
        a = torch.stack([per_agent[i](obs[:, i]) for i in range(N)], 1)
        ref_actor = -critic_1(torch.cat([batch["state"], a.flatten(-2)], -1)).mean()
    assert out["loss_actor"] == pytest.approx(float(ref_actor), rel=1e-5)
    for t0, p0, t1, p1 in zip(target_before, actor_before, learner.target_actor.parameters(), learner.actor_net.parameters()):
        assert not torch.equal(p0, p1)  # the actors moved
        torch.testing.assert_close(t1, (1 - cfg.tau) * t0 + cfg.tau * p1)
    assert all(p.grad is not None for p in learner.critic.parameters())  # from the critic step, not the actor's


def test_terminated_rows_do_not_bootstrap():
    torch.manual_seed(0)
    learner = MATD3(_spec(), O, S, MATD3Config(width=8, gamma=0.99))
    batch = _batch(terminated_rows=range(B))  # every row terminal: the target is the reward alone
    with torch.no_grad():
        x = torch.cat([batch["state"], batch["agent", "action"].flatten(-2)], -1)
        ref = sum(((c(x).squeeze(-1) - batch["next", TEAM_REWARD].squeeze(-1)) ** 2) for c in _critic_nets(learner.critic))
    assert learner.update(batch)["loss_qvalue"] == pytest.approx(float(ref.mean()), rel=1e-5)


def test_state_dict_round_trip_and_old_checkpoints_refused():
    torch.manual_seed(0)
    a = MATD3(_spec(), O, S, MATD3Config(width=8))
    for _ in range(3):
        a.update(_batch())
    b = MATD3(_spec(), O, S, MATD3Config(width=8))
    b.load_state_dict(copy.deepcopy(a.state_dict()))  # (as from a file: Adam would share a's state tensors)
    torch.manual_seed(2)
    la = a.update(_batch())
    torch.manual_seed(2)
    assert b.update(_batch()) == la and b.updates == a.updates == 4
    with pytest.raises(ValueError, match="older version"):
        b.load_state_dict({"loss": {}, "opt_actor": {}, "opt_critic": {}, "updates": 0})


def test_exploration_policy_adds_clipped_noise_only_under_random_exploration():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    torch.manual_seed(0)
    learner = MATD3(_spec(), O, S, MATD3Config(width=8))
    td = TensorDict({"agent": {"observation": torch.randn(2000, N, O)}}, batch_size=[2000])
    mean = learner.actor_net(td["agent", "observation"]).detach()
    with torch.no_grad():
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            assert torch.equal(learner.policy()(td.clone())["agent", "action"], mean)
        with set_exploration_type(ExplorationType.RANDOM):
            noisy = learner.policy(sigma=0.3)(td.clone())["agent", "action"]
            wide = learner.policy(sigma=5.0)(td.clone())["agent", "action"]
    inside = (mean + 0.9 < 1) & (mean - 0.9 > -1)  # far enough from the bounds that clipping is rare
    assert (noisy - mean)[inside].std().item() == pytest.approx(0.3, rel=0.05)
    assert (noisy - mean)[inside].mean().abs().item() < 0.02
    assert wide.abs().max() <= 1 and (wide.abs() == 1).float().mean() > 0.5  # clipped to the action bounds


def test_adam_step_is_the_optimiser_step_exactly():
    """``adam_step`` (the functional Adam on the optimiser's state) against ``opt.step()``: the same
    parameters and state, bit for bit, over 20 steps with weight decay; the first step creates the state."""
    torch.manual_seed(0)
    nets = [nn.Sequential(nn.Linear(5, 7), nn.ReLU(), nn.Linear(7, 2))]
    nets.append(copy.deepcopy(nets[0]))
    opts = [torch.optim.Adam(n.parameters(), lr=1e-2, weight_decay=0.01, fused=True) for n in nets]
    for _ in range(20):
        x = torch.randn(9, 5)
        for net, opt, step in zip(nets, opts, (lambda o: o.step(), adam_step)):
            opt.zero_grad(set_to_none=True)
            net(x).pow(2).sum().backward()
            step(opt)
    for a, b in zip(*(n.parameters() for n in nets)):
        assert torch.equal(a, b)
    sa, sb = (o.state_dict()["state"] for o in opts)
    assert float(sb[0]["step"]) == 20
    for i in sa:
        for k in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(sa[i][k], sb[i][k])
