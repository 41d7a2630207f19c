"""What the failed evaluation episodes of finished MaMuJoCo runs are, and how far from the data they lie.

    python examples/mamujoco_stall_anatomy.py \\
        --runs runs/grid/2halfcheetah/Replay/maddpg_bc-none/seed0 runs/grid/2halfcheetah/Replay/maddpg_bc-coda-auto-knee/seed0 \\
        --episodes 20 --out results/grid/stall_anatomy.json

For each run folder (``checkpoint.pt`` and ``summary.json`` of ``examples/mamujoco_train.py``) the
final actor replays the run's own evaluation episodes (seeds ``eval_seed + k``, deterministic, the
hidden state carried, exactly as the run's final evaluation), and each episode is classified
(:mod:`torchrl_coda.train.mamujoco.stalls`):

* ``failed``: return below 10 % of the dataset mean (the summary's definition);
* ``static``: its last 100 states are one state (every entry within ``--tol``): a closed-loop fixed
  point, the body held still by a constant action; ``settle_step`` is when it locked in.

Then every static end state, the first 25 states of every episode (getting going from rest) and, for
scale, states of the episodes that did not fail (every 50th step) are measured against the nearest row of the run's dataset and, for a run with synthetic data,
of its last synthetic pool (RMS over state entries, in units of the data's per-entry std).

With ``--handoff-arm`` (e.g. ``maddpg_bc-none``) the same episodes are played once more with the
same seed's run of that arm driving the first ``--handoff-steps`` steps and the run's own actor the
rest (:class:`~torchrl_coda.train.mamujoco.stalls.HandoffPolicy`; both GRUs watch every step). A run
whose failures vanish when it is handed a body already in motion fails at getting going.

Writes ``--out`` (JSON: per run, every episode's return, class, settle step and distances, the fixed
points found and the action held there) and a PNG beside it: per run, each episode's motion
``max_j |s_t - s_{t-1}|_j`` (the largest in each block of 5 steps) against the step, failed episodes
in red.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from torchrl_coda.checkpoint import atomic_write_json, load_checkpoint
from torchrl_coda.cli import ArgumentParser, user_errors
from torchrl_coda.data.datasets import open_vault
from torchrl_coda.modules.gru_actor import GRUActor, GRUActorConfig
from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, make_env
from torchrl_coda.train.mamujoco.diagnostics import rollout_returns
from torchrl_coda.train.mamujoco.stalls import HandoffPolicy, episode_anatomy, nearest_row_distance
from torchrl_coda.train.mamujoco.summary import FAILED_FRACTION, dataset_mean_return

ACTOR_PREFIX = "actor_network_params."  # the actor's weights inside the loss module's state_dict
SCALE_EVERY = 50  # every 50th state of a non-failed episode: the on-policy distance for scale
MOTION_BLOCK = 5  # the motion curve is kept as the largest step change in each block of 5 steps (keeps its spikes)
START_STEPS = 25  # the first 25 steps of every episode: "getting going", measured against the data and the pool


def load_final_actor(run: Path) -> tuple[GRUActor, MaMuJoCoTrainConfig, dict]:
    """The run's final actor (from ``checkpoint.pt``), its config and the checkpoint itself."""
    ckpt, summary_path = run / "checkpoint.pt", run / "summary.json"
    if not ckpt.exists() or not summary_path.exists():
        raise ValueError(f"{run} is not a finished run: it needs checkpoint.pt and summary.json")
    summary = json.loads(summary_path.read_text())
    if not summary.get("finished"):
        raise ValueError(f"{run}'s summary.json says the run has not finished")
    state = load_checkpoint(ckpt, map_location="cpu")
    cfg = MaMuJoCoTrainConfig(**{**state["config"], "device": "cpu"})
    (n, o), a = summary["sizes"]["observation"], summary["sizes"]["action"][-1]
    actor = GRUActor(GRUActorConfig(n, o, a))
    weights = {k[len(ACTOR_PREFIX):]: v for k, v in state["loss"].items() if k.startswith(ACTOR_PREFIX)}
    actor.load_state_dict(weights, strict=True)
    return actor.eval(), cfg, state


def play(policy, cfg: MaMuJoCoTrainConfig, episodes: int, primer_of: GRUActor | None = None) -> list[dict]:
    """The run's evaluation episodes under ``policy``: each one's return, states ``[T, S]`` and joint actions
    ``[T, N, A]``. ``primer_of``: the GRU actor whose hidden state the env carries (the run's own evaluation)."""
    env = make_env(cfg, seed=cfg.eval_seed)
    if primer_of is not None:
        env.append_transform(primer_of.make_tensordict_primer())
    with set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(False):
        returns, rollouts = rollout_returns(env, policy, episodes)
    env.close()
    return [{"return": r, "states": ro["state"].double(), "actions": ro["agent", "action"].double()}
            for r, ro in zip(returns, rollouts)]


def _block_max(motion: torch.Tensor) -> list[float]:
    """The largest value of each block of ``MOTION_BLOCK`` steps, to 3 significant digits (the JSON stays small)."""
    pad = (-len(motion)) % MOTION_BLOCK
    blocks = torch.cat([motion, motion.new_zeros(pad)]).reshape(-1, MOTION_BLOCK).amax(-1)
    return [float(f"{v:.3g}") for v in blocks.tolist()]


def _median(x: torch.Tensor) -> float | None:
    return float(x.median()) if x.numel() else None


def anatomy_of_run(run: Path, episodes: int, tol: float, reference_cache: dict, handoff_arm: str | None = None,
                   handoff_steps: int = 100) -> dict:
    """One run's record: every episode's class, its fixed points and their distances (module docstring)."""
    actor, cfg, ckpt = load_final_actor(run)
    key = (str(cfg.vault), cfg.dataset)
    if key not in reference_cache:
        data = open_vault(cfg.vault, cfg.dataset)
        rows = data.storage.get(torch.arange(len(data)))["state"].double()
        reference_cache[key] = (rows, rows.std(0), dataset_mean_return(cfg.vault, cfg.dataset))
    rows, std, ref_return = reference_cache[key]
    pool = (ckpt.get("transform") or {}).get("windows")
    pool_rows = None if pool is None else pool["state"].double().reshape(-1, rows.shape[-1])
    played = play(actor, cfg, episodes, primer_of=actor)
    line = FAILED_FRACTION * ref_return if ref_return else None
    eps, fixed, scale_states = [], [], []
    start_states = torch.cat([e["states"][:START_STEPS] for e in played])
    for k, e in enumerate(played):
        anat = episode_anatomy(e["states"], tol=tol)
        failed = line is not None and e["return"] < line
        entry = {"k": k, "return": e["return"], "failed": failed, "static": anat["static"],
                 "settle_step": anat["settle_step"], "tail_motion": anat["tail_motion"], "length": len(e["states"])}
        if anat["static"]:
            s_end = e["states"][-1]
            entry["final_state"] = anat["final_state"]
            entry["held_action"] = e["actions"][-1].tolist()
            fixed.append(s_end)
        elif not failed:
            scale_states.append(e["states"][::SCALE_EVERY])
        entry["motion"] = _block_max((e["states"][1:] - e["states"][:-1]).abs().amax(-1))
        eps.append(entry)
    fixed_t = torch.stack(fixed) if fixed else torch.zeros(0, rows.shape[-1], dtype=torch.float64)
    scale_t = torch.cat(scale_states) if scale_states else torch.zeros(0, rows.shape[-1], dtype=torch.float64)
    d_fixed_data = nearest_row_distance(fixed_t, rows, std)
    d_scale_data = nearest_row_distance(scale_t, rows, std)
    d_fixed_pool = nearest_row_distance(fixed_t, pool_rows, std) if pool_rows is not None else None
    d_start_data = nearest_row_distance(start_states, rows, std)
    d_start_pool = nearest_row_distance(start_states, pool_rows, std) if pool_rows is not None else None
    d_scale_pool = nearest_row_distance(scale_t, pool_rows, std) if pool_rows is not None else None
    for i, entry in enumerate(e for e in eps if e["static"]):  # the static episodes, in the order of `fixed`
        entry["nearest_data_row_std"] = float(d_fixed_data[i])
        entry["nearest_pool_row_std"] = None if d_fixed_pool is None else float(d_fixed_pool[i])
    distinct = []  # fixed points up to 10 tol: one pose per cluster
    for s in fixed:
        if not any(float((s - d).abs().max()) <= 10 * tol for d in distinct):
            distinct.append(s)
    failed_n = sum(e["failed"] for e in eps)
    handoff = None
    lead_run = None if handoff_arm is None else run.parent.parent / handoff_arm / run.name  # same seed, lead arm
    if lead_run is not None and lead_run.resolve() != run.resolve():  # a run of the lead arm itself: no handoff
        lead, _, _ = load_final_actor(lead_run)
        led = play(HandoffPolicy(lead, actor, handoff_steps), cfg, episodes)
        handoff = {"lead": str(lead_run), "steps": handoff_steps, "returns": [e["return"] for e in led],
                   "failed": sum(line is not None and e["return"] < line for e in led),
                   "static": sum(episode_anatomy(e["states"], tol=tol)["static"] for e in led)}
    return {
        "run": str(run), "method": cfg.method, "guidance_scale": cfg.guidance_scale,
        "seed": cfg.seed, "update": int(ckpt["step"]), "episodes": episodes, "dataset_mean_return": ref_return,
        "failed": failed_n, "static": sum(e["static"] for e in eps),
        "failed_and_static": sum(e["failed"] and e["static"] for e in eps),
        "fixed_points": [s.tolist() for s in distinct],
        "median_settle_step": _median(torch.tensor([float(e["settle_step"]) for e in eps if e["static"]])),
        "fixed_point_nearest_data_row_std": _median(d_fixed_data),
        "fixed_point_nearest_pool_row_std": None if d_fixed_pool is None else _median(d_fixed_pool),
        "start_nearest_data_row_std": _median(d_start_data),
        "start_nearest_pool_row_std": None if d_start_pool is None else _median(d_start_pool),
        "on_policy_nearest_data_row_std": _median(d_scale_data),
        "on_policy_nearest_pool_row_std": None if d_scale_pool is None else _median(d_scale_pool),
        "handoff": handoff,
        "episodes_detail": eps,
    }


def _plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    fig, axes = plt.subplots(n, 1, figsize=(7, 1.7 * n), squeeze=False, sharex=True)
    for ax, r in zip(axes[:, 0], results):
        for e in r["episodes_detail"]:
            steps = [MOTION_BLOCK * i for i in range(len(e["motion"]))]
            ax.semilogy(steps, [max(m, 1e-9) for m in e["motion"]], color="tab:red" if e["failed"] else "tab:blue",
                        lw=0.6, alpha=0.6)
        name = Path(r["run"]).parent.name + "/" + Path(r["run"]).name
        ax.set_title(f"{name}: {r['failed']}/{r['episodes']} failed, {r['failed_and_static']} of them at a fixed point",
                     fontsize=9)
        ax.set_ylabel(f"max |s_t - s_(t-1)|\nper {MOTION_BLOCK} steps", fontsize=8)
    axes[-1, 0].set_xlabel("step (red: failed episode)")
    fig.tight_layout()
    fig.savefig(path, dpi=64)
    plt.close(fig)


def main(argv=None) -> dict:
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", required=True, help="finished run folders of examples/mamujoco_train.py "
                   "(required)")
    p.add_argument("--episodes", type=int, default=10,
                   help="evaluation episodes per run, seeds eval_seed + k (default: 10)")
    p.add_argument("--tol", type=float, default=1e-3,
                   help="an episode is static when its last 100 states are within this of its last (default: 1e-3)")
    p.add_argument("--handoff-arm", default=None,
                   help="also play each run with the same seed's run of this arm (a sibling folder, e.g. "
                   "maddpg_bc-none) acting for the first --handoff-steps steps (default: no handoff)")
    p.add_argument("--handoff-steps", type=int, default=100,
                   help="steps the --handoff-arm actor drives before the run's own (default: 100)")
    p.add_argument("--out", required=True, help="JSON path; the PNG is written beside it (required)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.handoff_steps < 0:
        p.error(f"--handoff-steps must be >= 0, got {args.handoff_steps}")
    if args.tol < 0:
        p.error(f"--tol must be >= 0, got {args.tol}")
    torch.set_num_threads(1)
    cache: dict = {}
    results = []
    for run in args.runs:
        r = anatomy_of_run(Path(run), args.episodes, args.tol, cache, args.handoff_arm, args.handoff_steps)
        print(f"{run}: {r['failed']}/{r['episodes']} failed, {r['failed_and_static']} at a fixed point "
              f"(median settle step {r['median_settle_step']}); fixed point to nearest data row "
              f"{r['fixed_point_nearest_data_row_std']} std, pool {r['fixed_point_nearest_pool_row_std']}; "
              f"first {START_STEPS} steps {r['start_nearest_data_row_std']} / {r['start_nearest_pool_row_std']}; "
              f"on-policy states {r['on_policy_nearest_data_row_std']} / {r['on_policy_nearest_pool_row_std']}"
              + (f"; handed over after {r['handoff']['steps']} steps: {r['handoff']['failed']} failed"
                 if r["handoff"] else ""), flush=True)
        results.append(r)
    out = {"episodes": args.episodes, "tol": args.tol, "runs": results}
    path = Path(args.out)
    atomic_write_json(path, out, indent=None)
    _plot(results, path.with_suffix(".png"))
    return out


if __name__ == "__main__":
    with user_errors():
        main()
