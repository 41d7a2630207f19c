"""Files that survive a fault: a truncated latest checkpoint costs the steps since the previous one,
two unreadable checkpoints are one clear error, summaries and records are written atomically.

Every kind of file is damaged the same way: :func:`truncate` keeps the first half of its bytes (a full
disk, a copy cut short).
"""

import json
import warnings
from pathlib import Path

import pytest
import torch

from helpers import random_episodes, tiny_mamujoco_vault, tiny_train_config
from torchrl_coda.checkpoint import (
    CheckpointFallbackWarning,
    atomic_write_json,
    checkpoint_exists,
    load_latest_or_previous,
    looks_complete,
    previous_path,
    read_json_or_none,
    save_with_previous,
)
from torchrl_coda.diffusion.model import DiffusionConfig, TrajectoryDiffusion
from torchrl_coda.diffusion.sampler import HeunSamplerConfig
from torchrl_coda.diffusion.unet1d import UNet1DConfig


def truncate(path) -> None:
    data = Path(path).read_bytes()
    Path(path).write_bytes(data[: len(data) // 2])


def fallback_warnings(record) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, CheckpointFallbackWarning)]


def assert_both_unreadable(err: pytest.ExceptionInfo, path) -> None:
    message = str(err.value)
    assert "\n" not in message
    assert str(path) in message and str(previous_path(path)) in message and "delete both" in message


# ---------------------------------------------------------------- the helpers
def test_save_keeps_the_previous_and_a_truncated_latest_falls_back(tmp_path):
    path = tmp_path / "run" / "checkpoint.pt"
    for step in (3, 6):
        save_with_previous({"step": step}, path)
    assert previous_path(path) == tmp_path / "run" / "checkpoint.prev.pt"
    assert {p.name for p in path.parent.iterdir()} == {"checkpoint.pt", "checkpoint.prev.pt"}
    state, which, note = load_latest_or_previous(path)
    assert (state["step"], which, note) == (6, path, None)

    truncate(path)
    assert not looks_complete(path)
    with pytest.warns(CheckpointFallbackWarning, match=r"checkpoint\.pt cannot be read .*at step 3: the updates "
                                                       r"after step 3 are redone"):
        state, which, note = load_latest_or_previous(path)
    assert state["step"] == 3 and which == previous_path(path) and "step 3" in note
    # the next save drops the damaged latest and keeps the good previous
    save_with_previous({"step": 6}, path)
    assert load_latest_or_previous(path)[0]["step"] == 6
    assert load_latest_or_previous(previous_path(path))[0]["step"] == 3


def test_both_unreadable_is_one_line_naming_both(tmp_path):
    path = tmp_path / "checkpoint.pt"
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_latest_or_previous(path)
    for step in (1, 2):
        save_with_previous({"step": step}, path)
    truncate(path)
    truncate(previous_path(path))
    with pytest.raises(ValueError, match="neither checkpoint can be read") as err:
        load_latest_or_previous(path)
    assert_both_unreadable(err, path)
    path.unlink()  # a save cut short between its two renames leaves the previous alone
    assert checkpoint_exists(path)
    with pytest.raises(ValueError, match=r"checkpoint\.pt \(missing\)") as err:
        load_latest_or_previous(path)
    assert_both_unreadable(err, path)


def test_summary_json_is_atomic_and_a_truncated_one_is_reported(tmp_path):
    path = tmp_path / "out" / "summary.json"
    atomic_write_json(path, {"finished": True, "values": list(range(100))})
    assert json.loads(path.read_text())["finished"] and [p.name for p in path.parent.iterdir()] == ["summary.json"]
    truncate(path)
    with pytest.warns(CheckpointFallbackWarning, match=r"summary\.json cannot be read .*; it is rebuilt"):
        assert read_json_or_none(path, "it is rebuilt") is None
    assert read_json_or_none(tmp_path / "none.json", "unused") is None


# ---------------------------------------------------------------- the diffusion fit
def _model():
    torch.manual_seed(0)
    config = DiffusionConfig(horizon=4, unet=UNet1DConfig(dim=8), batch_size=8, num_knots=16, lr=1e-2,
                             sampler=HeunSamplerConfig(num_steps=3))
    return TrajectoryDiffusion.from_data(random_episodes(5, 10, generator=torch.Generator().manual_seed(0)), config)


def test_diffusion_fit_resumes_from_the_previous_checkpoint(tmp_path):
    path = tmp_path / "diffusion.pt"

    def stop_at_6(step, loss):
        if step == 6:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _model().fit(steps=10, generator=torch.Generator().manual_seed(1), checkpoint_path=path, checkpoint_every=4,
                     callback=stop_at_6, progress=False)
    assert torch.load(path, weights_only=False)["step"] == 6
    assert torch.load(previous_path(path), weights_only=False)["step"] == 4
    truncate(path)
    with pytest.raises(ValueError, match="truncated or corrupt"):  # a finished model's file: no fallback
        TrajectoryDiffusion.load(path)

    resumed = _model()
    with pytest.warns(CheckpointFallbackWarning, match="at step 4: the fit steps after step 4 are redone"):
        resumed.fit(resume_from=path, checkpoint_path=path, progress=False)
    reference = _model()
    reference.fit(steps=10, generator=torch.Generator().manual_seed(1), progress=False)
    assert resumed.step == 10
    for key, value in reference.denoiser.state_dict().items():
        assert torch.equal(resumed.denoiser.state_dict()[key], value), key
    assert torch.load(path, weights_only=False)["step"] == 10

    truncate(path)
    truncate(previous_path(path))
    with pytest.raises(ValueError, match="neither checkpoint can be read") as err:
        _model().fit(resume_from=path, progress=False)
    assert_both_unreadable(err, path)


# ---------------------------------------------------------------- the MaMuJoCo runs
@pytest.fixture(scope="module")
def tiny_vault(tmp_path_factory):
    pytest.importorskip("gymnasium_robotics")
    pytest.importorskip("tensorstore")
    return tiny_mamujoco_vault(tmp_path_factory.mktemp("vault"))


def test_learner_resumes_from_the_previous_checkpoint(tiny_vault, tmp_path):
    from torchrl_coda.train.mamujoco import run_dir, train_mamujoco

    full = tiny_train_config(tiny_vault, tmp_path / "full", method="none", updates=9, eval_episodes=0)
    reference = train_mamujoco(full, progress=False)
    cfg = tiny_train_config(tiny_vault, tmp_path / "cut", method="none", updates=6, eval_episodes=0)
    train_mamujoco(cfg, progress=False)
    ckpt = run_dir(cfg) / "checkpoint.pt"
    assert torch.load(previous_path(ckpt), weights_only=False)["step"] == 3  # saved at 3 and 6
    truncate(ckpt)
    longer = tiny_train_config(tiny_vault, tmp_path / "cut", method="none", updates=9, eval_episodes=0)
    with pytest.warns(CheckpointFallbackWarning, match="at step 3: the updates after step 3 are redone"):
        s = train_mamujoco(longer, progress=False)
    assert s["finished"] and s["resumed_from"] == 3
    assert [h["loss_actor"] for h in s["history"]] == [h["loss_actor"] for h in reference["history"]]

    truncate(ckpt)
    truncate(previous_path(ckpt))
    (run_dir(cfg) / "summary.json").unlink()
    with pytest.raises(ValueError, match="neither checkpoint can be read") as err:
        train_mamujoco(longer, progress=False)
    assert_both_unreadable(err, ckpt)


def test_learner_rebuilds_a_truncated_summary_from_its_checkpoint(tiny_vault, tmp_path):
    from torchrl_coda.train.mamujoco import run_dir, train_mamujoco

    cfg = tiny_train_config(tiny_vault, tmp_path, method="none", eval_episodes=0)
    first = train_mamujoco(cfg, progress=False)
    truncate(run_dir(cfg) / "summary.json")
    with pytest.warns(CheckpointFallbackWarning, match=r"summary\.json cannot be read"):
        again = train_mamujoco(cfg, progress=False)
    assert again["finished"] and again["history"] == first["history"]
    assert json.loads((run_dir(cfg) / "summary.json").read_text())["history"] == first["history"]


def test_interrupted_diffusion_fit_falls_back_to_the_previous_checkpoint(tiny_vault, tmp_path):
    from torchrl_coda.train.mamujoco.diffusion import fit_or_load_diffusion

    cfg = tiny_train_config(tiny_vault, tmp_path, method="diffusion", diffusion_held_out_episodes=0)
    model, info = fit_or_load_diffusion(cfg, progress=False)
    path = cfg.model_path()
    record = path.with_suffix(".json")
    assert info["fitted_now"] and not previous_path(path).exists()  # a finished fit keeps one file
    # a finished model that cannot be read: one error naming it, its record and the remedy
    good = path.read_bytes()
    truncate(path)
    with pytest.raises(ValueError, match=r"cannot be read .*delete it and .*\.json to refit"):
        fit_or_load_diffusion(cfg, progress=False)
    # an interrupted fit (no record) whose latest checkpoint is truncated: its previous is resumed
    previous_path(path).write_bytes(good)
    record.unlink()
    with pytest.warns(CheckpointFallbackWarning, match="at step 5: the fit steps after step 5 are redone"):
        again, info = fit_or_load_diffusion(cfg, progress=False)
    assert info["fitted_now"] and again.step == 5 and record.exists() and not previous_path(path).exists()
    for key, value in model.denoiser.state_dict().items():
        assert torch.equal(again.denoiser.state_dict()[key], value), key
    # neither readable
    record.unlink()
    save_with_previous(TrajectoryDiffusion.load(path).state(), path)
    truncate(path)
    truncate(previous_path(path))
    with pytest.raises(ValueError, match="neither checkpoint can be read") as err:
        fit_or_load_diffusion(cfg, progress=False)
    assert_both_unreadable(err, path)


def test_generator_resumes_from_the_previous_checkpoint(tmp_path):
    """(That a resumed run writes the data of an uninterrupted one is ``test_collect.py``'s.)"""
    pytest.importorskip("gymnasium_robotics")
    pytest.importorskip("tensorstore")
    from torchrl_coda.train.dataset_generator.behaviour import MATD3Config
    from torchrl_coda.train.dataset_generator.collect import CollectConfig, collect

    def cfg(out, **kw):
        return CollectConfig(out=str(out), max_steps=20, total_steps=120, random_steps=20, frames_per_batch=20,
                             eval_every=40, eval_episodes=1, checkpoint_every=40, episodes=1, progress=False,
                             learner=MATD3Config(width=16, batch_size=16), **kw)

    out = tmp_path / "cut"
    assert collect(cfg(out, stop_after=80)) is None
    ckpt = out / "checkpoint.pt"
    assert torch.load(previous_path(ckpt), weights_only=False)["step"] == 40
    truncate(ckpt)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        collect(cfg(out))
    assert any("at step 40: the env steps after step 40 are redone" in m for m in fallback_warnings(record))
    assert not previous_path(ckpt).exists()  # a complete run keeps one checkpoint
    assert json.loads((out / "summary.json").read_text())["train_steps"] == 120
    assert all((out / "2halfcheetah.vlt" / f"{uid}.json").exists() for uid in ("Poor", "Medium", "Good", "Replay"))

    out = tmp_path / "both"
    assert collect(cfg(out, stop_after=40)) is None
    save_with_previous(torch.load(out / "checkpoint.pt", weights_only=False), out / "checkpoint.pt")
    truncate(out / "checkpoint.pt")
    truncate(previous_path(out / "checkpoint.pt"))
    with pytest.raises(ValueError, match="neither checkpoint can be read") as err:
        collect(cfg(out))
    assert_both_unreadable(err, out / "checkpoint.pt")


# ---------------------------------------------------------------- the tests' own timeouts
def test_timeout_scale_is_one_setting_with_a_clear_error(monkeypatch):
    from helpers import TIMEOUT_SCALE_VAR, timeout

    monkeypatch.delenv(TIMEOUT_SCALE_VAR, raising=False)
    assert timeout(120) == 360.0
    monkeypatch.setenv(TIMEOUT_SCALE_VAR, "10")
    assert timeout(60) == 600.0
    for bad in ("fast", "0", "-1", "inf", "nan"):
        monkeypatch.setenv(TIMEOUT_SCALE_VAR, bad)
        with pytest.raises(ValueError, match=f"{TIMEOUT_SCALE_VAR} must be a positive number.*got '{bad}'"):
            timeout(60)
