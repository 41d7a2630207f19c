"""Runs that cannot collide: run folders keyed by scenario, and a folder of another config or commit refused.

The issue's rule: a run counts as finished only if its recorded commit, config and evaluation
settings match the command; anything else is a one-line error naming the difference, never a
silent skip or resume. And the end of every run is evaluated over ``final_eval_episodes`` episodes.
"""

import json

import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("tensorstore")

from helpers import tiny_mamujoco_vault, tiny_train_config  # noqa: E402
from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, run_dir, train_mamujoco  # noqa: E402
from torchrl_coda.train.mamujoco.identity import run_differences  # noqa: E402
from torchrl_coda.train.mamujoco.summary import collect_runs, summarise  # noqa: E402
from torchrl_coda.train.mamujoco.summary_tables import critic_table  # noqa: E402
from torchrl_coda.train.mamujoco.sweep import run_status  # noqa: E402


@pytest.fixture(scope="module")
def tiny_vault(tmp_path_factory):
    return tiny_mamujoco_vault(tmp_path_factory.mktemp("vault"))


def test_scenario_keys_run_folders_and_models():
    half = MaMuJoCoTrainConfig(dataset="Replay", out_dir="runs/x")
    ant = MaMuJoCoTrainConfig(dataset="Replay", scenario="4ant", out_dir="runs/x")
    assert str(run_dir(half)) == "runs/x/2halfcheetah/Replay/maddpg_bc-none/seed0"
    assert str(run_dir(ant)) == "runs/x/4ant/Replay/maddpg_bc-none/seed0"
    assert str(half.model_path()) == "runs/x/2halfcheetah/diffusion/Replay.pt"
    assert str(ant.model_path()) == "runs/x/4ant/diffusion/Replay.pt"


def test_final_evaluation_plays_final_eval_episodes_and_records_each(tiny_vault, tmp_path):
    cfg = tiny_train_config(tiny_vault, tmp_path, method="none", updates=6, eval_every=3, eval_episodes=1,
                            final_eval_episodes=3)
    s = train_mamujoco(cfg, progress=False)
    assert [(e["step"], len(e["returns"])) for e in s["evals"]] == [(3, 1), (6, 3)]
    assert s["final_returns"] == s["evals"][-1]["returns"]
    assert len(set(s["final_returns"])) == 3  # three episodes of their own seeds (eval_seed + k), not one repeated
    assert s["final_return"] == pytest.approx(sum(s["final_returns"]) / 3)
    # the critic's on-policy value at each final episode's first step, beside its discounted return
    final = s["evals"][-1]
    assert len(final["critic_q0"]) == 3 and len(final["discounted_returns"]) == 3
    # HalfCheetah never terminates: every episode runs to the time limit, and the summary says so
    assert final["lengths"] == [20, 20, 20] and final["terminated"] == [False, False, False]
    assert "critic_q0" not in s["evals"][0]  # intermediate evaluations do not score the critic
    d = summarise(collect_runs(cfg.out_dir), q_reference=False)["2halfcheetah/Tiny"]["methods"]["maddpg_bc-none"]
    d = d["diagnostics"]
    q, g = sum(final["critic_q0"]) / 3, sum(final["discounted_returns"]) / 3
    assert d["terminated_episode_fraction"] == 0.0 and d["mean_episode_length"] == 20.0
    assert d["on_policy_value_error"] == pytest.approx(q - g) and d["on_policy_value_error_rel"] == pytest.approx((q - g) / abs(g))
    assert "| 2halfcheetah/Tiny | MADDPG+BC |" in critic_table({"2halfcheetah/Tiny": {"methods": {"maddpg_bc-none": {
        "label": "MADDPG+BC", "diagnostics": d}}}})


def test_discounted_return_of_an_episode(tiny_vault, tmp_path):
    from torchrl_coda.modules.gru_actor import GRUActor, GRUActorConfig
    from torchrl_coda.train.mamujoco import make_env
    from torchrl_coda.train.mamujoco.env import evaluate_episodes

    cfg = tiny_train_config(tiny_vault, tmp_path, env_max_steps=6)
    actor = GRUActor(GRUActorConfig(2, 12, 3))
    play = lambda gamma: evaluate_episodes(actor, _env(make_env, cfg, actor), 2, gamma=gamma)
    undiscounted, halved = play(1.0), play(0.5)
    assert [e["return"] for e in undiscounted] == pytest.approx([e["discounted_return"] for e in undiscounted])
    assert [e["return"] for e in halved] == pytest.approx([e["return"] for e in undiscounted])  # same episodes
    assert all(e["state0"].shape == (17,) and e["action0"].shape == (2, 3) for e in halved)
    # Σ_t 0.5^t r_t: a 6-step episode's rewards are bounded, so it differs from the plain sum
    assert any(abs(e["discounted_return"] - e["return"]) > 1e-6 for e in halved)


def test_evaluation_records_an_early_end_as_terminated():
    """An Ant whose torso starts outside a narrowed healthy range ([0.9, 1]; it starts near 0.75) is
    ended by the task on its first step: length 1, ``terminated``; with the time limit first, not."""
    pytest.importorskip("gymnasium_robotics")
    from torchrl_coda.envs.mamujoco import make_mamujoco_env
    from torchrl_coda.modules.gru_actor import GRUActor, GRUActorConfig
    from torchrl_coda.train.mamujoco.env import evaluate_episodes

    actor = GRUActor(GRUActorConfig(4, 42, 2))
    for z_range, (length, terminated) in (((0.9, 1.0), (1, True)), ((0.2, 1.0), (3, False))):
        env = make_mamujoco_env("Ant", "4x2", seed=0, episode_seeds=True, max_steps=3, healthy_z_range=z_range)
        env.append_transform(actor.make_tensordict_primer())
        played = evaluate_episodes(actor, env, 2)
        env.close()
        assert [(e["length"], e["terminated"]) for e in played] == [(length, terminated)] * 2, z_range


def _env(make_env, cfg, actor):
    env = make_env(cfg, seed=cfg.eval_seed)
    env.append_transform(actor.make_tensordict_primer())
    return env


def test_a_finished_run_of_another_config_or_commit_is_refused(tiny_vault, tmp_path):
    cfg = tiny_train_config(tiny_vault, tmp_path, method="none")
    first = train_mamujoco(cfg, progress=False)
    assert run_status(cfg) == "finished" and train_mamujoco(cfg, progress=False)["history"] == first["history"]
    # the same folder asked with other evaluation settings: one line naming the field, from the run and the sweep
    other = MaMuJoCoTrainConfig(**{**cfg.__dict__, "final_eval_episodes": 5})
    assert run_dir(other) == run_dir(cfg)
    with pytest.raises(ValueError, match=r"final_eval_episodes \(recorded 2, asked 5\)") as err:
        train_mamujoco(other, progress=False)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="final_eval_episodes"):
        run_status(other)
    # a recorded commit that is not this checkout's
    path = run_dir(cfg) / "summary.json"
    s = json.loads(path.read_text())
    s["code"] = {"commit": "0123456789abcdef0123", "dirty": False}
    path.write_text(json.dumps(s))
    if run_differences(s["config"], None, cfg) == [] and first["code"]["commit"]:  # inside a git checkout
        with pytest.raises(ValueError, match=r"commit \(recorded 0123456789ab, this checkout"):
            train_mamujoco(cfg, progress=False)
    # a summary recorded before a field existed did not run with it: not finished as asked
    del s["config"]["final_eval_episodes"]
    s["code"] = first["code"]
    path.write_text(json.dumps(s))
    with pytest.raises(ValueError, match=r"final_eval_episodes \(recorded '<absent>', asked 2\)"):
        train_mamujoco(cfg, progress=False)


def test_a_checkpoint_of_another_commit_is_not_resumed(tiny_vault, tmp_path):
    import torch

    cfg = tiny_train_config(tiny_vault, tmp_path, method="none", updates=6, checkpoint_every=3)
    train_mamujoco(cfg, progress=False)
    folder = run_dir(cfg)
    (folder / "summary.json").unlink()
    state = torch.load(folder / "checkpoint.pt", weights_only=False)
    if not state["code"]["commit"]:
        pytest.skip("outside a git checkout no commit is recorded")
    state["code"] = {"commit": "f" * 40, "dirty": False}
    torch.save(state, folder / "checkpoint.pt")
    longer = MaMuJoCoTrainConfig(**{**cfg.__dict__, "updates": 9})  # would resume from the checkpoint
    with pytest.raises(ValueError, match=r"holds a checkpoint of another configuration or code: commit"):
        train_mamujoco(longer, progress=False)
