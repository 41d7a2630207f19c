"""The sweep's Ray launcher (``--launcher ray``, torchrl_coda/train/mamujoco/sweep_ray.py) on a local Ray of 2 CPUs.

* two tiny runs (one with a diffusion fit first) finish through ``--launcher ray``, and running the
  same command again skips them;
* a run's summary is the same under both launchers on every field that is not a timing or a path;
* bad input ends in one line naming the value and the remedy: an unknown launcher, ``--address``
  without Ray's launcher, Ray absent, an address where no cluster answers.

The tests that start Ray are skipped when Ray is absent (``pip install 'torchrl_coda[ray]'``).
"""

from __future__ import annotations

import importlib.util
import json
import socket
import subprocess
import sys
import types
from pathlib import Path

import pytest
import torch

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("tensorstore")

from torchrl_coda.data.vault import transitions_to_leaves, write_vault  # noqa: E402
from torchrl_coda.envs import make_mamujoco_env  # noqa: E402
from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, run_dir  # noqa: E402
from torchrl_coda.train.mamujoco.sweep import grid_configs, run_grid, run_status  # noqa: E402
from torchrl_coda.train.mamujoco.sweep_ray import check_address, connect  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SWEEP = REPO / "examples" / "mamujoco_sweep.py"
#: the tiny run of tests/test_mamujoco_train.py, as run flags of the sweep
TINY = dict(updates=6, batch_size=4, seq_len=5, eval_every=6, eval_episodes=1, final_eval_episodes=1, env_max_steps=20, log_every=2,
            checkpoint_every=3, diffusion_fit_steps=5, sampler_steps=3, pool_size=8, refresh_every=3,
            diffusion_width=8, diffusion_held_out_episodes=1, diffusion_realism_every=2, diffusion_realism_windows=4)


def _sweep_module():
    spec = importlib.util.spec_from_file_location("example_mamujoco_sweep_ray", SWEEP)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _argv(vault: str, out_dir: Path, methods=("none", "diffusion"), **extra) -> list[str]:
    args = ["--datasets", "Tiny", "--methods", *methods, "--seeds", "0", "--vault", vault, "--out-dir", str(out_dir)]
    for name, value in {**TINY, **extra}.items():
        args += [f"--{name.replace('_', '-')}", str(value)]
    return args


def _configs(vault: str, out_dir: Path, methods=("none", "diffusion")) -> list[MaMuJoCoTrainConfig]:
    return grid_configs(["Tiny"], list(methods), [0], vault=vault, out_dir=str(out_dir), **TINY)


def _comparable(value, path=()):
    """``value`` without timings (``seconds``) and without the paths that name the output folder."""
    if isinstance(value, dict):
        return {k: _comparable(v, (*path, k)) for k, v in value.items()
                if k != "seconds" and (*path, k) not in {("config", "out_dir"), ("config", "diffusion_path")}}
    if isinstance(value, list):
        return [_comparable(v, path) for v in value]
    return value


@pytest.fixture(scope="module")
def tiny_vault(tmp_path_factory):
    root = tmp_path_factory.mktemp("vault") / "2halfcheetah.vlt"
    env = make_mamujoco_env(seed=0, max_steps=30)
    torch.manual_seed(0)
    write_vault(root, "Tiny", transitions_to_leaves(env.rollout(90, break_when_any_done=False)))
    return str(root)


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray instance of 2 CPUs for this module (the launcher uses a connected process's Ray)."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def ray_sweep(local_ray, tiny_vault, tmp_path_factory):
    """The two tiny runs (method none, and diffusion after its fit) through ``--launcher ray``."""
    out = tmp_path_factory.mktemp("ray") / "runs"
    result = _sweep_module().main(_argv(tiny_vault, out) + ["--launcher", "ray", "--jobs", "2"])
    return out, result


def test_two_runs_through_ray_finish_and_a_rerun_skips_them(ray_sweep, tiny_vault):
    out, result = ray_sweep
    configs = _configs(tiny_vault, out)
    assert result == {"skipped": 0, "ran": 2, "failed": []}
    assert [run_status(c) for c in configs] == ["finished", "finished"]
    assert configs[1].model_path().exists()  # the dataset's fit ran first, as its own task ...
    diffusion = json.loads((run_dir(configs[1]) / "summary.json").read_text())["diffusion"]
    assert diffusion["fitted_now"] is False  # ... and the run waited for it, then loaded it
    again = _sweep_module().main(_argv(tiny_vault, out) + ["--launcher", "ray", "--jobs", "2"])
    assert again == {"skipped": 2, "ran": 0, "failed": []}


def test_results_do_not_depend_on_the_launcher(ray_sweep, tiny_vault, tmp_path):
    out, _ = ray_sweep
    [on_ray] = _configs(tiny_vault, out, methods=("none",))
    [local] = _configs(tiny_vault, tmp_path / "runs", methods=("none",))
    assert run_grid([local], jobs=1, echo=lambda *_: None) == {"skipped": 0, "ran": 1, "failed": []}
    a = json.loads((run_dir(local) / "summary.json").read_text())
    b = json.loads((run_dir(on_ray) / "summary.json").read_text())
    assert a["final_returns"] == b["final_returns"] and a["evals"][0]["returns"] == b["evals"][0]["returns"]
    assert [h["loss_actor"] for h in a["history"]] == [h["loss_actor"] for h in b["history"]]
    assert _comparable(a) == _comparable(b)


def test_unknown_launcher_and_address_without_ray_name_the_value(tiny_vault, tmp_path, capsys):
    configs = _configs(tiny_vault, tmp_path)
    with pytest.raises(ValueError, match="unknown launcher 'slurm': use one of local, ray"):
        run_grid(configs, launcher="slurm")
    with pytest.raises(ValueError, match="add --launcher ray"):
        run_grid(configs, address="127.0.0.1:6379")
    sweep = _sweep_module()
    for flags, message in ((["--launcher", "slurm"], "invalid choice: 'slurm' (choose from "),
                           (["--address", "HEAD:6379"], "address 'HEAD:6379' is a Ray cluster's")):
        with pytest.raises(SystemExit) as info:
            sweep.main(_argv(tiny_vault, tmp_path) + flags)
        err = capsys.readouterr().err
        assert info.value.code == 2 and message in err and len(err.strip().splitlines()) == 1
        assert "local" in err and "ray" in err  # (the choices, quoted or not by the Python version)
    assert not (tmp_path / "Tiny").exists()  # nothing ran


def test_ray_absent_names_the_extra(tiny_vault, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'torchrl_coda\[ray\]'"):
        run_grid(_configs(tiny_vault, tmp_path), launcher="ray")
    with pytest.raises(SystemExit) as info:
        _sweep_module().main(_argv(tiny_vault, tmp_path) + ["--launcher", "ray"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "torchrl_coda[ray]" in err and len(err.strip().splitlines()) == 1
    # the package and the local launcher import without Ray
    code = "import sys; sys.modules['ray'] = None; import torchrl_coda.train.mamujoco.sweep, torchrl_coda.train.mamujoco.sweep_ray"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_unreachable_address_fails_fast_in_one_line(tiny_vault, tmp_path):
    with pytest.raises(ConnectionError, match="--address 127.0.0.1:1: no Ray cluster answers there"):
        check_address("127.0.0.1:1")
    cmd = [sys.executable, str(SWEEP), *_argv(tiny_vault, tmp_path), "--launcher", "ray", "--address", "127.0.0.1:1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "127.0.0.1:1" in lines[0] and "ray start --head" in lines[0]
    assert not (tmp_path / "Tiny").exists()


def test_a_refused_connection_is_one_line(monkeypatch):
    """Ray's own ConnectionError (e.g. a cluster that wants a token) is re-raised as one line."""
    listener = socket.create_server(("127.0.0.1", 0))  # something answers, so the socket check passes
    address = f"127.0.0.1:{listener.getsockname()[1]}"

    def init(**_):
        raise ConnectionError("Token authentication is enabled on this client\nsee the docs")

    fake = types.SimpleNamespace(is_initialized=lambda: False, init=init)
    with listener, pytest.raises(ConnectionError) as info:
        connect(fake, address, num_cpus=1)
    assert str(info.value).startswith(f"--address {address}: cannot connect") and "\n" not in str(info.value)
