"""The generator ablation: one change at a time on the same data, judged by the realism report.

    OMP_NUM_THREADS=1 python benchmarks/realism_ablation.py --variants obs_derived_w64 --out benchmarks/results/realism_ablation.json

Every variant fits a model on the same vault (Replay by default) from the same weight seed and
batch stream on one thread, then samples 1000 unguided windows from fixed seeds and runs
:func:`torchrl_coda.realism.realism_report` on them (physics re-simulation, reward, observation
map, temporal statistics, novelty against 5 held-out episodes). Results are appended to the JSON
as they finish (resumable: a variant already in the JSON is skipped, a fit interrupted midway
resumes from its checkpoint under ``--runs``); ``--plot`` draws the error against fit seconds.
Variants are named overrides of :data:`BASE` (``VARIANTS``); ``--list`` prints them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

from torchrl_coda import DiffusionConfig, TrajectoryDiffusion

#: the model ``mamujoco_train.py`` fitted before the ablation (width 16, 3000 x 256, all 49 channels)
BASE = {"horizon": 21, "unet": {"dim": 16}, "batch_size": 256, "lr": 1e-3, "fit_steps": 3000, "observations": "channels"}

VARIANTS: dict[str, dict] = {
    "base": {},
    # the levers the issue measured, re-measured here
    "w64": {"unet": {"dim": 64}, "fit_steps": 4000},
    # observations derived from the state by the env's map (25 channels instead of 49)
    "obs_derived_w64": {"unet": {"dim": 64}, "fit_steps": 4000, "observations": "derived"},
    # an affine normaliser instead of the CDF + logit one
    "obs_derived_w64_standard": {"unet": {"dim": 64}, "fit_steps": 4000, "observations": "derived",
                                 "normalizer": "standard"},
    # from here on, one change at a time to the best so far (derived observations, z-score, width 64)
    "std_w64_levels3": {"unet": {"dim": 64, "dim_mults": [1, 2, 4]}, "fit_steps": 4000,
                        "observations": "derived", "normalizer": "standard"},
    "std_w64_8k": {"unet": {"dim": 64}, "fit_steps": 8000, "observations": "derived", "normalizer": "standard"},
    "w64_standard": {"unet": {"dim": 64}, "fit_steps": 4000, "normalizer": "standard"},
}


def variant_config(name: str) -> tuple[DiffusionConfig, dict]:
    """The variant's ``DiffusionConfig`` and its fit settings (``fit_steps``, ``observations``)."""
    if name not in VARIANTS:
        raise SystemExit(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")
    merged = {**BASE, **VARIANTS[name]}
    merged["unet"] = {**BASE["unet"], **VARIANTS[name].get("unet", {})}
    fit = {k: merged.pop(k) for k in ("fit_steps", "observations")}
    return DiffusionConfig.from_dict(merged), fit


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
    args = p.parse_args(argv)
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
        path = Path(args.runs) / f"{args.dataset}-{name}.pt"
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
        fit_seconds = json.loads(timing.read_text())["fit_seconds"]
        windows = model.sample(args.windows, generator=torch.Generator().manual_seed(0))
        report = realism_report(windows, reference, simulator=simulator)
        results["variants"][name] = {"overrides": VARIANTS[name], "config": model.config.to_dict(),
                                     "observations": fit["observations"], "fit_steps": fit["fit_steps"],
                                     "fit_seconds": fit_seconds, "report": report.summary()}
        results["machine"] = {"cpu": _cpu_name(), "threads": 1, "matmul_gflops": _matmul_rate()}
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=1))
        print(name, json.dumps(report.headline()), f"fit {fit_seconds:.0f} s", flush=True)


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
