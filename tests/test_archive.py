"""A grid's finished runs survive the machine: archived, restored on a fresh run root, skipped by the sweep.

A real tiny run (MADDPG+BC and + diffusion on the tiny 2HalfCheetah vault) is saved into an archive,
its run root deleted, and the archive restored: the sweep's ``run_status`` reads the run as finished
again, the summary reads the same run with the same end time, and a different finished run at the same
path is refused on both sides.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("tensorstore")

from helpers import timeout, tiny_mamujoco_vault, tiny_train_config  # noqa: E402
from torchrl_coda.train.mamujoco import run_dir, train_mamujoco  # noqa: E402
from torchrl_coda.train.mamujoco.archive import DEFAULT_ARCHIVE, INDEX, diffusion_fits, restore_runs, save_runs  # noqa: E402
from torchrl_coda.train.mamujoco.summary import collect_runs  # noqa: E402
from torchrl_coda.train.mamujoco.sweep import run_status  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("archive")
    vault = tiny_mamujoco_vault(tmp)
    none = tiny_train_config(vault, tmp, method="none")
    diffusion = tiny_train_config(vault, tmp, method="diffusion")
    train_mamujoco(none, progress=False)
    train_mamujoco(diffusion, progress=False)
    return tmp, none, diffusion


def test_saved_runs_are_restored_and_skipped_as_finished(finished, tmp_path):
    tmp, none, diffusion = finished
    root, archive = Path(none.out_dir), tmp_path / "archive"
    before = {r["path"]: r for r in collect_runs(root)}
    ends = {r["path"]: r["finished_at"] for r in before.values()}
    saved = save_runs(root, archive)
    assert saved["saved"] == ["2halfcheetah/Tiny/maddpg_bc-diffusion/seed0/summary.json",
                              "2halfcheetah/Tiny/maddpg_bc-none/seed0/summary.json"]
    assert save_runs(root, archive) == {"saved": [], "unchanged": saved["saved"]}  # archived once
    # compact: no indentation, and the same content as the run's own summary
    text = (archive / saved["saved"][1]).read_text()
    assert "\n" not in text and json.loads(text) == json.loads((run_dir(none) / "summary.json").read_text())
    assert diffusion_fits(archive) == {"2halfcheetah/Tiny": 1}  # one fit behind the one run with synthetic data

    away = tmp_path / "away"  # a new machine: the run root holds nothing
    shutil.move(root, away)
    for cfg in (none, diffusion):
        assert run_status(cfg) == "new"
    out = restore_runs(archive, root)
    assert out == {"restored": saved["saved"], "present": []}
    for cfg in (none, diffusion):
        assert run_status(cfg) == "finished"
    after = collect_runs(root)
    assert len(after) == 2
    for r in after:  # the end time the summary reads comes back from the index, not from the copy
        assert r["finished_at"] == pytest.approx(ends[r["path"]])
        assert r["final_returns"] == before[r["path"]]["final_returns"]
    # the run's out_dir is part of its configuration: restored anywhere else, the sweep would refuse it
    with pytest.raises(ValueError, match="was run with --out-dir"):
        restore_runs(archive, tmp_path / "elsewhere")
    assert restore_runs(archive, root) == {"restored": [], "present": saved["saved"]}
    shutil.rmtree(root)
    shutil.move(away, root)  # the fixture's runs, checkpoints included, for the other tests


def test_a_different_run_at_an_archived_path_is_refused(finished, tmp_path):
    tmp, none, _ = finished
    root, archive = Path(none.out_dir), tmp_path / "archive"
    save_runs(root, archive)
    path = run_dir(none) / "summary.json"
    original = path.read_text()
    try:
        s = json.loads(original)
        s["final_return"] += 1.0
        path.write_text(json.dumps(s))
        with pytest.raises(ValueError, match="differs from its archived copy"):
            save_runs(root, archive)
        with pytest.raises(ValueError, match="holds another finished run than its archived copy"):
            restore_runs(archive, root)
        # an unfinished summary is neither archived nor in the way of a restore
        s["finished"] = False
        path.write_text(json.dumps(s))
        assert save_runs(root, tmp_path / "other")["saved"] == ["2halfcheetah/Tiny/maddpg_bc-diffusion/seed0/summary.json"]
        assert "2halfcheetah/Tiny/maddpg_bc-none/seed0/summary.json" in restore_runs(archive, root)["restored"]
        assert json.loads(path.read_text()) == json.loads(original)
    finally:
        path.write_text(original)
    with pytest.raises(ValueError, match="not an archive folder"):
        restore_runs(tmp_path / "nothing", root)


def test_refits_that_differ_are_counted(finished, tmp_path):
    tmp, _, diffusion = finished
    archive = tmp_path / "archive"
    save_runs(diffusion.out_dir, archive)
    other = archive / "2halfcheetah/Tiny/maddpg_bc-diffusion/seed1/summary.json"
    s = json.loads((archive / "2halfcheetah/Tiny/maddpg_bc-diffusion/seed0/summary.json").read_text())
    s["diffusion"]["fit_seconds"] += 100.0  # another sitting of the same fit: not a different fit
    other.parent.mkdir(parents=True)
    other.write_text(json.dumps(s))
    assert diffusion_fits(archive) == {"2halfcheetah/Tiny": 1}
    s["diffusion"]["fit_history"] = s["diffusion"]["fit_history"][:-1]  # a fit that went elsewhere
    other.write_text(json.dumps(s))
    assert diffusion_fits(archive) == {"2halfcheetah/Tiny": 2}


def test_the_example_saves_and_restores(finished, tmp_path):
    tmp, none, _ = finished
    root, archive, away = Path(none.out_dir), tmp_path / "archive", tmp_path / "away"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    script = str(ROOT / "examples" / "mamujoco_archive.py")

    def run(*args):
        return subprocess.run([sys.executable, script, *args], capture_output=True, text=True, env=env,
                              timeout=timeout(120))

    proc = run("save", "--out-dir", str(root), "--archive", str(archive))
    assert proc.returncode == 0, proc.stderr
    assert "saved 2 finished run(s), 0 already archived" in proc.stdout
    assert json.loads((archive / "last_save.json").read_text())["saved"] == 2
    assert (archive / INDEX).exists()
    shutil.move(root, away)
    try:
        proc = run("restore", "--out-dir", str(root), "--archive", str(archive))
        assert proc.returncode == 0, proc.stderr
        assert "restored 2 finished run(s), 0 already there" in proc.stdout
        assert len(collect_runs(root)) == 2
        proc = run("restore", "--out-dir", str(root), "--archive", str(tmp_path / "no"))
        assert proc.returncode == 2 and "not an archive folder" in proc.stderr and "Traceback" not in proc.stderr
    finally:
        shutil.rmtree(root, ignore_errors=True)
        shutil.move(away, root)


def test_a_rerun_elsewhere_reproduces_the_run_and_the_check_says_so(finished, tmp_path):
    """benchmarks/rerun_reproducibility.py: a CODA run with the adaptive λ (its diffusion model fitted
    anew) run again in another run root on the same machine gives the same episodes, and a changed
    episode is named."""
    tmp, none, _ = finished
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    first = tiny_train_config(none.vault, tmp_path / "first", method="coda", guidance_scale="auto-knee", updates=9)
    again = tiny_train_config(none.vault, tmp_path / "again", method="coda", guidance_scale="auto-knee", updates=9)
    runs = [train_mamujoco(cfg, progress=False) for cfg in (first, again)]
    assert all(r["diffusion"]["fitted_now"] for r in runs) and len(runs[0]["refreshes"]) == 3
    summary = subprocess.run([sys.executable, str(ROOT / "examples" / "mamujoco_summary.py"), "--out-dir", first.out_dir,
                              "--results", str(tmp_path / "results")], capture_output=True, text=True, env=env,
                             timeout=timeout(300))
    assert summary.returncode == 0, summary.stderr
    out = tmp_path / "rerun.json"
    script = str(ROOT / "benchmarks" / "rerun_reproducibility.py")

    def check(previous):
        proc = subprocess.run([sys.executable, script, "--previous", str(previous), "--out-dir", again.out_dir,
                               "--out", str(out)], capture_output=True, text=True, env=env, timeout=timeout(120))
        assert proc.returncode == 0, proc.stderr
        return json.loads(out.read_text())

    r = check(tmp_path / "results" / "summary.json")
    assert r["compared"] == 1 and r["identical"] == 1 and "model_name" in r["machine"]
    row = r["runs"][0]
    assert row["run"] == "2halfcheetah/Tiny/maddpg_bc-coda-auto-knee/seed0" and row["max_abs_episode_difference"] == 0.0
    assert runs[0]["diffusion"]["fit_history"] == runs[1]["diffusion"]["fit_history"]  # the refit is the same fit
    previous = json.loads((tmp_path / "results" / "summary.json").read_text())
    for run in previous["runs"]:
        run["final_returns"][1] += 2.5
    (tmp_path / "changed.json").write_text(json.dumps(previous))
    r = check(tmp_path / "changed.json")
    assert r["identical"] == 0 and r["runs"][0]["max_abs_episode_difference"] == pytest.approx(2.5)
    assert r["runs"][0]["mean_difference"] == pytest.approx(-2.5 / 2)


def test_the_default_archive_is_not_git_ignored():
    """The archive is committed: a path under it must not match .gitignore (``runs/`` matches any folder
    of that name)."""
    probe = f"{DEFAULT_ARCHIVE}/2halfcheetah/Replay/maddpg_bc-none/seed0/summary.json"
    proc = subprocess.run(["git", "check-ignore", "-q", probe], cwd=ROOT, capture_output=True)
    if proc.returncode == 128:
        pytest.skip("not a git checkout")
    assert proc.returncode == 1, f"{probe} is git-ignored"
