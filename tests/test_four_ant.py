"""4Ant end to end on a small vault generated in the test by the dataset generator itself.

``python -m torchrl_coda.train.dataset_generator.collect --scenario Ant --agent-conf 4x2`` at smoke size (240 training
steps of width-16 MATD3, episodes of at most 40 steps), with Ant's healthy torso height narrowed to
[0.5, 1] so that some episodes end early (``terminated``) and others at the time limit: the four
vaults and cards, windows that never cross an episode end, the diffusion fit and sampling at Ant's
sizes, the realism report's physics for Ant, a CODA run with MADDPG+BC on four agents evaluated on
the real env, and the layout errors for a 4-agent vault given to 2-agent parts.
"""

import functools
import json
import math
import re

import pytest
import torch

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("tensorstore")

from torchrl_coda.data.datasets import VaultDataset  # noqa: E402
from torchrl_coda.data.vault import EPISODE, episode_returns, load_vault  # noqa: E402
from torchrl_coda.train.dataset_generator import env as collect_env  # noqa: E402
from torchrl_coda.train.dataset_generator.behaviour import MATD3Config  # noqa: E402
from torchrl_coda.train.dataset_generator.collect import DATASETS, CollectConfig, collect  # noqa: E402
from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, train_mamujoco  # noqa: E402

torch.set_num_threads(1)
N, O, A, S = 4, 42, 2, 105  # agents, observation (agent_obsk 1), action, state = qpos[2:] | qvel | 78 contact forces
MAX_STEPS = 40


@pytest.fixture(scope="module")
def vault(tmp_path_factory):
    out = tmp_path_factory.mktemp("ant")
    cfg = CollectConfig(out=str(out), scenario="Ant", agent_conf="4x2", max_steps=MAX_STEPS, total_steps=240,
                        random_steps=80, frames_per_batch=40, eval_every=80, eval_episodes=1, checkpoint_every=120,
                        episodes=3, progress=False, learner=MATD3Config(width=16, batch_size=32))
    with pytest.MonkeyPatch.context() as mp:  # unhealthy below z = 0.5 (Ant-v5's default is 0.2): early ends
        mp.setattr(collect_env, "make_mamujoco_env",
                   functools.partial(collect_env.make_mamujoco_env, healthy_z_range=(0.5, 1.0)))
        cards = collect(cfg)
    return out / "4ant.vlt", cards


def test_generator_writes_four_vaults_with_terminated_and_truncated_episodes(vault):
    root, cards = vault
    assert root.name == "4ant.vlt" and set(cards) == set(DATASETS)
    replay = load_vault(root, "Replay")
    term, trunc = replay["next", "terminated"].reshape(-1), replay["next", "truncated"].reshape(-1)
    assert bool(term.any()) and bool(trunc.any())  # both ways of ending are in the data
    ep = replay[EPISODE]
    ends = torch.nonzero(term | trunc).reshape(-1)
    # every stored Replay episode is complete (ends with done), a terminated one before the time limit
    assert int(ends[-1]) == replay.shape[0] - 1 and cards["Replay"]["episodes"] == ends.numel()
    lengths = torch.bincount(ep)
    assert int(lengths.max()) <= MAX_STEPS and int(lengths[ep[term]].min()) < MAX_STEPS
    assert torch.equal(ep[ends], torch.arange(ends.numel()))  # one end per episode
    for uid in ("Poor", "Medium", "Good"):
        td = load_vault(root, uid)
        assert td["agent", "observation"].shape[1:] == (N, O) and td["state"].shape[1:] == (S,)
        assert cards[uid]["episodes"] == 3 == episode_returns(td).numel()
        card = json.loads((root / f"{uid}.json").read_text())
        assert card["env_settings"] == {"scenario": "Ant", "agent_conf": "4x2", "agent_obsk": 1, "time_limit": MAX_STEPS,
                                        "underlying": "Gymnasium Ant-v5 (defaults)", "terminates": True}
        lengths = torch.bincount(td[EPISODE])  # episodes end early (terminated) or at the time limit
        assert card["terminated_episodes"] == int(td["next", "terminated"].sum())
        assert card["episode_lengths"] == {"min": int(lengths.min()), "mean": float(lengths.float().mean()),
                                           "max": int(lengths.max())}
        assert card["episode_length"] == (MAX_STEPS if bool((lengths == MAX_STEPS).all()) else None)
        assert all((root / "policies" / f"{uid}_actor_{i}.pt").is_file() for i in range(N))


def test_windows_never_cross_an_episode_end(vault, tmp_path):
    root, _ = vault
    data = VaultDataset(root, "Replay", batch_size=16, slice_len=5, root=tmp_path / "cache")
    batch = data.sample()
    assert batch.shape == (16, 5) and batch["agent", "observation"].shape == (16, 5, N, O)
    ep = batch[EPISODE]
    assert bool((ep == ep[:, :1]).all())  # one episode per window
    done = batch["next", "done"].reshape(16, 5)
    assert not bool(done[:, :-1].any())  # an episode end (terminal or time limit) only at a window's last step


def _run_cfg(root, tmp_path, **kw):
    base = dict(vault=str(root), dataset="Replay", scenario="4ant", updates=300, batch_size=4, seq_len=5,
                eval_every=300, eval_episodes=1, final_eval_episodes=1, env_max_steps=20, log_every=100, checkpoint_every=300,
                out_dir=str(tmp_path / "runs"), diffusion_fit_steps=4, diffusion_width=8, diffusion_batch_size=16,
                diffusion_held_out_episodes=1, diffusion_realism_every=2, diffusion_realism_windows=4,
                sampler_steps=3, pool_size=8, refresh_every=150, method="coda", guidance_scale="0.6")
    base.update(kw)
    return MaMuJoCoTrainConfig(**base)


def test_coda_run_with_four_agents_fits_samples_judges_and_evaluates(vault, tmp_path):
    root, _ = vault
    s = train_mamujoco(_run_cfg(root, tmp_path), progress=False)
    assert s["finished"] and [e["step"] for e in s["evals"]] == [300] and len(s["final_returns"]) == 1
    # the diffusion model at Ant's sizes: observations derived from the 105-dim state by the env's map
    d = s["diffusion"]
    assert d["spec"]["scenario"] == "4ant" and d["spec"]["observations"] == "derived"
    real = d["realism"]["real"]  # held-out real windows replay exactly in the simulator (the contact forces too)
    assert real["state_error"] < 1e-3 and real["observation_mismatch"] == 0.0
    # the synthetic pools: made at steps 0 and 150, each judged by Ant's physics
    assert [r["step"] for r in s["refreshes"]] == [0, 150]
    for r in s["refreshes"]:  # a 4-step model's windows break Ant's physics, and the judge sees it (in std units)
        pool = r["pool_realism"]
        assert math.isfinite(pool["state_error"]) and pool["state_error"] > max(0.05, 100 * real["state_error"])
        assert math.isfinite(pool["reward_error_rel"]) and pool["observation_mismatch"] < 1e-5
    assert all(torch.isfinite(torch.tensor(h["loss_qvalue"])) for h in s["history"])


def test_a_four_agent_vault_given_to_two_agent_parts_is_a_layout_error(vault, tmp_path):
    from tensordict import TensorDict

    from torchrl_coda import DiffusionConfig, TrajectoryDiffusion
    from torchrl_coda.modules import GRUActor, GRUActorConfig

    root, _ = vault
    td = load_vault(root, "Good")
    actor = GRUActor(GRUActorConfig(n_agents=2, obs_dim=12, action_dim=3))
    with pytest.raises(ValueError, match=r"observation has \[N, O\] = \[4, 42\], the actor was built for n_agents=2"):
        actor(TensorDict({("agent", "observation"): td["agent", "observation"][:3], "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3]))
    from torchrl_coda.envs import make_mamujoco_env

    two = make_mamujoco_env(seed=0, max_steps=30)
    torch.manual_seed(0)
    model = TrajectoryDiffusion.from_data(two.rollout(60, break_when_any_done=False),
                                          DiffusionConfig(horizon=5, batch_size=8))
    with pytest.raises(ValueError, match=re.escape(
            "field ('agent', 'observation') has per-step shape [4, 42], the layout expects [2, 12] "
            "(n_agents=2, obs_dim=12, action_dim=3, state_dim=17); the data have 4 agents, the model 2;")):
        model.prepare_data(td)
    with pytest.raises(ValueError, match=re.escape(
            "field ('agent', 'observation') has per-step shape (4, 42), the env spec says (2, 12)")):
        train_mamujoco(_run_cfg(root, tmp_path, scenario="2halfcheetah", method="none"), progress=False)
