"""Dataset generator: tiny run writes 4 vaults + cards; same seed => same data; resume == uninterrupted."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("tensorstore")

from torchrl_coda.train.dataset_generator.behaviour import MATD3Config  # noqa: E402
from torchrl_coda.train.dataset_generator.collect import DATASETS, CollectConfig, collect, main  # noqa: E402
from torchrl_coda.data.vault import episode_returns, load_vault, read_vault  # noqa: E402

torch.set_num_threads(1)

_CARD = {"behaviour", "env", "env_settings", "episode_length", "episode_returns", "episodes", "fields", "noise_sigma",
         "return_max", "return_mean", "return_min", "return_std", "seed", "snapshot", "snapshot_eval_return",
         "snapshot_train_step", "source", "transitions", "vault_name", "vault_uid", "versions"}
SHARED_CARD_FIELDS = {"Poor": _CARD, "Medium": _CARD, "Good": _CARD, "Replay": _CARD | {"training_run"}}
SHARED = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "mamujoco" / "2halfcheetah.vlt"


def _cfg(out, **kw):
    base = dict(out=str(out), max_steps=40, total_steps=240, random_steps=80, frames_per_batch=40,
                eval_every=80, eval_episodes=1, checkpoint_every=120, episodes=2, progress=False,
                learner=MATD3Config(width=16, batch_size=32))
    base.update(kw)
    return CollectConfig(**base)


def _leaves(out):
    return {uid: read_vault(out / "2halfcheetah.vlt", uid) for uid in DATASETS}


def _assert_same(a, b):
    for uid in DATASETS:
        assert a[uid].keys() == b[uid].keys()
        for k in a[uid]:
            np.testing.assert_array_equal(a[uid][k], b[uid][k], err_msg=f"{uid}/{k}")


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    out = tmp_path_factory.mktemp("a")
    cards = collect(_cfg(out))
    return out, cards


def test_writes_four_vaults_and_cards(run_a):
    out, cards = run_a
    vdir = out / "2halfcheetah.vlt"
    assert set(cards) == set(DATASETS)
    for uid in DATASETS:
        card = json.loads((vdir / f"{uid}.json").read_text())
        td = load_vault(vdir, uid)
        returns = episode_returns(td).numpy()
        assert card["transitions"] == td.shape[0]
        assert card["episodes"] == returns.size
        np.testing.assert_allclose(returns, card["episode_returns"], rtol=1e-6)
        np.testing.assert_allclose(card["return_mean"], returns.mean(), rtol=1e-6)
        assert card["versions"]["mujoco"] and card["versions"]["torchrl"]
        # episodes end by the time limit only (HalfCheetah), never by termination
        assert not td["next", "terminated"].any()
        assert td["agent", "action"].abs().max() <= 1
        # every field of the shared vaults' cards (shared/datasets/mamujoco/2halfcheetah.vlt/*.json)
        assert SHARED_CARD_FIELDS[uid] <= set(card), SHARED_CARD_FIELDS[uid] - set(card)
        assert set(card["env_settings"]) == {"scenario", "agent_conf", "agent_obsk", "underlying", "time_limit",
                                             "terminates"}
        assert card["env_settings"]["terminates"] is False and card["episode_length"] == 40
        assert card["terminated_episodes"] == 0 and card["episode_lengths"]["max"] == 40
    for uid in ("Poor", "Medium", "Good"):
        card = cards[uid]
        assert card["episodes"] == 2 and card["transitions"] == 80 and card["noise_sigma"] == 0.2
        assert card["snapshot_train_step"] == card["snapshot"]["train_step"]
        assert card["snapshot"]["policy_files"] == [f"policies/{uid}_actor_0.pt", f"policies/{uid}_actor_1.pt"]
        assert card["snapshot"]["selection"].startswith("best" if uid == "Good" else "eval return closest to")
        assert (vdir / "policies" / f"{uid}_actor_0.pt").is_file() and (vdir / "policies" / f"{uid}_actor_1.pt").is_file()
    assert cards["Replay"]["transitions"] == 240 and cards["Replay"]["episodes"] == 6
    run = cards["Replay"]["training_run"]
    assert run["env_steps"] == 240 and run["episodes"] == 6 and run["episode_indices"] == list(range(6))
    assert run["random_phase_episodes_included"] == 2  # 80 random steps: the first two 40-step episodes
    # the stored actors load as the behaviour policy and act on the vault's observations
    from torchrl_coda.modules.behaviour_actors import load_behaviour_actors

    good = load_behaviour_actors(vdir / "policies", "Good")
    td = load_vault(vdir, "Good")[:5]
    assert good(td.select(("agent", "observation")))["agent", "action"].shape == (5, 2, 3)
    # Good is the best evaluated snapshot
    summary = json.loads((out / "summary.json").read_text())
    snaps = summary["snapshots"]
    assert summary["datasets"]["Good"]["snapshot_train_step"] == cards["Good"]["snapshot"]["train_step"]
    assert (out / "eval_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # the eval curve, as a PNG
    assert cards["Good"]["snapshot"]["eval_return"] == max(s["eval_return"] for s in snaps)
    assert [s["step"] for s in snaps] == [0, 80, 160, 240]
    # no temp files left behind by the atomic writes
    assert not list(out.rglob("*.tmp*"))


def test_same_seed_same_data(run_a, tmp_path):
    out_b = tmp_path / "b"
    collect(_cfg(out_b))
    _assert_same(_leaves(run_a[0]), _leaves(out_b))


def test_resume_equals_uninterrupted_run(tmp_path):
    # 50-step episodes, 120-step segments: episodes running at a segment end are cut (truncated) there
    cfg = dict(max_steps=50, frames_per_batch=40)
    out_ref = tmp_path / "ref"
    collect(_cfg(out_ref, **cfg))
    ref = _leaves(out_ref)
    td = load_vault(out_ref / "2halfcheetah.vlt", "Replay")
    lengths = torch.bincount(td["episode"].squeeze(-1)).tolist()
    assert lengths == [50, 50, 20, 50, 50, 20]
    assert torch.equal(td["next", "truncated"].squeeze(-1).nonzero().squeeze(-1),
                       torch.tensor([49, 99, 119, 169, 219, 239]))

    out = tmp_path / "resumed"
    assert collect(_cfg(out, stop_after=120, **cfg)) is None  # interrupted after the first checkpoint
    assert (out / "checkpoint.pt").is_file() and not (out / "2halfcheetah.vlt").exists()
    assert torch.load(out / "checkpoint.pt", weights_only=False)["step"] == 120
    with pytest.raises(ValueError, match="different configuration"):
        collect(_cfg(out, seed=1, **cfg))
    collect(_cfg(out, **cfg))  # resume
    _assert_same(ref, _leaves(out))


def test_cli_other_seed_differs(run_a, tmp_path):
    out_a, _ = run_a
    argv = ["--out", str(tmp_path), "--seed", "3", "--max-steps", "40", "--total-steps", "80",
            "--random-steps", "40", "--frames-per-batch", "40", "--eval-every", "40", "--eval-episodes", "1",
            "--checkpoint-every", "80", "--episodes", "1", "--width", "16", "--batch-size", "32",
            "--no-progress"]
    assert main(argv) == 0
    other = read_vault(tmp_path / "2halfcheetah.vlt", "Replay")
    ref = read_vault(out_a / "2halfcheetah.vlt", "Replay")
    assert not np.array_equal(other["observations"][:, :40], ref["observations"][:, :40])


def test_snapshot_selection_rule():
    from torchrl_coda.train.dataset_generator.collect import select_snapshots

    snaps = [{"step": s, "eval_return": r} for s, r in
             [(0, 0.0), (10, -50.0), (20, 120.0), (30, 330.0), (40, 1000.0), (50, 700.0)]]
    cfg = CollectConfig(out="unused", frames_per_batch=10, total_steps=50, eval_every=10, checkpoint_every=10,
                        poor_fraction=0.1, medium_fraction=0.3)
    pick = select_snapshots(cfg, snaps)
    # targets from the untrained (step 0) return to the best: 100 and 300
    assert (pick["Poor"]["step"], pick["Medium"]["step"], pick["Good"]["step"]) == (20, 30, 40)
    absolute = CollectConfig(out="unused", frames_per_batch=10, total_steps=50, eval_every=10,
                             checkpoint_every=10, poor_target=-40.0, medium_target=650.0)
    pick = select_snapshots(absolute, snaps)
    assert (pick["Poor"]["step"], pick["Medium"]["step"]) == (10, 50)


def test_replay_selection_every_kth_or_an_exact_count():
    from torchrl_coda.train.dataset_generator.record import replay_episodes

    def cfg(**kw):
        return CollectConfig(out="unused", frames_per_batch=10, total_steps=50, eval_every=10, checkpoint_every=10, **kw)

    # 2HalfCheetah's recipe: 800 episodes, every 8th = 100 episodes; the exact count picks the same ones
    every_8th = replay_episodes(800, cfg(replay_every=8))
    assert every_8th.tolist() == list(range(7, 800, 8))
    assert torch.equal(replay_episodes(800, cfg(replay_episodes=100)), every_8th)
    # Ant: an episode count not known in advance (early ends) still gives exactly 100, the last one included
    kept = replay_episodes(437, cfg(replay_episodes=100)).tolist()
    assert len(kept) == len(set(kept)) == 100 and kept == sorted(kept) and kept[0] >= 0 and kept[-1] == 436
    assert max(np.diff(kept)) - min(np.diff(kept)) <= 1  # evenly spaced
    with pytest.raises(ValueError, match="replay_episodes=100, but the run has only 60 complete training episodes"):
        replay_episodes(60, cfg(replay_episodes=100))
    with pytest.raises(ValueError, match="replay_every and replay_episodes must be >= 1"):
        cfg(replay_episodes=0)


@pytest.mark.skipif(not SHARED.is_dir(), reason="the shared datasets are not on this machine")
def test_the_card_fields_listed_here_are_the_shared_cards():
    for uid, fields in SHARED_CARD_FIELDS.items():
        assert set(json.loads((SHARED / f"{uid}.json").read_text())) == fields
