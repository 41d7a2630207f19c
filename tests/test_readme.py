"""Every Python block of README.md and of the docs pages runs, and every relative link resolves.

Each page's blocks run in order, in one namespace per page (like a notebook), with tiny sizes: the
pages show the real sizes, and this test rewrites them through ``TINY``, an explicit table per page of
literal replacements, each of which must occur exactly as often as the table says (so an edit that
drops or duplicates one fails here instead of silently running at full size). ``BLOCKS`` says how many
Python blocks each page holds; a page missing from it must hold none. The shared vault is replaced by
a small generated one with the same structure (2 agents, observation 12, action 3, state 17, uid
``"Replay"``), the vault cache by a temporary folder, and relative paths (``runs/...``) land in
``tmp_path``; ``FIXTURES`` writes the files a page starts from (the diffusion checkpoint that the
README's step 2 writes, for the page that continues the README). Blocks of other languages (bash,
plain text) are not run; no Python block is skipped.
"""

import logging
import re
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("tensorstore")  # the vault recipes
pytest.importorskip("gymnasium_robotics")  # the evaluation recipes step the real MaMuJoCo env

from torchrl_coda.data.vault import write_vault  # noqa: E402

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
SHARED_VAULT = "../shared/datasets/mamujoco/2halfcheetah.vlt"
FENCE = re.compile(r"^(?P<indent>[ \t]*)```(?P<lang>[^\n`]*)\n(?P<body>.*?)^(?P=indent)```[ \t]*$", re.M | re.S)
TINY_DIFFUSION = ("DiffusionConfig(horizon=21, batch_size=16, unet=UNet1DConfig(dim=8), "
                  "sampler=HeunSamplerConfig(num_steps=3))")
# the number of Python blocks of each page (relative to the repository root); any other page holds none
BLOCKS = {
    "README.md": 6,  # the API tour and the 5 recipes
    "docs/api.md": 1,  # the MaMuJoCo learner, a block inside a list item
    "docs/torchrl-losses.md": 4,  # set-up, TD3+BC and IQL, the collector, the IQL evaluation
}
# per page: (page text, what the test runs instead, occurrences in the page's Python blocks)
TINY = {
    "README.md": [
        (SHARED_VAULT, "<vault>", 2),
        ("DiffusionConfig(horizon=21)", TINY_DIFFUSION, 2),
        ("model.fit(steps=8000,", "model.fit(steps=3,", 2),
        ("model.sample(1000,", "model.sample(4,", 2),
        ("held_out_split(transitions, episodes=5)", "held_out_split(transitions, episodes=1)", 1),
        ("num_trajectories=1000", "num_trajectories=8", 2),
        ("frames_per_batch=2000, total_frames=20_000", "frames_per_batch=42, total_frames=84", 1),
        ("range(10_000)", "range(2)", 1),
        ("max_steps=1000", "max_steps=4", 1),
        ("for episode in range(10)", "for episode in range(2)", 1),
    ],
    "docs/api.md": [
        (SHARED_VAULT, "<vault>", 1),
    ],
    "docs/torchrl-losses.md": [
        (SHARED_VAULT, "<vault>", 1),
        ("num_trajectories=1000", "num_trajectories=8", 1),
        ("range(10_000)", "range(2)", 2),
        ("frames_per_batch=21_000, total_frames=105_000", "frames_per_batch=42, total_frames=84", 1),
        ("range(2000)", "range(2)", 1),
        ("max_steps=1000", "max_steps=4", 1),
    ],
}
# relative links allowed to point at a file that does not exist yet
NOT_YET = {
    # written by `python examples/mamujoco_summary.py ... --page docs/comparison.md` once the
    # MaMuJoCo comparison's re-run on the realistic generator has finished
    "docs/comparison.md",
}


def pages() -> list[str]:
    """README.md and every docs page, relative to the repository root."""
    return ["README.md", *sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md"))]


def python_blocks(text: str) -> list[tuple[int, str]]:
    """``(line, code)`` of every fenced ```python block (indented ones in lists too), in order."""
    out = []
    for m in FENCE.finditer(text):
        if m["lang"].strip() == "python":
            out.append((text.count("\n", 0, m.start()) + 1, textwrap.dedent(m["body"])))
    return out


def tiny_vault(path: Path, lengths=(30, 26, 34, 25), seed=0) -> None:
    """2HalfCheetah-shaped vault (uid "Replay"): episodes of ``lengths`` steps, the second terminal,
    the last unfinished, the others truncated; a fifth of the actions exactly at the bounds; each
    agent's observation is its entries of the state (MaMuJoCo's map, which the recipes pass)."""
    from torchrl_coda.envs.mamujoco_physics import mamujoco_observation_index

    rng = np.random.default_rng(seed)
    t, n = sum(lengths), 2
    ends = np.cumsum(lengths) - 1
    term = np.zeros((1, t, n), bool)
    trunc = np.zeros((1, t, n), bool)
    term[0, ends[1]] = True
    trunc[0, [ends[0], ends[2]]] = True
    state = rng.normal(size=(1, t, 17)).astype(np.float32)
    leaves = {
        "observations": state[:, :, np.array(mamujoco_observation_index())],  # [1, t, 2, 12]
        "actions": np.clip(rng.normal(scale=0.8, size=(1, t, n, 3)), -1, 1).astype(np.float32),
        "rewards": np.repeat(rng.normal(size=(1, t, 1)), n, -1).astype(np.float32),
        "terminals": term,
        "truncations": trunc,
        "infos.state": state,
    }
    write_vault(path, "Replay", leaves)


def readme_checkpoint(vault: Path) -> None:
    """``runs/readme/diffusion.pt`` as the README's step 2 writes it, at the tiny sizes."""
    from torchrl_coda import DiffusionConfig, TrajectoryDiffusion
    from torchrl_coda.data import load_vault
    from torchrl_coda.diffusion import HeunSamplerConfig, UNet1DConfig
    from torchrl_coda.envs.mamujoco_physics import mamujoco_observation_index
    from torchrl_coda.realism import held_out_split

    fit, _ = held_out_split(load_vault(str(vault), "Replay"), episodes=1)
    config = DiffusionConfig(horizon=21, batch_size=16, unet=UNet1DConfig(dim=8), sampler=HeunSamplerConfig(num_steps=3))
    model = TrajectoryDiffusion.from_data(fit, config, seed=0, observation_index=mamujoco_observation_index())
    model.fit(steps=3, generator=torch.Generator().manual_seed(0), checkpoint_path="runs/readme/diffusion.pt",
              progress=False)


FIXTURES = {"docs/torchrl-losses.md": readme_checkpoint}


def check_readme(ns: dict, tmp_path: Path) -> None:
    assert ns["transitions"]["episode"].shape == ns["transitions"].shape  # 1-D ids, SliceSampler's layout
    assert ns["windows"].shape == (32, 20)
    assert ns["flat"].shape[0] == ns["transitions"].shape[0] - 3  # two truncated ends, one unfinished
    assert (tmp_path / "runs" / "readme" / "diffusion.pt").is_file()
    assert ns["model"].layout.derives_observations and ns["model"].config.normalizer == "standard"
    # the report ran every section (the tiny vault's random states are no physics: no floor to check here)
    assert ns["real"].headline()["novelty_ratio"] == pytest.approx(1.0)  # held-out windows against themselves
    assert ns["report"].physics is not None and ns["report"].consistency["rms"] < 1e-5  # derived observations
    assert isinstance(ns["report"].failures(), list)
    assert (tmp_path / "runs" / "readme" / "coda" / "scalars" / "coda_refresh_seconds.csv").is_file()  # the logger hook
    assert ns["coda"].num_refreshes >= 1 and ns["coda"].source.last_round["guidance_scale"] is not None
    assert len(ns["returns"]) == 2 and all(np.isfinite(ns["returns"]))


def check_api(ns: dict, tmp_path: Path) -> None:
    assert bool(ns["out"]["loss_actor"].isfinite()) and bool(ns["out"]["loss_qvalue"].isfinite())
    assert any(p.grad is not None for p in ns["loss"].actor_network_params.values(True, True))  # backward ran


def check_torchrl_losses(ns: dict, tmp_path: Path) -> None:
    assert ns["flat"].shape[0] == ns["transitions"].shape[0] - 3  # as in the README's step 1
    assert ns["td3_data"].sample()["synthetic"].any()  # half of every batch is synthetic
    assert ns["collector"].num_refreshes == 2
    assert ns["iql_episode"].shape == (4,)


CHECKS = {"README.md": check_readme, "docs/api.md": check_api, "docs/torchrl-losses.md": check_torchrl_losses}


def test_python_blocks_are_found():
    found = {page: len(python_blocks((ROOT / page).read_text())) for page in pages()}
    assert {page: n for page, n in found.items() if n} == BLOCKS, "update BLOCKS, TINY and CHECKS in test_readme.py"
    assert set(TINY) == set(BLOCKS) == set(CHECKS)
    api = python_blocks((ROOT / "docs" / "api.md").read_text())
    assert api[0][1].startswith("import torch\n\nfrom torchrl_coda.data import VaultDataset")  # the list item, dedented


@pytest.mark.parametrize("page", list(BLOCKS))
def test_python_blocks_run(page, tmp_path, monkeypatch):
    vault = tmp_path / "2halfcheetah.vlt"
    tiny_vault(vault)
    monkeypatch.setenv("TORCHRL_CODA_VAULT_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    if page in FIXTURES:
        FIXTURES[page](vault)
    blocks = python_blocks((ROOT / page).read_text())
    assert len(blocks) == BLOCKS[page]
    for old, new, count in TINY[page]:
        found = sum(code.count(old) for _, code in blocks)
        assert found == count, f"{page}'s Python blocks hold {old!r} {found} times, test_readme.py expects {count}"
        new = new.replace("<vault>", str(vault))
        blocks = [(line, code.replace(old, new)) for line, code in blocks]

    from torchrl_coda.diffusion import HeunSamplerConfig, UNet1DConfig

    ns = {"__name__": "readme", "HeunSamplerConfig": HeunSamplerConfig, "UNet1DConfig": UNet1DConfig}
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)  # the README calls logging.basicConfig
    try:
        for line, code in blocks:
            exec(compile(code, f"{page} (block at line {line})", "exec"), ns)
    finally:
        for h in root.handlers[:]:
            if h not in handlers:
                root.removeHandler(h)
        root.setLevel(level)

    CHECKS[page](ns, tmp_path)  # the page did what it says


LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\((?P<target>[^()\s]+)(?:\s+\"[^\"]*\")?\)")


def anchors(text: str) -> set[str]:
    """GitHub's anchors of a Markdown page's headings (lower case, punctuation dropped, spaces -> '-')."""
    out, seen = set(), {}
    for heading in re.findall(r"^#{1,6}[ \t]+(.+?)[ \t]*#*[ \t]*$", strip_code(text, inline=False), re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.replace("`", "").strip().lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def strip_code(text: str, inline: bool = True) -> str:
    """The text without fenced blocks (their ``#`` lines are not headings) and, with ``inline``, without
    inline code spans (their brackets are not links)."""
    text = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)
    return re.sub(r"`[^`\n]*`", "``", text) if inline else text


def test_relative_links_resolve():
    broken = []
    for page in pages():
        text = (ROOT / page).read_text()
        for m in LINK.finditer(strip_code(text)):
            target = m["target"]
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto:, ...
                continue
            path, _, anchor = target.partition("#")
            dest = (ROOT / page).parent / path if path else ROOT / page
            rel = Path(dest.resolve()).relative_to(ROOT).as_posix() if dest.resolve().is_relative_to(ROOT) else None
            if rel in NOT_YET and not dest.exists():
                continue
            if not dest.exists():
                broken.append(f"{page}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest.read_text()):
                broken.append(f"{page}: {target} (no heading with that anchor)")
    assert not broken, "broken links:\n" + "\n".join(broken)
    assert any("docs/comparison.md" in m["target"] for m in LINK.finditer((ROOT / "README.md").read_text()))
