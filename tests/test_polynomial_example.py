"""examples/polynomial_games.py end to end (the polynomial games, paper Fig. 1-2)."""

import importlib
import json
import math
import sys
from pathlib import Path

import pytest
import torch

from torchrl_coda import TrajectoryDiffusion

REPO = Path(__file__).resolve().parents[1]


def load_example():
    # importable by name, so that the example's worker processes (spawned) find it too
    if str(REPO / "examples") not in sys.path:
        sys.path.insert(0, str(REPO / "examples"))
    return importlib.import_module("polynomial_games")


def test_quick_run_writes_results_and_plots(tmp_path):
    ex = load_example()
    report = ex.main(ex.Config(quick=True, workers=1, out=str(tmp_path)))
    res = json.loads((tmp_path / "results.json").read_text())
    assert set(res["games"]) == {"multiplication", "twin_peaks"}
    for game in res["games"].values():
        assert set(game["methods"]) == set(ex.METHODS)
        for m in game["methods"].values():
            assert len(m["final_return"]) == 1 and math.isfinite(m["final_return"][0])
        assert "analytic" in game["methods"]["none"]["seeds"][0]
    for png in report["plots"]:
        assert Path(png).stat().st_size > 10_000


def test_cli_rejects_unknown_flags_and_methods():
    ex = load_example()
    with pytest.raises(SystemExit):
        ex.parse_args(["--learner-stepz", "3"])
    with pytest.raises(ValueError, match="unknown methods"):
        ex.Config(methods=("coda",))


def test_cli_takes_the_refresh_settings():
    ex = load_example()
    assert ex.parse_args([]).coda_refresh_every == 3 and ex.parse_args([]).stale_nats is None
    assert ex.parse_args(["--stale-nats", "0.0005"]).stale_nats == 0.0005
    assert ex.parse_args(["--stale-nats", "none"]).stale_nats is None


@pytest.fixture(scope="module")
def figure_run(tmp_path_factory):
    """The figure run at 2 seeds (the README's full run uses 5): about 2/5 of its learner cost."""
    ex = load_example()
    out = tmp_path_factory.mktemp("poly")
    ex.main(ex.Config(seeds=2, out=str(out)))
    return json.loads((out / "results.json").read_text()), out


def test_coda_reaches_the_optimum_in_every_seed(figure_run):
    res, _ = figure_run
    mult, twin = res["games"]["multiplication"], res["games"]["twin_peaks"]
    for method in ("coda_cfg", "coda_guidance"):
        assert min(mult["methods"][method]["final_return"]) >= 0.95
        assert min(twin["methods"][method]["final_return"]) >= 0.55


def test_guided_twin_peaks_path_is_smooth_and_fast(figure_run):
    # the default refresh period K = 3 is in the stable regime (K lr < ln(7/3)/2): no return drop
    # after a refresh (K = 10 dropped to about -1 after every refresh) and the optimum within 50 updates
    res, _ = figure_run
    twin = res["games"]["twin_peaks"]["methods"]["coda_guidance"]
    assert all(n is not None and n <= 50 for n in twin["updates_to_optimum"]), twin["updates_to_optimum"]
    assert max(twin["largest_return_drop"]) < 0.02, twin["largest_return_drop"]
    assert all(n == 34 for n in twin["num_refreshes"])  # 100 updates, a refresh every 3
    mult = res["games"]["multiplication"]["methods"]["coda_guidance"]
    assert all(r == 1.0 for r in mult["final_return"])


def test_baselines_stop_where_brud_theory_says(figure_run):
    res, _ = figure_run
    twin = res["games"]["twin_peaks"]
    # centred dataset => the analytic BRUD fixed point is (0, 0) up to sampling error
    assert max(abs(v) for v in twin["dataset"]["analytic"]["fixed_point"]) < 0.02
    for method in ("none", "unconditional"):
        for s in twin["methods"][method]["seeds"]:
            assert s["distance_to_fixed_point"] < 0.02, (method, s["reached_theta"], s["analytic"])
            assert s["final_return"] < 0.1  # far from the optimum 9/16
    mult = res["games"]["multiplication"]
    for s in mult["methods"]["none"]["seeds"]:
        # the non-augmented learner's mean update is the constant field (mean a_y, mean a_x)
        est = torch.tensor(s["measured_field"])
        ref = torch.tensor(s["analytic"]["constant_field"])
        assert torch.allclose(est, ref, atol=1e-4)
        assert s["final_return"] < 0.0  # it stays near the start (-0.64, 0.65)


def test_cfg_samples_concentrate_near_the_given_theta(figure_run):
    _, out = figure_run
    model = TrajectoryDiffusion.load(out / "models" / "twin_peaks_action.pt")
    for theta in ([0.3, -0.4], [-0.6, -0.6]):
        s = model.sample(1000, cond=torch.tensor(theta), generator=torch.Generator().manual_seed(0))
        a = s["agent", "action"][:, 0, :, 0]
        assert torch.allclose(a.mean(0), torch.tensor(theta), atol=0.08), (theta, a.mean(0))
        assert bool((a.std(0) < 0.2).all())


def test_library_run_game_takes_a_users_dataset():
    """The experiment is library code: ``run_game`` trains every method on the dataset it is given."""
    from torchrl_coda.data import PolynomialDatasetConfig
    from torchrl_coda.envs import make_polynomial_dataset
    from torchrl_coda.envs import make_game
    from torchrl_coda.train.polynomial.games import PolynomialExperimentConfig, run_game

    game = make_game("twin_peaks")
    data = make_polynomial_dataset(game, PolynomialDatasetConfig(behaviour="uniform", size=500),
                                   torch.Generator().manual_seed(3))
    data["agent", "action"][:, 0] = data["agent", "action"][:, 0].clamp(0.2, 1.0)  # a skewed dataset of our own
    cfg = PolynomialExperimentConfig(quick=True, methods=("none", "coda_guidance"), workers=1, out="")
    res = run_game(game, cfg, data=data)
    assert res["dataset"]["behaviour"] == "given" and res["dataset"]["size"] == 500
    assert res["dataset"]["mean"][0] == pytest.approx(float(data["agent", "action"][:, 0, 0].mean()), abs=1e-6)
    assert set(res["methods"]) == {"none", "coda_guidance"}
    assert all(math.isfinite(r) for m in res["methods"].values() for r in m["final_return"])

    with pytest.raises(ValueError, match=r"\('agent', 'action'\)"):
        run_game(game, cfg, data=data.exclude(("agent", "action")))
    bad = data.clone()
    bad["agent", "action"] *= 3
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        run_game(game, cfg, data=bad)
