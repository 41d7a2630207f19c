"""The MaMuJoCo experiment: one run per method, resume, the sweep and the summary, on a tiny vault.

The vault is written in the test from random-action rollouts of the real 2HalfCheetah env
(3 episodes of 30 steps), so nothing here needs ``../shared``.
"""

import json
import math

import pytest
import torch

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("tensorstore")

from helpers import tiny_mamujoco_vault, tiny_train_config  # noqa: E402
from torchrl_coda.data.vault import transitions_to_leaves, write_vault  # noqa: E402
from torchrl_coda import TrajectoryDiffusion  # noqa: E402
from torchrl_coda.envs import make_mamujoco_env  # noqa: E402
from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, run_dir, train_mamujoco  # noqa: E402
from torchrl_coda.train.mamujoco.summary import collect_runs, mean_se, summarise  # noqa: E402
from torchrl_coda.train.mamujoco.summary_tables import markdown_table  # noqa: E402
from torchrl_coda.train.mamujoco.sweep import grid_commands, grid_configs, run_status  # noqa: E402


@pytest.fixture(scope="module")
def tiny_vault(tmp_path_factory):
    return tiny_mamujoco_vault(tmp_path_factory.mktemp("vault"))


tiny = tiny_train_config


@pytest.mark.parametrize("method,learner", [("none", "maddpg_bc"), ("diffusion", "maddpg_bc"),
                                            ("coda", "maddpg_bc"), ("none", "bc")])
def test_each_method_smoke_run(tiny_vault, tmp_path, method, learner):
    cfg = tiny(tiny_vault, tmp_path, method=method, learner=learner)
    s = train_mamujoco(cfg, progress=False)
    folder = run_dir(cfg)
    assert s["finished"] and (folder / "curve.png").exists() and (folder / "csv").exists()
    assert json.loads((folder / "summary.json").read_text())["final_return"] == s["final_return"]
    assert len(s["final_returns"]) == 2 and math.isfinite(s["final_return"])  # final_eval_episodes, not 1
    assert [h["step"] for h in s["history"]] == [2, 4, 6]
    if learner == "maddpg_bc":
        assert all(math.isfinite(h["loss_qvalue"]) for h in s["history"])
    if method == "none":
        assert s["refreshes"] == [] and s["diffusion"] is None
    else:
        # a pool at step 0 and one regenerated at step 3; mixed batches give Q on real and synthetic rows
        assert [r["step"] for r in s["refreshes"]] == [0, 3]
        assert all(math.isfinite(r["pool_logp"]) for r in s["refreshes"])
        # each new pool's realism report (physics re-simulated in MuJoCo)
        assert all(r["pool_realism"]["state_error"] > 0 for r in s["refreshes"])
        assert "q_data_synthetic" in s["history"][-1] and "q_data_real" in s["history"][-1]
        assert s["diffusion"]["fit_steps"] == 5
        scales = [r.get("guidance_scale") for r in s["refreshes"]]
        if method == "coda":  # the adaptive choice of every round is logged, with its realism check
            assert all(v is not None and v >= 0 for v in scales)
            assert all(r["realism"] is not None for r in s["refreshes"])
        else:  # "diffusion" is unguided whatever --guidance-scale says
            assert scales == [None, None]
    # finished: running it again returns the same summary without training
    assert train_mamujoco(cfg, progress=False)["seconds"] == s["seconds"]


def test_knee_arm_probes_its_grid_and_chooses_by_the_knee(tiny_vault, tmp_path):
    """``guidance_scale="auto-knee"``: its own run folder, every round probed on the knee grid and
    recorded with its rule, and each recorded choice is what the knee rule gives on that probe."""
    from torchrl_coda.replay.adaptive_scale import choose_scale
    from torchrl_coda.train.mamujoco.diffusion import ADAPTIVE_KNEE_GRID

    cfg = tiny(tiny_vault, tmp_path, method="coda", guidance_scale="auto-knee")
    s = train_mamujoco(cfg, progress=False)
    assert run_dir(cfg).parent.name == "maddpg_bc-coda-auto-knee" and s["arm"] == "maddpg_bc-coda-auto-knee"
    assert len(s["refreshes"]) == 2
    for r in s["refreshes"]:
        assert r["rule"] == "knee" and tuple(r["grid"]) == ADAPTIVE_KNEE_GRID[:len(r["grid"])]
        index, _ = choose_scale(r["grid"], r["log_likelihood"], r["realism"], 0.25, 0.25, "knee", 0.5)
        assert r["guidance_scale"] == r["grid"][index]


@pytest.mark.parametrize("method", ["none", "coda"])
def test_resumed_run_equals_uninterrupted(tiny_vault, tmp_path, method):
    full = tiny(tiny_vault, tmp_path / "a", method=method, updates=8, eval_episodes=0)
    train_mamujoco(full, progress=False)
    part = tiny(tiny_vault, tmp_path / "b", method=method, updates=4, eval_episodes=0)
    part = MaMuJoCoTrainConfig(**{**part.__dict__, "diffusion_path": str(full.model_path())})
    full = MaMuJoCoTrainConfig(**{**full.__dict__, "diffusion_path": str(full.model_path())})
    train_mamujoco(part, progress=False)
    resumed = MaMuJoCoTrainConfig(**{**part.__dict__, "updates": 8})
    s = train_mamujoco(resumed, progress=False)
    assert s["resumed_from"] == 4
    a = torch.load(run_dir(full) / "checkpoint.pt", weights_only=False)
    b = torch.load(run_dir(resumed) / "checkpoint.pt", weights_only=False)
    assert a["step"] == b["step"] == 8
    for key, value in a["loss"].items():
        torch.testing.assert_close(b["loss"][key], value, rtol=0, atol=0, msg=key)
    assert [h["loss_actor"] for h in a["history"]] == [h["loss_actor"] for h in b["history"]]


def test_sampling_precision_sets_the_loaded_models_autocast(tiny_vault, tmp_path):
    """The shared model is fitted in float32; each run samples it at its own precision."""
    from torchrl_coda.train.mamujoco import fit_or_load_diffusion

    bf16 = tiny(tiny_vault, tmp_path, method="coda", sampling_precision="bfloat16")
    model, info = fit_or_load_diffusion(bf16, progress=False)  # fits, saves, loads
    assert info["fitted_now"] and model.config.autocast == "bfloat16"
    assert TrajectoryDiffusion.load(bf16.model_path()).config.autocast is None  # fitted in float32
    again, info = fit_or_load_diffusion(tiny(tiny_vault, tmp_path, method="coda"), progress=False)
    assert not info["fitted_now"] and again.config.autocast is None
    s = train_mamujoco(MaMuJoCoTrainConfig(**{**bf16.__dict__, "eval_episodes": 0}), progress=False)
    assert s["finished"] and all(math.isfinite(r["pool_logp"]) for r in s["refreshes"])
    with pytest.raises(ValueError, match="sampling_precision"):
        tiny(tiny_vault, tmp_path, sampling_precision="float16")


def test_bad_inputs_name_the_field(tiny_vault, tmp_path):
    with pytest.raises(ValueError, match="method"):
        tiny(tiny_vault, tmp_path, method="synther")
    with pytest.raises(ValueError, match="guidance_scale"):
        tiny(tiny_vault, tmp_path, guidance_scale="lots")
    with pytest.raises(FileNotFoundError, match="vault"):
        train_mamujoco(tiny(tiny_vault, tmp_path, vault=str(tmp_path / "none.vlt")), progress=False)
    # a 2HalfCheetah vault against the 4Ant env: the error names the observation field
    with pytest.raises(ValueError, match="observation"):
        train_mamujoco(tiny(tiny_vault, tmp_path, scenario="4ant"), progress=False)
    # a vault without the global state
    env = make_mamujoco_env(seed=0, max_steps=10)
    leaves = transitions_to_leaves(env.rollout(20, break_when_any_done=False))
    leaves.pop("infos.state")
    from torchrl_coda.data.vault import VaultFields

    write_vault(tmp_path / "nostate.vlt", "X", leaves, fields=VaultFields(state=None))
    with pytest.raises(ValueError, match="state"):
        train_mamujoco(tiny(tiny_vault, tmp_path, vault=str(tmp_path / "nostate.vlt"), dataset="X"), progress=False)


def test_sweep_skips_finished_and_resumes_interrupted(tiny_vault, tmp_path):
    from torchrl_coda.train.mamujoco.sweep import run_grid

    configs = grid_configs(["Tiny"], ["none"], [0, 1], ["maddpg_bc", "bc"], **{
        k: v for k, v in tiny(tiny_vault, tmp_path).__dict__.items() if k not in ("dataset", "method", "seed", "learner")})
    assert len(configs) == 4
    lines = grid_commands(configs)
    assert len(lines) == 4 and all(line.startswith("OMP_NUM_THREADS=1 ") and "mamujoco_train.py" in line for line in lines)
    # seed 0 of maddpg_bc finished, seed 1 interrupted after 3 updates (a checkpoint, no summary)
    train_mamujoco(configs[0], progress=False)
    interrupted = MaMuJoCoTrainConfig(**{**configs[1].__dict__, "updates": 3})
    train_mamujoco(interrupted, progress=False)
    (run_dir(interrupted) / "summary.json").unlink()
    assert [run_status(c) for c in configs] == ["finished", "interrupted", "new", "new"]
    result = run_grid(configs, jobs=2, echo=lambda *_: None)
    assert result == {"skipped": 1, "ran": 3, "failed": []}
    assert all(run_status(c) == "finished" for c in configs)
    resumed = json.loads((run_dir(configs[1]) / "summary.json").read_text())
    assert resumed["resumed_from"] == 3
    assert run_grid(configs, jobs=2, echo=lambda *_: None) == {"skipped": 4, "ran": 0, "failed": []}


def test_guidance_arms_never_share_a_folder(tmp_path):
    configs = grid_configs(["Replay"], ["none", "diffusion", "coda"], [0, 1], guidance_scales=["auto", "0.6"],
                           out_dir=str(tmp_path))
    # seed by seed, so a sweep stopped part-way has matched seeds of every arm
    assert [(c.seed, c.name) for c in configs] == [
        (s, n) for s in (0, 1)
        for n in ("maddpg_bc-none", "maddpg_bc-diffusion", "maddpg_bc-coda-auto", "maddpg_bc-coda-0.6")]
    assert len({run_dir(c) for c in configs}) == 8
    assert {c.guidance_scale for c in configs if c.method == "coda"} == {"auto", "0.6"}
    assert MaMuJoCoTrainConfig(method="coda", guidance_scale="0.60").name == "maddpg_bc-coda-0.6"
    assert MaMuJoCoTrainConfig(method="coda", guidance_scale="auto-knee").name == "maddpg_bc-coda-auto-knee"
    with pytest.raises(ValueError, match="'auto', 'auto-knee'"):
        MaMuJoCoTrainConfig(method="coda", guidance_scale="auto-max")
    assert MaMuJoCoTrainConfig(method="diffusion", guidance_scale="3").name == "maddpg_bc-diffusion"  # λ = 0 anyway
    with pytest.raises(ValueError, match="share a run folder"):
        grid_configs(["Replay"], ["coda"], [0], guidance_scales=["0.6", "0.60"])
    with pytest.raises(ValueError, match="not both"):
        grid_configs(["Replay"], ["coda"], [0], guidance_scales=["auto"], guidance_scale="1")


def _fake_run(root, ds, learner, method, seed, final, evals, history=None, returns=None):
    folder = root / ds / f"{learner}-{method}" / f"seed{seed}"
    folder.mkdir(parents=True)
    ev = [{"step": st, "mean": v} for st, v in evals]
    if returns is not None:
        for e, r in zip(ev, returns):
            e["returns"] = r
    s = {"finished": True, "dataset": ds, "learner": learner, "method": method, "seed": seed,
         "final_return": final, "final_returns": [final],
         "history": history if history is not None else [{"step": 10, "q_data": 1.0}],
         "evals": ev, "refreshes": [],
         "config": {"vault": str(root / "no.vlt"), "updates": 10, "guidance_scale": "0.6"},
         "seconds": {"train": 1.0, "eval": 0.5, "generation": 0.0, "updates_per_s": 10.0}}
    (folder / "summary.json").write_text(json.dumps(s))


def test_summary_mean_and_standard_error_on_hand_made_logs(tmp_path):
    for seed, final in enumerate([100.0, 200.0, 600.0]):
        _fake_run(tmp_path, "Replay", "maddpg_bc", "none", seed, final, [(5, final / 2), (10, final)])
    _fake_run(tmp_path, "Replay", "maddpg_bc", "coda", 0, 50.0, [(10, 50.0)])
    m, se = mean_se([100.0, 200.0, 600.0])
    assert m == pytest.approx(300.0) and se == pytest.approx(math.sqrt(70000.0 / 3))  # std 264.58 / sqrt(3)
    summary = summarise(collect_runs(tmp_path))
    g = summary["2halfcheetah/Replay"]["methods"]["maddpg_bc-none"]
    assert g["mean"] == pytest.approx(300.0) and g["se"] == pytest.approx(152.7525, rel=1e-5)
    assert [c["step"] for c in g["curve"]] == [5, 10] and g["curve"][0]["mean"] == pytest.approx(150.0)
    assert math.isnan(summary["2halfcheetah/Replay"]["methods"]["maddpg_bc-coda-0.6"]["se"])  # its λ names the arm
    table = markdown_table(summary)
    assert "300.0 ± 152.8 (n=3)" in table and "50.0 (n=1)" in table


def test_summary_at_an_update_failed_episodes_and_critic_curve(tmp_path):
    # two 20-update runs (evaluated at 10 and 20) and one 10-update run; read at update 10
    hist = lambda k: [{"step": st, "q_data": k * st, "q_policy": k * st - 1} for st in (500, 1000, 1500)]
    _fake_run(tmp_path, "Replay", "maddpg_bc", "none", 0, 900.0, [(10, 100.0), (20, 900.0)], hist(1.0),
              [[150.0, 50.0], [900.0, 900.0]])
    _fake_run(tmp_path, "Replay", "maddpg_bc", "none", 1, 700.0, [(10, 300.0), (20, 700.0)], hist(3.0),
              [[300.0, 300.0], [700.0, 700.0]])
    _fake_run(tmp_path, "Replay", "bc", "none", 0, 40.0, [(5, 40.0)])
    runs = collect_runs(tmp_path)
    at10 = summarise(runs, at=10, q_reference=False)
    g = at10["2halfcheetah/Replay"]["methods"]["maddpg_bc-none"]
    assert g["final_returns"] == [100.0, 300.0] and g["mean"] == pytest.approx(200.0)
    assert at10["_left_out"] == {"2halfcheetah/Replay/bc-none": 1}  # no evaluation at update 10
    assert [c["step"] for c in g["curve"]] == [10]  # later evaluations cut
    # critic curve: mean over seeds at every 500th update, cut at update 10 -> nothing after 10
    assert g["critic_curve"] == []
    last = summarise(runs, q_reference=False)
    g = last["2halfcheetah/Replay"]["methods"]["maddpg_bc-none"]
    assert g["mean"] == pytest.approx(800.0)
    assert [(c["step"], c["q_data"], c["q_policy"]) for c in g["critic_curve"]] == [
        (500, 1000.0, 999.0), (1000, 2000.0, 1999.0), (1500, 3000.0, 2999.0)]
    # no data card / vault here, so no dataset mean and no failed-episode fraction
    assert g["diagnostics"]["failed_episode_fraction"] is None
    assert "800.0 ± 100.0 (n=2)" in markdown_table(last)


def test_failed_episodes_counted_against_the_dataset_mean(tmp_path):
    vault = tmp_path / "v.vlt"
    vault.mkdir()
    (vault / "Replay.json").write_text(json.dumps({"return_mean": 1000.0}))
    _fake_run(tmp_path / "runs", "Replay", "maddpg_bc", "none", 0, 0.0, [(10, 0.0)], returns=[[99.0, 100.0, 501.0, 900.0]])
    s = json.loads((tmp_path / "runs/Replay/maddpg_bc-none/seed0/summary.json").read_text())
    s["config"]["vault"] = str(vault)
    (tmp_path / "runs/Replay/maddpg_bc-none/seed0/summary.json").write_text(json.dumps(s))
    summary = summarise(collect_runs(tmp_path / "runs"), q_reference=False)
    d = summary["2halfcheetah/Replay"]["methods"]["maddpg_bc-none"]["diagnostics"]
    assert d["failed_episode_fraction"] == pytest.approx(0.25)  # only 99 is below 10 % of 1000 (100 is not)
    assert d["median_episode_return"] == 501.0
    assert "0.0 (n=1, 0 %, 25 % failed)" in markdown_table(summary, fractions=True)


def test_discounted_return_to_go_reference_values():
    import torch

    from torchrl_coda.train.mamujoco.summary import discounted_return_to_go

    reward = torch.tensor([1.0, 1.0, 1.0, 2.0, 2.0])
    episode = torch.tensor([0, 0, 0, 1, 1])
    terminated = torch.tensor([False, False, False, True, False])  # a terminal at the start of episode 1
    g = discounted_return_to_go(reward, episode, terminated, gamma=0.5)
    assert g.tolist() == [1.75, 1.5, 1.0, 2.0, 2.0]


def test_fit_watches_its_realism_and_a_model_of_another_spec_is_refused(tiny_vault, tmp_path):
    from torchrl_coda.train.mamujoco import fit_or_load_diffusion

    cfg = tiny(tiny_vault, tmp_path, method="diffusion")
    model, info = fit_or_load_diffusion(cfg, progress=False)
    assert info["fitted_now"] and model.layout.derives_observations and model.config.normalizer == "standard"
    # validation loss and the realism report every diffusion_realism_every = 2 fit steps
    assert [e["step"] for e in info["fit_history"]] == [2, 4]
    assert all(math.isfinite(e["val_loss"]) and e["state_error"] > 0 for e in info["fit_history"])
    folder = cfg.model_path().parent
    assert (folder / "Tiny_fit.png").exists() and (folder / "Tiny_fit" / "csv").exists()
    # the final report: real held-out windows are the floor, the synthetic ones are judged against it
    assert info["realism"]["real"]["state_error"] < 1e-4 and info["realism"]["synthetic"]["state_error"] > 1e-3
    assert info["spec"]["diffusion"]["unet"]["dim"] == 8 and info["spec"]["observations"] == "derived"
    # a run summary carries the record
    s = train_mamujoco(MaMuJoCoTrainConfig(**{**cfg.__dict__, "eval_episodes": 0}), progress=False)
    assert s["diffusion"]["spec"] == info["spec"] and s["diffusion"]["realism"] == info["realism"]
    # sampling-only settings share the model; a fit setting that differs is refused, naming it
    again, info2 = fit_or_load_diffusion(tiny(tiny_vault, tmp_path, method="diffusion", sampler_steps=4,
                                              sampler_churn_max=2.0), progress=False)
    assert not info2["fitted_now"] and again.config.sampler.num_steps == 4 and again.config.sampler.S_max == 2.0
    with pytest.raises(ValueError, match=r"diffusion\.unet\.dim \(saved 8, asked 16\)"):
        fit_or_load_diffusion(tiny(tiny_vault, tmp_path, method="diffusion", diffusion_width=16), progress=False)
    with pytest.raises(ValueError, match=r"observations \(saved 'derived', asked 'channels'\)"):
        fit_or_load_diffusion(tiny(tiny_vault, tmp_path, method="diffusion", diffusion_observations="channels"),
                              progress=False)
    with pytest.raises(ValueError, match="diffusion_observations"):
        tiny(tiny_vault, tmp_path, diffusion_observations="both")
    # a model recorded before UNet1DConfig.attention_heads existed had none: it loads as attention_heads 0,
    # and a recorded attention block is not the command's convolution-only network
    record = cfg.model_path().with_suffix(".json")
    saved = json.loads(record.read_text())
    del saved["spec"]["diffusion"]["unet"]["attention_heads"]
    record.write_text(json.dumps(saved))
    assert not fit_or_load_diffusion(cfg, progress=False)[1]["fitted_now"]
    saved["spec"]["diffusion"]["unet"]["attention_heads"] = 2
    record.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match=r"attention_heads \(saved 2, asked 0\)"):
        fit_or_load_diffusion(cfg, progress=False)
