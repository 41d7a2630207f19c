"""The comparison's summary: λ arms apart, paired differences with t intervals, pool realism, the page."""

import json
import math

import pytest

from torchrl_coda.train.mamujoco.paired import paired_difference, t_cdf, t_quantile
from torchrl_coda.train.mamujoco.summary import arm_label, collect_runs, summarise
from torchrl_coda.train.mamujoco.summary_tables import paired_table, realism_table


@pytest.mark.parametrize("p,df,ref", [(0.975, 1, 12.7062), (0.975, 2, 4.3027), (0.975, 4, 2.7764),
                                      (0.975, 30, 2.0423), (0.995, 10, 3.1693), (0.9, 5, 1.4759)])
def test_t_quantile_reference_values(p, df, ref):
    assert t_quantile(p, df) == pytest.approx(ref, abs=2e-4)
    assert t_quantile(1 - p, df) == pytest.approx(-ref, abs=2e-4)
    assert t_cdf(ref, df) == pytest.approx(p, abs=1e-5)


def test_paired_difference_over_matched_seeds_only():
    d = paired_difference({0: 10.0, 1: 20.0, 2: 30.0}, {0: 8.0, 1: 15.0, 2: 31.0, 3: 99.0})
    assert d["seeds"] == [0, 1, 2] and d["differences"] == [2.0, 5.0, -1.0]
    # mean 2, std 3, s.e. sqrt(3), t_{0.975, 2} = 4.3027
    assert d["mean"] == pytest.approx(2.0) and d["se"] == pytest.approx(math.sqrt(3.0))
    assert d["ci_low"] == pytest.approx(2.0 - 4.3027 * math.sqrt(3.0), abs=1e-3)
    assert d["ci_high"] == pytest.approx(2.0 + 4.3027 * math.sqrt(3.0), abs=1e-3)
    one = paired_difference({0: 1.0}, {0: 3.0})
    assert one["mean"] == -2.0 and math.isnan(one["ci_low"])
    assert paired_difference({0: 1.0}, {1: 1.0})["n"] == 0
    with pytest.raises(ValueError, match="level"):
        paired_difference({}, {}, level=1.5)


def _run(root, arm, seed, final, scale="0.6", refreshes=()):
    learner, method = arm.split("-")[:2]
    folder = root / "Replay" / arm / f"seed{seed}"
    folder.mkdir(parents=True)
    s = {"finished": True, "dataset": "Replay", "learner": learner, "method": method, "seed": seed, "arm": arm,
         "code": {"commit": "abc123", "dirty": False}, "final_return": final, "final_returns": [final],
         "history": [{"step": 10, "q_data": 1.0}], "evals": [{"step": 10, "mean": final, "returns": [final]}],
         "refreshes": list(refreshes), "config": {"vault": str(root / "no.vlt"), "updates": 10, "guidance_scale": scale},
         "seconds": {"setup": 1.0, "train": 100.0, "eval": 10.0, "generation": 25.0, "pool_realism": 2.0,
                     "updates_per_s": 0.1, "generation_fraction_of_train": 0.25}}
    (folder / "summary.json").write_text(json.dumps(s))


def _refresh(scale, state, logp, stale=True):
    r = {"step": 0, "pool_logp": logp, "guidance_scale": scale,
         "pool_realism": {"state_error": state, "reward_error_rel": state / 2, "observation_mismatch": 0.0}}
    if stale:
        r["stale_pool_logp"] = logp - 1.0
    return r


@pytest.fixture
def runs(tmp_path):
    for seed in range(3):
        _run(tmp_path, "maddpg_bc-none", seed, 100.0 + seed)
        _run(tmp_path, "maddpg_bc-coda-auto", seed, 110.0 + 2 * seed, "auto",
             [_refresh(1.0, 0.2, -1.0), _refresh(3.0, 0.3, -0.5)])
        _run(tmp_path, "maddpg_bc-coda-0.6", seed, 90.0, "0.6",  # the first pool has no previous one
             [_refresh(0.6, 0.2, -9.0, stale=False), _refresh(0.6, 0.2, -2.0)])
        _run(tmp_path, "maddpg_bc-diffusion", seed, 95.0, "0.6", [_refresh(None, 0.2, -3.0)])  # unguided: λ None
    return tmp_path


def test_lambda_arms_are_summarised_apart_with_paired_differences(runs):
    summary = summarise(collect_runs(runs), q_reference=False)
    methods = summary["2halfcheetah/Replay"]["methods"]
    assert set(methods) == {"maddpg_bc-none", "maddpg_bc-diffusion", "maddpg_bc-coda-auto", "maddpg_bc-coda-0.6"}
    assert methods["maddpg_bc-diffusion"]["diagnostics"]["chosen_guidance_scales"] == []
    assert methods["maddpg_bc-coda-auto"]["mean"] == pytest.approx(112.0)
    assert methods["maddpg_bc-coda-0.6"]["mean"] == pytest.approx(90.0)
    assert methods["maddpg_bc-coda-auto"]["label"] == arm_label("maddpg_bc-coda-auto") == "+ CODA (λ auto)"
    d = methods["maddpg_bc-coda-auto"]["diagnostics"]
    assert d["pool_realism"]["state_error"] == pytest.approx(0.25) and d["chosen_guidance_scales"] == [1.0, 3.0] * 3
    paired = {(p["a"], p["b"]): p for p in summary["2halfcheetah/Replay"]["paired"]}
    assert set(paired) == {("maddpg_bc-coda-auto", "maddpg_bc-none"), ("maddpg_bc-coda-auto", "maddpg_bc-coda-0.6"),
                           ("maddpg_bc-diffusion", "maddpg_bc-none"), ("maddpg_bc-coda-auto", "maddpg_bc-diffusion"),
                           ("maddpg_bc-coda-0.6", "maddpg_bc-none"), ("maddpg_bc-coda-0.6", "maddpg_bc-diffusion")}
    assert paired[("maddpg_bc-coda-0.6", "maddpg_bc-none")]["differences"] == [-10.0, -11.0, -12.0]
    auto_none = paired[("maddpg_bc-coda-auto", "maddpg_bc-none")]
    assert auto_none["differences"] == [10.0, 11.0, 12.0] and auto_none["n"] == 3
    assert auto_none["ci_low"] == pytest.approx(11.0 - 4.3027 * 1 / math.sqrt(3), abs=1e-3)
    t = summary["2halfcheetah/Replay"]["time"]
    assert t["runs"] == 12 and t["run_hours"] == pytest.approx(12 * 113.0 / 3600)
    assert "+ CODA (λ auto) − MADDPG+BC | 3 | 11.0 ± 0.6 |" in paired_table(summary)
    table = realism_table(summary)
    # fresh and stale over the same refreshes: the first pool (-9, no stale) is left out of both
    d06 = methods["maddpg_bc-coda-0.6"]["diagnostics"]
    assert d06["pool_logp"] == pytest.approx(-5.5) and d06["fresh_pool_logp"] == pytest.approx(-2.0)
    assert d06["stale_minus_fresh_logp"] == pytest.approx(-1.0) and d06["stale_above_fresh_fraction"] == 0.0
    assert ("| 2halfcheetah/Replay | + CODA (λ = 0.6) | 90.0 ± 0.0 | 0.6 | 0.200 | 0.100 | 0.000 | -2.000 / -3.000 | "
            "-1.0000 (0%) | 25% |") in table
    assert "1–3 (median 3)" in table  # the adaptive arm's λ over its refreshes


def test_paper_table_directions_and_lambda_response(runs, tmp_path):
    from torchrl_coda.train.mamujoco.paper import direction
    from torchrl_coda.train.mamujoco.summary_plots import error_axis_limits, lambda_response, plot_lambda_response
    from torchrl_coda.train.mamujoco.summary_tables import paper_table

    (runs / "no.vlt").mkdir()
    (runs / "no.vlt" / "Replay.json").write_text(json.dumps({"return_mean": 100.0}))
    summary = summarise(collect_runs(runs), q_reference=False)
    table = paper_table(summary)
    row = next(line for line in table.splitlines() if line.startswith("| 2halfcheetah | Replay |"))
    assert "6855.0 ± 79.7" in row and "6438.9 ± 135.3" in row and "6925.0 ± 72.9" in row  # the paper's Table 1
    # CODA λ 0.6 − unconditional: -5 on every seed, the paper's +7.6 %: opposite
    assert "-5.0 % (-5.0 % … -5.0 %, n=3) / +7.6 % → opposite" in row
    # + unconditional − MADDPG+BC: -5, -6, -7 (t interval -8.5 … -3.5), the paper's -6.1 %: its direction
    assert "-6.0 % (-8.5 % … -3.5 %, n=3) / -6.1 % → the paper's" in row
    assert direction(-1.0, 2.0, 0.05) == "within noise (the paper's side)" and direction(float("nan"), 1.0, 0.1) == "–"
    pts = lambda_response(summary["2halfcheetah/Replay"])
    assert [(p["lambda"], p["mean"], p["pool_logp"]) for p in pts] == [(0.0, 95.0, -3.0), (0.6, 90.0, -2.0)]
    assert plot_lambda_response(summary, tmp_path / "lambda.png") == ["2halfcheetah/Replay"]
    assert (tmp_path / "lambda.png").stat().st_size > 10_000
    # the pools' state-error axis starts at 0: 0.1847 → 0.1850 std reads as flat, not as the full axis
    assert error_axis_limits([0.1847, 0.1850]) == (0.0, pytest.approx(0.21275))


def test_why_the_adaptive_lambda_chose_what_it_chose():
    from torchrl_coda.train.mamujoco.summary import binding_reason, lambda_binding

    grid, ll = [0.0, 0.3, 1.0, 3.0], [-3.0, -2.0, -1.0, -1.5]
    # the likelihood peaks at 1, which the realism rule refused: it bound, and 0.3 was chosen
    assert binding_reason({"guidance_scale": 0.3, "grid": grid, "log_likelihood": ll,
                           "admissible": [True, True, False, False]}) == "realism"
    assert binding_reason({"guidance_scale": 1.0, "grid": grid, "log_likelihood": ll,
                           "admissible": [True] * 4, "stopped_at_collapse": True}) == "likelihood"
    rising = [-3.0, -2.0, -1.0, -0.5]
    assert binding_reason({"guidance_scale": 3.0, "grid": grid, "log_likelihood": rising,
                           "admissible": [True] * 4}) == "grid_edge"
    assert binding_reason({"guidance_scale": None, "grid": grid, "log_likelihood": ll}) is None  # unguided
    # the knee rule stopped short of the admissible maximum (3) at 1
    assert binding_reason({"guidance_scale": 1.0, "grid": grid, "log_likelihood": rising, "rule": "knee",
                           "admissible": [True] * 4}) == "knee"
    assert binding_reason({"guidance_scale": 1.0, "grid": grid, "log_likelihood": ll, "rule": "knee",
                           "admissible": [True] * 4}) == "likelihood"  # 1 is the maximum itself
    shares = lambda_binding([{"guidance_scale": 0.3, "grid": grid, "log_likelihood": ll,
                              "admissible": [True, True, False, False]},
                             {"guidance_scale": 3.0, "grid": grid, "log_likelihood": rising, "admissible": [True] * 4}])
    assert shares == {"realism": 0.5, "grid_edge": 0.5, "knee": 0.0, "likelihood": 0.0, "rounds": 2}


def test_summary_command_writes_the_page(runs, tmp_path):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "mamujoco_summary", Path(__file__).resolve().parents[1] / "examples" / "mamujoco_summary.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out, page = tmp_path / "res", tmp_path / "docs" / "comparison.md"
    mod.main(["--out-dir", str(runs), "--results", str(out), "--page", str(page),
              "--runs", "maddpg_bc-none", "maddpg_bc-coda-auto"])
    text = page.read_text()
    assert "do not edit by hand" in text and "--page" in text
    assert "+ CODA (λ auto) − MADDPG+BC" in text and "| + CODA (λ = 0.6) |" not in text  # no such column
    assert "| primary: + CODA (λ = 0.6) − + unconditional diffusion | 2halfcheetah/Replay | not run |" in text
    assert "![bars](../res/bars.png)" in text and (out / "bars.png").exists() and (out / "paired.md").exists()
    saved = json.loads((out / "summary.json").read_text())
    assert {r["arm"] for r in saved["runs"]} == {"maddpg_bc-none", "maddpg_bc-coda-auto"}
    with pytest.raises(SystemExit):
        mod.main(["--out-dir", str(runs), "--results", str(out), "--datasets", "Poor"])


def _group(dataset, mean_return, arms, paired=()):
    return {"dataset": dataset, "dataset_mean_return": mean_return, "paired": list(paired),
            "methods": {a: {"mean": m, "se": se, "final_returns": finals, "seeds": list(range(len(finals))),
                            "label": arm_label(a),
                            "diagnostics": {"failed_episode_fraction": 0.1}} for a, (m, se, finals) in arms.items()}}


def test_targets_are_measured_and_judged(runs):
    from torchrl_coda.train.mamujoco.targets import headline, targets, targets_table

    (runs / "no.vlt").mkdir()
    (runs / "no.vlt" / "Replay.json").write_text(json.dumps({"return_mean": 100.0}))
    summary = summarise(collect_runs(runs), q_reference=False)
    rows = {(r["target"].split(":")[0], r["group"]): r for r in targets(summary)}
    primary = rows[("primary", "2halfcheetah/Replay")]
    # CODA 0.6 − unconditional: -5 on every seed, an interval that excludes 0 on the side opposite the paper's
    assert primary["verdict"] == "met" and primary["detail"] == "direction: opposite"
    # + unconditional − MADDPG+BC: -6 % (CI -8.5 … -3.5 %) straddles the -5 % margin: too wide to say
    ni = rows[("non-inferiority", "2halfcheetah/Replay")]
    assert ni["verdict"] == "not shown" and "-8.5 %" in ni["measured"]
    assert rows[("adaptive (λ auto)", "2halfcheetah/Replay")]["verdict"] == "met"  # 112 against 90
    assert "| **met** |" in targets_table(targets(summary))
    assert headline(summary).startswith("+ CODA (λ = 0.6) − + unconditional diffusion on 2halfcheetah/Replay: -5.0 %")

    # Medium with fixed λ arms, and 4Ant's go/no-go (hand-built groups: what summarise gives)
    medium = _group("Medium", 1000.0, {"maddpg_bc-coda-auto": (1200.0, 5.0, [1195.0, 1205.0]),
                                       "maddpg_bc-coda-0.3": (1210.0, 5.0, [1205.0, 1215.0]),
                                       "maddpg_bc-coda-1": (1230.0, 5.0, [1225.0, 1235.0]),
                                       "maddpg_bc-coda-auto-knee": (1225.0, 5.0, [1220.0, 1230.0])})
    ant = _group("Replay", 806.0, {"maddpg_bc-none": (990.0, 10.0, [980.0, 990.0, 1000.0])})
    rows = targets({"2halfcheetah/Medium": medium, "4ant/Replay": ant})
    near = next(r for r in rows if "best fixed" in r["target"])
    assert near["verdict"] == "not met" and "-3.0 % against λ = 1" in near["measured"]  # 1200 vs 1230 of 1000
    knee = next(r for r in rows if "best fixed" in r["target"] and "knee" in r["target"])  # each rule's arm judged
    assert knee["verdict"] == "met" and "-0.5 % against λ = 1" in knee["measured"]
    go = next(r for r in rows if r["target"].startswith("4Ant"))
    assert go["verdict"] == "met" and "990.0 (95 % CI 947.0 … 1033.0)" in go["measured"]  # 990 ± 4.303 × 10
    assert "terminated" not in go["measured"]  # runs that did not record it: nothing claimed
    ant["methods"]["maddpg_bc-none"]["diagnostics"].update(terminated_episode_fraction=0.04, mean_episode_length=981.5)
    go = next(r for r in targets({"4ant/Replay": ant}) if r["target"].startswith("4Ant"))
    assert "10 % of episodes failed, 4 % terminated (mean length 982 steps)" in go["measured"]
    assert rows[0]["verdict"] == "not shown" and rows[0]["measured"] == "not run"  # no Replay primary pair
    ant["methods"]["maddpg_bc-none"].update(mean=900.0)
    assert next(r for r in targets({"4ant/Replay": ant}) if r["target"].startswith("4Ant"))["verdict"] == "not met"


def test_adaptive_target_compares_matched_seeds_not_arm_means():
    from torchrl_coda.train.mamujoco.targets import targets

    # the adaptive arm's mean over 4 seeds (1150) is above λ = 0.6's over 2 (1100), but on the two
    # seeds both ran it is 50 lower on each: the target is not met
    replay = _group("Replay", 1000.0, {"maddpg_bc-coda-auto": (1150.0, 50.0, [1050.0, 1050.0, 1250.0, 1250.0]),
                                       "maddpg_bc-coda-0.6": (1100.0, 0.0, [1100.0, 1100.0])})
    row = next(r for r in targets({"2halfcheetah/Replay": replay}) if r["target"].startswith("adaptive"))
    assert row["verdict"] == "not met" and row["measured"].startswith("-5.0 %") and "n = 2 seeds" in row["measured"]
    assert "arm means 1150.0 (4 seeds) and 1100.0 (2)" in row["detail"]
    # one seed in common: too few to judge, as for every target
    replay["methods"]["maddpg_bc-coda-0.6"]["seeds"] = [0, 8]
    row = next(r for r in targets({"2halfcheetah/Replay": replay}) if r["target"].startswith("adaptive"))
    assert row["verdict"] == "not shown" and row["detail"] == "fewer than 2 matched seeds"


def test_summary_command_rewrites_the_marked_sections(runs, tmp_path):
    import importlib.util
    from pathlib import Path

    from torchrl_coda.train.mamujoco.summary_tables import marker

    spec = importlib.util.spec_from_file_location(
        "mamujoco_summary", Path(__file__).resolve().parents[1] / "examples" / "mamujoco_summary.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    (begin, end), (hb, he) = marker("mamujoco-summary"), marker("mamujoco-headline")
    results, readme = tmp_path / "results.md", tmp_path / "README.md"
    results.write_text(f"# Results\n\nkept above\n\n{begin}\nold table\n{end}\n\nkept below\n")
    readme.write_text(f"- **Results**: {hb}\nold headline\n{he}\n")
    out = tmp_path / "res"
    mod.main(["--out-dir", str(runs), "--results", str(out), "--results-section", str(results), "--headline", str(readme)])
    text = results.read_text()
    assert "kept above" in text and "kept below" in text and "old table" not in text
    assert "| target | vault | measured | verdict | note |" in text and "6925.0 ± 72.9" in text
    assert "| 2halfcheetah/Replay | + CODA (λ auto) − MADDPG+BC | 3 | 11.0 ± 0.6 |" in text  # the paired CIs
    assert "old headline" not in readme.read_text() and "on 2halfcheetah/Replay" in readme.read_text()
    assert (out / "targets.md").exists() and json.loads((out / "summary.json").read_text())["targets"]
    readme.write_text("no markers\n")
    with pytest.raises(SystemExit):  # refused before any work, naming the markers
        mod.main(["--out-dir", str(runs), "--results", str(out), "--headline", str(readme)])


def test_results_section_says_when_no_pair_has_run():
    from torchrl_coda.train.mamujoco.summary_tables import results_section

    ant = _group("Replay", 806.0, {"maddpg_bc-none": (990.0, 10.0, [980.0, 990.0, 1000.0])})
    ant["scenario"] = "4ant"
    text = results_section({"4ant/Replay": ant}, "cmd")
    assert "None yet: no vault has two arms of a pair." in text and "| dataset | difference |" not in text
    assert "4Ant go/no-go" in text


def test_marked_part_keeps_its_list_item_indentation():
    from torchrl_coda.train.mamujoco.summary_tables import marker, replace_marked

    b, e = marker("x")
    page = f"- item:\n  {b}\n  old\n  {e}\n- next\n"
    assert replace_marked(page, "x", "line 1\n\nline 2\n") == f"- item:\n  {b}\n  line 1\n\n  line 2\n  {e}\n- next\n"
    with pytest.raises(ValueError, match="x: end"):
        replace_marked(f"{e}\n{b}\n", "x", "")  # in the wrong order


def test_lambda_rules_replayed_on_the_recorded_probes():
    """Other λ rules judged on the adaptive rounds' own probes: the rule in force reproduces the
    rounds' choices; a tighter realism tolerance and the knee rule pick smaller λ where the likelihood
    saturates; a probe that stopped at a collapse (shorter lists) is read as far as it went."""
    from torchrl_coda.train.mamujoco.lambda_rules import IN_FORCE, KNEE, replay_rule, rule_replay

    grid = [0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0]
    saturating = {"guidance_scale": 3.0, "grid": grid, "log_likelihood": [-7.5, -6.9, -5.6, -2.1, -0.01, -0.03, -0.25],
                  "realism": [0.186, 0.184, 0.183, 0.192, 0.232, 0.231, 0.267]}
    assert replay_rule(saturating, "max", 0.25, 0.25) == 3.0  # 0.232 <= 1.25 x 0.186 + 1e-3 and <= 0.25
    assert replay_rule(saturating, "max", 0.10, 0.25) == 1.0  # 0.232 > 1.1 x 0.186: 3 refused
    assert replay_rule(saturating, "knee", 0.25, 0.25, 0.9) == 3.0  # -2.1 is 73 % of the gain, -0.01 100 %
    assert replay_rule(saturating, "knee", 0.25, 0.25, 0.7) == 1.0
    stopped = {"guidance_scale": 1.0, "grid": grid, "log_likelihood": [-3.0, -2.0, -1.0, -2.9],
               "realism": [0.2, 0.2, 0.2, 0.2]}
    assert replay_rule(stopped, "max", 0.25, 0.25) == 0.3  # the likelihood's maximum over the probed part
    assert replay_rule({"guidance_scale": None}, "max", 0.25, 0.25) is None  # an unguided pool has no probe
    with pytest.raises(ValueError, match="unknown lambda rule"):
        replay_rule(saturating, "median", 0.25, 0.25)
    with pytest.raises(ValueError, match="fraction"):
        replay_rule(saturating, "knee", 0.25, 0.25, 0.0)
    out = rule_replay([saturating, {"guidance_scale": None}, {**saturating, "guidance_scale": 3.0}])
    assert out[IN_FORCE]["chosen"] == [3.0, 3.0] and out["_recorded"]["matches_recorded"] is True
    # a round of the knee arm records its rule, and is checked against that rule's replay
    knee_round = {**saturating, "guidance_scale": 1.0, "rule": "knee"}
    assert rule_replay([saturating, knee_round])["_recorded"]["matches_recorded"] is True
    assert rule_replay([{**knee_round, "guidance_scale": 3.0}])["_recorded"]["matches_recorded"] is False
    assert rule_replay([knee_round])[KNEE]["chosen"] == [1.0]
    assert out["max, tolerance 0.1"]["counts"] == {"1": 2} and out["max, tolerance 0.1"]["median"] == 1.0
    assert rule_replay([{"guidance_scale": 0.6}]) is None  # fixed-λ rounds are not probed


def test_lambda_rules_table_sets_the_replay_beside_the_fixed_arms(tmp_path):
    from torchrl_coda.train.mamujoco.summary_tables import lambda_rules_table

    grid = [0.0, 0.3, 1.0, 3.0]
    probe = {"grid": grid, "log_likelihood": [-7.0, -5.0, -2.0, -0.01], "realism": [0.2, 0.2, 0.21, 0.24]}
    for seed in range(2):
        _run(tmp_path, "maddpg_bc-coda-auto", seed, 50.0, "auto",
             [{**_refresh(3.0, 0.2, -1.0), **probe}, {**_refresh(3.0, 0.2, -1.0), **probe}])
        _run(tmp_path, "maddpg_bc-coda-auto-knee", seed, 75.0, "auto-knee",
             [{**_refresh(1.0, 0.2, -2.0), **probe, "rule": "knee"}])
        for scale, final in (("0.3", 80.0), ("1", 70.0 + seed)):
            _run(tmp_path, f"maddpg_bc-coda-{scale}", seed, final, scale, [_refresh(float(scale), 0.2, -2.0)])
    summary = summarise(collect_runs(tmp_path), q_reference=False)
    table = lambda_rules_table(summary)
    assert "**2halfcheetah/Replay**, + CODA (λ auto) (4 adaptive rounds over 2 seed(s); return 50.0 ± 0.0)" in table
    assert "| max, tolerance 0.25 (auto) | 3: 4 | 3 |" in table
    # the knee arm gets its own table; its rounds replay to its own choice (-2.0 >= -7 + 0.5 x 6.99)
    assert "**2halfcheetah/Replay**, + CODA (λ auto, knee) (2 adaptive rounds over 2 seed(s); return 75.0 ± 0.0)" in table
    assert "| knee 0.5, tolerance 0.25 (auto-knee) | 1: 2 | 1 |" in table
    assert summary["2halfcheetah/Replay"]["methods"]["maddpg_bc-coda-auto-knee"]["diagnostics"][
        "lambda_rule_replay"]["_recorded"]["matches_recorded"] is True
    assert "| max, tolerance 0.1 | 1: 4 | 1 |" in table  # 0.24 > 1.1 x 0.2: 3 refused
    assert "| fixed λ | 0.3 | 1 |" in table and "| return (seeds) | 80.0 ± 0.0 (2) | 70.5 ± 0.5 (2) |" in table
    assert lambda_rules_table({}) == "No adaptive rounds."


def test_failure_split_separates_failed_episodes_from_the_episodes_that_ran():
    from torchrl_coda.train.mamujoco.summary import failure_split, paired_differences
    from torchrl_coda.train.mamujoco.summary_tables import failure_split_table

    # dataset mean 1000: an episode below 100 fails. Arm a fails 1 of 4 episodes on every seed, b 2 of 4
    # on seed 0 and 3 of 4 on seed 1; the episodes that ran return 900 (a) and 800 or 1000 (b).
    a = {"seeds": [0, 1, 2], "final_returns": [0.0] * 3,
         "episode_returns": [[900, 900, 900, -50], [900, 900, 900, 20], [900, 900, 900, 99]]}
    b = {"seeds": [0, 1], "final_returns": [0.0] * 2,
         "episode_returns": [[800, 800, -10, -10], [1000, 0, 0, 0]]}
    split = failure_split(a, b, 1000.0)
    f, r = split["failed_share"], split["running_mean"]
    assert f["seeds"] == [0, 1] and f["differences"] == pytest.approx([0.25 - 0.5, 0.25 - 0.75])
    assert r["differences"] == pytest.approx([100.0, -100.0]) and r["mean"] == pytest.approx(0.0)
    # a seed where one arm ran no episode has no running mean: only the failed share counts it
    b["episode_returns"][1] = [0, 0, 0, 0]
    split = failure_split(a, b, 1000.0)
    assert split["failed_share"]["n"] == 2 and split["running_mean"]["seeds"] == [0]
    assert failure_split(a, b, None) == {}  # no dataset mean: no threshold
    methods = {"maddpg_bc-coda-0.6": {**a, "label": "x"}, "maddpg_bc-diffusion": {**b, "label": "y"}}
    summary = {"2halfcheetah/Replay": {"dataset_mean_return": 1000.0,
                                       "paired": paired_differences(methods, 1000.0), "methods": methods}}
    # failed share −50 points (differences −25, −75: s.e. 25, t₁ = 12.706); one running seed: no interval
    assert ("| 2halfcheetah/Replay | + CODA (λ = 0.6) − + unconditional diffusion | 2 | -50.0 [-367.7, +267.7] | 1 "
            "| +100.0 | +10.0 |") in failure_split_table(summary)
