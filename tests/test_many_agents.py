"""The whole pipeline with 4 and 6 agents on the real MaMuJoCo envs (4Ant "4x2", HalfCheetah "6x1").

There are no 4- or 6-agent datasets: each case writes random-action rollouts of the real env
(3 episodes of 16 steps) to a tiny vault in the OG-MARL format and reads it back as a
``VaultDataset``, as the MaMuJoCo runs read theirs. Then, at tiny sizes: the layout from the
data, a few diffusion fit steps, guided sampling with a ``GRUActor``, ``CODATransform`` on the
dataset's replay buffer, MADDPG+BC updates on its mixed batches, and an evaluation episode through
the actor's primer and ``env.rollout``.
"""

import math
from types import SimpleNamespace

import pytest
import torch

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("tensorstore")

from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type  # noqa: E402
from torchrl.modules import set_recurrent_mode  # noqa: E402
from torchrl.objectives import SoftUpdate  # noqa: E402

from torchrl_coda import CODATransform, DiffusionConfig, PolicyGuidance, TrajectoryDiffusion, TrajectoryLayout  # noqa: E402
from torchrl_coda.data.datasets import VaultDataset  # noqa: E402
from torchrl_coda.data.vault import transitions_to_leaves, write_vault  # noqa: E402
from torchrl_coda.diffusion.sampler import HeunSamplerConfig  # noqa: E402
from torchrl_coda.diffusion.unet1d import UNet1DConfig  # noqa: E402
from torchrl_coda.envs import make_mamujoco_env  # noqa: E402
from torchrl_coda.envs.mamujoco import PadObservationWrapper  # noqa: E402
from torchrl_coda.modules import GRUActor, GRUActorConfig, TwinCritic, TwinCriticConfig  # noqa: E402
from torchrl_coda.objectives import MADDPGBCLoss  # noqa: E402
from torchrl_coda.train.mamujoco import evaluate_actor  # noqa: E402

torch.set_num_threads(1)

# scenario, agent_conf, and the sizes of this install: N agents, O obs (padded), A action, S state,
# the raw per-agent observation sizes and C = S + N*O + N*A + 2 channels
CASES = {
    "4ant": ("Ant", "4x2", dict(n=4, o=42, a=2, s=105, raw_obs=[42, 42, 42, 42], channels=283)),
    "6halfcheetah": ("HalfCheetah", "6x1", dict(n=6, o=9, a=1, s=17, raw_obs=[9, 9, 8, 9, 9, 8], channels=79)),
}
EPISODE_LEN, EPISODES = 16, 3
SEQ_LEN, BATCH = 5, 4
HORIZON = SEQ_LEN + 1  # as the MaMuJoCo runs: every synthetic step of a window has its successor


def _rollout_vault(env, root):
    """Random-action rollouts of ``env`` written as a vault; returns the vault folder."""
    torch.manual_seed(0)  # the env's random actions come from torch's global RNG
    roll = env.rollout(EPISODES * EPISODE_LEN, break_when_any_done=False)
    write_vault(root / "random.vlt", "Random", transitions_to_leaves(roll))
    return root / "random.vlt"


def _dataset(case, **kw):
    return VaultDataset(case.vault, "Random", batch_size=BATCH, slice_len=SEQ_LEN, root=case.cache, **kw)


def _coda_buffer(case, actor, seed=0):
    data = _dataset(case)
    transform = CODATransform(case.model, actor, ratio=0.5, refresh_every=1000, num_trajectories=8,
                              guidance_scale=0.6, generator=torch.Generator().manual_seed(seed))
    transform.attach(data)
    return data, transform


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def case(request, tmp_path_factory):
    scenario, conf, sizes = CASES[request.param]
    root = tmp_path_factory.mktemp(request.param)
    env = make_mamujoco_env(scenario, conf, seed=0, max_steps=EPISODE_LEN)
    vault = _rollout_vault(env, root)
    c = SimpleNamespace(name=request.param, scenario=scenario, conf=conf, env=env, vault=vault,
                        cache=root / "cache", **sizes)
    c.data = _dataset(c, env=env)  # the vault's fields checked against the env's specs
    c.flat = c.data.storage.get(torch.arange(len(c.data)))
    config = DiffusionConfig(horizon=HORIZON, unet=UNet1DConfig(dim=8), batch_size=16,
                             sampler=HeunSamplerConfig(num_steps=3))
    c.model = TrajectoryDiffusion.from_data(c.data, config, seed=0)
    c.fit_losses = c.model.fit(steps=3, generator=torch.Generator().manual_seed(0), progress=False)
    torch.manual_seed(1)
    c.actor = GRUActor(GRUActorConfig(c.n, c.o, c.a))
    yield c
    env.close()


# ------------------------------------------------------------------ env and data


@pytest.mark.parametrize("name", list(CASES))
def test_pad_observation_wrapper_pads_with_zeros_only_where_sizes_differ(name):
    from gymnasium_robotics import mamujoco_v1

    scenario, conf, sizes = CASES[name]
    raw = mamujoco_v1.parallel_env(scenario, conf, agent_obsk=1)
    padded = PadObservationWrapper(mamujoco_v1.parallel_env(scenario, conf, agent_obsk=1))
    assert [raw.observation_space(a).shape[0] for a in raw.possible_agents] == sizes["raw_obs"]
    assert all(padded.observation_space(a).shape == (sizes["o"],) for a in padded.possible_agents)
    assert padded.padded == (min(sizes["raw_obs"]) < sizes["o"])
    (obs_raw, _), (obs_pad, _) = raw.reset(seed=3), padded.reset(seed=3)
    zero = {a: raw.action_space(a).sample() * 0 for a in raw.possible_agents}
    steps = [(obs_raw, obs_pad), (raw.step(zero)[0], padded.step(zero)[0])]
    for o_raw, o_pad in steps:
        for agent, size in zip(raw.possible_agents, sizes["raw_obs"]):
            assert o_pad[agent].shape == (sizes["o"],)
            assert (o_pad[agent][:size] == o_raw[agent]).all()  # the agent's own observation, unchanged
            assert (o_pad[agent][size:] == 0).all()
    raw.close()
    padded.close()


def test_env_specs_and_random_data(case):
    check_env_specs(case.env)
    obs_spec, act_spec = case.env.full_observation_spec, case.env.full_action_spec
    assert obs_spec["agent", "observation"].shape == (case.n, case.o)
    assert act_spec["agent", "action"].shape == (case.n, case.a)
    assert obs_spec["state"].shape == (case.s,)
    t = EPISODES * EPISODE_LEN
    d = case.flat
    assert d.shape == (t,) and len(case.data) == t
    assert d["agent", "observation"].shape == (t, case.n, case.o) and d["state"].shape == (t, case.s)
    assert d["agent", "action"].shape == (t, case.n, case.a) and d["agent", "action"].abs().max() <= 1
    reward = d["next", "agent", "reward"]
    assert reward.shape == (t, case.n, 1) and torch.equal(reward, reward[:, :1].expand_as(reward))  # team reward
    assert int(d["next", "done"].sum()) == EPISODES  # three time-limit ends, no terminal
    # padded observation entries (HalfCheetah 6x1: agents 2 and 5) are zero, the others are not all zero
    for i, size in enumerate(case.raw_obs):
        assert (d["agent", "observation"][:, i, size:] == 0).all()
        assert (d["agent", "observation"][:, i, :size] != 0).any()


def test_layout_from_data_and_specs(case):
    layout = TrajectoryLayout.from_tensordict(case.flat)
    assert (layout.n_agents, layout.obs_dim, layout.action_dim, layout.state_dim) == (case.n, case.o, case.a, case.s)
    assert layout.num_channels == case.channels == case.s + case.n * (case.o + case.a) + 2
    specs = TrajectoryLayout.from_specs(case.env.full_observation_spec, case.env.full_action_spec)
    assert specs.to_dict() == layout.to_dict() == case.model.layout.to_dict()
    batch = case.data.sample()
    x = layout.to_channels(batch)  # [B, C, L]
    assert x.shape == (BATCH, case.channels, SEQ_LEN)
    obs = x[:, layout.slice("observation")]
    act = x[:, layout.action_channels]
    for i in range(case.n):  # agent-major channel blocks
        assert torch.equal(obs[:, i * case.o : (i + 1) * case.o], batch["agent", "observation"][:, :, i].transpose(1, 2))
        assert torch.equal(act[:, i * case.a : (i + 1) * case.a], batch["agent", "action"][:, :, i].transpose(1, 2))
    back = layout.from_channels(x)
    for key in ("state", ("agent", "observation"), ("agent", "action")):
        assert torch.equal(back[key], batch[key])


# ------------------------------------------------------------------ diffusion and guidance


def test_fit_and_guided_sampling(case):
    assert len(case.fit_losses) == 3 and all(math.isfinite(v) for v in case.fit_losses)
    layout, n = case.model.layout, 8
    guidance = PolicyGuidance(case.actor, 0.6)
    gen = lambda: torch.Generator().manual_seed(1)  # noqa: E731
    x = case.model.sample_channels(n, guidance=guidance, generator=gen())
    assert x.shape == (n, case.channels, HORIZON) and torch.isfinite(x).all()
    unguided = case.model.sample_channels(n, generator=gen())
    # lambda = 0 is unguided bit for bit; lambda > 0 moves the actions
    assert torch.equal(case.model.sample_channels(n, guidance=guidance.with_scale(0.0), generator=gen()), unguided)
    assert not torch.equal(x[:, layout.action_channels], unguided[:, layout.action_channels])
    w = layout.from_channels(x)
    assert w.shape == (n, HORIZON)
    assert w["agent", "observation"].shape == (n, HORIZON, case.n, case.o)
    assert w["agent", "action"].shape == (n, HORIZON, case.n, case.a)
    assert w["agent", "action"].abs().max() <= 1
    assert w["next", "agent", "reward"].shape == (n, HORIZON, case.n, 1) and w["synthetic"].all()
    assert w["mask"][:, :-1].all() and not w["mask"][:, -1].any()
    # the guidance reads each agent's observation and action where the layout puts them
    inputs = guidance.policy_inputs(x, layout)
    assert torch.equal(inputs["agent", "observation"], w["agent", "observation"])
    assert torch.equal(inputs["agent", "action"], w["agent", "action"])
    g = guidance.gradient(case.model.normalizer(x), layout, case.model.normalizer)
    assert g.shape == (n, case.n * case.a, HORIZON) and torch.isfinite(g).all() and (g != 0).any()
    for i, size in enumerate(case.raw_obs):  # a constant (padded) channel is generated exactly
        assert (w["agent", "observation"][..., i, size:] == 0).all()


def test_transform_batches_match_real_batches(case):
    data, transform = _coda_buffer(case, case.actor)
    real = _dataset(case).sample()
    batch = data.sample()
    assert batch.shape == real.shape == (BATCH, SEQ_LEN)
    real_keys, keys = set(real.keys(True, True)), set(batch.keys(True, True))
    assert keys - real_keys == {"synthetic", ("collector", "mask")} and real_keys <= keys
    for key in real_keys:
        assert batch[key].shape == real[key].shape and batch[key].dtype == real[key].dtype, key
    assert batch["agent", "observation"].shape == (BATCH, SEQ_LEN, case.n, case.o)
    syn = batch["synthetic"]
    assert syn.shape == (BATCH, SEQ_LEN, 1) and syn.dtype == torch.bool
    rows = syn.squeeze(-1).any(-1)
    assert torch.equal(rows, syn.squeeze(-1).all(-1))  # whole windows are synthetic or real
    assert int(rows.sum()) == round(0.5 * BATCH) and torch.equal(rows, transform.last_synthetic)
    # synthetic rows have no storage slot; real rows are the stored transitions at their index
    assert (batch["index"][rows] == -1).all() and (batch["index"][~rows] >= 0).all()
    stored = case.flat[batch["index"][~rows].reshape(-1)]
    assert torch.equal(batch["agent", "observation"][~rows].reshape(-1, case.n, case.o), stored["agent", "observation"])
    # synthetic rows are windows of the pool generated for this actor (its first L steps)
    pool = transform._windows[:, :SEQ_LEN]
    assert pool.shape == (8, SEQ_LEN)
    for obs in batch["agent", "observation"][rows]:
        assert any(torch.equal(obs, p) for p in pool["agent", "observation"])
    assert batch["collector", "mask"][~rows].all()


# ------------------------------------------------------------------ learner and evaluation


def test_maddpg_bc_updates_on_mixed_batches(case):
    torch.manual_seed(2)
    actor = GRUActor(GRUActorConfig(case.n, case.o, case.a))
    loss = MADDPGBCLoss(actor, TwinCritic(TwinCriticConfig(case.s, case.n, case.a)))
    opt_a = torch.optim.Adam(list(loss.actor_network_params.values(True, True)), lr=3e-4)
    opt_c = torch.optim.Adam(list(loss.qvalue_network_params.values(True, True)), lr=3e-4)
    updater = SoftUpdate(loss, tau=0.005)
    data, transform = _coda_buffer(case, actor, seed=1)
    before = {k: v.detach().clone() for k, v in loss.state_dict().items()}
    for _ in range(3):
        batch = data.sample()
        assert int(batch["synthetic"].squeeze(-1).any(-1).sum()) == round(0.5 * BATCH)
        out = loss(batch)
        assert out["q_data_rows"].shape == (BATCH,)
        for key in ("loss_actor", "loss_qvalue", "q_data", "q_policy", "lmbd", "bc_loss", "target_value"):
            assert out[key].shape == () and math.isfinite(float(out[key].detach())), key
        assert 0 < float(out["valid_fraction"]) <= 1
        opt_a.zero_grad(set_to_none=True)
        opt_c.zero_grad(set_to_none=True)
        (out["loss_actor"] + out["loss_qvalue"]).backward()
        opt_a.step()
        opt_c.step()
        updater.step()
    after = loss.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(k.startswith("actor_network_params") for k in moved)
    assert any(k.startswith("qvalue_network_params") for k in moved)
    assert any(k.startswith("target_actor_network_params") for k in moved)  # SoftUpdate moved the targets
    assert any(k.startswith("target_qvalue_network_params") for k in moved)
    assert transform.num_refreshes == 1  # one pool, generated for the live actor on the first sample


def test_evaluation_episode_carries_the_hidden_state(case):
    steps = 5
    env = make_mamujoco_env(case.scenario, case.conf, seed=1, max_steps=steps)
    env.append_transform(case.actor.make_tensordict_primer())
    returns = evaluate_actor(case.actor, env, 1)
    env.close()
    assert len(returns) == 1 and math.isfinite(returns[0])
    env = make_mamujoco_env(case.scenario, case.conf, seed=1, max_steps=steps)
    env.append_transform(case.actor.make_tensordict_primer())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(False):
        ro = env.rollout(100, case.actor, break_when_any_done=True)
        window, _ = case.actor.forward_sequence(ro["agent", "observation"][None])
    env.close()
    assert ro.shape == (steps,) and bool(ro["next", "truncated"][-1]) and not ro["next", "terminated"].any()
    assert ro["agent", "action"].shape == (steps, case.n, case.a) and ro["agent", "action"].abs().max() <= 1
    rhs = ro["agent", "rhs"]
    assert rhs.shape == (steps, case.n, 64) and (rhs[0] == 0).all() and (rhs[1:] != 0).any()
    assert torch.equal(rhs[1:], ro["next", "agent", "rhs"][:-1])  # carried from step to step by the primer
    # stepping through the episode gives the actions of one window over the same observations
    torch.testing.assert_close(ro["agent", "action"], window[0], rtol=1e-5, atol=1e-6)
    assert returns[0] == pytest.approx(float(ro["next", "agent", "reward"][:, 0, 0].sum()), rel=1e-6)
