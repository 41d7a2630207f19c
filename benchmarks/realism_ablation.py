"""The generator ablation: one change at a time on the same data, judged by the realism report.

    OMP_NUM_THREADS=1 python benchmarks/realism_ablation.py --variants obs_derived_w64 --out benchmarks/results/realism_ablation.json

Every variant fits a model on the same vault (Replay by default) from the same weight seed and
batch stream on one thread, then samples 1000 unguided windows from each of the seeds 0, 1, 2 and runs
:func:`torchrl_coda.realism.realism_report` on them (physics re-simulation, reward, observation
map, temporal statistics, novelty against 5 held-out episodes). Results are appended to the JSON
as they finish (resumable: a variant already in the JSON is skipped, a fit interrupted midway
resumes from its checkpoint under ``--runs``; processes may run side by side, each row is merged into
the file as it is when the row finishes); ``--plot`` draws the error against fit seconds.
Variants are named overrides of :data:`BASE` (``VARIANTS``); ``--list`` prints them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import torch

from torchrl_coda import DiffusionConfig, TrajectoryDiffusion
from torchrl_coda.checkpoint import atomic_write_json

#: the model ``mamujoco_train.py`` fitted before the ablation (width 16, 3000 x 256, all 49 channels)
BASE = {"horizon": 21, "unet": {"dim": 16}, "batch_size": 256, "lr": 1e-3, "fit_steps": 3000, "observations": "channels"}

_STD = {"unet": {"dim": 64}, "fit_steps": 4000, "observations": "derived", "normalizer": "standard"}

VARIANTS: dict[str, dict] = {
    "base": {},
    # width 64 and a longer fit (0.74 std was measured for these settings on another machine)
    "w64": {"unet": {"dim": 64}, "fit_steps": 4000},
    # observations derived from the state by the env's map (25 channels instead of 49)
    "obs_derived_w64": {"unet": {"dim": 64}, "fit_steps": 4000, "observations": "derived"},
    # an affine normaliser instead of the CDF + logit one: on all 49 channels, then on the 25
    "w64_standard": {"unet": {"dim": 64}, "fit_steps": 4000, "normalizer": "standard"},
    "obs_derived_w64_standard": dict(_STD),
    # from here on, one change at a time to obs_derived_w64_standard
    "std_w96": {**_STD, "unet": {"dim": 96}},
    "std_w128": {**_STD, "unet": {"dim": 128}},
    # sampling only, on the width-128 model: churn below sigma 5, 80 Heun steps, the raw weights (no EMA)
    "std_w128_smax5": {"reuse": "std_w128", "sampler": {"S_max": 5.0}},
    "std_w128_steps80": {"reuse": "std_w128", "sampler": {"num_steps": 80}},
    "std_w128_no_ema": {"reuse": "std_w128", "use_ema": False},
    # generate each window's first state and its one-step state differences instead of the states
    "std_w64_diff": {**_STD, "state_differences": True},
    "std_w64_levels3": {**_STD, "unet": {"dim": 64, "dim_mults": [1, 2, 4]}},
    "std_w64_attn": {**_STD, "unet": {"dim": 64, "attention_heads": 4}},
    "std_w64_b512": {**_STD, "batch_size": 512},
    # each channel in the smaller of its std and its one-step change's std (root height x2.6, pitch x7.1
    # on Replay), sigma_data pinned at the z-score's 1 so that the other channels see the same preconditioning
    "std_w64_step": {**_STD, "normalizer": "step", "sigma_data": 1.0},
    # the same on std_w64_pmean (P_mean -0.5 trains more at the high noise where the magnified channels'
    # spread between windows is set), and sampled with churn below sigma 5
    "std_w64_pmean_step": {**_STD, "loss": {"P_mean": -0.5}, "normalizer": "step", "sigma_data": 1.0},
    "std_w64_pmean_step_smax5": {"reuse": "std_w64_pmean_step", "sampler": {"S_max": 5.0}},
    # the step unit with a wider training-noise distribution (P_std 1.6): at x7.1 the pitch's spread between
    # windows is set near sigma = 7, which log sigma ~ N(-1.2, 1.2) reaches 0.4 % of the time and N(-1.2, 1.6) 3 %
    "std_w64_step_pstd16": {**_STD, "loss": {"P_std": 1.6}, "normalizer": "step", "sigma_data": 1.0},
    # the step unit's magnification capped at its square root (pitch x2.7 instead of x7.1 on Replay)
    "std_w64_step_sqrt": {**_STD, "normalizer": "step_sqrt", "sigma_data": 1.0},
    # default_w64's recipe (8000 steps, cosine, P_mean -0.5, churn below sigma 5) with the step unit, fitted here
    "default_w64_step": {**_STD, "fit_steps": 8000, "lr_schedule": "cosine", "loss": {"P_mean": -0.5},
                         "sampler": {"S_max": 5.0}, "normalizer": "step", "sigma_data": 1.0},
    "std_w96_attn": {**_STD, "unet": {"dim": 96, "attention_heads": 4}},
    "std_w64_8k": {**_STD, "fit_steps": 8000},
    # sampling only (the 8000-step model): no churn at all, or churn only below sigma = S_max, so that
    # the high-noise steps, where a window's mode is chosen, stay deterministic
    "std_w64_8k_ode": {"reuse": "std_w64_8k", "sampler": {"S_churn": 0.0}},
    "std_w64_8k_smax5": {"reuse": "std_w64_8k", "sampler": {"S_max": 5.0}},
    "std_w64_cosine": {**_STD, "lr_schedule": "cosine"},
    "std_w64_cosine_smax5": {"reuse": "std_w64_cosine", "sampler": {"S_max": 5.0}},
    # EDM's P_mean = -1.2 is for sigma_data = 0.5; the same noise levels relative to sigma_data ~ 1
    "std_w64_pmean": {**_STD, "loss": {"P_mean": -0.5}},
    "std_w64_pmean_smax5": {"reuse": "std_w64_pmean", "sampler": {"S_max": 5.0}},
    "std_w64_8k_cosine": {**_STD, "fit_steps": 8000, "lr_schedule": "cosine"},
    "std_w64_8k_cosine_smax5": {"reuse": "std_w64_8k_cosine", "sampler": {"S_max": 5.0}},
    # the default until width 96: the model mamujoco_fit_diffusion.py fitted with no flags (read from its path, in
    # the run layout before scenario keys)
    "default_w64": {**_STD, "model": "runs/mamujoco/diffusion/{dataset}.pt", "fit_steps": 8000, "lr_schedule": "cosine",
                    "loss": {"P_mean": -0.5}, "sampler": {"S_max": 5.0}},
    # the same settings at width 96 (python examples/mamujoco_fit_diffusion.py --dataset <vault> --diffusion-width 96
    # --out-dir runs/w96); "report" takes the seeds' headlines from mamujoco_realism.py's report of the same model
    # and sampler instead of sampling them again
    "default_w96": {**_STD, "unet": {"dim": 96}, "model": "runs/w96/diffusion/{dataset}.pt", "fit_steps": 8000,
                    "lr_schedule": "cosine", "loss": {"P_mean": -0.5}, "sampler": {"S_max": 5.0},
                    "report": "results/realism/{dataset}/realism.json"},
    "default_w96_steps80": {"reuse": "default_w96", "sampler": {"num_steps": 80}, "report": None},
    "default_w96_steps20": {"reuse": "default_w96", "sampler": {"num_steps": 20}, "report": None},
}


#: what each variant changes, for the table (against the row it names)
CHANGES = {
    "base": "the generator before: width 16, CDF normaliser, 49 channels, 3000 steps",
    "w64": "base + width 64, 4000 steps",
    "obs_derived_w64": "w64 + observations derived (25 channels)",
    "w64_standard": "w64 + z-score normaliser (49 channels)",
    "obs_derived_w64_standard": "obs_derived_w64 + z-score normaliser",
    "std_w96": "obs_derived_w64_standard + width 96",
    "std_w128": "obs_derived_w64_standard + width 128 (fitted on an AVX2-only EPYC beside other jobs, the "
                "seconds those of its last 3711 steps: not comparable)",
    "std_w128_smax5": "std_w128 sampled with churn below sigma 5 only",
    "std_w128_steps80": "std_w128 sampled with 80 Heun steps (159 network calls) instead of 40",
    "std_w128_no_ema": "std_w128 sampled from the raw weights instead of their EMA (decay 0.999)",
    "std_w64_diff": "obs_derived_w64_standard + one-step state differences generated instead of states "
                    "(fitted on an AVX2-only EPYC beside other jobs: its seconds are not comparable)",
    "std_w64_levels3": "obs_derived_w64_standard + a third level (1, 2, 4)",
    "std_w64_attn": "obs_derived_w64_standard + 4-head self-attention over time after the middle block",
    "std_w64_b512": "obs_derived_w64_standard + batch 512 (twice the windows per step)",
    "std_w64_step": "obs_derived_w64_standard + each channel in the smaller of its std and its one-step change's "
                    "(sigma_data 1; fitted on an AVX2-only EPYC beside three other jobs: its seconds are not comparable)",
    "std_w64_pmean_step": "std_w64_pmean + the step unit (sigma_data 1; fitted as std_w64_step)",
    "std_w64_pmean_step_smax5": "std_w64_pmean_step, churn below sigma 5",
    "std_w64_step_pstd16": "std_w64_step + P_std 1.6 (a wider training-noise distribution; fitted as std_w64_step)",
    "std_w64_step_sqrt": "obs_derived_w64_standard + each channel in the geometric mean of its std and the step unit "
                         "(sigma_data 1; fitted as std_w64_step)",
    "default_w64_step": "default_w64's recipe + the step unit (sigma_data 1; fitted by this script in several sittings "
                        "beside other jobs: its seconds count the last 5000 steps only)",
    "std_w96_attn": "std_w96 + 4-head self-attention over time after the middle block (fitted in three sittings beside other jobs: its seconds count the last 2000 steps only)",
    "std_w64_8k": "obs_derived_w64_standard + 8000 steps",
    "std_w64_8k_ode": "std_w64_8k sampled without churn",
    "std_w64_8k_smax5": "std_w64_8k sampled with churn below sigma 5 only",
    "std_w64_cosine": "obs_derived_w64_standard + cosine lr decay",
    "std_w64_cosine_smax5": "std_w64_cosine, churn below sigma 5",
    "std_w64_pmean": "obs_derived_w64_standard + P_mean -0.5",
    "std_w64_pmean_smax5": "std_w64_pmean, churn below sigma 5",
    "std_w64_8k_cosine": "std_w64_8k + cosine lr decay",
    "std_w64_8k_cosine_smax5": "std_w64_8k_cosine, churn below sigma 5",
    "default_w64": "std_w64_8k_cosine_smax5 + P_mean -0.5 (the default until width 96, fitted by mamujoco_fit_diffusion.py)",
    "default_w96": "default_w64 at width 96 (fitted by mamujoco_fit_diffusion.py --diffusion-width 96; two fits side by side)",
    "default_w96_steps80": "default_w96 sampled with 80 Heun steps",
    "default_w96_steps20": "default_w96 sampled with 20 Heun steps (39 network calls, half of 40's cost)",
}

SEEDS = (0, 1, 2)  # each variant's report: 1000 windows from each seed; the table shows the mean


def variant_config(name: str) -> tuple[DiffusionConfig, dict]:
    """The variant's ``DiffusionConfig`` and its fit settings (``fit_steps``, ``observations``, ``reuse``).

    A variant with ``"reuse": other`` samples ``other``'s fitted model with its own sampler settings.
    """
    if name not in VARIANTS:
        raise SystemExit(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")
    own = dict(VARIANTS[name])
    reuse = own.pop("reuse", None)
    parent = VARIANTS[reuse] if reuse else {}
    merged = {**BASE, **parent, **own}
    for sub in ("unet", "sampler", "loss"):
        merged[sub] = {**BASE.get(sub, {}), **parent.get(sub, {}), **own.get(sub, {})}
    fit = {k: merged.pop(k) for k in ("fit_steps", "observations")}
    fit["reuse"], fit["model"] = reuse, merged.pop("model", None)
    fit["use_ema"] = merged.pop("use_ema", True)
    fit["report"] = merged.pop("report", None)
    # every variant is an override of the paper's settings (the base row), not of today's defaults
    return DiffusionConfig.paper(**merged), fit


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), help="variants to run (default: all)")
    p.add_argument("--vault", default=None, help="vault folder (default: the shared 2halfcheetah.vlt)")
    p.add_argument("--dataset", default="Replay", help="vault uid (default Replay)")
    p.add_argument("--windows", type=int, default=1000, help="unguided windows per report (default 1000)")
    p.add_argument("--runs", default="runs/realism_ablation", help="checkpoint folder (default runs/realism_ablation)")
    p.add_argument("--out", default="benchmarks/results/realism_ablation.json", help="results JSON")
    p.add_argument("--list", action="store_true", help="print the variants and exit")
    p.add_argument("--fit-only", action="store_true", help="fit (or finish fitting) the variants, report nothing")
    p.add_argument("--plot", default=None,
                   help="PNG of the error against fit seconds (default: the --out JSON's name with .png)")
    p.add_argument("--docs", default=None,
                   help="markdown page whose ablation table (between its markers) is rewritten from the JSON "
                        "(default: docs/realism.md for Replay, the page's vault; none for another vault)")
    args = p.parse_args(argv)
    args.plot = args.plot or str(Path(args.out).with_suffix(".png"))
    docs = args.docs or ("docs/realism.md" if args.dataset == "Replay" else None)
    if args.list:
        for name in VARIANTS:
            print(name, json.dumps(variant_config(name)[0].to_dict()["unet"]), VARIANTS[name])
        return
    torch.set_num_threads(1)
    from torchrl_coda.envs.mamujoco_physics import MuJoCoSimulator, mamujoco_observation_index
    from torchrl_coda.realism import held_out_split, vault_transitions

    out = Path(args.out)
    results = json.loads(out.read_text()) if out.exists() else {"variants": {}}
    train, held_out = held_out_split(vault_transitions(args.vault, args.dataset), episodes=5)
    reference = None
    for name in args.variants:
        if name in results["variants"]:
            print(f"{name}: done already", file=sys.stderr)
            continue
        config, fit = variant_config(name)
        path = Path(args.runs) / f"{args.dataset}-{fit['reuse'] or name}.pt"
        if fit["model"]:  # a model fitted elsewhere (its record beside it holds the fit seconds)
            path = Path(fit["model"].format(dataset=args.dataset))
            if not path.with_suffix(".json").exists():
                raise SystemExit(f"variant {name}: fit {path} first (python examples/mamujoco_fit_diffusion.py "
                                 f"--dataset {args.dataset})")
        path.parent.mkdir(parents=True, exist_ok=True)
        timing = path.with_suffix(".json")
        if not timing.exists():
            index = mamujoco_observation_index() if fit["observations"] == "derived" else None
            t0 = time.perf_counter()
            if path.exists():  # an interrupted fit: continue it (the seconds then count this part only)
                model = TrajectoryDiffusion.load(path)
                model.fit(train, resume_from=path, checkpoint_path=path)
            else:
                gen = torch.Generator().manual_seed(12345)
                model = TrajectoryDiffusion.from_data(train, config, seed=12345, observation_index=index)
                model.fit(steps=fit["fit_steps"], generator=gen, checkpoint_path=path)
            timing.write_text(json.dumps({"fit_seconds": time.perf_counter() - t0, "cpu": _cpu_name(),
                                          "matmul_gflops": _matmul_rate()}))
        if args.fit_only:
            continue
        from torchrl_coda.realism import RealismReference, realism_report

        if reference is None:
            reference = RealismReference.from_transitions(train, held_out, horizon=BASE["horizon"],
                                                          observation_index=mamujoco_observation_index())
            simulator = MuJoCoSimulator("HalfCheetah", "2x3")
        model = TrajectoryDiffusion.load(path)
        model.config = dataclasses.replace(model.config, sampler=config.sampler)  # a variant may sample differently
        fit_seconds = json.loads(timing.read_text())["fit_seconds"]
        given = _given_report(fit["report"], args, path, model)
        if given is not None:  # the same windows as mamujoco_realism.py's report: taken from it, not sampled again
            headlines, summary = given["synthetic_headlines"], given["synthetic"]
        else:
            reports = [realism_report(model.sample(args.windows, generator=torch.Generator().manual_seed(seed),
                                                   use_ema=fit["use_ema"]),
                                      reference, simulator=simulator) for seed in SEEDS]
            headlines, summary = [r.headline() for r in reports], reports[0].summary()
        mean = {k: sum(h[k] for h in headlines) / len(headlines) for k in headlines[0] if headlines[0][k] is not None}
        machine = {"cpu": _cpu_name(), "threads": 1, "matmul_gflops": _matmul_rate()}
        row = {"overrides": VARIANTS[name], "config": model.config.to_dict(),
               "observations": fit["observations"], "fit_steps": fit["fit_steps"],
               "fit_seconds": fit_seconds, "seeds": list(SEEDS), "headlines": headlines,
               "headline_mean": mean, "failures": _failures(mean),
               "report": summary, "from_report": None if given is None else given["_path"],
               "machine": machine}  # rows may come from different machines
        # merged into the file as it is now: another ablation process beside this one may have added rows
        results = json.loads(out.read_text()) if out.exists() else {"variants": {}}
        results["variants"][name], results["machine"], results["scale"] = row, machine, naive_predictors(reference)
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out, results)
        print(name, json.dumps({k: round(v, 4) for k, v in mean.items()}), f"fit {fit_seconds:.0f} s", flush=True)
    if results["variants"] and not args.fit_only:
        results = json.loads(out.read_text()) if out.exists() else results
        results["width_scaling"] = width_scaling(results)
        atomic_write_json(out, results)
        plot_ablation(results, Path(args.plot))
        if docs:
            write_table(results, Path(docs))


#: one recipe (obs_derived_w64_standard: 4000 x 256, constant lr) at increasing widths: the compute curve
WIDTH_LINEAGE = ("obs_derived_w64_standard", "std_w96", "std_w128")


def _given_report(template: str | None, args, model_path: Path, model) -> dict | None:
    """``mamujoco_realism.py``'s report of this very model, sampler and windows, or ``None`` (then sample)."""
    if not template:
        return None
    path = Path(template.format(dataset=args.dataset))
    if not path.exists():
        raise SystemExit(f"{path} absent: python examples/mamujoco_realism.py --model {model_path} "
                         f"--dataset {args.dataset} --out {path.parent} --check")
    rep = json.loads(path.read_text())
    same = (Path(rep["config"]["model"]).resolve() == model_path.resolve()
            and rep["model_config"]["sampler"] == model.config.to_dict()["sampler"]
            and rep["config"]["windows"] == args.windows and list(rep["config"]["seeds"]) == list(SEEDS)
            and rep["config"]["held_out_episodes"] == 5)
    if not same:
        raise SystemExit(f"{path} is a report of another model, sampler, window count or seeds than this variant")
    return {**rep, "_path": str(path)}


def fit_flops(config: DiffusionConfig, channels: int, steps: int) -> float:
    """FLOPs of a fit: ``steps`` x one training step's forward and backward of the denoiser on a batch of
    ``config.batch_size`` windows of ``channels`` x ``config.horizon`` (counted by ``FlopCounterMode``:
    machine-independent, unlike fit seconds)."""
    from torch.utils.flop_counter import FlopCounterMode

    from torchrl_coda.diffusion.unet1d import TemporalUNet1D

    net = TemporalUNet1D(channels, config.horizon, 0, config.unet)
    x = torch.randn(config.batch_size, channels, config.horizon)
    with FlopCounterMode(display=False) as counter:
        net(x, torch.zeros(config.batch_size)).pow(2).mean().backward()
    return float(counter.get_total_flops()) * steps


def variant_flops(name: str, v: dict) -> float:
    """The fit FLOPs of a variant's model (:func:`fit_flops`; a ``reuse`` row's are its parent's), stored in ``v``."""
    if "fit_flops" not in v:
        config, fit = variant_config(name)
        v["fit_flops"] = fit_flops(config, 25 if fit["observations"] == "derived" else 49, v["fit_steps"])
    return v["fit_flops"]


def width_scaling(results: dict, targets=(0.15, 0.10)) -> dict | None:
    """A power law ``error = c * FLOPs^b`` through the width lineage's (fit FLOPs, state error), and the
    fit FLOPs it extrapolates to for each target error (``None`` with fewer than two rows).

    An extrapolation from the rows measured: a direction, not a promise.
    """
    import math

    rows = [(n, results["variants"][n]) for n in WIDTH_LINEAGE if n in results["variants"]]
    if len(rows) < 2:
        return None
    for name, v in rows:
        variant_flops(name, v)
    xs = [math.log(v["fit_flops"]) for _, v in rows]
    ys = [math.log(v["headline_mean"]["state_error"]) for _, v in rows]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    a = my - b * mx
    return {"rows": [n for n, _ in rows], "exponent": b, "log_coefficient": a,
            "points": [[v["fit_flops"], v["headline_mean"]["state_error"], v["config"]["unet"]["dim"]] for _, v in rows],
            "flops_for": {f"{t:g}": math.exp((math.log(t) - a) / b) if b < 0 else None for t in targets}}


def naive_predictors(reference) -> dict:
    """The one-step state error (data std) of "the state stays where it is" and "an unrelated state" on
    the held-out windows, for scale (the reference's own :meth:`~RealismReference.naive_errors`)."""
    return reference.naive_errors(~reference.state_constant)


COLUMNS = [("state_error", "state error (std)", "{:.3f}"), ("reward_error_rel", "reward error / reward std", "{:.3f}"),
           ("observation_mismatch", "obs mismatch (std)", "{:.3f}"), ("lag1_max_diff", "max lag-1 diff", "{:.3f}"),
           ("novelty_ratio", "novelty ratio", "{:.2f}"), ("w1_mean", "mean W1 (std)", "{:.3f}"),
           ("window_return_w1", "window-return W1 (std)", "{:.3f}")]
TABLE_START, TABLE_END = "<!-- realism ablation table: written by benchmarks/realism_ablation.py -->", "<!-- end of table -->"


def table_markdown(results: dict) -> str:
    """The ablation as a markdown table, one row per variant in the order of :data:`VARIANTS`."""
    head = ("| variant | change | fit steps x batch | width | fit TFLOP | fit (s, 1 thread) | "
            + " | ".join(c[1] for c in COLUMNS) + " |")
    lines = [head, "|" + "---|" * (6 + len(COLUMNS))]
    for name in [n for n in VARIANTS if n in results["variants"]]:
        v = results["variants"][name]
        cfg, head_numbers = v["config"], v["headline_mean"]
        cells = [fmt.format(head_numbers[k]) if head_numbers.get(k) is not None else "–" for k, _, fmt in COLUMNS]
        change = CHANGES.get(name, "")
        lines.append(f"| `{name}` | {change} | {v['fit_steps']} x {cfg['batch_size']} | {cfg['unet']['dim']} "
                     f"| {variant_flops(name, v) / 1e12:.0f} | {v['fit_seconds']:.0f} | " + " | ".join(cells) + " |")
    scale = results.get("scale")
    if scale:
        lines += ["", f"For scale, on the held-out windows: \"the state stays where it is\" is {scale['state_stays']:.2f} std "
                  f"away from the next state, an unrelated state {scale['unrelated_state']:.2f}."]
    return "\n".join(lines)


def _failures(headline: dict) -> list[str]:
    from torchrl_coda.realism import threshold_failures

    return threshold_failures(headline)  # the thresholds applied to the seeds' mean


def write_table(results: dict, docs: Path) -> None:
    """Rewrite the table between the markers of ``docs`` (the page must already hold them)."""
    if not docs.exists():
        return
    text = docs.read_text()
    if TABLE_START not in text or TABLE_END not in text:
        return
    before, rest = text.split(TABLE_START, 1)
    after = rest.split(TABLE_END, 1)[1]
    docs.write_text(before + TABLE_START + "\n" + table_markdown(results) + "\n" + TABLE_END + after)


def plot_ablation(results: dict, path: Path) -> None:
    """One-step state error and the lag-1 gap against fit seconds, one point per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for ax, key, label, limit in ((axes[0], "state_error", "one-step state error (data std)", 0.25),
                                  (axes[1], "lag1_max_diff", "max |lag-1 autocorrelation - data's|", 0.1)):
        for name, v in results["variants"].items():
            value = v["headline_mean"].get(key)
            if value is None:
                continue
            ax.plot(v["fit_seconds"], value, "o")
            ax.annotate(name, (v["fit_seconds"], value), fontsize=7, xytext=(3, 3), textcoords="offset points")
        if key == "state_error":
            ax.axhline(0.10, color="red", ls=":", lw=1, label="new bar 0.10")
        ax.axhline(limit, color="grey", ls=":", lw=1, label=f"old bar {limit}" if key == "state_error" else f"threshold {limit}")
        ax.set(xlabel="fit seconds (1 thread)", ylabel=label, yscale="log", title=label)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    scaling = results.get("width_scaling")
    if scaling:
        plot_compute_curve(scaling, path.with_name(path.stem + "_compute.png"), results)


def plot_compute_curve(scaling: dict, path: Path, results: dict | None = None) -> None:
    """The width lineage's state error against fit FLOPs, with its power law extrapolated to the new bar,
    and (given ``results``) every other fitted row of the standard recipe as a grey point: a lever below
    the line buys more physics per FLOP than width does."""
    import math

    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.6))
    for flops, err, width in scaling["points"]:
        ax.plot(flops, err, "o", color="C0")
        ax.annotate(f"width {width}", (flops, err), fontsize=8, xytext=(4, 4), textcoords="offset points")
    for name, v in (results or {}).get("variants", {}).items():
        standard = v["config"].get("normalizer") == "standard"
        if name in scaling["rows"] or name not in VARIANTS or "reuse" in VARIANTS[name] or not standard:
            continue
        flops, err = variant_flops(name, v), v["headline_mean"]["state_error"]
        ax.plot(flops, err, "s", color="0.5", ms=4)
        ax.annotate(name, (flops, err), fontsize=6, color="0.35", xytext=(4, -8), textcoords="offset points")
    lo = min(p[0] for p in scaling["points"])
    hi = max([lo * 2] + [f for f in scaling["flops_for"].values() if f])
    xs = [lo * (hi / lo) ** (i / 50) for i in range(51)]
    ax.plot(xs, [math.exp(scaling["log_coefficient"]) * x ** scaling["exponent"] for x in xs], "k--", lw=1,
            label=f"power law through the points: error ∝ FLOPs^{scaling['exponent']:.2f}")
    for target, color in (("0.15", "orange"), ("0.1", "red")):
        ax.axhline(float(target), color=color, ls=":", lw=1, label=f"{target} std")
    ax.set(xscale="log", yscale="log", xlabel="fit FLOPs (steps x one step's forward + backward)",
           ylabel="one-step state error (data std)", title="Replay: error against fit compute (blue: the width lineage, grey: other rows)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return os.uname().machine


def _matmul_rate(n: int = 1024, repeats: int = 5) -> float:
    a = torch.randn(n, n)
    a @ a
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ a
    return 2 * n**3 * repeats / (time.perf_counter() - t0) / 1e9


if __name__ == "__main__":
    main()
