"""Cost against the number of agents: sampling (unguided, guided) and one MADDPG+BC update for 2, 4, 6 agents.

Per-agent sizes are read from the specs of the real MaMuJoCo envs built by ``make_mamujoco_env``:

==============  ===========  ===  ===  ===  ===  ============================
case            agent_conf    N    O    A    S   C = S + N*O + N*A + 2
==============  ===========  ===  ===  ===  ===  ============================
2HalfCheetah    "2x3"          2   12    3   17   49
4Ant            "4x2"          4   42    2  105   283
6HalfCheetah    "6x1"          6    9    1   17   79  (observations 9/8, padded)
==============  ===========  ===  ===  ===  ===  ============================

(the table is what this install gives; the JSON records what the run read). For each case:

* ``unguided`` - ``TrajectoryDiffusion.sample_channels(n)``: ``n`` trajectories of H = 21 steps
  (``diffusion_config`` of ``torchrl_coda/train/mamujoco/run.py``: width-16 U-Net, 2 levels, 40 Heun
  steps = 79 network calls), in one sampler batch;
* ``guided``   - the same with ``PolicyGuidance(GRUActor, scale=0.6)`` (the paper's actor, one
  network shared by the agents: Linear 64 -> GRU 64 -> Linear -> tanh; 39 guided steps);
* ``update``   - one MADDPG+BC learner update as ``benchmarks/learner.py`` times it: ``rb.sample()``
  of 32 windows x 20 steps (``SliceSampler``), ``MADDPGBCLoss`` (GRUActor + ``TwinCritic`` 128x128,
  K = 2), one backward, both Adam steps (3e-4), ``SoftUpdate`` (0.005).

Weights are untrained and the data random with the env's shapes (the cost does not depend on
either); the diffusion model's normaliser is fitted on stand-in data (Gaussian state and
observations, uniform actions), as in ``benchmarks/sampler.py``.

FLOPs: ``torch.utils.flop_counter.FlopCounterMode`` (matmuls and convolutions; elementwise ops
count 0) on one network forward of the ``[n, C, H]`` batch, on one whole unguided and one whole
guided sampling run (the guidance's actor forward + backward included), on one guidance step
alone, and on one learner forward + backward (Adam and ``SoftUpdate`` are elementwise). The JSON
also holds the whole-run counts rebuilt from the parts (79 forwards, + 39 guidance steps), which
must equal the counted ones.

Timing: ``--repeats`` rounds; in each round every case runs its three arms once (one sampling
run each; ``update`` as the mean of enough updates to last about ``--target-s``), and the order
of the cases rotates from round to round, so slow phases of a shared machine hit every agent count
alike. Before every timed arm a float32 1024x1024 matmul loop measures the machine's rate at the
run's thread count; that arm's floor is ``FLOPs / rate`` and its ratio ``seconds / floor``. Every
repeat (seconds and rates) is in the JSON; tables and plots use medians. The load averages before
and after go in ``notes``.

    OMP_NUM_THREADS=1 python benchmarks/agents_scaling.py --threads 1
    python benchmarks/agents_scaling.py --n 64 --repeats 2 --out /tmp/agents.json   # small check
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import tensordict
import torch
import torchrl
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode
from torchrl.objectives import SoftUpdate
from tqdm.auto import tqdm

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from learner import Learner, _GlobalOnly, calibrate, count_flops, make_buffer, matmul_rate, med, time_updates  # noqa: E402

from torchrl_coda import PolicyGuidance, TrajectoryDiffusion, TrajectoryLayout, guidance_schedule  # noqa: E402
from torchrl_coda.envs import make_mamujoco_env  # noqa: E402
from torchrl_coda.modules import GRUActor, GRUActorConfig, TwinCritic, TwinCriticConfig  # noqa: E402
from torchrl_coda.objectives import MADDPGBCConfig, MADDPGBCLoss  # noqa: E402
from torchrl_coda.train.mamujoco import MaMuJoCoTrainConfig, diffusion_config  # noqa: E402

#: (name, scenario, agent_conf) of the three cases, in agent order.
CASES = (("2halfcheetah", "HalfCheetah", "2x3"), ("4ant", "Ant", "4x2"), ("6halfcheetah", "HalfCheetah", "6x1"))
ARMS = ("unguided", "guided", "update")
GUIDANCE_SCALE = 0.6
LR = 3e-4
TAU = 0.005
MATMUL_SIZE = 1024


# ------------------------------------------------------------------ sizes and data


def env_sizes(scenario: str, agent_conf: str) -> dict:
    """``{"state", "agents", "obs", "action"}`` read from the specs of ``make_mamujoco_env(scenario, agent_conf)``."""
    env = make_mamujoco_env(scenario, agent_conf)
    try:
        obs = env.full_observation_spec["agent", "observation"].shape
        act = env.full_action_spec["agent", "action"].shape
        state = env.full_observation_spec["state"].shape
    finally:
        env.close()
    return {"state": int(state[-1]), "agents": int(obs[-2]), "obs": int(obs[-1]), "action": int(act[-1])}


def random_transitions(sizes: dict, episodes: int, length: int, seed: int = 0) -> TensorDict:
    """Flat random transitions with the env's shapes (time-limit truncation every ``length`` steps)."""
    s, n, o, a = sizes["state"], sizes["agents"], sizes["obs"], sizes["action"]
    g = torch.Generator().manual_seed(seed)
    t = episodes * length
    done = torch.zeros(t, 1, dtype=torch.bool)
    done[length - 1 :: length] = True
    obs, state = torch.randn(t, n, o, generator=g), torch.randn(t, s, generator=g)
    nxt = lambda x: torch.cat([x[1:], x[-1:]])  # noqa: E731
    return TensorDict({
        "state": state, ("agent", "observation"): obs,
        ("agent", "action"): torch.rand(t, n, a, generator=g) * 2 - 1,
        ("next", "state"): nxt(state), ("next", "agent", "observation"): nxt(obs),
        ("next", "agent", "reward"): torch.randn(t, 1, 1, generator=g).expand(t, n, 1).clone(),
        ("next", "done"): done.clone(), ("next", "terminated"): torch.zeros_like(done),
        ("next", "truncated"): done.clone(), "episode": torch.arange(t) // length,
    }, [t])


# ------------------------------------------------------------------ one case


class Case:
    """One agent count: the diffusion model, guidance, learner and buffer at that env's sizes."""

    def __init__(self, name: str, scenario: str, agent_conf: str, a):
        self.name, self.scenario, self.agent_conf = name, scenario, agent_conf
        self.sizes = sz = env_sizes(scenario, agent_conf)
        s, n, o, act = sz["state"], sz["agents"], sz["obs"], sz["action"]
        self.layout = TrajectoryLayout(n_agents=n, obs_dim=o, action_dim=act, state_dim=s)
        cfg = diffusion_config(MaMuJoCoTrainConfig(seq_len=a.seq_len))
        self.dcfg = dataclasses.replace(cfg, sample_batch_size=a.n)  # all n trajectories in one sampler call
        self.model = TrajectoryDiffusion(self.layout, self.dcfg, seed=0).eval()
        c = self.layout.num_channels
        g = torch.Generator().manual_seed(0)
        fake = torch.randn(20_000, c, generator=g)  # stand-in data for the normaliser
        fake[:, self.layout.action_channels] = torch.rand(20_000, n * act, generator=g) * 2 - 1
        fake[:, self.layout.slice("terminated")] = 0.0
        self.model.normalizer.fit(fake)
        torch.manual_seed(0)
        self.guidance = PolicyGuidance(GRUActor(GRUActorConfig(n, o, act)), scale=GUIDANCE_SCALE)
        torch.manual_seed(0)
        actor = GRUActor(GRUActorConfig(n, o, act))
        loss = MADDPGBCLoss(actor, TwinCritic(TwinCriticConfig(s, n, act)), MADDPGBCConfig(tau=TAU))
        opts = (torch.optim.Adam(list(loss.actor_network_params.values(True, True)), lr=LR),
                torch.optim.Adam(list(loss.qvalue_network_params.values(True, True)), lr=LR))
        self.learner = Learner("maddpg_bc", loss, opts, SoftUpdate(loss, tau=TAU), actor)
        self.rb = make_buffer(random_transitions(sz, a.episodes, a.episode_len), a.batch, a.seq_len)
        self.n = a.n
        self.updates_per_repeat = 1

    # -------------------------------------------------------------- the three arms
    def sample(self, guided: bool) -> None:
        self.model.sample_channels(self.n, guidance=self.guidance if guided else None,
                                   generator=torch.Generator().manual_seed(0))

    def run(self, arm: str) -> float:
        """Seconds of one timed arm (``update``: per update, mean over ``updates_per_repeat``)."""
        if arm == "update":
            return time_updates(self.learner, self.rb, self.updates_per_repeat)
        t0 = time.perf_counter()
        self.sample(arm == "guided")
        return time.perf_counter() - t0

    # -------------------------------------------------------------- FLOPs
    def count_flops(self) -> dict:
        c, h = self.layout.num_channels, self.dcfg.horizon
        net = self.model.ema.module
        x, sigma = torch.randn(self.n, c, h), torch.full((self.n,), 1.0)

        def counted(fn) -> int:
            counter = FlopCounterMode(display=False)
            counter.mod_tracker = _GlobalOnly()
            with counter:
                fn()
            return int(counter.get_total_flops())

        with torch.no_grad():
            forward = counted(lambda: net(x, sigma))
        hook = self.guidance.step_hook(self.layout, self.model.normalizer)
        steps = self.dcfg.sampler.num_steps
        out = {
            "network_forward": forward,
            "guidance_step": counted(lambda: hook(x, x, sigma, 0, steps)),
            "unguided": counted(lambda: self.sample(False)),
            "guided": counted(lambda: self.sample(True)),
            "update": count_flops(self.learner, self.rb.sample()),
        }
        # cross-check of the whole-run counts: 2N - 1 forwards, and N - 1 guided steps (the last has lambda 0)
        calls, guided_steps = 2 * steps - 1, int((guidance_schedule(self.guidance.schedule, steps) != 0).sum())
        out["from_parts"] = {"unguided": calls * forward,
                             "guided": calls * forward + guided_steps * out["guidance_step"],
                             "network_calls": calls, "guided_steps": guided_steps}
        return out

    def describe(self) -> dict:
        return {"name": self.name, "scenario": self.scenario, "agent_conf": self.agent_conf, **self.sizes,
                "channels": self.layout.num_channels, "horizon": self.dcfg.horizon,
                "unet": {"dim": self.dcfg.unet.dim, "dim_mults": list(self.dcfg.unet.dim_mults)},
                "heun_steps": self.dcfg.sampler.num_steps, "network_calls": 2 * self.dcfg.sampler.num_steps - 1,
                "trajectories": self.n,
                "diffusion_parameters": sum(p.numel() for p in self.model.denoiser.parameters()),
                "actor_parameters": sum(p.numel() for p in self.guidance.policy.parameters()),
                "critic_parameters": sum(p.numel() for p in self.learner.loss.qvalue_network_params.values(True, True)),
                "critic_input": self.sizes["state"] + self.sizes["agents"] * self.sizes["action"]}


# ------------------------------------------------------------------ main


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads of the whole run")
    p.add_argument("--n", type=int, default=256, help="trajectories per sampling run")
    p.add_argument("--repeats", type=int, default=5, help="timed rounds (each times every case and arm once)")
    p.add_argument("--target-s", type=float, default=1.0, help="seconds per timed learner repeat (sets the update count)")
    p.add_argument("--batch", type=int, default=32, help="windows per learner batch")
    p.add_argument("--seq-len", type=int, default=20, help="learner window length (diffusion horizon: seq_len + 1)")
    p.add_argument("--episodes", type=int, default=10, help="random episodes in the learner's buffer")
    p.add_argument("--episode-len", type=int, default=500, help="steps per random episode")
    p.add_argument("--matmul-iters", type=int, default=10, help="matmuls per rate measurement")
    p.add_argument("--out", default=str(HERE / "results" / "agents_scaling.json"))
    p.add_argument("--png", default=None, help="plot path (default: --out with .png)")
    a = p.parse_args(argv)
    for name in ("threads", "n", "repeats", "batch", "seq_len", "episodes", "episode_len", "matmul_iters"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(a, name)}")
    if a.episode_len < a.seq_len:
        p.error("--episode-len must be >= --seq-len")
    if not a.target_s > 0:
        p.error("--target-s must be > 0")
    a.png = a.png or str(Path(a.out).with_suffix(".png"))
    return a


def summarise(case: Case, seconds: dict, rates: dict, flops: dict) -> dict:
    out = {}
    for arm in ARMS:
        floors = [flops[arm] / r["rate"] for r in rates[arm]]
        ratios = [s / f for s, f in zip(seconds[arm], floors)]
        out[arm] = {"seconds": seconds[arm], "matmul": rates[arm], "floor_s": floors, "ratio": ratios,
                    "median_seconds": med(seconds[arm]), "median_floor_s": med(floors), "median_ratio": med(ratios),
                    "flops": flops[arm]}
    out["update"]["updates_per_repeat"] = case.updates_per_repeat
    out["update"]["median_updates_per_s"] = 1 / out["update"]["median_seconds"]
    out["guided_over_unguided"] = out["guided"]["median_seconds"] / out["unguided"]["median_seconds"]
    out["guided_over_unguided_flops"] = flops["guided"] / flops["unguided"]
    return out


def main(argv=None) -> dict:
    a = parse_args(argv)
    torch.set_num_threads(a.threads)
    load_before = os.getloadavg()
    t_start = time.perf_counter()
    cases = [Case(*c, a) for c in tqdm(CASES, desc="building cases", file=sys.stderr)]
    flops = {c.name: c.count_flops() for c in tqdm(cases, desc="counting FLOPs", file=sys.stderr)}
    for c in tqdm(cases, desc="warm-up", file=sys.stderr):
        c.sample(False)
        c.sample(True)
        c.updates_per_repeat = calibrate(c.learner, c.rb, a.target_s, 3, 3)

    seconds = {c.name: {arm: [] for arm in ARMS} for c in cases}
    rates = {c.name: {arm: [] for arm in ARMS} for c in cases}
    order = []
    bar = tqdm(total=a.repeats * len(cases) * len(ARMS), desc="timed repeats", unit="arm", file=sys.stderr)
    for r in range(a.repeats):
        rotated = cases[r % len(cases):] + cases[: r % len(cases)]
        order.append([c.name for c in rotated])
        for c in rotated:
            for arm in ARMS:
                rates[c.name][arm].append(matmul_rate(a.matmul_iters))
                seconds[c.name][arm].append(c.run(arm))
                bar.set_postfix_str(f"{c.name} {arm} {seconds[c.name][arm][-1]:.3g} s")
                bar.update(1)
    bar.close()
    load_after = os.getloadavg()

    results = []
    for c in cases:
        results.append({**c.describe(), "flops": flops[c.name], **summarise(c, seconds[c.name], rates[c.name], flops[c.name])})
    base = results[0]
    scaling = [{"agents": r["agents"], "channels": r["channels"],
                **{f"{arm}_seconds_over_2_agents": r[arm]["median_seconds"] / base[arm]["median_seconds"] for arm in ARMS},
                **{f"{arm}_flops_over_2_agents": r[arm]["flops"] / base[arm]["flops"] for arm in ARMS}}
               for r in results]
    result = {
        "benchmark": "cost against the number of agents: unguided / guided sampling and one MADDPG+BC update, "
                     "2HalfCheetah 2x3, 4Ant 4x2, HalfCheetah 6x1",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([os.path.relpath(sys.argv[0]) if argv is None else "benchmarks/agents_scaling.py",
                             *(sys.argv[1:] if argv is None else argv)]),
        "settings": {"threads": torch.get_num_threads(), "n": a.n, "repeats": a.repeats, "target_repeat_s": a.target_s,
                     "batch": a.batch, "seq_len": a.seq_len, "learner_data": f"random, {a.episodes} x {a.episode_len} steps",
                     "guidance": f"PolicyGuidance(GRUActor 64/64 shared, scale={GUIDANCE_SCALE}, cosine)",
                     "matmul": f"float32 {MATMUL_SIZE}x{MATMUL_SIZE}, {a.matmul_iters} per measurement, "
                               "one measurement before every timed arm",
                     "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"), "order_per_repeat": order},
        "definitions": {
            "unguided/guided seconds": "one sampling run of n trajectories (sample_channels, one sampler batch)",
            "update seconds": "per update: rb.sample() + MADDPGBCLoss + backward + 2 Adam steps + SoftUpdate "
                              "(mean over updates_per_repeat updates)",
            "flops": "FlopCounterMode: network_forward = one forward on [n, C, H]; unguided / guided = a whole "
                     "sampling run; guidance_step = one guidance hook call (actor forward + backward); update = one "
                     "learner forward + backward",
            "floor_s": "flops / the matmul rate (mean over its loop) measured just before that repeat",
            "ratio": "seconds / floor_s",
        },
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
                    "python": platform.python_version(), "torch": torch.__version__, "torchrl": torchrl.__version__,
                    "tensordict": tensordict.__version__},
        "notes": {"load": {"getloadavg_before": list(load_before), "getloadavg_after": list(load_after),
                           "comment": "1/5/15-minute load averages; above the machine's cpu_count the timed process "
                                      "shared the cores with other work, and the figures are provisional"},
                  "wall_s": time.perf_counter() - t_start},
        "cases": results,
        "scaling": scaling,
    }
    os.makedirs(os.path.dirname(os.path.abspath(a.out)) or ".", exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(result, f, indent=1)
    plot(result, a.png)
    print_table(result)
    print(f"wrote {a.out} and {a.png}")
    return result


def print_table(result: dict) -> None:
    n = result["settings"]["n"]
    print(f"threads {result['settings']['threads']}, n = {n} trajectories, medians of {result['settings']['repeats']} repeats")
    print(f"{'case':<14}{'N':>3}{'C':>5}{'arm':>10}{'seconds':>10}{'GFLOP':>9}{'GFLOP/s':>9}{'floor s':>10}{'ratio':>7}")
    for r in result["cases"]:
        for arm in ARMS:
            x = r[arm]
            rate = med([m["rate"] for m in x["matmul"]]) / 1e9
            print(f"{r['name']:<14}{r['agents']:>3}{r['channels']:>5}{arm:>10}{x['median_seconds']:>10.4f}"
                  f"{x['flops'] / 1e9:>9.3f}{rate:>9.1f}{x['median_floor_s']:>10.4f}{x['median_ratio']:>7.1f}")


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = result["cases"]
    agents = [r["agents"] for r in cases]
    labels = [f"{r['agents']}\n{r['agent_conf']}, C={r['channels']}" for r in cases]
    n = result["settings"]["n"]
    names = {"unguided": f"unguided sampling (n={n})", "guided": f"guided sampling (n={n})",
             "update": "MADDPG+BC update (32x20)"}
    colours = {"unguided": "tab:blue", "guided": "tab:orange", "update": "tab:green"}
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for arm in ARMS:
        col = colours[arm]
        for x, r in zip(agents, cases):
            axes[0].scatter([x] * len(r[arm]["seconds"]), r[arm]["seconds"], color=col, alpha=0.35, s=12)
        axes[0].plot(agents, [r[arm]["median_seconds"] for r in cases], marker="o", color=col, label=names[arm])
        axes[0].plot(agents, [r[arm]["median_floor_s"] for r in cases], ls="--", color=col, alpha=0.7)
        axes[1].plot(agents, [r[arm]["flops"] for r in cases], marker="o", color=col, label=names[arm])
        axes[2].plot(agents, [r[arm]["median_ratio"] for r in cases], marker="o", color=col, label=names[arm])
    axes[0].set(yscale="log", ylabel="seconds (dots: repeats; dashed: FLOP floor)", title="seconds per run / update")
    axes[1].set(yscale="log", ylabel="FLOPs", title="FLOPs per run / update")
    axes[2].set(ylabel="seconds / floor", title="time over its compute floor")
    for ax in axes:
        ax.set_xticks(agents, labels)
        ax.set_xlabel("agents")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.suptitle(f"cost against the number of agents ({result['settings']['threads']} thread(s), "
                 f"{platform.processor() or platform.machine()}; load {result['notes']['load']['getloadavg_before'][0]:.1f})",
                 fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
