"""Code moved in the layout clean-up keeps working under its old name for one release, with a warning."""

import importlib
import subprocess
import sys
import warnings

import pytest

from helpers import timeout


@pytest.mark.parametrize("old,new,name", [
    ("torchrl_coda.data.collect", "torchrl_coda.train.collect", "CollectConfig"),
    ("torchrl_coda.data.behaviour", "torchrl_coda.train.behaviour", "MATD3Config"),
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


def test_old_collect_command_still_runs():
    with warnings.catch_warnings():
        proc = subprocess.run([sys.executable, "-m", "torchrl_coda.data.collect", "--help"],
                              capture_output=True, text=True, timeout=timeout(120))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "--total-steps" in proc.stdout and "default:" in proc.stdout
