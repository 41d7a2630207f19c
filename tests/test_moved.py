"""Code moved in the layout clean-up keeps working under its old name for one release, with a warning."""

import importlib
import subprocess
import sys
import warnings

import pytest

from helpers import timeout


@pytest.mark.parametrize("old,new,name", [
    ("torchrl_coda.data.collect", "torchrl_coda.train.dataset_generator.collect", "CollectConfig"),
    ("torchrl_coda.data.behaviour", "torchrl_coda.train.dataset_generator.behaviour", "MATD3Config"),
    # the train package's flat modules, moved into one sub-package per job
    ("torchrl_coda.train.collect", "torchrl_coda.train.dataset_generator.collect", "collect"),
    ("torchrl_coda.train.collect_config", "torchrl_coda.train.dataset_generator.config", "CollectConfig"),
    ("torchrl_coda.train.collect_env", "torchrl_coda.train.dataset_generator.env", "eval_snapshot"),
    ("torchrl_coda.train.collect_datasets", "torchrl_coda.train.dataset_generator.record", "write_datasets"),
    ("torchrl_coda.train.behaviour", "torchrl_coda.train.dataset_generator.behaviour", "MATD3"),
    ("torchrl_coda.train.mamujoco_config", "torchrl_coda.train.mamujoco.config", "MaMuJoCoTrainConfig"),
    ("torchrl_coda.train.mamujoco_diffusion", "torchrl_coda.train.mamujoco.diffusion", "fit_or_load_diffusion"),
    ("torchrl_coda.train.mamujoco_env", "torchrl_coda.train.mamujoco.env", "load_windows"),
    ("torchrl_coda.train.sweep", "torchrl_coda.train.mamujoco.sweep", "run_grid"),
    ("torchrl_coda.train.sweep_ray", "torchrl_coda.train.mamujoco.sweep_ray", "import_ray"),
    ("torchrl_coda.train.summary", "torchrl_coda.train.mamujoco.summary", "summarise"),
    ("torchrl_coda.train.summary_plots", "torchrl_coda.train.mamujoco.summary_plots", "plot_bars"),
    ("torchrl_coda.train.summary_tables", "torchrl_coda.train.mamujoco.summary_tables", "paired_table"),
    ("torchrl_coda.train.paired", "torchrl_coda.train.mamujoco.paired", "paired_difference"),
    ("torchrl_coda.train.diagnostics", "torchrl_coda.train.mamujoco.diagnostics", "ContextLimitedPolicy"),
    ("torchrl_coda.train.polynomial_games", "torchrl_coda.train.polynomial.games", "run_game"),
    # a name outside ``__all__`` still reaches the new module
    ("torchrl_coda.train.polynomial_games", "torchrl_coda.train.polynomial.games", "diffusion_config"),
])
def test_moved_modules_reexport_with_a_deprecation_warning(old, new, name):
    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=new.replace(".", r"\.")):
        mod = importlib.import_module(old)
    assert getattr(mod, name) is getattr(importlib.import_module(new), name)


def test_make_polynomial_dataset_moved_to_envs():
    import torchrl_coda.data as data
    from torchrl_coda.envs import make_polynomial_dataset

    with pytest.warns(DeprecationWarning, match="torchrl_coda.envs.make_polynomial_dataset"):
        old = data.make_polynomial_dataset
    assert old is make_polynomial_dataset
    with pytest.raises(AttributeError, match="no attribute 'not_there'"):
        data.not_there  # noqa: B018


@pytest.mark.parametrize("module", ["torchrl_coda.data.collect", "torchrl_coda.train.collect"])
def test_old_collect_command_still_runs(module):
    with warnings.catch_warnings():
        proc = subprocess.run([sys.executable, "-m", module, "--help"],
                              capture_output=True, text=True, timeout=timeout(120))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "--total-steps" in proc.stdout and "default:" in proc.stdout


def test_the_mamujoco_package_keeps_the_old_module_names():
    """``train/mamujoco.py`` became the package ``train/mamujoco/``: its names import as before, no warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        from torchrl_coda.train.mamujoco import (  # noqa: F401
            LEARNERS, METHODS, MaMuJoCoTrainConfig, _Run, arm_name, code_version, diffusion_config,
            evaluate_actor, fit_or_load_diffusion, make_env, run_dir, train_mamujoco)
        from torchrl_coda.train.mamujoco import run
        from torchrl_coda.train.polynomial import BiasTrainConfig, train_bias_actor  # noqa: F401
    assert train_mamujoco is run.train_mamujoco
