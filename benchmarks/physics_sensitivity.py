"""How precise must a window be to pass the physics bar? Real windows with noise, re-simulated.

    python benchmarks/physics_sensitivity.py --dataset Replay --report results/realism/Replay/realism.json \\
        --out benchmarks/results/physics_sensitivity_replay.json

The realism report's one-step state error (``physics_errors``: the simulator started in a window's
``s_t`` and stepped with its ``a_t``, against the window's own ``s_{t+1}``, in the fit data's per-dim
std) is 0 on real windows. This script adds Gaussian noise of ``eps`` x each entry's data std to real
held-out transitions (the report's own split and std) and measures the same error, for each place the
noise can sit:

- ``all``: ``s_t``, ``s_{t+1}`` and the joint action (what a generator whose every entry is off by
  ``eps`` std produces);
- ``next``: ``s_{t+1}`` only (the error is ``eps`` by construction: a check of the units);
- ``start``: ``s_t`` only, so the error is the simulator's amplification of a wrong start;
  ``start_qpos`` / ``start_qvel`` split it into the positions and the velocities;
- ``action``: the joint action only (action std units; the simulator clips to the control range);
- with ``--single-dims EPS``: ``start`` noise of ``EPS`` std in one kinematic entry of ``s_t`` at a time
  (``single_dims`` in the JSON), which says which entries a window must get most right.

The same noise draw is scaled for every ``eps``. With ``--report`` (a ``mamujoco_realism.py``
``realism.json``) it also reads the generator's measured state error and per-dim profile, and gives the
``eps`` of ``all`` noise that matches it and the ``eps`` the bar allows (log-log interpolation).
Only kinematic entries (qpos/qvel) are perturbed: the simulator does not read Ant's contact forces.
The simulator judges; nothing here generates or repairs a window.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

from torchrl_coda.data.datasets import DEFAULT_VAULT
from torchrl_coda.data.keys import TransitionKeys
from torchrl_coda.envs.mamujoco import SCENARIOS
from torchrl_coda.envs.mamujoco_physics import MuJoCoSimulator
from torchrl_coda.realism import RealismReference, RealismThresholds, held_out_split, vault_transitions
from torchrl_coda.realism.physics import known_successor, physics_errors, summarise_physics

KINDS = ("all", "next", "start", "start_qpos", "start_qvel", "action")


def perturb(flat, kind: str, eps: float, noise: dict, state_std: torch.Tensor, action_std: torch.Tensor,
            npos: int, kin: int, keys: TransitionKeys):
    """A copy of transitions ``[m]`` with ``eps`` x std of the fixed ``noise`` draw added where ``kind`` says
    (a kind of :data:`KINDS`, or ``"start_dim<d>"``: entry ``d`` of ``s_t`` alone)."""
    out = flat.clone()
    scale = torch.zeros_like(state_std)
    scale[:kin] = state_std[:kin]
    start_dims = {"all": slice(0, kin), "start": slice(0, kin), "start_qpos": slice(0, npos),
                  "start_qvel": slice(npos, kin)}
    if kind.startswith("start_dim"):
        d = int(kind.removeprefix("start_dim"))
        start_dims[kind] = slice(d, d + 1)
    if kind in start_dims:
        mask = torch.zeros_like(scale)
        mask[start_dims[kind]] = 1
        s = out.get(keys.state).double()
        out.set(keys.state, (s + eps * noise["state"] * scale * mask).to(out.get(keys.state).dtype))
    if kind in ("all", "next"):
        s = out.get(keys.next_state).double()
        out.set(keys.next_state, (s + eps * noise["next"] * scale).to(out.get(keys.next_state).dtype))
    if kind in ("all", "action"):
        a = out.get(keys.action).double()
        out.set(keys.action, (a + eps * noise["action"] * action_std).to(out.get(keys.action).dtype))
    return out


def log_interp(xs: list[float], ys: list[float], target: float) -> float | None:
    """x at which the piecewise log-log line through (xs, ys) reaches ``target`` (``None`` outside)."""
    for (x0, y0), (x1, y1) in zip(zip(xs, ys), zip(xs[1:], ys[1:])):
        if min(y0, y1) <= target <= max(y0, y1) and y0 > 0 and y1 > 0 and y0 != y1:
            t = (math.log(target) - math.log(y0)) / (math.log(y1) - math.log(y0))
            return math.exp(math.log(x0) + t * (math.log(x1) - math.log(x0)))
    return None


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="2halfcheetah", choices=sorted(SCENARIOS), help="(default: %(default)s)")
    p.add_argument("--vault", default=DEFAULT_VAULT, help="vault folder (default: %(default)s)")
    p.add_argument("--dataset", default="Replay", help="vault uid (default: %(default)s)")
    p.add_argument("--held-out-episodes", type=int, default=5, help="the report's hold-out (default: %(default)s)")
    p.add_argument("--horizon", type=int, default=21, help="window length of the report (default: %(default)s)")
    p.add_argument("--transitions", type=int, default=3000,
                   help="held-out transitions re-simulated per setting, evenly spaced (default: %(default)s)")
    p.add_argument("--eps", type=float, nargs="+", default=[0.01, 0.02, 0.05, 0.1, 0.2],
                   help="noise levels in data std (default: %(default)s)")
    p.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS, help="(default: all of them)")
    p.add_argument("--single-dims", type=float, default=None, metavar="EPS",
                   help="also perturb one kinematic entry of s_t at a time by EPS std (default: not run)")
    p.add_argument("--report", default=None, help="a realism.json whose generator to place on the curve (default: none)")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise draw (default: %(default)s)")
    p.add_argument("--out", required=True, help="JSON to write (a PNG beside it)")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    keys = TransitionKeys()
    task, conf = SCENARIOS[a.scenario]
    fit, held = held_out_split(vault_transitions(a.vault, a.dataset), a.held_out_episodes)
    reference = RealismReference.from_transitions(fit, held, a.horizon, bank_windows=10, statistic_windows=10)
    sim = MuJoCoSimulator(task, conf)
    windows = reference.held_out_windows.reshape(-1)
    windows = windows[known_successor(windows)]
    flat = windows[torch.linspace(0, windows.shape[0] - 1, min(a.transitions, windows.shape[0])).round().long()]
    state_std = reference.state_std.double()
    action_std = fit.get(keys.action).double().std(0).clamp_min(1e-6)
    npos, kin = sim.nq - sim.skip, sim.kinematic_dim
    g = torch.Generator().manual_seed(a.seed)
    noise = {"state": torch.randn(flat.shape[0], state_std.numel(), generator=g, dtype=torch.float64),
             "next": torch.randn(flat.shape[0], state_std.numel(), generator=g, dtype=torch.float64),
             "action": torch.randn(*flat.get(keys.action).shape, generator=g, dtype=torch.float64)}
    summarise = lambda e: summarise_physics(e, reference.reward_std, reference.state_constant, kin)  # noqa: E731
    t0 = time.perf_counter()
    floor = summarise(physics_errors(flat, sim, state_std, keys))
    sim_seconds = time.perf_counter() - t0
    results = {}
    for kind in a.kinds:
        rows = []
        for eps in a.eps:
            s = summarise(physics_errors(perturb(flat, kind, eps, noise, state_std, action_std, npos, kin, keys),
                                         sim, state_std, keys))
            rows.append({"eps": eps, "state_error": s["state_error_rms"], "gain": s["state_error_rms"] / eps,
                         "per_dim": s["state_error_per_dim"], "worst_dim": s["state_error_worst_dim"],
                         "reward_error_rel": s["reward_error_rel"], "reward_bias_rel": s["reward_bias_rel"]})
            print(f"{kind:>10} eps {eps:<5} state error {s['state_error_rms']:.4f} (x{s['state_error_rms'] / eps:.2f}), "
                  f"worst dim {s['state_error_worst_dim']} {s['state_error_max_dim']:.3f}, reward {s['reward_error_rel']:.4f}",
                  flush=True)
        results[kind] = rows
    single = None
    if a.single_dims is not None:
        single = {"eps": a.single_dims, "state_error": [], "worst_dim": []}
        for d in range(kin):
            s = summarise(physics_errors(perturb(flat, f"start_dim{d}", a.single_dims, noise, state_std, action_std,
                                                 npos, kin, keys), sim, state_std, keys))
            single["state_error"].append(s["state_error_rms"])
            single["worst_dim"].append(s["state_error_worst_dim"])
            print(f"s_t[{d}] alone, eps {a.single_dims}: state error {s['state_error_rms']:.4f}, "
                  f"worst dim {s['state_error_worst_dim']}", flush=True)
    bar = RealismThresholds.for_scenario(a.scenario).state_error
    out = {"command": " ".join(["benchmarks/physics_sensitivity.py", *(sys.argv[1:] if argv is None else argv)]),
           "scenario": a.scenario, "vault": Path(a.vault).name, "dataset": a.dataset, "transitions": int(flat.shape[0]),
           "kinematic_dim": kin, "position_dim": npos, "floor": floor["state_error_rms"],
           "seconds_per_transition": sim_seconds / flat.shape[0], "bar": bar, "results": results,
           "single_dims": single}
    if "all" in results:
        xs, ys = [r["eps"] for r in results["all"]], [r["state_error"] for r in results["all"]]
        out["eps_at_bar"] = log_interp(xs, ys, bar)
    if a.report:
        rep = json.loads(Path(a.report).read_text())
        gen = {"report": a.report, "state_error": rep["synthetic_mean"]["state_error"],
               "per_dim": rep["synthetic"]["physics"]["state_error_per_dim"]}
        if "all" in results:
            gen["eps_equivalent"] = log_interp(xs, ys, gen["state_error"])
        out["generator"] = gen
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    plot(out, Path(a.out).with_suffix(".png"))
    print(json.dumps({k: v for k, v in out.items() if k != "results"}, indent=1))
    return out


def plot(out: dict, path: Path) -> None:
    """Left: state error against noise per kind, with the bar and the generator; right: per-dim profiles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 4.5))
    for kind, rows in out["results"].items():
        ax.loglog([r["eps"] for r in rows], [r["state_error"] for r in rows], "o-", label=kind)
    ax.axhline(out["bar"], color="k", ls="--", lw=1, label=f"bar {out['bar']}")
    gen = out.get("generator")
    if gen:
        ax.axhline(gen["state_error"], color="r", ls=":", lw=1, label=f"generator {gen['state_error']:.3f}")
    ax.set_xlabel("noise (data std per entry)")
    ax.set_ylabel("one-step state error (data std)")
    ax.set_title(f"{out['scenario']} {out['dataset']}: real windows plus noise, re-simulated")
    ax.legend(fontsize=8)
    dims = range(out["kinematic_dim"])
    nan = lambda v: [float("nan") if x is None else x for x in v[: out["kinematic_dim"]]]  # noqa: E731
    if "all" in out["results"]:
        rows = out["results"]["all"]
        target = gen["state_error"] if gen else out["bar"]
        row = min(rows, key=lambda r: abs(math.log(r["state_error"] / target)))
        bx.plot(dims, nan(row["per_dim"]), "o-", label=f"all noise, eps {row['eps']}")
    if "start" in out["results"]:
        row = out["results"]["start"][len(out["results"]["start"]) // 2]
        bx.plot(dims, nan(row["per_dim"]), "s--", label=f"start noise only, eps {row['eps']}")
    if gen:
        bx.plot(dims, nan(gen["per_dim"]), "r^-", label="generator (seed 0)")
    bx.set_xlabel("state dim")
    bx.set_ylabel("RMS error (data std)")
    bx.set_title("per-dim one-step error")
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
