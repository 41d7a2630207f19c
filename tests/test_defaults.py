"""The library's defaults are the realistic generator; ``DiffusionConfig.paper()`` keeps the paper's.

The reference values below were taken from the code before the defaults changed: ``OLD_DEFAULTS`` is
``DiffusionConfig().to_dict()`` as it was, ``POLYNOMIAL_CONFIG`` the polynomial games' quick config, and
the seeded numbers a run of ``fit_models`` / ``run_game`` at that commit (6b8392b).
"""

import pytest
import torch

from helpers import random_episodes
from torchrl_coda.diffusion import DiffusionConfig, EDMLossConfig, HeunSamplerConfig, TrajectoryDiffusion, UNet1DConfig
from torchrl_coda.diffusion.fitting import DEFAULT_FIT_STEPS
from torchrl_coda.diffusion.model import load_checkpoint

OLD_DEFAULTS = {
    # (attention_heads: a field added later, whose default 0 is the network as it was)
    "horizon": 20, "unet": {"dim": 16, "dim_mults": [1, 2], "kernel_size": 3, "emb_dim": None, "attention_heads": 0},
    "loss": {"P_mean": -1.2, "P_std": 1.2, "sigma_min": 0.002, "sigma_max": 80.0},
    "sampler": {"num_steps": 40, "sigma_min": 0.002, "sigma_max": 80.0, "rho": 7.0, "S_churn": 80.0, "S_min": 0.05,
                "S_max": 50.0, "S_noise": 1.003},
    "sigma_data": None, "cond_dim": 0, "cond_dropout": 0.1, "lr": 0.001, "lr_schedule": "constant", "batch_size": 1000,
    "grad_clip": 1.0, "ema_decay": 0.999, "num_knots": 1024, "normalizer": "cdf", "state_differences": False,
    "sample_batch_size": 4096, "trace_sampling": True, "trace_min_batch": 256, "autocast": None,
}
#: the polynomial games' quick config (H = 1, width 32, lr 1e-2, batch 256, 8 Heun steps), before the change
POLYNOMIAL_CONFIG = {
    **OLD_DEFAULTS, "horizon": 1, "unet": {**OLD_DEFAULTS["unet"], "dim": 32}, "lr": 0.01, "batch_size": 256,
    "sampler": {**OLD_DEFAULTS["sampler"], "num_steps": 8},
}


def normal(v):
    """Config dicts compared with tuples and lists alike."""
    if isinstance(v, dict):
        return {k: normal(x) for k, x in v.items()}
    return [normal(x) for x in v] if isinstance(v, (list, tuple)) else v


def test_the_default_config_is_the_realistic_generator():
    cfg = DiffusionConfig()
    assert (cfg.unet.dim, cfg.normalizer, cfg.lr_schedule, cfg.loss.P_mean, cfg.sampler.S_max, cfg.batch_size,
            cfg.lr) == (96, "standard", "cosine", -0.5, 5.0, 256, 1e-3)
    assert DEFAULT_FIT_STEPS == 8000
    # every other entry is as it was
    changed = {"unet", "loss", "sampler", "lr_schedule", "batch_size", "normalizer"}
    assert {k: v for k, v in normal(cfg.to_dict()).items() if k not in changed} == \
        {k: v for k, v in OLD_DEFAULTS.items() if k not in changed}
    assert UNet1DConfig().dim == 96 and EDMLossConfig().P_mean == -0.5 and HeunSamplerConfig().S_max == 5.0
    assert UNet1DConfig().attention_heads == 0  # no attention unless asked: the paper's convolution-only U-Net


def test_the_mamujoco_run_reads_its_generator_from_the_library_defaults():
    from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, diffusion_config

    run = MaMuJoCoTrainConfig()
    assert run.diffusion_fit_steps == DEFAULT_FIT_STEPS
    assert diffusion_config(run) == DiffusionConfig(horizon=run.seq_len + 1)  # one place holds the numbers
    assert (run.diffusion_width, run.diffusion_normalizer, run.diffusion_p_mean, run.sampler_churn_max) == \
        (96, "standard", -0.5, 5.0)


def test_from_data_builds_the_default():
    model = TrajectoryDiffusion.from_data(random_episodes(2, 25))
    assert model.config == DiffusionConfig()
    assert type(model.normalizer).__name__ == "StandardNormalizer"


def test_the_paper_preset_keeps_the_old_defaults():
    assert normal(DiffusionConfig.paper().to_dict()) == OLD_DEFAULTS
    assert normal(DiffusionConfig.paper(horizon=21).to_dict()) == {**OLD_DEFAULTS, "horizon": 21}
    # a dict updates the paper's sub-config; an object replaces it whole
    cfg = DiffusionConfig.paper(unet={"dim": 32}, sampler={"num_steps": 8}, loss={"P_std": 1.0})
    assert (cfg.unet.dim, cfg.unet.dim_mults, cfg.sampler.num_steps, cfg.sampler.S_max, cfg.loss.P_mean,
            cfg.loss.P_std) == (32, (1, 2), 8, 50.0, -1.2, 1.0)
    assert DiffusionConfig.paper(sampler=HeunSamplerConfig(num_steps=8)).sampler.S_max == 5.0
    with pytest.raises(TypeError, match=r"unknown DiffusionConfig keys \['widht'\]"):
        DiffusionConfig.paper(widht=32)
    with pytest.raises(TypeError, match=r"unknown DiffusionConfig.unet keys \['width'\]"):
        DiffusionConfig.paper(unet={"width": 32})


def test_the_polynomial_games_keep_their_settings_and_numbers():
    from torchrl_coda.data import PolynomialDatasetConfig
    from torchrl_coda.envs import make_game, make_polynomial_dataset
    from torchrl_coda.train.polynomial.games import PolynomialExperimentConfig, diffusion_config, fit_models, run_game

    quick = PolynomialExperimentConfig(quick=True, methods=("unconditional",), workers=1, out="")
    assert normal(diffusion_config(quick).to_dict()) == POLYNOMIAL_CONFIG
    assert normal(diffusion_config(quick, cond_dim=2).to_dict()) == {**POLYNOMIAL_CONFIG, "cond_dim": 2}
    full = normal(diffusion_config(PolynomialExperimentConfig()).to_dict())
    assert full == {**POLYNOMIAL_CONFIG, "sampler": {**POLYNOMIAL_CONFIG["sampler"], "num_steps": 20}}
    # a seeded tiny run gives the numbers it gave before the defaults changed
    torch.set_num_threads(1)
    game = make_game("twin_peaks")
    data = make_polynomial_dataset(game, PolynomialDatasetConfig(behaviour="uniform", size=500),
                                   torch.Generator().manual_seed(3))
    models, _ = fit_models(game, data, quick, torch.Generator().manual_seed(0))
    a = models["unconditional"].sample(4, generator=torch.Generator().manual_seed(1))["agent", "action"][:, 0, :, 0]
    before = [[0.3576451241970062, -0.6383790969848633], [-0.16366370022296906, -0.9101871252059937],
              [0.9369096755981445, -0.11611204594373703], [-0.3246704339981079, 0.0895068421959877]]
    assert torch.allclose(a, torch.tensor(before), rtol=0, atol=1e-5), a.tolist()
    res = run_game(game, PolynomialExperimentConfig(quick=True, methods=("unconditional", "coda_guidance"), workers=1,
                                                    out=""), data=data)
    final = {m: v["final_return"] for m, v in res["methods"].items()}
    assert final["unconditional"] == pytest.approx([-0.10486304759979248], abs=1e-4)
    assert final["coda_guidance"] == pytest.approx([0.03425786644220352], abs=1e-4)


def test_an_old_default_checkpoint_is_refused_by_a_default_model(tmp_path):
    data = random_episodes(3, 8)
    old = TrajectoryDiffusion.from_data(data, DiffusionConfig.paper(horizon=4, batch_size=8))
    path = tmp_path / "old.pt"
    old.save(path)
    new = TrajectoryDiffusion.from_data(data, DiffusionConfig(horizon=4, batch_size=8))
    with pytest.raises(ValueError) as err:
        new.load_state(load_checkpoint(path))
    msg = str(err.value)
    assert "\n" not in msg
    for part in ("in ['unet', 'normalizer']", "unet.dim (checkpoint 16, model 96)",
                 "normalizer (checkpoint 'cdf', model 'standard')", "TrajectoryDiffusion.load(path)",
                 "DiffusionConfig.paper(horizon=...)"):
        assert part in msg, (part, msg)
    with pytest.raises(ValueError, match=r"unet\.dim \(checkpoint 16, model 96\)"):
        new.fit(steps=1, resume_from=path, progress=False)  # never a silent refit
    assert TrajectoryDiffusion.load(path).config == DiffusionConfig.paper(horizon=4, batch_size=8)


def test_an_interrupted_mamujoco_fit_of_another_spec_is_refused(tmp_path):
    from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, diffusion_config
    from torchrl_coda.train.mamujoco.diffusion import check_partial_fit, fit_spec

    def run(**kw):
        return MaMuJoCoTrainConfig(**{**dict(seq_len=3, diffusion_width=8, diffusion_batch_size=8, diffusion_fit_steps=2,
                                             diffusion_observations="channels"), **kw})

    model = TrajectoryDiffusion.from_data(random_episodes(3, 8), diffusion_config(run()), seed=0)
    model.fit(steps=2, progress=False)
    check_partial_fit(tmp_path, model, fit_spec(run()))  # its own spec: continued
    check_partial_fit(tmp_path, model, fit_spec(run(sampler_churn_max=50.0)))  # sampling only: shared
    with pytest.raises(ValueError, match=r"started with another configuration: diffusion\.unet\.dim \(saved 8, asked 16\)"):
        check_partial_fit(tmp_path, model, fit_spec(run(diffusion_width=16)))
    with pytest.raises(ValueError, match=r"fit_steps \(saved 2, asked 5\)"):
        check_partial_fit(tmp_path, model, fit_spec(run(diffusion_fit_steps=5)))
    with pytest.raises(ValueError, match=r"observations \(saved 'channels', asked 'derived'\)"):
        check_partial_fit(tmp_path, model, fit_spec(run(diffusion_observations="derived")))
