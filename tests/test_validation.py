"""Bad inputs get errors that name the field and say what to do (docs/bad_inputs.md).

Vault errors (missing field, wrong version, inconsistent lengths) are covered by
``tests/test_vault.py::test_errors_name_the_field``; the dataset-cache rebuild by
``tests/test_datasets.py::test_cache_rebuilt_if_incomplete_or_stale``.
"""

import importlib
import re
import sys
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import ProbabilisticActor, TanhNormal

from helpers import random_episodes, stateless_pairs
from torchrl_coda import CODATransform, PolicyGuidance, TrajectoryLayout
from torchrl_coda.diffusion.guidance import CFGDenoiser
from torchrl_coda.diffusion.model import DiffusionConfig, TrajectoryDiffusion, load_checkpoint
from torchrl_coda.diffusion.sampler import HeunSamplerConfig
from torchrl_coda.diffusion.unet1d import UNet1DConfig
from torchrl_coda.utils import resolve_device

REPO = Path(__file__).resolve().parents[1]
OBS, ACT, REW = ("agent", "observation"), ("agent", "action"), ("next", "agent", "reward")


def tiny(**kw):
    base = dict(horizon=4, unet=UNet1DConfig(dim=8), batch_size=8, num_knots=16,
                sampler=HeunSamplerConfig(num_steps=3))
    base.update(kw)
    return DiffusionConfig(**base)


def field(key):
    """Regex matching a key as the messages print it (``repr``)."""
    return re.escape(repr(key))


@pytest.fixture(scope="module")
def episodes():
    return random_episodes(5, 10, generator=torch.Generator().manual_seed(0))


@pytest.fixture(scope="module")
def model(episodes):
    return TrajectoryDiffusion.from_data(episodes, tiny())


def load_example():
    if str(REPO / "examples") not in sys.path:
        sys.path.insert(0, str(REPO / "examples"))
    return importlib.import_module("polynomial_games")


# ----------------------------------------------------------------------------- dataset values
@pytest.mark.parametrize("key", ["state", OBS, ACT, REW])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_nonfinite_values_name_the_field(episodes, key, value):
    bad = episodes.clone()
    bad.get(key).view(-1)[7] = value
    with pytest.raises(ValueError, match=field(key) + r" has 1 NaN/inf values; clean the dataset"):
        TrajectoryDiffusion.from_data(bad, tiny())


@pytest.mark.parametrize("value", [1.5, -1.0001])
def test_action_outside_bounds_names_the_field(episodes, value):
    bad = episodes.clone()
    bad[ACT][0, 0, 0] = value
    with pytest.raises(ValueError, match=field(ACT) + r".*outside the action bounds \[-1.0, 1.0\]"):
        TrajectoryDiffusion.from_data(bad, tiny())
    # the same data are fine with the right bounds
    TrajectoryDiffusion.from_data(bad, tiny(), action_low=-2.0, action_high=2.0)


# ----------------------------------------------------------------------------- shapes and ranks
def test_wrong_rank_of_observations_actions_state(episodes):
    with pytest.raises(ValueError, match=r"field " + field(OBS) + r" has shape \[50, 6\]; it must be \[\*batch, N, D\]"):
        TrajectoryDiffusion.from_data(episodes.clone(False).set(OBS, episodes[OBS].flatten(1)), tiny())
    bad = episodes.clone(False)
    bad.set(ACT, episodes[ACT][..., 0])
    with pytest.raises(ValueError, match=r"field " + field(ACT) + r" has shape \[50, 2\]; it must be \[\*batch, N, D\]"):
        TrajectoryDiffusion.from_data(bad, tiny())
    bad = episodes.clone(False)
    bad.set("state", episodes["state"][..., None])
    with pytest.raises(ValueError, match=r"'state' must be \[\*batch, S\]"):
        TrajectoryDiffusion.from_data(bad, tiny())


def test_wrong_shape_against_the_model(model, episodes):
    bad = episodes.clone(False)
    bad.set(REW, episodes[REW][..., 0])  # [T, N] instead of [T, N, 1]
    with pytest.raises(ValueError, match=field(REW) + r" has per-step shape \[2\], the layout expects \[2, 1\]"):
        model.prepare_data(bad)
    bad = episodes.clone(False)
    bad.set(ACT, torch.zeros(50, 2, 3))
    with pytest.raises(ValueError, match=field(ACT) + r" has per-step shape \[2, 3\].*action_dim=2"):
        model.prepare_data(bad)
    bad = episodes.clone(False)
    bad.set("state", torch.zeros(50, 5))
    with pytest.raises(ValueError, match=r"'state' has per-step shape \[5\].*state_dim=4"):
        model.prepare_data(bad)
    with pytest.raises(ValueError, match=r"windowed data have H = 3, the model has horizon 4"):
        model.prepare_data(episodes[:48].reshape(16, 3))
    with pytest.raises(ValueError, match=r"data must have batch \[T\].*got \[5, 2, 5\]"):
        model.prepare_data(episodes.reshape(5, 2, 5))


def test_agent_count_of_data_differs_from_model(model):
    three = random_episodes(5, 10, n_agents=3)
    with pytest.raises(ValueError, match=field(OBS) + r".*the data have 3 agents, the model 2"):
        model.fit(three, steps=1, progress=False)
    with pytest.raises(ValueError, match=field(OBS) + r".*the data have 3 agents, the model 2"):
        model.layout.check(three)
    # observations and actions that disagree on the agent count
    bad = three.clone(False)
    bad.set(ACT, torch.zeros(50, 2, 2))
    with pytest.raises(ValueError, match=r"agent count differs: .*3 agents.*has 2"):
        TrajectoryDiffusion.from_data(bad, tiny())


def test_horizon_empty_and_episode_ends(episodes):
    with pytest.raises(ValueError, match=r"horizon H = 11 is longer than every episode.*smaller horizon"):
        TrajectoryDiffusion.from_data(episodes, tiny(horizon=11))
    with pytest.raises(ValueError, match=r"dataset is empty \(no transitions\)"):
        TrajectoryDiffusion.from_data(episodes[:0], tiny())
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    with pytest.raises(ValueError, match=r"dataset is empty: the replay buffer holds no transitions"):
        TrajectoryDiffusion.from_data(rb, tiny())
    no_ends = episodes.exclude("episode")
    no_ends["next", "done"].zero_()
    with pytest.raises(ValueError, match=r"no episode ends .*mark episode ends or give an 'episode' id"):
        TrajectoryDiffusion.from_data(no_ends, tiny())


def test_missing_keys_given_to_the_model(model, episodes):
    for key in (OBS, ACT, REW, "state"):
        with pytest.raises(KeyError, match=r"missing the key " + field(key)):
            model.prepare_data(episodes.exclude(key))
    with pytest.raises(KeyError, match=r"need \('next', 'terminated'\) or \('next', 'done'\); add"):
        model.prepare_data(episodes.exclude(("next", "done"), ("next", "terminated")))
    with pytest.raises(KeyError, match=r"missing the key " + field(ACT)):
        TrajectoryDiffusion.from_data(episodes.exclude(ACT), tiny())
    with pytest.raises(TypeError, match=r"expected a TensorDict or a TorchRL replay buffer, got dict"):
        model.prepare_data({"state": torch.zeros(3)})


def test_fit_arguments(model):
    with pytest.raises(ValueError, match=r"fit steps must be >= 0"):
        model.fit(steps=-1, progress=False)
    with pytest.raises(ValueError, match=r"needs condition=.*cond_dim = 0"):
        model.fit(steps=1, condition=lambda w, g: torch.zeros(w.shape[0], 1), progress=False)
    with pytest.raises(ValueError, match=r"checkpoint_every must be >= 1"):
        model.fit(steps=1, checkpoint_every=0, progress=False)
    fresh = TrajectoryDiffusion(model.layout, tiny())
    with pytest.raises(ValueError, match=r"fit\(\) needs data the first time"):
        fresh.fit(steps=1, progress=False)
    with pytest.raises(RuntimeError, match=r"the model has no fitted normaliser: fit\(\) or load\(\) it first"):
        fresh.sample(2)
    with pytest.raises(ValueError, match=r"n must be >= 1, got 0"):
        model.sample(0)


# ----------------------------------------------------------------------------- CODATransform
def _pair_buffer(action_dim=1, n=64):
    g = torch.Generator().manual_seed(0)
    data = stateless_pairs(torch.rand(n, 2, generator=g) * 2 - 1)
    if action_dim != 1:
        data.set(ACT, data[ACT].expand(n, 2, action_dim).clone())
    data.set("extra", torch.zeros(n, 3))  # a key the model does not generate
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=16)
    rb.extend(data)
    return data, rb


def test_transform_batch_keys_and_layout_mismatch():
    data, rb = _pair_buffer()
    model = TrajectoryDiffusion.from_data(data.exclude("extra"), tiny(horizon=1))
    rb.append_transform(CODATransform(model, ratio=0.5, num_trajectories=8))
    with pytest.raises(ValueError, match=r"key\(s\) \['extra'\] that the diffusion model does not generate.*fill="):
        rb.sample()  # a key the model does not generate needs an explicit fill
    _, rb = _pair_buffer()
    rb.append_transform(CODATransform(model, ratio=0.5, num_trajectories=8, fill={"extra": 2.0}))
    batch = rb.sample()
    assert int(batch["synthetic"].sum()) == 8 and bool((batch["extra"][batch["synthetic"][:, 0]] == 2).all())

    wide, _ = _pair_buffer(action_dim=2)
    other = TrajectoryDiffusion.from_data(wide.exclude("extra"), tiny(horizon=1))  # A = 2, buffer A = 1
    _, rb = _pair_buffer()
    rb.append_transform(CODATransform(other, ratio=0.5, num_trajectories=8))
    with pytest.raises(ValueError, match=r"synthetic field " + field(ACT) + r" has per-row shape \[2, 2\].*\[2, 1\].*fit it"):
        rb.sample()
    for bad in (dict(ratio=1.5), dict(refresh_every=0)):
        with pytest.raises(ValueError, match=r"CODATransform (ratio|refresh_every)"):
            CODATransform(model, **bad)


# ----------------------------------------------------------------------------- configs and CLI
def test_config_unknown_or_mistyped_keys():
    with pytest.raises(TypeError, match=r"unknown DiffusionConfig keys \['horizn'\]; known keys"):
        DiffusionConfig.from_dict({"horizn": 20})
    with pytest.raises(TypeError, match=r"unknown DiffusionConfig.unet keys \['width'\]"):
        DiffusionConfig.from_dict({"unet": {"width": 8}})
    with pytest.raises(TypeError, match=r"DiffusionConfig.horizon must be int, got '20'"):
        DiffusionConfig.from_dict({"horizon": "20"})
    with pytest.raises(TypeError, match=r"DiffusionConfig.sampler.num_steps must be int, got 4.5"):
        DiffusionConfig.from_dict({"sampler": {"num_steps": 4.5}})
    with pytest.raises(TypeError, match=r"DiffusionConfig.sigma_data must be float or None"):
        DiffusionConfig.from_dict({"sigma_data": "1.8"})
    with pytest.raises(TypeError, match=r"DiffusionConfig.unet must be a dict or a UNet1DConfig"):
        DiffusionConfig.from_dict({"unet": 16})
    with pytest.raises(TypeError, match=r"DiffusionConfig.__init__\(\) got an unexpected keyword"):
        DiffusionConfig(horizn=3)
    with pytest.raises(ValueError, match=r"DiffusionConfig.horizon must be >= 1"):
        DiffusionConfig(horizon=0)
    cfg = DiffusionConfig(horizon=3, unet=UNet1DConfig(dim=8, dim_mults=(1,)))
    assert DiffusionConfig.from_dict(cfg.to_dict()) == cfg


def test_cli_typo_flag_is_an_argparse_error(capsys):
    ex = load_example()
    with pytest.raises(SystemExit) as err:
        ex.parse_args(["--quick", "--typo"])
    assert err.value.code == 2
    assert "unrecognized arguments: --typo" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ex.parse_args(["--seeds", "three"])
    assert "argument --seeds: invalid int value: 'three'" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"unknown methods \['coda'\]"):
        ex.Config(methods=("coda",))


# ----------------------------------------------------------------------------- devices
def test_cuda_requested_without_cuda(monkeypatch, capsys, model):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match=r"--device cuda requested but CUDA is not available.*--device cpu"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match=r"--device cuda requested but CUDA is not available"):
        TrajectoryDiffusion(model.layout, tiny(), device="cuda")
    with pytest.raises(ValueError, match=r"--device 'gpu' is not a device name"):
        resolve_device("gpu")
    assert resolve_device("auto") == torch.device("cpu") == resolve_device(None)
    ex = load_example()
    with pytest.raises(SystemExit) as err:
        ex.parse_args(["--device", "cuda"])
    assert err.value.code == 2
    assert "--device cuda requested but CUDA is not available" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"--device cuda requested"):
        ex.main(ex.Config(quick=True, device="cuda", out="/nonexistent/never-created"))


def test_device_argument_fits_and_samples_there(episodes):
    model = TrajectoryDiffusion.from_data(episodes, tiny(), device="cpu")
    assert model.device == torch.device("cpu")
    assert all(p.device.type == "cpu" for p in model.parameters())
    g = torch.Generator().manual_seed(0)
    model.fit(steps=2, generator=g, progress=False)
    s = model.sample(3, generator=torch.Generator().manual_seed(1))
    assert s.device == torch.device("cpu") and s.batch_size == (3, 4)


# ----------------------------------------------------------------------------- guidance
def test_guidance_scale_must_be_finite_and_non_negative(model):
    policy = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 2), in_keys=[OBS], out_keys=[ACT])
    for scale in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"guidance scale must be finite and >= 0"):
            PolicyGuidance(policy, scale=scale)
        with pytest.raises(ValueError, match=r"CFG scale must be finite and >= 0"):
            CFGDenoiser(model.denoiser, torch.zeros(1, 1), scale)
    with pytest.raises(ValueError, match=r"unknown guidance schedule 'cosin'"):
        PolicyGuidance(policy, schedule="cosin")
    with pytest.raises(ValueError, match=r"surrogate_std must be > 0"):
        PolicyGuidance(policy, surrogate_std=0.0)


def test_policy_output_shape_must_match_action_channels(model):
    three = TensorDictModule(lambda o: torch.zeros(*o.shape[:-2], 3, 2), in_keys=[OBS], out_keys=[ACT])
    with pytest.raises(ValueError, match=r"policy output " + field(ACT) + r" has shape \[2, 4, 3, 2\].*\[2, 4, 2, 2\]"):
        model.sample(2, guidance=PolicyGuidance(three, scale=1.0))

    class Params(torch.nn.Module):
        def forward(self, obs):  # one action dim instead of the model's two
            loc = torch.zeros(*obs.shape[:-1], 1)
            return loc, torch.ones_like(loc)

    module = TensorDictModule(Params(), in_keys=[OBS], out_keys=[("agent", "loc"), ("agent", "scale")])
    actor = ProbabilisticActor(module, in_keys=[("agent", "loc"), ("agent", "scale")], out_keys=[ACT],
                               distribution_class=TanhNormal)
    with pytest.raises(ValueError, match=r"policy distribution over " + field(ACT) + r" has shape \[2, 4, 2, 1\]"):
        model.sample(2, guidance=PolicyGuidance(actor, scale=1.0))


def test_cfg_condition_errors():
    data = stateless_pairs(torch.rand(32, 2) * 2 - 1)
    model = TrajectoryDiffusion.from_data(data, tiny(horizon=1, cond_dim=2))
    with pytest.raises(ValueError, match=r"cond must be \[4, 2\], got \[4, 3\]"):
        model.sample(4, cond=torch.zeros(3))
    with pytest.raises(ValueError, match=r"cond has NaN/inf values"):
        model.sample(4, cond=torch.tensor([0.0, float("nan")]))
    plain = TrajectoryDiffusion.from_data(data, tiny(horizon=1))
    with pytest.raises(ValueError, match=r"this model is unconditional \(cond_dim = 0\)"):
        plain.sample(4, cond=torch.zeros(2))


# ----------------------------------------------------------------------------- checkpoints
def test_checkpoint_of_another_configuration(model, episodes, tmp_path):
    path = tmp_path / "m.pt"
    model.save(path)
    state = load_checkpoint(path)
    three = TrajectoryDiffusion.from_data(random_episodes(5, 10, n_agents=3), tiny())
    with pytest.raises(ValueError, match=r"checkpoint layout .*n_agents': 2.*does not match.*n_agents': 3.*TrajectoryDiffusion.load"):
        three.load_state(state)
    wider = TrajectoryDiffusion(model.layout, tiny(unet=UNet1DConfig(dim=16)))
    with pytest.raises(ValueError, match=r"checkpoint config differs from this model's in \['unet'\]"):
        wider.load_state(state)
    with pytest.raises(ValueError, match=r"checkpoint config differs .*\['horizon'\]"):
        TrajectoryDiffusion(model.layout, tiny(horizon=2)).load_state(state)
    with pytest.raises(ValueError, match=r"layout .*does not match"):
        three.fit(steps=1, resume_from=path, progress=False)
    # what the checkpoint says is rebuilt exactly by load()
    assert TrajectoryDiffusion.load(path).config == model.config
    # a checkpoint saved before unet.attention_heads existed had no attention: it loads into the default
    del state["config"]["unet"]["attention_heads"]
    twin = TrajectoryDiffusion(model.layout, model.config)
    twin.load_state(state)
    assert twin.step == model.step
    attn = TrajectoryDiffusion(model.layout, tiny(unet=UNet1DConfig(dim=model.config.unet.dim, attention_heads=2)))
    with pytest.raises(ValueError, match=r"unet\.attention_heads \(checkpoint 0, model 2\)"):
        attn.load_state(state)


def test_truncated_or_corrupt_checkpoint(model, tmp_path):
    path = tmp_path / "m.pt"
    model.save(path)
    raw = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(ValueError, match=r"checkpoint '.*cut.pt' is truncated or corrupt"):
        TrajectoryDiffusion.load(tmp_path / "cut.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(ValueError, match=r"checkpoint '.*junk.pt' is truncated or corrupt"):
        TrajectoryDiffusion.load(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError, match=r"no checkpoint at '.*missing.pt'"):
        TrajectoryDiffusion.load(tmp_path / "missing.pt")
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(ValueError, match=r"does not hold a dict"):
        TrajectoryDiffusion.load(tmp_path / "list.pt")
    state = load_checkpoint(path)
    torch.save({k: v for k, v in state.items() if k != "ema"}, tmp_path / "noema.pt")
    with pytest.raises(ValueError, match=r"not a TrajectoryDiffusion checkpoint \(missing 'ema'\)"):
        TrajectoryDiffusion.load(tmp_path / "noema.pt")
    torch.save(dict(state, format=99), tmp_path / "future.pt")
    with pytest.raises(ValueError, match=r"has format 99; this version reads formats 1 to 2"):
        TrajectoryDiffusion.load(tmp_path / "future.pt")
    bad_weights = dict(state, denoiser={k: v[..., :1] if v.ndim else v for k, v in state["denoiser"].items()})
    with pytest.raises(ValueError, match=r"checkpoint weights do not fit this model"):
        model.load_state(bad_weights)


def test_layout_check_directly():
    layout = TrajectoryLayout(n_agents=2, obs_dim=3, action_dim=2, state_dim=4)
    td = random_episodes(1, 5, n_agents=2, obs_dim=5)
    with pytest.raises(ValueError, match=field(OBS) + r" has per-step shape \[2, 5\].*obs_dim=3"):
        layout.check(td)
    with pytest.raises(ValueError, match=r"TrajectoryLayout.n_agents must be >= 1"):
        TrajectoryLayout(n_agents=0, obs_dim=1, action_dim=1)
    with pytest.raises(ValueError, match=r"action bounds must satisfy low < high"):
        TrajectoryLayout(n_agents=1, obs_dim=1, action_dim=1, action_low=1.0, action_high=-1.0)
