"""Every Python block of README.md runs: in order, in one namespace (like a notebook), with tiny sizes.

The README shows the real sizes; this test rewrites them through ``TINY``, an explicit table of literal
replacements, each of which must occur exactly as often as the table says (so a README edit that drops
or duplicates one fails here instead of silently running at full size). The shared vault is replaced by
a small generated one with the same structure (2 agents, observation 12, action 3, state 17, uid
``"Replay"``), the vault cache by a temporary folder, and relative paths (``runs/...``) land in
``tmp_path``. Blocks of other languages (bash, plain text) are not run; no Python block is skipped.
"""

import logging
import re
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("tensorstore")  # the vault recipes
pytest.importorskip("gymnasium_robotics")  # the evaluation recipe steps the real MaMuJoCo env

from torchrl_coda.data.vault import write_vault  # noqa: E402

torch.set_num_threads(1)
README = Path(__file__).resolve().parents[1] / "README.md"
SHARED_VAULT = "../shared/datasets/mamujoco/2halfcheetah.vlt"
FENCE = re.compile(r"^(?P<indent>[ \t]*)```(?P<lang>[^\n`]*)\n(?P<body>.*?)^(?P=indent)```[ \t]*$", re.M | re.S)
TINY_DIFFUSION = ("DiffusionConfig(horizon=21, batch_size=16, unet=UNet1DConfig(dim=8), "
                  "sampler=HeunSamplerConfig(num_steps=3))")
# (README text, what the test runs instead, occurrences in the Python blocks)
TINY = [
    ("DiffusionConfig(horizon=21)", TINY_DIFFUSION, 1),
    ("DiffusionConfig(horizon=21, batch_size=256)", TINY_DIFFUSION, 1),
    ("model.fit(steps=10_000,", "model.fit(steps=3,", 1),
    ("model.fit(steps=3000,", "model.fit(steps=3,", 1),
    ("model.sample(1000,", "model.sample(4,", 1),
    ("num_trajectories=1000", "num_trajectories=8", 3),
    ("frames_per_batch=2000, total_frames=20_000", "frames_per_batch=42, total_frames=84", 1),
    ("frames_per_batch=21_000, total_frames=105_000", "frames_per_batch=42, total_frames=84", 1),
    ("range(10_000)", "range(2)", 3),
    ("range(2000)", "range(2)", 1),
    ("max_steps=1000", "max_steps=4", 1),
    ("for episode in range(10)", "for episode in range(2)", 1),
]


def python_blocks(text: str) -> list[tuple[int, str]]:
    """``(line, code)`` of every fenced ```python block (indented ones in lists too), in order."""
    out = []
    for m in FENCE.finditer(text):
        if m["lang"].strip() == "python":
            out.append((text.count("\n", 0, m.start()) + 1, textwrap.dedent(m["body"])))
    return out


def tiny_vault(path: Path, lengths=(30, 26, 34, 25), seed=0) -> None:
    """2HalfCheetah-shaped vault (uid "Replay"): episodes of ``lengths`` steps, the second terminal,
    the last unfinished, the others truncated; a fifth of the actions exactly at the bounds."""
    rng = np.random.default_rng(seed)
    t, n = sum(lengths), 2
    ends = np.cumsum(lengths) - 1
    term = np.zeros((1, t, n), bool)
    trunc = np.zeros((1, t, n), bool)
    term[0, ends[1]] = True
    trunc[0, [ends[0], ends[2]]] = True
    leaves = {
        "observations": rng.normal(size=(1, t, n, 12)).astype(np.float32),
        "actions": np.clip(rng.normal(scale=0.8, size=(1, t, n, 3)), -1, 1).astype(np.float32),
        "rewards": np.repeat(rng.normal(size=(1, t, 1)), n, -1).astype(np.float32),
        "terminals": term,
        "truncations": trunc,
        "infos.state": rng.normal(size=(1, t, 17)).astype(np.float32),
    }
    write_vault(path, "Replay", leaves)


def test_python_blocks_are_found():
    blocks = python_blocks(README.read_text())
    assert len(blocks) >= 9  # the API tour (2) and the 7 recipes
    assert any(code.startswith("from torchrl_coda.modules import GRUActor") for _, code in blocks)  # the list item


def test_readme_python_blocks_run(tmp_path, monkeypatch):
    vault = tmp_path / "2halfcheetah.vlt"
    tiny_vault(vault)
    monkeypatch.setenv("TORCHRL_CODA_VAULT_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    blocks = python_blocks(README.read_text())
    table = [(SHARED_VAULT, str(vault), 2), *TINY]
    for old, new, count in table:
        found = sum(code.count(old) for _, code in blocks)
        assert found == count, f"README Python blocks hold {old!r} {found} times, test_readme.py expects {count}"
        blocks = [(line, code.replace(old, new)) for line, code in blocks]

    from torchrl_coda.diffusion import HeunSamplerConfig, UNet1DConfig

    ns = {"__name__": "readme", "HeunSamplerConfig": HeunSamplerConfig, "UNet1DConfig": UNet1DConfig}
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)  # the README calls logging.basicConfig
    try:
        for line, code in blocks:
            exec(compile(code, f"README.md (block at line {line})", "exec"), ns)
    finally:
        for h in root.handlers[:]:
            if h not in handlers:
                root.removeHandler(h)
        root.setLevel(level)

    # the notebook did what it says
    assert ns["transitions"]["episode"].shape == ns["transitions"].shape  # 1-D ids, SliceSampler's layout
    assert ns["windows"].shape == (32, 20)
    assert ns["flat"].shape[0] == ns["transitions"].shape[0] - 3  # two truncated ends, one unfinished
    assert (tmp_path / "runs" / "readme" / "diffusion.pt").is_file()
    assert (tmp_path / "runs" / "readme" / "coda" / "scalars" / "coda_refresh_seconds.csv").is_file()  # the logger hook
    assert ns["coda"].num_refreshes >= 1 and ns["coda"].source.last_round["guidance_scale"] is not None
    assert ns["collector"].num_refreshes == 2
    assert len(ns["returns"]) == 2 and all(np.isfinite(ns["returns"]))
    assert ns["iql_episode"].shape == (4,)
