"""Tables and plots of the MaMuJoCo comparison from the runs' ``summary.json`` files.

:func:`collect_runs` reads every finished run under a root; :func:`summarise` groups them by
(dataset, learner, method) into mean ± standard error over seeds of the final evaluation return
(each seed's own mean over its evaluation episodes), learning curves, and the CODA diagnostics
(on-policy log-likelihood of the synthetic pool, critic values on real vs synthetic rows), read at the
last evaluation or at a given update (``at=``, e.g. to compare 10k-update runs with the first half of
20k-update runs). The learner diagnostics sit beside them: the critic's mean ``Q`` on dataset and on
policy actions over training against the dataset's Monte-Carlo discounted return-to-go (what a
converged critic of the behaviour data would give), and the fraction of evaluation episodes that
fail (return below 10 % of the dataset mean). Runs are grouped by scenario and dataset
(``"2halfcheetah/Replay"``: :func:`group_of`), then by arm (learner, method and, for CODA, the
guidance scale), and :func:`paired_differences` compares arms over matched seeds.
``train/mamujoco/summary_tables.py`` renders the result as Markdown, ``train/mamujoco/summary_plots.py`` as figures.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

from torchrl_coda.checkpoint import read_json_or_none
from torchrl_coda.train.mamujoco.config import arm_name, is_adaptive
from torchrl_coda.train.mamujoco.lambda_rules import rule_replay
from torchrl_coda.train.mamujoco.paired import paired_difference, seeds_to_finals

__all__ = ["collect_runs", "mean_se", "dataset_mean_return", "discounted_return_to_go", "dataset_q_reference", "summarise",
           "paired_differences", "failure_split", "arm_of", "arm_label", "arms_present", "datasets_of", "group_of", "scenario_of",
           "binding_reason", "lambda_binding"]

GAMMA = 0.99  # MADDPGBCConfig.gamma: the discount of the critic the Monte-Carlo reference is compared with
FAILED_FRACTION = 0.1  # an evaluation episode "fails" below this fraction of the dataset mean return (a stall)

ARM_ORDER = ("maddpg_bc-none", "maddpg_bc-diffusion", "maddpg_bc-coda-auto", "maddpg_bc-coda-auto-knee",
             "maddpg_bc-coda-0.6", "bc-none")
COLOURS = {"maddpg_bc-none": "tab:green", "maddpg_bc-diffusion": "tab:orange", "maddpg_bc-coda-auto": "tab:blue",
           "maddpg_bc-coda-auto-knee": "tab:cyan", "maddpg_bc-coda-0.6": "tab:purple", "bc-none": "tab:gray"}
METHOD_LABELS = {
    ("maddpg_bc", "none"): "MADDPG+BC",
    ("maddpg_bc", "diffusion"): "+ unconditional diffusion",
    ("maddpg_bc", "coda"): "+ CODA",
    ("bc", "none"): "BC only",
}
# the comparisons the table reports as paired differences (a − b over matched seeds); the first is the
# comparison's primary one, named in advance: CODA at the paper's λ against unconditional diffusion
PAIRS = (("maddpg_bc-coda-0.6", "maddpg_bc-diffusion"), ("maddpg_bc-coda-auto", "maddpg_bc-none"), ("maddpg_bc-coda-0.6", "maddpg_bc-none"),
         ("maddpg_bc-diffusion", "maddpg_bc-none"), ("maddpg_bc-coda-auto", "maddpg_bc-coda-0.6"),
         ("maddpg_bc-coda-auto", "maddpg_bc-diffusion"), ("maddpg_bc-coda-auto-knee", "maddpg_bc-none"),
         ("maddpg_bc-coda-auto-knee", "maddpg_bc-coda-0.6"), ("maddpg_bc-coda-auto-knee", "maddpg_bc-diffusion"),
         ("maddpg_bc-coda-auto-knee", "maddpg_bc-coda-auto"))
POOL_REALISM_KEYS = ("state_error", "reward_error_rel", "observation_mismatch")


def arm_of(run: dict) -> str:
    """A run's arm (:func:`~torchrl_coda.train.mamujoco.arm_name`): recorded, or rebuilt from its config."""
    if run.get("arm"):
        return run["arm"]
    return arm_name(run["learner"], run["method"], run.get("config", {}).get("guidance_scale", "0.6"))


def arm_label(arm: str) -> str:
    """``"+ CODA (λ auto)"``, ``"+ CODA (λ = 0.6)"``, ``"MADDPG+BC"``, ..."""
    learner, method, *scale = arm.split("-", 2)
    label = METHOD_LABELS.get((learner, method), f"{learner}-{method}")
    if scale:
        label += f" (λ {scale[0].replace('-', ', ')})" if is_adaptive(scale[0]) else f" (λ = {scale[0]})"
    return label


def scenario_of(run: dict) -> str:
    """A run's scenario (runs recorded before the field existed were 2HalfCheetah)."""
    return run.get("config", {}).get("scenario", "2halfcheetah")


def group_of(run: dict) -> str:
    """``"<scenario>/<dataset>"``: the summary's group (dataset names repeat across scenarios)."""
    return f"{scenario_of(run)}/{run['dataset']}"


def collect_runs(root: str | Path) -> list[dict]:
    """Every finished run's summary under ``root`` (``<root>/<scenario>/<dataset>/<arm>/seed<k>/summary.json``,
    :func:`~torchrl_coda.train.mamujoco.run_dir`; folders of the older ``<root>/<dataset>/<arm>/seed<k>``
    layout are read too)."""
    runs = []
    for path in sorted(Path(root).glob("**/seed*/summary.json")):
        s = read_json_or_none(path, "the run is left out (re-run it to rewrite its summary)")
        if s is not None and s.get("finished"):
            s["path"] = str(path.parent)
            s["finished_at"] = path.stat().st_mtime  # the summary is written when the run ends
            runs.append(s)
    return runs


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error ``std(ddof=1) / sqrt(n)`` (``nan`` s.e. for one value)."""
    n = len(values)
    if n == 0:
        return math.nan, math.nan
    m = sum(values) / n
    if n == 1:
        return m, math.nan
    var = sum((v - m) ** 2 for v in values) / (n - 1)
    return m, math.sqrt(var / n)


def dataset_mean_return(vault: str | Path, uid: str) -> float | None:
    """The dataset's mean episode return: its data card (``<vault>/<uid>.json``) or, without one, the vault."""
    card = Path(vault) / f"{uid}.json"
    if card.exists():
        return float(json.loads(card.read_text())["return_mean"])
    if not (Path(vault) / uid).exists():
        return None
    from torchrl_coda.data.vault import episode_returns, load_vault

    return float(episode_returns(load_vault(vault, uid)).mean())


def discounted_return_to_go(reward, episode, terminated, gamma: float = GAMMA):
    """``G_t = r_t + γ G_{t+1}`` within each episode (0 after its last stored step or a terminal).

    Args:
        reward: ``[T]`` team reward of each transition.
        episode: ``[T]`` episode id (rows of one episode contiguous, in time order).
        terminated: ``[T]`` bool.

    Returns:
        ``[T]`` float64 tensor. A critic trained by bootstrapping on the behaviour data converges to
        about this on dataset actions (slightly above at time-limit ends, which it bootstraps through).
    """
    import torch

    r = reward.reshape(-1).double().tolist()
    ep = episode.reshape(-1).tolist()
    term = terminated.reshape(-1).bool().tolist()
    g, out = 0.0, [0.0] * len(r)
    for t in range(len(r) - 1, -1, -1):
        if t == len(r) - 1 or ep[t + 1] != ep[t] or term[t]:
            g = 0.0
        g = r[t] + gamma * g
        out[t] = g
    return torch.tensor(out, dtype=torch.float64)


def dataset_q_reference(vault: str | Path, uid: str, gamma: float = GAMMA) -> float | None:
    """Mean discounted return-to-go over the dataset's transitions (the scale a converged critic reaches)."""
    if not (Path(vault) / uid).exists():
        return None
    from torchrl_coda.data.vault import EPISODE, load_vault

    td = load_vault(vault, uid)
    reward = td.get(("next", "agent", "reward")).reshape(td.shape[0], -1).mean(-1)
    terminated = td.get(("next", "terminated")).reshape(td.shape[0], -1).any(-1)
    return float(discounted_return_to_go(reward, td.get(EPISODE), terminated, gamma).mean())


def _tail_mean(history: list[dict], key: str, frac: float = 0.25) -> float | None:
    pts = [h[key] for h in history if key in h]
    if not pts:
        return None
    k = max(1, int(len(pts) * frac))
    return sum(pts[-k:]) / k


def _eval_at(run: dict, at: int | None) -> dict | None:
    if at is None:
        return run["evals"][-1] if run.get("evals") else None
    return next((e for e in run.get("evals", []) if e["step"] == at), None)


def _until(run: dict, at: int | None) -> dict:
    """The run with its logs cut at update ``at``."""
    if at is None:
        return run
    return {**run, "history": [h for h in run["history"] if h["step"] <= at],
            "evals": [e for e in run["evals"] if e["step"] <= at],
            "refreshes": [e for e in run.get("refreshes", []) if e.get("step", 0) <= at]}


def _critic_curve(rs: Sequence[dict], every: int = 500) -> list[dict]:
    """Mean over seeds of ``q_data`` / ``q_policy`` at every ``every``-th logged update."""
    by_step: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rs:
        for h in r["history"]:
            if h["step"] % every == 0 and "q_data" in h:
                for k in ("q_data", "q_policy"):
                    by_step[h["step"]][k].append(h[k])
    return [{"step": st, **{k: sum(v) / len(v) for k, v in d.items()}, "n": len(d["q_data"])}
            for st, d in sorted(by_step.items())]


def summarise(runs: Sequence[dict], at: int | None = None, q_reference: bool = True) -> dict:
    """Group runs by scenario and dataset (:func:`group_of`), then arm (learner, method and CODA's λ): return mean ± s.e., curves,
    diagnostics (with the synthetic pools' realism), and the paired differences of :data:`PAIRS`.

    Args:
        runs: from :func:`collect_runs`.
        at: read every run at its evaluation of update ``at`` (runs without one are left out and
            counted in ``"left_out"``); ``None``: each run's last evaluation.
        q_reference: also compute each dataset's Monte-Carlo return-to-go (reads the vault).
    """
    groups: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    left_out = defaultdict(int)
    for r in runs:
        name = arm_of(r)
        final = _eval_at(r, at)
        if final is None:
            left_out[f"{group_of(r)}/{name}"] += 1
            continue
        groups[group_of(r)][name].append({**_until(r, at), "_final": final})
    out = {}
    for group, by_method in groups.items():
        any_run = next(iter(by_method.values()))[0]
        vault, ds = any_run["config"]["vault"], any_run["dataset"]
        ref = dataset_mean_return(vault, ds)
        entry = {"scenario": scenario_of(any_run), "dataset": ds, "dataset_mean_return": ref, "at_update": at,
                 "q_monte_carlo": dataset_q_reference(vault, ds) if q_reference else None, "methods": {}}
        for name, rs in sorted(by_method.items()):
            finals = [r["_final"]["mean"] for r in rs]
            episodes = [x for r in rs for x in r["_final"].get("returns", [])]
            m, se = mean_se(finals)
            steps = sorted({e["step"] for r in rs for e in r["evals"]})
            curve = []
            for st in steps:
                vals = [e["mean"] for r in rs for e in r["evals"] if e["step"] == st]
                cm, cse = mean_se(vals)
                curve.append({"step": st, "mean": cm, "se": cse, "n": len(vals)})
            diag = {
                "q_data_real": _tail_mean_all(rs, "q_data_real"),
                "q_data_synthetic": _tail_mean_all(rs, "q_data_synthetic"),
                "q_data": _tail_mean_all(rs, "q_data"),
                "q_policy": _tail_mean_all(rs, "q_policy"),
                "pool_logp": _refresh_mean(rs, "pool_logp"),
                **_fresh_and_stale(rs),
                "real_logp": _refresh_mean(rs, "real_logp"),
                "guidance_scales": sorted({str(r["config"]["guidance_scale"]) for r in rs}),
                "chosen_guidance_scales": _refresh_values(rs, "guidance_scale"),
                "lambda_binding": lambda_binding([e for r in rs for e in r.get("refreshes", [])]),
                "lambda_rule_replay": rule_replay([e for r in rs for e in r.get("refreshes", [])]),
                "pool_realism": {k: _pool_realism_mean(rs, k) for k in POOL_REALISM_KEYS},
                "failed_episode_fraction": (sum(x < FAILED_FRACTION * ref for x in episodes) / len(episodes)
                                            if ref and episodes else None),
                "median_episode_return": sorted(episodes)[len(episodes) // 2] if episodes else None,
                **_episode_ends(rs),
                **_on_policy_value_error(rs),
            }
            last_q = [next((h["q_data"] for h in reversed(r["history"]) if "q_data" in h), None) for r in rs]
            last_q = [q for q in last_q if q is not None]
            if last_q and entry["q_monte_carlo"]:
                diag["final_q_data_over_monte_carlo"] = sum(last_q) / len(last_q) / entry["q_monte_carlo"]
            secs = [r["seconds"] for r in rs]
            entry["methods"][name] = {
                "label": arm_label(name),
                "seeds": [r["seed"] for r in rs],
                "final_returns": finals,
                "episode_returns": [r["_final"].get("returns", []) for r in rs],
                "episodes_per_seed": sorted({len(r["_final"].get("returns", [])) for r in rs}),
                "mean": m,
                "se": se,
                "fraction_of_dataset_mean": (m / ref) if ref else None,
                "updates": sorted({r["config"]["updates"] for r in rs}),
                "curve": curve,
                "critic_curve": _critic_curve(rs),
                "diagnostics": diag,
                "seconds_mean": {k: sum(s.get(k) or 0.0 for s in secs) / len(secs)
                                 for k in ("train", "eval", "generation", "pool_realism", "updates_per_s",
                                           "generation_fraction_of_train")},
                "seconds_total": sum(_run_seconds(r) for r in rs),
                "commits": sorted({str((r.get("code") or {}).get("commit")) for r in rs}),
            }
        entry["paired"] = paired_differences(entry["methods"], ref)
        entry["time"] = _time_of([r for rs in by_method.values() for r in rs])
        out[group] = entry
    if left_out:
        out["_left_out"] = dict(left_out)
    return out


def paired_differences(methods: dict, dataset_mean: float | None = None, pairs=PAIRS) -> list[dict]:
    """``a − b`` of final returns over the seeds both arms ran, for each pair of :data:`PAIRS` present,
    with its 95 % t interval (:func:`~torchrl_coda.train.mamujoco.paired.paired_difference`) and, given the
    dataset's mean return, the same as a fraction of it."""
    out = []
    for a, b in pairs:
        if a not in methods or b not in methods:
            continue
        d = paired_difference(seeds_to_finals(methods[a]["seeds"], methods[a]["final_returns"]),
                              seeds_to_finals(methods[b]["seeds"], methods[b]["final_returns"]))
        frac = {k: d[k] / dataset_mean if dataset_mean else None for k in ("mean", "ci_low", "ci_high")}
        out.append({"a": a, "b": b, "label": f"{arm_label(a)} − {arm_label(b)}", **d,
                    "fraction_of_dataset_mean": frac, **failure_split(methods[a], methods[b], dataset_mean)})
    return out


def _failed_and_running(episodes: Sequence[float], threshold: float) -> tuple[float, float | None]:
    """One seed's final episodes: the share that failed (below ``threshold``) and the mean of the rest."""
    running = [x for x in episodes if x >= threshold]
    return 1 - len(running) / len(episodes), (sum(running) / len(running) if running else None)


def failure_split(arm_a: dict, arm_b: dict, dataset_mean: float | None) -> dict:
    """Split a paired difference ``a − b`` into its two parts, each over matched seeds with its t interval.

    A seed's mean return is ``(1 − f) · r + f · r_failed``, where ``f`` is the share of its final episodes
    that failed (below :data:`FAILED_FRACTION` of the dataset mean), ``r`` the mean of those that ran and
    ``r_failed`` (near 0) the mean of those that failed. ``"failed_share"`` is the paired difference of ``f``; ``"running_mean"``
    that of ``r`` (over the seeds where both arms ran at least one episode). Empty without the dataset's
    mean or the per-episode returns."""
    if not dataset_mean:
        return {}
    threshold = FAILED_FRACTION * dataset_mean
    failed, running = [], []  # per arm: seed → failed share, seed → mean of the episodes that ran
    for arm in (arm_a, arm_b):
        split = {s: _failed_and_running(e, threshold)
                 for s, e in zip(arm["seeds"], arm.get("episode_returns", [])) if e}
        if not split:
            return {}
        failed.append({s: f for s, (f, _) in split.items()})
        running.append({s: r for s, (_, r) in split.items() if r is not None})
    return {"failed_share": paired_difference(*failed), "running_mean": paired_difference(*running)}


def pair_of(entry: dict, a: str, b: str) -> dict | None:
    """The paired difference ``a − b`` of a summary group (:func:`paired_differences`), or ``None``."""
    return next((p for p in entry.get("paired", []) if p["a"] == a and p["b"] == b), None)


def _episode_ends(rs: Sequence[dict]) -> dict:
    """Over the final evaluation episodes of ``rs``: the share that the task ended (``terminated``, e.g.
    an unhealthy Ant, as opposed to the time limit) and the mean episode length; ``None`` for runs
    that did not record them."""
    terminated = [t for r in rs for t in r["_final"].get("terminated", [])]
    lengths = [n for r in rs for n in r["_final"].get("lengths", [])]
    return {"terminated_episode_fraction": sum(terminated) / len(terminated) if terminated else None,
            "mean_episode_length": sum(lengths) / len(lengths) if lengths else None}


def _run_seconds(run: dict) -> float:
    return sum(run["seconds"].get(k) or 0.0 for k in ("setup", "train", "eval", "pool_realism"))


def _time_of(rs: Sequence[dict]) -> dict:
    """Run time summed over runs and the wall span from the first run's start (its end less its run
    time) to the last run's end; the span covers any pauses between sittings."""
    ends = [r["finished_at"] for r in rs if r.get("finished_at")]
    starts = [r["finished_at"] - _run_seconds(r) for r in rs if r.get("finished_at")]
    return {"runs": len(rs), "run_hours": sum(_run_seconds(r) for r in rs) / 3600,
            "wall_hours": (max(ends) - min(starts)) / 3600 if ends else None}


def binding_reason(refresh: dict) -> str | None:
    """Why an adaptive round chose its λ, from its probe (``None`` for a round without one):

    - ``"realism"``: the λ of highest probe likelihood was not admissible (the realism rule bound);
    - ``"grid_edge"``: the choice is the largest λ probed and probing did not stop at a collapse
      (a larger λ was never tried);
    - ``"knee"``: a round of the knee rule (``"auto-knee"``) chose a smaller λ than the admissible maximum;
    - ``"likelihood"``: the choice is the likelihood's own maximum over the probed grid.
    """
    grid, ll = refresh.get("grid"), refresh.get("log_likelihood")
    if not grid or not ll or refresh.get("guidance_scale") is None:
        return None
    finite = [v if math.isfinite(v) else -math.inf for v in ll]
    top = max(range(len(finite)), key=lambda i: (finite[i], -i))
    chosen = grid.index(refresh["guidance_scale"]) if refresh["guidance_scale"] in grid else None
    admissible = refresh.get("admissible")
    if admissible is not None and not admissible[top]:
        return "realism"
    if chosen == len(grid) - 1 and not refresh.get("stopped_at_collapse"):
        return "grid_edge"
    if refresh.get("rule") == "knee" and chosen is not None and chosen < top:
        return "knee"
    return "likelihood"


def lambda_binding(refreshes: Sequence[dict]) -> dict | None:
    """The share of adaptive rounds per :func:`binding_reason` (``None`` without adaptive rounds)."""
    reasons = [r for r in (binding_reason(e) for e in refreshes) if r is not None]
    if not reasons:
        return None
    return {k: reasons.count(k) / len(reasons) for k in ("realism", "grid_edge", "knee", "likelihood")} | {"rounds": len(reasons)}


def _on_policy_value_error(rs) -> dict:
    """The critic against the Monte-Carlo return on the final evaluation's own episodes: per run the mean
    ``min_k Q_k(s_0, π(s_0))`` and the mean discounted return from ``s_0``, then means over runs; the error
    ``Q − G`` also as a fraction of ``|G|``. ``None`` where the runs recorded neither (BC, older runs)."""
    pairs = []
    for r in rs:
        q, g = r["_final"].get("critic_q0"), r["_final"].get("discounted_returns")
        if q and g:
            pairs.append((sum(q) / len(q), sum(g) / len(g)))
    if not pairs:
        return {"on_policy_q0": None, "on_policy_mc_return": None, "on_policy_value_error": None,
                "on_policy_value_error_rel": None}
    q = sum(p[0] for p in pairs) / len(pairs)
    g = sum(p[1] for p in pairs) / len(pairs)
    err = sum(p[0] - p[1] for p in pairs) / len(pairs)
    return {"on_policy_q0": q, "on_policy_mc_return": g, "on_policy_value_error": err,
            "on_policy_value_error_rel": err / abs(g) if g else None}


def _refresh_values(rs, key):
    return [e[key] for r in rs for e in r.get("refreshes", []) if e.get(key) is not None]  # (unguided: None)


def _pool_realism_mean(rs, key):
    vals = [e["pool_realism"][key] for r in rs for e in r.get("refreshes", [])
            if key in (e.get("pool_realism") or {}) and e["pool_realism"][key] is not None]
    return sum(vals) / len(vals) if vals else None


def _tail_mean_all(rs, key):
    vals = [v for v in (_tail_mean(r["history"], key) for r in rs) if v is not None]
    return sum(vals) / len(vals) if vals else None


def _fresh_and_stale(rs) -> dict:
    """The pools' on-policy log-likelihood fresh and stale over the same refreshes: those with a previous
    pool (the first refresh, at update 0, has none, and its fresh pool scores far lower under the
    untrained policy), and their paired difference ``stale − fresh`` (both scored by the same policy)."""
    pairs = [(e["pool_logp"], e["stale_pool_logp"]) for r in rs for e in r.get("refreshes", [])
             if e.get("pool_logp") is not None and e.get("stale_pool_logp") is not None]
    if not pairs:
        return {"fresh_pool_logp": None, "stale_pool_logp": None, "stale_minus_fresh_logp": None,
                "stale_above_fresh_fraction": None}
    n = len(pairs)
    return {"fresh_pool_logp": sum(f for f, _ in pairs) / n, "stale_pool_logp": sum(s for _, s in pairs) / n,
            "stale_minus_fresh_logp": sum(s - f for f, s in pairs) / n,
            "stale_above_fresh_fraction": sum(s > f for f, s in pairs) / n}


def _refresh_mean(rs, key):
    vals = [e[key] for r in rs for e in r.get("refreshes", []) if key in e]
    return sum(vals) / len(vals) if vals else None


def datasets_of(summary: dict) -> list[str]:
    """The dataset entries of a :func:`summarise` result (without its ``"_left_out"`` note)."""
    return [k for k in summary if not k.startswith("_")]


def arms_present(summary: dict, order: Sequence[str] = ARM_ORDER) -> list[str]:
    """The arms of the summary's datasets: those of ``order`` first, in its order, then any others sorted."""
    found = {m for e in summary.values() for m in e["methods"]}
    return [m for m in order if m in found] + sorted(found - set(order))
