"""Smoke runs of the benchmark scripts with tiny settings."""

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

from helpers import timeout

REPO = Path(__file__).resolve().parents[1]


def _positive_rates(node, path=""):
    """Every value under a key naming a rate (``updates_per_s``, ``rate``, ``best``) is a positive number."""
    if isinstance(node, dict):
        for k, v in node.items():
            here = f"{path}.{k}"
            if "updates_per_s" in k or k in ("rate", "best", "median_rate"):
                values = v.values() if isinstance(v, dict) else (v if isinstance(v, list) else [v])
                for x in values:
                    for y in (x.values() if isinstance(x, dict) else (x if isinstance(x, list) else [x])):
                        assert isinstance(y, (int, float)) and y > 0, (here, y)
            _positive_rates(v, here)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            _positive_rates(v, f"{path}[{i}]")


def test_learner_benchmark_quick(tmp_path):
    out = tmp_path / "learner.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "learner.py"), "--quick", "--threads", "1", "--out", str(out)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout(120),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    for key in ("date", "machine", "notes", "settings", "table", "configs", "side_by_side", "coda", "targets"):
        assert key in r, key
    assert r["quick"] is True
    assert r["machine"]["cpu_count"] == os.cpu_count() and r["machine"]["torch"] == torch.__version__
    assert len(r["notes"]["load"]["getloadavg_before"]) == len(r["notes"]["load"]["getloadavg_after"]) == 3
    assert sorted((c["batch"], c["threads"]) for c in r["configs"]) == [(32, 1), (256, 1)]
    for c in r["configs"]:
        assert len(c["matmul"]["repeats"]) == r["settings"]["repeats"]  # one before every timed repeat
        arm = c["new"]
        assert len(arm["seconds_per_update"]) == r["settings"]["repeats"]
        assert arm["flops_per_update"] > 0 and arm["floor_s"] > 0 and arm["ratio"] > 0
    side = r["side_by_side"]
    assert side["processes"] == 2 and [p["threads"] for p in side["per_process"]] == [1, 1]
    coda = r["coda"]
    assert coda["transform"]["ratio"] == 0.5 and coda["transform"]["refresh_every"] == 2000
    assert coda["diffusion"]["horizon"] == 21 and coda["diffusion"]["heun_steps"] == 40
    assert all(t > 0 for t in coda["generation_round_s"]) and coda["ratio_coda_over_none"] > 0
    assert len(r["table"]) == 2 + 2  # two window sizes, two side-by-side processes
    _positive_rates(r)


def test_sampler_benchmark_quick(tmp_path):
    out = tmp_path / "sampler.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(  # --shards 2: the rows of 2 shards on 2 threads are timed too
        [sys.executable, str(REPO / "benchmarks" / "sampler.py"), "--threads", "1", "--shards", "2", "--n", "8",
         "--repeats", "2", "--autocast", "bfloat16", "--out", str(out)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout(180),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    rows = {"bare", "bare_reference", "unguided", "guided", "fit_steps", "fit_steps_reference",
            "unguided_shards", "guided_shards", "fit_shards_loop", "fit_shards_threads",
            "unguided_untraced", "unguided_shards_untraced", "unguided_bf16", "guided_bf16"}
    assert rows <= set(r["all_seconds"]) and r["shape"]["shards_on_threads"] == 2
    assert {"unguided_shards_over_floor", "unguided_over_unguided_shards"} <= set(r["ratios"])
    has_kd = "k_diffusion" in r["all_seconds"]
    assert has_kd == ("skipped" not in r["notes"]["k_diffusion"])
    assert has_kd == ("k_diffusion_over_unguided" in r["ratios"])
    assert len(r["all_matmul_flops_per_s"]) == 2  # one rate before every round
    for times in r["all_seconds"].values():
        assert len(times) == 2 and all(t["wall"] > 0 and t["cpu"] >= 0 for t in times)
    # same maths: the fast network's counted FLOPs are the reference's (+ 0.4 % for its variances,
    # - its cached weight-only products)
    assert abs(r["flops_per_forward_fast_network_counted"] / r["flops_per_forward"] - 1) < 0.01
    assert abs(r["flops_per_fit_step_fast_network_counted"] / r["flops_per_fit_step"] - 1) < 0.01
    assert r["notes"]["max_abs_diff_network_vs_reference"] < 1e-4
    assert r["shape"]["network_calls"] == 79 and r["shape"]["channels"] == 49
    assert r["notes"]["autocast"] == "bfloat16" and "unguided_over_unguided_bf16" in r["ratios"]
    close = r["notes"]["bf16_vs_fp32_samples"]  # bfloat16 forwards, the same noise: close samples
    assert 0 < close["max_abs_diff_normalised"] < 0.5 and close["max_abs_diff_channel_mean"] < 0.1


def test_fit_step_benchmark_quick(tmp_path):
    """benchmarks/fit_step.py times the generator's fit step with both training convolutions against
    the FLOP floor, after checking that their gradients agree."""
    out = tmp_path / "fit_step.json"
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "fit_step.py"), "--batch", "4", "--steps", "1", "--repeats", "2",
         "--out", str(out)],
        cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=timeout(180),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert set(r["rows"]) == {"im2col", "conv2d"} and r["network"] == {"width": 96, "channels": 25, "horizon": 21,
                                                                       "batch": 4}
    assert r["gradient_relative_difference"] < 1e-4
    assert r["step_gflop"] > 0 and len(r["matmul_rates_gflops"]) == 2
    for row in r["rows"].values():
        assert len(row["repeats"]) == 2 and row["floor_ratio_wall"] > 0 and row["seconds_per_step"] > 0
    assert len(r["conv2d_over_im2col_cpu"]["per_round"]) == 2


def test_collect_steps_benchmark_quick(tmp_path):
    out = tmp_path / "collect_steps.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "collect_steps.py"), "--quick", "--scenarios", "2halfcheetah",
         "--out", str(out)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout(300),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    e = r["results"]["2halfcheetah"]
    assert e["target_steps_per_s"] == 250.0 and e["env_only_steps_per_s"] > 0
    assert len(e["current"]["steps_per_s"]) == 1 and e["current"]["median_steps_per_s"] > 0
    assert e["current"]["collect_ms_per_step"] > 0 and e["current"]["update_ms"] > 0
    if r["baseline_commit"] is not None:  # a git checkout: today's learner beside the old one
        # the same TD3 update, less the second critic in the actor loss (TD3's actor loss reads Q_1 only)
        assert 0.8 * e["baseline"]["update_flops"] < e["current"]["update_flops"] < e["baseline"]["update_flops"]
        assert e["speedup_current_over_baseline"] > 0


def test_realism_ablation_table_counts_each_rows_fit_flops(tmp_path):
    """The ablation's table gives every row its fit FLOPs (a reused model's are its parent's) and the
    compute plot draws the width lineage with the other rows beside it."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        import realism_ablation as ra
    finally:
        sys.path.pop(0)

    def row(name, error):
        config, fit = ra.variant_config(name)
        return {"config": config.to_dict(), "fit_steps": fit["fit_steps"], "fit_seconds": 1.0,
                "headline_mean": {"state_error": error}}

    results = {"variants": {n: row(n, e) for n, e in (("obs_derived_w64_standard", 0.24), ("std_w96", 0.18),
                                                      ("std_w64_attn", 0.21), ("std_w64_8k_smax5", 0.23),
                                                      ("std_w64_8k", 0.21))}}
    table = ra.table_markdown(results)
    attn = results["variants"]["std_w64_attn"]["fit_flops"]
    assert attn > results["variants"]["obs_derived_w64_standard"]["fit_flops"]  # the attention block's share
    assert f"| 4000 x 256 | 64 | {attn / 1e12:.0f} | 1 | 0.210 |" in table
    assert results["variants"]["std_w64_8k_smax5"]["fit_flops"] == results["variants"]["std_w64_8k"]["fit_flops"]
    scaling = ra.width_scaling(results)
    assert scaling["rows"] == ["obs_derived_w64_standard", "std_w96"] and scaling["exponent"] < 0
    ra.plot_compute_curve(scaling, tmp_path / "compute.png", results)
    assert (tmp_path / "compute.png").stat().st_size > 10_000


def test_fit_histories_compares_fits_at_their_shared_steps(tmp_path):
    """Two monitors, one stopped early: each keeps all its readings, the comparison is at the steps both
    have, and a file that is not a monitor is refused by name."""
    a = [{"step": s, "state_error": e, "val_loss": 0.5} for s, e in ((500, 1.8), (1000, 1.66), (1500, 1.6))]
    b = [{"step": s, "state_error": e, "val_loss": 0.4} for s, e in ((1000, 0.87), (500, 1.14))]
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "b.json").write_text(json.dumps(b))
    out = tmp_path / "cmp.json"
    subprocess.run([sys.executable, str(REPO / "benchmarks" / "fit_histories.py"), "--history",
                    f"w64={tmp_path / 'a.json'}", "--history", f"w128={tmp_path / 'b.json'}", "--out", str(out)],
                   check=True, timeout=timeout(120))
    res = json.loads(out.read_text())
    assert res["runs"]["w64"]["steps"] == [500, 1000, 1500] and res["runs"]["w128"]["steps"] == [500, 1000]
    assert res["shared_steps"] == [500, 1000]
    assert res["at_shared_steps"]["state_error"] == {"w64": [1.8, 1.66], "w128": [1.14, 0.87]}
    assert "reward_error_rel" not in res["at_shared_steps"]  # neither monitor has it
    assert out.with_suffix(".png").stat().st_size > 5_000
    (tmp_path / "bad.json").write_text(json.dumps({"step": 1}))
    bad = subprocess.run([sys.executable, str(REPO / "benchmarks" / "fit_histories.py"), "--history",
                          f"x={tmp_path / 'bad.json'}", "--out", str(out)], capture_output=True, text=True,
                         timeout=timeout(120))
    assert bad.returncode != 0 and "bad.json: not a fit monitor history" in bad.stderr


def test_physics_sensitivity_measures_noise_in_the_reports_units(tmp_path):
    """Real windows re-simulate to 0; noise on s_{t+1} alone comes back as itself (the unit check); more
    noise is more error; one entry at a time gives one figure per kinematic entry; JSON and PNG are written."""
    import pytest

    pytest.importorskip("gymnasium_robotics")
    pytest.importorskip("tensorstore")
    from helpers import tiny_mamujoco_vault

    vault = tiny_mamujoco_vault(tmp_path)
    out = tmp_path / "sens.json"
    cmd = [sys.executable, str(REPO / "benchmarks" / "physics_sensitivity.py"), "--vault", vault, "--dataset", "Tiny",
           "--held-out-episodes", "1", "--horizon", "5", "--transitions", "20", "--eps", "0.01", "0.1",
           "--kinds", "all", "next", "start_qpos", "--single-dims", "0.05", "--out", str(out)]
    proc = subprocess.run(cmd, cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True,
                          timeout=timeout(180))
    assert proc.returncode == 0, proc.stderr[-2000:]
    d = json.loads(out.read_text())
    assert d["floor"] < 1e-4 and d["transitions"] == 20 and d["kinematic_dim"] == 17 and d["position_dim"] == 8
    small, large = d["results"]["next"]  # the error of s_{t+1} + eps std is eps std (one noise draw, scaled)
    assert abs(small["gain"] - 1) < 0.2 and abs(large["gain"] - small["gain"]) < 1e-6
    err = [r["state_error"] for r in d["results"]["all"]]
    assert 0 < err[0] < err[1]
    assert len(d["single_dims"]["state_error"]) == 17 and min(d["single_dims"]["state_error"]) > 0
    assert out.with_suffix(".png").stat().st_size > 10_000


def test_state_tails_gives_each_kinematic_entrys_step_over_its_std(tmp_path):
    """On a 2HalfCheetah vault (no contact part) the rest is None and step_to_std has one ratio per
    kinematic entry, equal to the one computed from the episodes' own consecutive rows."""
    import pytest

    pytest.importorskip("gymnasium_robotics")
    pytest.importorskip("tensorstore")
    from helpers import tiny_mamujoco_vault
    from torchrl_coda.realism import vault_transitions

    vault = tiny_mamujoco_vault(tmp_path)
    out = tmp_path / "tails.json"
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "state_tails.py"), "--vault", vault, "--dataset",
                           "Tiny", "--kinematic", "17", "--out", str(out)], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout(120))
    assert proc.returncode == 0, proc.stderr[-2000:]
    d = json.loads(out.read_text())
    assert d["rest"] is None and len(d["step_to_std"]) == 17
    data = vault_transitions(vault, "Tiny")
    s, ep = data["state"].double(), data["episode"]
    step = (s[1:] - s[:-1])[ep[1:] == ep[:-1]]
    expected = (step.std(0) / s.std(0))[:17]
    assert torch.allclose(torch.tensor(d["step_to_std"], dtype=torch.float64), expected, atol=1e-4)
