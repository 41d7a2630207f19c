"""Adaptive guidance scale: lambda chosen per round from a probe of a log grid."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from test_guidance_bounds import deterministic, saturated_actions
from helpers import stateless_pairs
from torchrl_coda import CODACollector, CODATransform, PolicyGuidance
from torchrl_coda.diffusion.model import DiffusionConfig, TrajectoryDiffusion
from torchrl_coda.diffusion.unet1d import UNet1DConfig
from torchrl_coda.replay.synthetic import (
    AdaptiveScale,
    ObservationStateConsistency,
    SyntheticSource,
    choose_scale,
)

GRID = (0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)


def config(horizon):
    return DiffusionConfig.paper(horizon=horizon, unet=UNet1DConfig(dim=16), lr=1e-2, batch_size=128, num_knots=64,
                                 sampler={"num_steps": 8})


def sliced_episodes(n_episodes, length, generator):
    """MaMuJoCo-like transitions: agent i observes exactly state[2i:2i+2]; its action ~ 0.8 o_i[0]."""
    t = n_episodes * length
    state = torch.randn(t, 4, generator=generator)
    obs = state.view(t, 2, 2).clone()
    act = (0.8 * obs[..., :1] + 0.1 * torch.randn(t, 2, 1, generator=generator)).clamp(-1, 1)
    done = torch.zeros(t, 1, dtype=torch.bool)
    done[length - 1 :: length] = True
    return TensorDict({
        "state": state, ("agent", "observation"): obs, ("agent", "action"): act,
        ("next", "agent", "reward"): torch.randn(t, 1, 1, generator=generator).expand(t, 2, 1).clone(),
        ("next", "done"): done, ("next", "truncated"): done.clone(), ("next", "terminated"): torch.zeros_like(done),
    }, [t])


@pytest.fixture(scope="module")
def saturated_model():
    """H = 1, no state (polynomial-game layout), 40 % of the actions at +-1."""
    g = torch.Generator().manual_seed(0)
    data = stateless_pairs(saturated_actions(2000, g))
    model = TrajectoryDiffusion.from_data(data, config(1), seed=0)
    model.fit(steps=150, generator=g, progress=False)
    return model, data


@pytest.fixture(scope="module")
def sliced_model():
    """H = 4 with a global state that the observations slice exactly."""
    g = torch.Generator().manual_seed(0)
    data = sliced_episodes(100, 10, g)
    model = TrajectoryDiffusion.from_data(data, config(4), seed=0)
    model.fit(steps=300, generator=g, progress=False)
    return model, data


def source(model, policy, seed=0, **kw):
    return SyntheticSource(model, guidance=PolicyGuidance(policy), adaptive=AdaptiveScale(**kw),
                           generator=torch.Generator().manual_seed(seed))


def without_seconds(record):
    return {k: v for k, v in record.items() if "seconds" not in k}


def test_choice_is_deterministic_for_a_seeded_generator(saturated_model):
    model, _ = saturated_model
    policy = deterministic([[0.0], [0.0]])
    a, b = source(model, policy, seed=3), source(model, policy, seed=3)
    wa, wb = a.generate_windows(32), b.generate_windows(32)
    assert without_seconds(a.last_round) == without_seconds(b.last_round)
    assert torch.equal(wa["agent", "action"], wb["agent", "action"])
    ra = a.last_round
    assert ra["round"] == 1 and ra["adaptive"] and ra["num_trajectories"] == 32
    assert ra["guidance_scale"] in ra["grid"] and ra["grid"] == list(GRID[: len(ra["grid"])])
    assert len(ra["log_likelihood"]) == len(ra["grid"]) == len(ra["admissible"])
    assert ra["probe_seconds"] > 0 and ra["seconds"] > 0 and ra["probe_trajectories"] == 64
    a.generate_windows(32)
    assert a.last_round["round"] == 2  # each round probes again (its own seed)


def test_picks_the_interior_likelihood_peak_before_collapse(saturated_model):
    model, _ = saturated_model
    src = source(model, deterministic([[0.0], [0.0]]), collapse_fraction=None)
    src.generate_windows(16)
    r = src.last_round
    ll, lam = r["log_likelihood"], r["guidance_scale"]
    # measured: -0.52 (lambda 0), -0.16 (1), -0.04 (3), then the collapse: -0.37 (10), -0.90 (30)
    assert r["realism_check"] == "none" and r["realism"] is None  # no state: likelihood only
    assert r["grid"] == list(GRID) and 0.0 < lam < GRID[-1]
    i = r["grid"].index(lam)
    assert ll[i] == max(ll) and ll[i] > ll[0] + 0.3
    assert ll[-1] < ll[i] - 0.2  # the collapse past the peak
    # with the stopping rule the grid is cut after the collapse, and the choice is the same
    stop = source(model, deterministic([[0.0], [0.0]]))
    stop.generate_windows(16)
    assert stop.last_round["guidance_scale"] == lam
    assert stop.last_round["stopped_at_collapse"] and len(stop.last_round["grid"]) < len(GRID)


def test_learned_observation_state_map(sliced_model):
    model, data = sliced_model
    check = ObservationStateConsistency.from_model(model)
    lay = model.layout
    assert check.obs_index.tolist() == list(range(lay.slice("observation").start, lay.slice("observation").stop))
    assert check.state_index.tolist() == [0, 1, 2, 3]  # agent i's observation is state[2i:2i+2]
    x = lay.to_channels(data)[:40].T.reshape(1, lay.num_channels, 40)
    assert check(x).tolist() == [0.0]  # exact on the data
    off = x.clone()
    off[:, lay.slice("observation")] += 0.5 * check.scale.view(1, -1, 1)
    torch.testing.assert_close(check(off), torch.tensor([0.5]))  # in units of the channel's std
    # no state, or no equal channel: no map (likelihood-only fallback)
    assert ObservationStateConsistency.fit(torch.randn(50, lay.num_channels), lay) is None
    assert ObservationStateConsistency.from_model(TrajectoryDiffusion(lay, config(4))) is None


def test_rejects_a_lambda_that_breaks_realism(sliced_model):
    model, _ = sliced_model
    policy = deterministic([[0.9], [-0.9]])  # far from the data's a = 0.8 o: likelihood rises up to lambda 100
    grid = (0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0)
    src = source(model, policy, grid=grid, collapse_fraction=None, probe_trajectories=128)
    rec = src.probe_scales()
    ll, real, ok = rec["log_likelihood"], rec["realism"], rec["admissible"]
    # measured: mismatch 0.105 up to lambda = 1, 0.113 at 3, 0.21 at 10, 0.93 at 100 (in data stds),
    # while the likelihood goes -4.5 -> -1.6 (3) -> -0.35 (10) -> -0.05 (100)
    assert rec["realism_check"] == "observation_state"
    chosen = grid.index(rec["guidance_scale"])
    assert ok[chosen] and ll[chosen] == max(v for v, a in zip(ll, ok) if a)
    rejected = [i for i in range(len(grid)) if not ok[i]]
    assert rejected and all(real[i] > 1.25 * real[0] for i in rejected)
    assert max(ll[i] for i in rejected) > ll[chosen] + 0.5  # it would have won on likelihood alone
    assert 0 < chosen < len(grid) - 1
    blind = source(model, policy, grid=grid, collapse_fraction=None, probe_trajectories=128, realism=None)
    assert blind.probe_scales()["guidance_scale"] == grid[ll.index(max(ll))] > rec["guidance_scale"]


def test_choose_scale_rule():
    grid = [0.0, 0.1, 1.0, 10.0]
    assert choose_scale(grid, [-5.0, -4.0, -2.0, -3.0]) == (2, [True] * 4)
    # lambda = 1 breaks realism (x2 over lambda 0): the best admissible is 10
    assert choose_scale(grid, [-5.0, -4.0, -2.0, -3.0], [0.1, 0.1, 0.2, 0.11], 0.25) == (3, [True, True, False, True])
    assert choose_scale(grid, [-5.0, math.nan, -math.inf, -6.0]) == (0, [True] * 4)  # nothing beats unguided
    with pytest.raises(ValueError, match="start at 0"):
        AdaptiveScale(grid=(0.1, 1.0))
    with pytest.raises(ValueError, match="'auto', None or a callable"):
        AdaptiveScale(realism="state")


def test_knee_rule_takes_the_smallest_lambda_with_its_share_of_the_gain():
    """A saturating likelihood (0 is the deterministic surrogate's maximum): "max" goes to the saturated
    lambda, "knee" to the smallest admissible one reaching the fraction of the best admissible gain."""
    grid = [0.0, 0.3, 0.6, 1.0, 3.0, 10.0]
    ll = [-8.0, -5.0, -3.5, -2.0, -0.01, -0.02]
    assert choose_scale(grid, ll)[0] == 4
    assert choose_scale(grid, ll, rule="knee")[0] == 2  # -3.5 >= -8 + 0.5 x 7.99
    assert choose_scale(grid, ll, rule="knee", knee_fraction=0.8)[0] == 4  # -2.0 < -1.6
    assert choose_scale(grid, ll, rule="knee", knee_fraction=0.75)[0] == 3
    # realism refuses 0.6 and 3: the knee of what remains (best admissible 10, reach -4.01) is 1
    realism = [0.2, 0.2, 0.4, 0.2, 0.4, 0.2]
    assert choose_scale(grid, ll, realism, 0.25, rule="knee") == (3, [True, True, False, True, False, True])
    assert choose_scale(grid, [-5.0, -6.0, -7.0, -8.0, -9.0, -9.0], rule="knee")[0] == 0  # no gain: unguided
    assert choose_scale(grid, [-math.inf, -5.0, -4.0, -1.0, -0.5, -1.0], rule="knee")[0] == 1  # unscorable lambda 0
    with pytest.raises(ValueError, match="rule"):
        choose_scale(grid, ll, rule="median")
    with pytest.raises(ValueError, match="knee_fraction"):  # refused even where the unguided probe wins
        choose_scale(grid, [-5.0, -6.0, -7.0, -8.0, -9.0, -9.0], rule="knee", knee_fraction=None)
    with pytest.raises(ValueError, match="rule must be one of"):
        AdaptiveScale(rule="median")
    with pytest.raises(ValueError, match="knee_fraction"):
        AdaptiveScale(rule="knee", knee_fraction=0.0)


def test_knee_rule_in_the_probe_picks_a_smaller_lambda_than_max(saturated_model):
    """The same probe (same seed, same noise) under both rules: the knee's lambda is never larger, and
    it is the one :func:`choose_scale` gives on the recorded likelihoods."""
    model, _ = saturated_model
    policy = deterministic([[0.0], [0.0]])
    kw = dict(collapse_fraction=None, probe_trajectories=32, realism=None)
    most = source(model, policy, seed=1, **kw).probe_scales()
    knee = source(model, policy, seed=1, rule="knee", **kw).probe_scales()
    assert knee["log_likelihood"] == most["log_likelihood"] and knee["rule"] == "knee" and most["rule"] == "max"
    assert knee["guidance_scale"] <= most["guidance_scale"]
    assert knee["guidance_scale"] == knee["grid"][choose_scale(knee["grid"], knee["log_likelihood"], rule="knee")[0]]


def test_auto_through_codatransform_on_a_torchrl_replay_buffer(saturated_model):
    model, data = saturated_model
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(4000), batch_size=64)
    rb.extend(data)
    t = CODATransform(model, deterministic([[0.0], [0.0]]), ratio=0.5, refresh_every=2, num_trajectories=128,
                      guidance_scale="auto", generator=torch.Generator().manual_seed(0))
    rb.append_transform(t)
    batch = rb.sample()
    assert batch.shape == (64,) and int(batch["synthetic"].sum()) == 32
    assert all(bool(torch.isfinite(v).all()) for v in batch.values(True, True) if v.is_floating_point())
    r = t.source.last_round
    assert r["adaptive"] and r["num_trajectories"] == 128 and 0.0 < r["guidance_scale"] < GRID[-1]
    rb.sample()
    assert t.source.last_round["round"] == 1  # no refresh on the 2nd sample
    rb.sample()
    assert t.source.last_round["round"] == 2 and t.num_refreshes == 2
    with pytest.raises(ValueError, match="needs a policy"):
        CODATransform(model, None, guidance_scale="auto")
    with pytest.raises(ValueError, match="'auto'"):
        CODATransform(model, deterministic([[0.0], [0.0]]), guidance_scale="adaptive")


def test_auto_in_codacollector(saturated_model):
    model, _ = saturated_model
    c = CODACollector(model, deterministic([[0.0], [0.0]]), frames_per_batch=32, total_frames=64,
                      guidance_scale=AdaptiveScale(probe_trajectories=16), seed=0)
    rounds = [c.source.last_round["guidance_scale"] for batch in c if batch is not None]
    assert len(rounds) == 2 and all(lam in GRID for lam in rounds)
    assert c.source.last_round["probe_trajectories"] == 16


def test_a_realism_check_with_a_batch_score_is_judged_by_it(sliced_model):
    """A check with ``batch(x)`` (physics: the report's RMS) is scored by it, not by the mean of its
    per-trajectory scores; the records hold the batch scores."""
    model, _ = sliced_model
    per_trajectory = ObservationStateConsistency.from_model(model)

    class Scaled:  # the same check, with a batch score of its own (2 x the RMS of the per-trajectory scores)
        returned = []

        def __call__(self, x):
            return per_trajectory(x)

        def batch(self, x):
            self.returned.append(2 * float(per_trajectory(x).pow(2).mean().sqrt()))
            return self.returned[-1]

    policy = deterministic([[0.9], [-0.9]])
    grid = (0.0, 1.0, 10.0)
    plain = source(model, policy, grid=grid, collapse_fraction=None, realism=per_trajectory).probe_scales()
    check = Scaled()
    scaled = source(model, policy, grid=grid, collapse_fraction=None, realism=check).probe_scales()
    assert plain["log_likelihood"] == scaled["log_likelihood"]  # the same probes (same seed)
    assert scaled["realism"] == check.returned and len(check.returned) == len(grid)
    for mean, batch in zip(plain["realism"], scaled["realism"]):  # RMS >= mean: 2 RMS > 1.99 mean
        assert batch > 1.99 * mean > 0


def test_a_precise_unguided_measurement_calibrates_the_probe(sliced_model):
    """``realism_unguided``: each lambda's reading is its probe's ratio to the unguided probe (the same
    noise) times the precise unguided number, so lambda = 0 reads that number whatever the probe's seed."""
    from torchrl_coda.replay.adaptive_scale import calibrated

    assert calibrated([0.2, 0.3, 0.5], 0.25) == pytest.approx([0.25, 0.375, 0.625])
    assert calibrated([0.0, 0.3], 0.25) == [0.0, 0.3] and calibrated([0.2, 0.3], None) == [0.2, 0.3]
    model, _ = sliced_model
    check = ObservationStateConsistency.from_model(model)
    policy = deterministic([[0.9], [-0.9]])
    grid = (0.0, 1.0, 10.0)
    readings = []
    for seed in (0, 1, 2):
        plain = source(model, policy, seed=seed, grid=grid, collapse_fraction=None, realism=check).probe_scales()
        fixed = source(model, policy, seed=seed, grid=grid, collapse_fraction=None, realism=check,
                       realism_unguided=0.05).probe_scales()
        assert plain["realism_probe"] is None and fixed["realism_probe"] == plain["realism"]
        assert fixed["realism"] == pytest.approx(calibrated(plain["realism"], 0.05))
        assert fixed["admissible"] == plain["admissible"]  # the relative bound is scale-free
        readings.append(fixed["realism"][0])
    assert readings == pytest.approx([0.05] * 3)
    with pytest.raises(ValueError, match="realism_unguided"):
        AdaptiveScale(realism_unguided=0.0)
