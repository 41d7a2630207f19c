"""The realism report: real windows are its floor, broken ones fail it, bad inputs are named.

The fixture is random-action rollouts of the real 2HalfCheetah env (6 episodes of 60 steps), so
nothing here needs ``../shared``; the shared Replay vault is checked too where it is present.
"""

import math
from pathlib import Path

import pytest
import torch

pytest.importorskip("gymnasium_robotics")

from helpers import timeout  # noqa: E402
from torchrl_coda.data.datasets import DEFAULT_VAULT  # noqa: E402
from torchrl_coda.envs import make_mamujoco_env  # noqa: E402
from torchrl_coda.envs.mamujoco_physics import MuJoCoSimulator, mamujoco_observation_index  # noqa: E402
from torchrl_coda.realism import (  # noqa: E402
    RealismReference,
    RealismThresholds,
    cut_windows,
    held_out_split,
    realism_report,
)
from torchrl_coda.realism.physics import PhysicsRealism  # noqa: E402

H = 8


@pytest.fixture(scope="module")
def rollouts():
    env = make_mamujoco_env(seed=0, max_steps=60)
    torch.manual_seed(0)
    parts = []
    for k in range(6):
        ro = env.rollout(60, break_when_any_done=True)
        ro.set("episode", torch.full(ro.shape, k))
        parts.append(ro)
    env.close()
    return torch.cat(parts)


@pytest.fixture(scope="module")
def reference(rollouts):
    fit, held = held_out_split(rollouts, episodes=2)
    return RealismReference.from_transitions(fit, held, H, observation_index=mamujoco_observation_index(),
                                             bank_windows=500, statistic_windows=500, held_out_windows=100)


@pytest.fixture(scope="module")
def simulator():
    return MuJoCoSimulator("HalfCheetah", "2x3")


def _reshift(w):
    """``("next", state)`` made consistent with the rows' new order (as a generator's windows are)."""
    w = w.clone()
    w.set(("next", "state"), torch.cat([w["state"][:, 1:], w["state"][:, -1:]], 1))
    missing = torch.zeros(*w.shape, 1, dtype=torch.bool)
    missing[:, -1] = True
    w.set("next_missing", missing)
    return w


def test_held_out_split_spreads_the_episodes(rollouts):
    fit, held = held_out_split(rollouts, episodes=2)
    assert sorted(torch.unique(held["episode"]).tolist()) == [1, 4]
    assert fit.shape[0] + held.shape[0] == rollouts.shape[0]
    with pytest.raises(ValueError, match="hold out"):
        held_out_split(rollouts, episodes=6)
    # episodes that end early (Ant's terminations) are passed over when shorter than the windows
    short = rollouts.clone()
    ids = short["episode"].clone()
    ids[(ids == 1) & (torch.arange(ids.numel()) % 2 == 0)] = 99  # episode 1 loses half of its steps to id 99
    short.set("episode", ids)
    n1 = int((ids == 1).sum())
    _, held = held_out_split(short, episodes=2, min_length=n1 + 1)
    assert 1 not in torch.unique(held["episode"]).tolist() and 99 not in torch.unique(held["episode"]).tolist()
    with pytest.raises(ValueError, match="at least 10000 steps"):
        held_out_split(rollouts, episodes=2, min_length=10_000)


def test_real_windows_are_the_floor(reference, simulator):
    rep = realism_report(reference.held_out_windows, reference, simulator=simulator)
    assert rep.physics["state_error_rms"] < 1e-4 and rep.physics["state_error_p99"] < 1e-4
    assert rep.physics["reward_error_rms"] < 1e-4
    assert rep.consistency["rms"] == 0.0
    assert math.isclose(rep.novelty["ratio"], 1.0)
    assert rep.physics["transitions"] == reference.held_out_windows.shape[0] * H  # real windows: every successor known
    assert len(rep.physics["state_error_per_dim"]) == 17 and len(rep.temporal["lag1"]) == 17
    # the root height varies slowly and its window means spread: within windows its lag-1 is lower
    assert rep.temporal["lag1_within"][0] < rep.temporal["lag1"][0]


@pytest.mark.parametrize("breakage", ["time_reversed", "agents_swapped", "actions_shuffled"])
def test_broken_windows_fail_the_physics(reference, simulator, breakage):
    w = reference.held_out_windows.clone()
    if breakage == "time_reversed":
        w = _reshift(w[:, torch.arange(H - 1, -1, -1)])
    elif breakage == "agents_swapped":
        w.set(("agent", "action"), w["agent", "action"].flip(-2))
    else:
        w.set(("agent", "action"), w["agent", "action"][torch.randperm(w.shape[0], generator=torch.Generator().manual_seed(0))])
    rep = realism_report(w, reference, simulator=simulator)
    assert rep.physics["state_error_rms"] >= 0.5, rep.physics["state_error_rms"]
    assert any(f.startswith("state_error") for f in rep.failures(RealismThresholds()))


def test_copies_of_the_training_data_score_zero_novelty(rollouts, reference, simulator):
    fit, _ = held_out_split(rollouts, episodes=2)
    copies = cut_windows(fit, H, 50)
    rep = realism_report(copies, reference, simulator=simulator)
    assert rep.novelty["ratio"] < 0.05 and rep.failures() == ["novelty_ratio = %.4g, needs >= 0.9" % rep.novelty["ratio"]]
    # the training windows' returns are the data's own; shifted rewards move the whole distribution
    assert rep.marginal["window_return_w1"] < 0.25 and rep.headline()["window_return_w1"] == rep.marginal["window_return_w1"]
    reward = ("next", "agent", "reward")
    copies.set(reward, copies.get(reward) + 3 * copies.get(reward).std())
    far = realism_report(copies, reference, simulator=simulator).marginal
    assert far["window_return_w1"] > 1.0 and far["window_return_mean"] > rep.marginal["window_return_mean"]


def test_physics_realism_scores_each_trajectory(reference, simulator):
    from torchrl_coda.data.trajectories import TrajectoryLayout

    layout = TrajectoryLayout.from_tensordict(reference.held_out_windows.reshape(-1))
    x = layout.to_channels(reference.held_out_windows[:4])
    broken = x.clone()
    broken[2:, layout.action_channels] = -broken[2:, layout.action_channels]
    score = PhysicsRealism(simulator, layout, reference.state_std)(broken)
    assert score.shape == (4,) and bool((score[:2] < 1e-4).all()) and bool((score[2:] > 0.05).all())


def test_bad_inputs_name_the_field(reference, simulator, rollouts):
    with pytest.raises(KeyError, match="state"):
        realism_report(reference.held_out_windows.exclude("state"), reference, simulator=simulator)
    with pytest.raises(ValueError, match="H = 8"):
        realism_report(reference.held_out_windows[:, :4], reference)
    with pytest.raises(ValueError, match="cannot set the simulator state"):
        MuJoCoSimulator("Swimmer", "2x1")
    with pytest.raises(ValueError, match="not a MaMuJoCo env"):
        from torchrl_coda.envs import make_polynomial_env

        MuJoCoSimulator.from_env(make_polynomial_env("multiplication"))
    wrong = [list(reversed(row)) for row in mamujoco_observation_index()]
    fit, held = held_out_split(rollouts, episodes=2)
    with pytest.raises(ValueError, match="observation map does not hold.*'agent', 'observation'"):
        RealismReference.from_transitions(fit, held, H, observation_index=wrong)


def test_simulator_from_a_torchrl_env_knows_its_partition():
    sim = MuJoCoSimulator.from_env(make_mamujoco_env())
    assert (sim.scenario, sim.agent_conf, sim.state_dim) == ("HalfCheetah", "2x3", 17)


@pytest.mark.skipif(not Path(DEFAULT_VAULT).exists(), reason="the shared vaults are not here")
def test_shared_replay_vault_replays_exactly(simulator):
    from torchrl_coda.realism import vault_transitions

    fit, held = held_out_split(vault_transitions(DEFAULT_VAULT, "Replay"), episodes=5)
    ref = RealismReference.from_transitions(fit, held, 21, observation_index=mamujoco_observation_index(),
                                            bank_windows=2000, held_out_windows=300)
    rep = realism_report(ref.held_out_windows, ref, simulator=simulator)
    assert rep.physics["state_error_rms"] < 1e-4 and rep.consistency["rms"] == 0.0
    rev = _reshift(ref.held_out_windows[:, torch.arange(20, -1, -1)])
    assert realism_report(rev, ref, simulator=simulator).physics["state_error_rms"] >= 0.5


def test_realism_example_writes_json_and_png_and_checks(tmp_path):
    """examples/mamujoco_realism.py on a tiny vault of the real env and a model fitted on it."""
    import json
    import os
    import subprocess
    import sys

    pytest.importorskip("tensorstore")
    from torchrl_coda.data.vault import transitions_to_leaves, write_vault
    from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, fit_or_load_diffusion

    root = tmp_path / "2halfcheetah.vlt"
    env = make_mamujoco_env(seed=0, max_steps=30)
    torch.manual_seed(0)
    write_vault(root, "Tiny", transitions_to_leaves(env.rollout(180, break_when_any_done=False)))
    cfg = MaMuJoCoTrainConfig(vault=str(root), dataset="Tiny", seq_len=5, out_dir=str(tmp_path / "runs"),
                              diffusion_fit_steps=4, diffusion_width=8, sampler_steps=3,
                              diffusion_held_out_episodes=2, diffusion_realism_every=0)
    fit_or_load_diffusion(cfg, progress=False)
    repo = Path(__file__).resolve().parents[1]
    script = [sys.executable, str(repo / "examples" / "mamujoco_realism.py")]
    args = ["--model", str(cfg.model_path()), "--vault", str(root), "--dataset", "Tiny", "--held-out-episodes", "2",
            "--windows", "16", "--out", str(tmp_path / "out"), "--check"]
    envvars = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(script + args, cwd=repo, env=envvars, capture_output=True, text=True, timeout=timeout(300))
    assert proc.returncode == 1, proc.stderr[-3000:]  # a 4-step model misses the thresholds
    assert "realism check failed: state_error" in proc.stderr
    result = json.loads((tmp_path / "out" / "realism.json").read_text())
    assert result["real"]["physics"]["state_error_rms"] < 1e-4
    assert result["synthetic"]["physics"]["state_error_rms"] > 0.25 and result["failures"]
    assert result["synthetic"]["windows"] == 16 and (tmp_path / "out" / "realism.png").stat().st_size > 10_000
    assert len(result["synthetic_headlines"]) == 3 and "**synthetic, mean**" in (tmp_path / "out" / "table.md").read_text()
    assert result["model_config"]["sampler"]["num_steps"] == 3  # the model's own sampler, as fitted
    # a run's sampler steps are a sampling choice: judged at another value, the report records it
    more = subprocess.run(script + args[:-3] + ["--seeds", "0", "--out", str(tmp_path / "out5"), "--sampler-steps", "5"],
                          cwd=repo, env=envvars, capture_output=True, text=True, timeout=timeout(300))
    assert more.returncode == 0, more.stderr[-3000:]
    five = json.loads((tmp_path / "out5" / "realism.json").read_text())
    assert five["model_config"]["sampler"]["num_steps"] == 5 and five["model_config"]["sampler"]["S_max"] == 5.0
    assert five["synthetic_headlines"][0]["state_error"] != result["synthetic_headlines"][0]["state_error"]
    bad = subprocess.run(script + ["--model", str(tmp_path / "absent.pt")], cwd=repo, env=envvars,
                         capture_output=True, text=True, timeout=timeout(120))
    assert bad.returncode == 2 and "no such file" in bad.stderr and "Traceback" not in bad.stderr
    # a model fitted for another scenario (its layout), or on another dataset (its fit record)
    other = subprocess.run(script + args[:6] + ["--scenario", "4ant"], cwd=repo, env=envvars, capture_output=True,
                           text=True, timeout=120)
    assert other.returncode == 2 and "fitted for another scenario" in other.stderr and "Traceback" not in other.stderr
    record = cfg.model_path().with_suffix(".json")
    info = json.loads(record.read_text())
    info["spec"]["dataset"] = "Good"
    record.write_text(json.dumps(info))
    other = subprocess.run(script + args[:6], cwd=repo, env=envvars, capture_output=True, text=True, timeout=120)
    assert other.returncode == 2 and "fitted on dataset 'Good'" in other.stderr and "--dataset 'Tiny'" in other.stderr


def test_ant_state_replays_and_its_observations_follow_the_map():
    """4Ant: state = qpos[2:] | qvel | 78 contact forces; the simulator recomputes the forces."""
    env = make_mamujoco_env("Ant", "4x2", seed=0, max_steps=40)
    torch.manual_seed(0)
    ro = env.rollout(40, break_when_any_done=True)
    sim = MuJoCoSimulator.from_env(env)
    assert (sim.scenario, sim.agent_conf, sim.state_dim) == ("Ant", "4x2", 105)
    nxt = torch.as_tensor(sim.step(ro["state"], ro["agent", "action"]).next_state)
    assert float((nxt - ro["next", "state"].double()).abs().max()) < 1e-4
    index = mamujoco_observation_index("Ant", "4x2")
    from torchrl_coda.realism.statistics import observation_mismatch

    err = observation_mismatch(ro["agent", "observation"].double(), ro["state"].double(), index,
                               ro["state"].double().std(0).clamp_min(1e-6))
    assert len(index) == 4 and len(index[0]) == 42 and float(err.abs().max()) == 0.0


def test_physics_realism_batch_score_is_the_reports_state_error(reference, simulator):
    """The adaptive probe's batch score is the report's ``state_error`` (global RMS) on the same windows,
    not the mean of per-trajectory RMS, which Jensen's inequality puts below it."""
    from torchrl_coda.data.trajectories import TrajectoryLayout

    w = _reshift(reference.held_out_windows[:6])  # the last step's successor unknown, as in generated windows
    gen = torch.Generator().manual_seed(1)
    noise = torch.randn(w["agent", "action"].shape, generator=gen) * torch.linspace(0, 0.3, 6)[:, None, None, None]
    w.set(("agent", "action"), (w["agent", "action"] + noise).clamp(-1, 1))  # trajectories broken by different amounts
    layout = TrajectoryLayout.from_tensordict(w.reshape(-1))
    realism = PhysicsRealism(simulator, layout, reference.state_std)
    x = layout.to_channels(w)
    report = realism_report(w, reference, simulator=simulator).headline()["state_error"]
    assert realism.batch(x) == pytest.approx(report, rel=1e-5)
    assert float(realism(x).mean()) < 0.97 * realism.batch(x)  # the per-trajectory mean reads low
