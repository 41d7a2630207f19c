"""The command lines explain themselves and end user mistakes in one line (torchrl_coda/cli.py).

* every flag of every ``examples/*.py`` script and of ``python -m torchrl_coda.train.dataset_generator.collect`` has a
  description and shows its default in ``--help`` (the parsers are captured in-process and their
  ``_actions`` inspected);
* the config dataclasses document every field (``Args:`` block or ``field(metadata={"help": ...})``);
* a dataset the vault lacks, a vault with a truncated file, or a bad config value ends the script with one
  ``<script>: error: ...`` line and exit status 2, before any training.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import importlib.util
import os
import re
import runpy
import subprocess
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from helpers import timeout
from torchrl_coda.cli import (
    ArgumentParser,
    check_vault,
    config_from_args,
    docstring_args,
    field_descriptions,
    name_the_flag,
    show_default,
    user_errors,
)
from torchrl_coda.data.vault_format import VaultNotFoundError

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((REPO / "examples").glob("*.py"))
MODULES = ["torchrl_coda.train.dataset_generator.collect"]  # module command lines (python -m ...)
#: switches (no value) whose "default" would say nothing: allowed without "(default: ...)"
SWITCHES = {"--help", "--print-only", "--quick", "--no-coda", "--no-resume", "--no-progress"}
DEFAULT = re.compile(r"\(default: [^)]+\)")


# ------------------------------------------------------------------ --help of every script


class _Parsed(Exception):
    def __init__(self, parser):
        super().__init__("parser captured")
        self.parser = parser


def parser_of(target, monkeypatch) -> argparse.ArgumentParser:
    """The parser a script builds when run as ``__main__`` (caught at its first ``parse_*args`` call)."""

    def capture(self, args=None, namespace=None):
        raise _Parsed(self)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args", capture)
    monkeypatch.setattr(sys, "argv", [str(target), "--help"])
    with pytest.raises(_Parsed) as info, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (runpy: "found in sys.modules"; deprecation shims)
        if isinstance(target, Path):
            runpy.run_path(str(target), run_name="__main__")
        else:
            runpy.run_module(target, run_name="__main__")
    return info.value.parser


def flag_problems(parser: argparse.ArgumentParser) -> list[str]:
    """Each flag without a description, or (a switch of ``SWITCHES`` aside) without its default."""
    parser.format_help()  # renders: a stray '%' in a help text would raise here
    formatter = parser._get_formatter()
    problems = []
    for action in parser._actions:
        flag = max(action.option_strings, key=len) if action.option_strings else action.dest
        text = formatter._expand_help(action) if action.help and action.help != argparse.SUPPRESS else ""
        if not re.sub(r"\(default: [^)]*\)|\(required\)", "", text).strip(" .;,"):
            problems.append(f"{flag}: no description")
        if flag in SWITCHES:
            assert action.nargs == 0, f"{flag} is allow-listed as a switch but takes a value"
        elif not (DEFAULT.search(text) or (action.required and "(required)" in text)):
            problems.append(f"{flag}: no default shown")
    return problems


@pytest.mark.parametrize("target", EXAMPLES + MODULES,
                         ids=[p.name for p in EXAMPLES] + [f"-m {m}" for m in MODULES])
def test_every_flag_has_a_description_and_its_default(target, monkeypatch):
    parser = parser_of(target, monkeypatch)
    problems = flag_problems(parser)
    assert not problems, f"{target}: " + "; ".join(problems)


def test_sweep_help_says_where_the_run_flags_go(monkeypatch):
    parser = parser_of(REPO / "examples" / "mamujoco_sweep.py", monkeypatch)
    assert "MaMuJoCoTrainConfig" in parser.epilog and "--updates" in parser.epilog


def _load(name: str):
    """An example script as a module (not run as ``__main__``)."""
    spec = importlib.util.spec_from_file_location(f"example_{name}", REPO / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # (dataclasses look their module up)
    spec.loader.exec_module(mod)
    return mod


#: every config dataclass a command line is built from: (module or examples/<script>, class)
CONFIGS = [
    ("torchrl_coda.train.mamujoco", "MaMuJoCoTrainConfig"),
    ("torchrl_coda.train.dataset_generator.collect", "CollectConfig"),
    ("torchrl_coda.train.dataset_generator.behaviour", "MATD3Config"),
    ("torchrl_coda.train.polynomial.games", "PolynomialExperimentConfig"),
    ("torchrl_coda.data.datasets", "VaultDatasetConfig"),
    ("examples/mamujoco_realism.py", "RealismConfig"),
    ("examples/mamujoco_steering.py", "Config"),
    ("examples/torchrl_dropin.py", "Config"),
]


@pytest.mark.parametrize("where, name", CONFIGS, ids=[f"{w}:{n}" for w, n in CONFIGS])
def test_configs_document_every_field(where, name):
    if where.startswith("examples/"):
        mod = _load(Path(where).stem)
    else:
        mod = importlib.import_module(where)
    cls = getattr(mod, name)
    missing = [f.name for f in dataclasses.fields(cls) if f.name not in field_descriptions(cls)]
    assert not missing, f"{where}:{name}: no description (Args: block) for {missing}"


# ------------------------------------------------------------------ descriptions from docstrings


@dataclass
class _Base:
    """Base.

    Args:
        alpha: the first
            of the fields, over
            three lines.
        beta (int): with a type.
    """

    alpha: int = 1
    beta: int = 2


@dataclass
class _Child(_Base):
    """Child.

    Attributes:
        beta: redocumented here.
        lo, hi: the bounds, ``lo <= hi``; see :class:`~torchrl_coda.cli.ArgumentParser` and
            :func:`torchrl_coda.cli.fail`:

            * nested lists
              stay in the entry.
        gamma: 50 % of it.

    Returns:
        nothing: (not a field).
    """

    lo: float = 0.0
    hi: float = 1.0
    gamma: float = 0.5
    delta: tuple[int, ...] = (1, 2)
    eps: str | None = None
    flag: bool = False
    on: bool = True
    given: str = field(default="x", metadata={"help": "from the metadata"})
    undocumented: int = 0


def test_field_descriptions_read_args_blocks_and_metadata():
    d = field_descriptions(_Child)
    assert d["alpha"] == "the first of the fields, over three lines."  # inherited, multi-line
    assert d["beta"] == "redocumented here."  # the subclass's entry wins
    text = ("the bounds, lo <= hi; see ArgumentParser and torchrl_coda.cli.fail: * nested lists stay in the "
            "entry.")
    assert d["lo"] == d["hi"] == text
    assert d["given"] == "from the metadata"
    assert "undocumented" not in d and "nothing" not in d
    assert docstring_args(None) == {} and docstring_args("One line.") == {}


def test_config_parser_help_shows_descriptions_and_defaults(capsys):
    with pytest.raises(SystemExit) as err:
        config_from_args(_Child, ["--help"])
    assert err.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "--alpha N the first of the fields, over three lines. (default: 1)" in out
    assert "--gamma X 50 % of it. (default: 0.5)" in out
    assert "--delta N [N ...]" in out and "(default: 1 2)" in out
    assert "(a value, or 'none') (default: none)" in out
    assert "--flag (default: off)" in out and "--on, --no-on (default: on)" in out
    cfg = config_from_args(_Child, ["--delta", "3", "--no-on", "--eps", "none", "--lo", "-1"])
    assert cfg.delta == (3,) and cfg.on is False and cfg.eps is None and cfg.lo == -1.0
    assert [show_default(v) for v in (None, True, (), "", (0.5, 1))] == ["none", "on", "empty", "''", "0.5 1"]


# ------------------------------------------------------------------ one-line errors


def _one_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    return lines[0]


def test_user_errors_are_one_line_and_bugs_keep_their_traceback(capsys):
    with pytest.raises(SystemExit) as err, user_errors("prog"):
        raise VaultNotFoundError("no dataset 'X' in v.vlt;\navailable: A", vault="v.vlt", uid="X")
    assert err.value.code == 2
    assert _one_line(capsys.readouterr().err) == "prog: error: no dataset 'X' in v.vlt; available: A"
    for bug in (KeyError("k"), AttributeError("a"), RuntimeError("r"), ValueError("a plain ValueError")):
        with pytest.raises(type(bug)), user_errors("prog"):
            raise bug
    with pytest.raises(SystemExit):
        ArgumentParser(prog="p").parse_args(["--nope"])
    assert _one_line(capsys.readouterr().err) == "p: error: unrecognized arguments: --nope"


def test_messages_name_the_flag():
    from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig

    assert name_the_flag(MaMuJoCoTrainConfig, "ratio must be in [0, 1], got 2.0") == "--ratio must be in [0, 1], got 2.0"
    assert name_the_flag(MaMuJoCoTrainConfig, "MaMuJoCoTrainConfig.seq_len must be >= 1") == "--seq-len must be >= 1"
    assert name_the_flag(MaMuJoCoTrainConfig, "ratios are odd") == "ratios are odd"


def _tiny_vault(root: Path, uids=("Good", "Replay"), t=40) -> Path:
    from torchrl_coda.data.vault import write_vault

    rng = np.random.default_rng(0)
    term = np.zeros((1, t, 2), bool)
    term[0, t // 2] = True
    leaves = {
        "observations": rng.normal(size=(1, t, 2, 12)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(1, t, 2, 3)).astype(np.float32),
        "rewards": np.repeat(rng.normal(size=(1, t, 1)), 2, -1).astype(np.float32),
        "terminals": term,
        "truncations": np.zeros((1, t, 2), bool),
        "infos.state": rng.normal(size=(1, t, 17)).astype(np.float32),
    }
    for uid in uids:
        write_vault(root, uid, leaves)
    return root


def _truncate_largest_chunk(uid_dir: Path) -> Path:
    """Cuts the largest tensorstore data file of a uid folder to half its size (a truncated copy)."""
    chunk = max((p for p in (uid_dir / "d").iterdir() if p.is_file()), key=lambda p: p.stat().st_size)
    with open(chunk, "r+b") as handle:
        handle.truncate(chunk.stat().st_size // 2)
    return chunk


def test_check_vault_names_the_flag_and_the_available_datasets(tmp_path):
    vault = _tiny_vault(tmp_path / "2halfcheetah.vlt")
    check_vault(vault, "Good")
    with pytest.raises(ValueError, match=r"^--dataset: no dataset 'Expert' in 2halfcheetah.vlt; available: Good, Replay$"):
        check_vault(vault, "Expert")
    with pytest.raises(ValueError, match=r"^--vault: vault '.*absent.vlt' not found"):
        check_vault(tmp_path / "absent.vlt", "Good")


def _script(name: str, *args: str, tmp_path: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TORCHRL_CODA_VAULT_CACHE": str(tmp_path / "cache")}
    return subprocess.run([sys.executable, str(REPO / "examples" / name), *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=timeout(120))


def test_train_script_unknown_dataset_is_one_line_before_any_work(tmp_path):
    vault = _tiny_vault(tmp_path / "2halfcheetah.vlt")
    runs = tmp_path / "runs"
    proc = _script("mamujoco_train.py", "--vault", str(vault), "--dataset", "Expert", "--out-dir", str(runs),
                   tmp_path=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert _one_line(proc.stderr) == ("mamujoco_train.py: error: --dataset: no dataset 'Expert' in "
                                      "2halfcheetah.vlt; available: Good, Replay")
    assert not runs.exists()  # no run folder: the check comes before any work


def test_train_script_truncated_vault_is_one_line_naming_vault_uid_and_field(tmp_path):
    vault = _tiny_vault(tmp_path / "2halfcheetah.vlt")
    _truncate_largest_chunk(vault / "Good")
    proc = _script("mamujoco_train.py", "--vault", str(vault), "--dataset", "Good", "--out-dir",
                   str(tmp_path / "runs"), "--updates", "1", "--eval-episodes", "0", tmp_path=tmp_path)
    assert proc.returncode == 2, proc.stderr
    line = _one_line(proc.stderr)
    assert line.startswith("mamujoco_train.py: error: vault ") and "Traceback" not in proc.stderr
    assert str(vault) in line and "uid 'Good'" in line
    assert re.search(r"field '(observations|actions|rewards|terminals|truncations|infos\.state|vault_index)'", line)
    assert "re-copy the vault" in line and "regenerate" in line
    run = tmp_path / "runs" / "Good" / "maddpg_bc-none" / "seed0"
    assert not (run / "checkpoint.pt").exists() and not (run / "summary.json").exists()  # nothing trained


def test_train_script_bad_config_value_is_one_line_naming_the_field(tmp_path, capsys):
    vault = _tiny_vault(tmp_path / "2halfcheetah.vlt", uids=("Good",))
    train = _load("mamujoco_train")
    with pytest.raises(SystemExit) as err:
        train.main(["--vault", str(vault), "--dataset", "Good", "--ratio", "2", "--out-dir", str(tmp_path / "runs")])
    assert err.value.code == 2
    assert _one_line(capsys.readouterr().err).endswith("error: --ratio must be in [0, 1], got 2.0")
    assert not (tmp_path / "runs").exists()

