"""The generator's bar: reward bias, the worst state dim, 4Ant's contact forces and constant dims,
the thresholds, a map of another scenario, and fits that diverge."""

import math

import pytest
import torch

pytest.importorskip("gymnasium_robotics")

from tiny_models import mamujoco_data, tiny_config  # noqa: E402
from torchrl_coda import TrajectoryDiffusion  # noqa: E402
from torchrl_coda.diffusion.fitting import FitDiverged  # noqa: E402
from torchrl_coda.diffusion.unet1d import UNet1DConfig  # noqa: E402
from torchrl_coda.envs import make_mamujoco_env  # noqa: E402
from torchrl_coda.envs.mamujoco_physics import MuJoCoSimulator, mamujoco_observation_index  # noqa: E402
from torchrl_coda.realism import RealismReference, RealismThresholds, held_out_split, realism_report  # noqa: E402
from torchrl_coda.realism.report import threshold_failures  # noqa: E402
from torchrl_coda.train.mamujoco.diffusion import diverged  # noqa: E402

H = 8


def _rollouts(scenario, conf, episodes, steps):
    env = make_mamujoco_env(scenario, conf, seed=0, max_steps=steps)
    torch.manual_seed(0)
    parts = []
    for k in range(episodes):
        ro = env.rollout(steps, break_when_any_done=True)
        ro.set("episode", torch.full(ro.shape, k))
        parts.append(ro)
    env.close()
    return torch.cat(parts)


@pytest.fixture(scope="module")
def cheetah():
    fit, held = held_out_split(_rollouts("HalfCheetah", "2x3", 5, 50), episodes=2)
    ref = RealismReference.from_transitions(fit, held, H, observation_index=mamujoco_observation_index(),
                                            bank_windows=300, statistic_windows=300, held_out_windows=60)
    return ref, MuJoCoSimulator("HalfCheetah", "2x3")


@pytest.fixture(scope="module")
def ant():
    data = _rollouts("Ant", "4x2", 5, 30)
    fit, held = held_out_split(data, episodes=2, min_length=H)
    ref = RealismReference.from_transitions(fit, held, H, observation_index=mamujoco_observation_index("Ant", "4x2"),
                                            bank_windows=300, statistic_windows=300, held_out_windows=60)
    return ref, MuJoCoSimulator("Ant", "4x2"), data


def test_the_bar_is_the_issues():
    t = RealismThresholds()
    assert (t.state_error, t.state_error_dim, t.reward_error, t.reward_bias) == (0.10, 0.20, 0.10, 0.02)
    assert (t.observation_mismatch, t.lag1, t.novelty_ratio, t.contact_error) == (0.05, 0.1, 0.9, 0.5)
    assert (t.guided_ratio_1, t.guided_ratio_3) == (1.1, 1.5)
    assert RealismThresholds.for_scenario("4ant").state_error == 0.15
    assert RealismThresholds.for_scenario("2halfcheetah") == t


def test_reward_bias_and_worst_dim_are_reported_and_judged(cheetah):
    ref, sim = cheetah
    real = realism_report(ref.held_out_windows, ref, simulator=sim).physics
    assert abs(real["reward_bias_rel"]) < 1e-4 and real["state_error_max_dim"] < 1e-4
    shifted = ref.held_out_windows.clone()
    shifted.set(("next", "agent", "reward"), shifted["next", "agent", "reward"] + 0.1 * ref.reward_std)
    rep = realism_report(shifted, ref, simulator=sim)
    assert rep.physics["reward_bias_rel"] == pytest.approx(0.1, rel=1e-3)  # rewards too high: positive
    assert rep.physics["reward_error_rel"] == pytest.approx(0.1, rel=1e-3)
    assert any(f.startswith("reward_bias_rel = 0.1") and "|.| <= 0.02" in f for f in rep.failures())
    # one state dim off by 0.3 std: the RMS over 17 dims stays under 0.10, the worst-dim bar catches it
    nudged = ref.held_out_windows.clone()
    nxt = nudged["next", "state"].clone()
    nxt[..., 9] += 0.3 * ref.state_std[9].float()
    nudged.set(("next", "state"), nxt)
    phys = realism_report(nudged, ref, simulator=sim).physics
    assert phys["state_error_worst_dim"] == 9 and phys["state_error_max_dim"] == pytest.approx(0.3, rel=0.02)
    assert phys["state_error_rms"] < 0.10
    assert threshold_failures({"state_error": 0.05, "state_error_max_dim": 0.3}) == ["state_error_max_dim = 0.3, needs <= 0.2"]
    assert threshold_failures({"reward_bias_rel": -0.019}) == [] and threshold_failures({"reward_bias_rel": -0.03})


def test_ant_contact_forces_apart_and_constant_dims_by_their_absolute_error(ant):
    ref, sim, _ = ant
    constant = ref.state_constant
    assert bool(constant[27:].any()) and not bool(constant[:27].any())  # bodies that never touch anything
    rep = realism_report(ref.held_out_windows, ref, simulator=sim)
    phys = rep.physics
    assert phys["state_error_rms"] < 5e-3 and phys["contact_error_rms"] < 0.05  # real windows: the floor
    assert phys["constant_dims"] == int(constant.sum()) and phys["constant_abs_error_max"] == 0.0
    assert all(phys["state_error_per_dim"][d] is None for d in constant.nonzero().flatten().tolist())
    assert len(phys["state_error_per_dim"]) == 105 and math.isfinite(rep.temporal["lag1_max_abs_diff"])
    stays, unrelated = phys["naive_contact"]["state_stays"], phys["naive_contact"]["unrelated_state"]
    assert 0.2 < stays < 3 and 0.2 < unrelated < 3 and phys["naive_kinematic"]["state_stays"] > 0.2
    physics_failures = [f for f in rep.failures(RealismThresholds.for_scenario("4ant"))
                        if f.startswith(("state_error", "reward", "contact"))]  # (5 tiny episodes: lag-1 may differ)
    assert rep.headline()["contact_error_rel"] < 0.1 and not physics_failures
    # "the state stays where it is" as the synthetic successor: contact error = the naive one (rel 1)
    w = ref.held_out_windows.clone()
    w.set(("next", "state"), w["state"].clone())
    stay = realism_report(w, ref, simulator=sim).headline()
    assert stay["contact_error_rel"] == pytest.approx(1.0, rel=0.05) and stay["state_error"] > 0.2


def test_a_4ant_vault_read_with_the_2halfcheetah_map_names_the_field(ant):
    _, _, data = ant
    fit, held = held_out_split(data, episodes=2, min_length=H)
    with pytest.raises(ValueError, match=r"observation map is \[2\]\[12\].*'agent', 'observation'.*\[N=4, O=42\]"):
        RealismReference.from_transitions(fit, held, H, observation_index=mamujoco_observation_index())


def test_a_nan_loss_stops_the_fit_and_keeps_the_last_good_checkpoint(tmp_path):
    model = TrajectoryDiffusion.from_data(mamujoco_data(), tiny_config(6, unet=UNet1DConfig(dim=16)), seed=0)

    def poison(step, loss):
        if step == 3:  # weights go non-finite after step 3: step 4's loss is NaN
            with torch.no_grad():
                next(model.denoiser.parameters()).fill_(float("nan"))

    path = tmp_path / "m.pt"
    with pytest.raises(FitDiverged, match=r"diverged at step 4 \(loss nan\).*kept at .*m\.pt") as err:
        model.fit(steps=10, generator=torch.Generator().manual_seed(0), progress=False, checkpoint_path=path,
                  checkpoint_every=2, callback=poison)
    assert err.value.step == 4
    kept = TrajectoryDiffusion.load(path)
    assert kept.step == 2 and all(bool(torch.isfinite(p).all()) for p in kept.denoiser.parameters())


def test_held_out_realism_that_blows_up_is_divergence():
    assert diverged({"val_loss": 0.5, "state_error": 0.3}, [0.4, 0.25]) is None
    assert diverged({"val_loss": 0.5, "state_error": 0.7}, [0.2]) is None  # 3.5x, but under 1 std
    assert "state error 1.2" in diverged({"val_loss": 0.5, "state_error": 1.2}, [0.3])
    assert "validation loss nan" in diverged({"val_loss": float("nan"), "state_error": 0.2}, [0.2])
    assert "state error inf" in diverged({"val_loss": 1.0, "state_error": float("inf")}, [])
    assert diverged({"val_loss": 1.0, "state_error": 1.5}, []) is None  # nothing to compare with yet
