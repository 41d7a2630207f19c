"""CODA as a drop-in for a plain TorchRL offline MARL loop (MaMuJoCo 2HalfCheetah, MADDPG+BC).

The loop is ordinary TorchRL: an offline replay buffer of multi-agent windows, a loss module
(``MADDPGBCLoss``, BRUD MADDPG+BC on recurrent windows, a TorchRL ``LossModule``), Adam and ``SoftUpdate``.
Enabling CODA is the block marked ``# --- CODA ---``: fit a trajectory diffusion model on the
same buffer and append a ``CODATransform`` that mixes policy-guided synthetic windows into every
sampled batch. ``--no-coda`` runs the same loop without it.

Data: the shared 2HalfCheetah vault (``../shared/datasets/mamujoco/2halfcheetah.vlt``, uid
``--uid``) when it exists, otherwise a small dataset of random-action rollouts in
``make_mamujoco_env``.

    python examples/torchrl_dropin.py --uid Replay --out outputs/dropin.json
    python examples/torchrl_dropin.py --quick                  # < 60 s smoke run, no evaluation
    python examples/torchrl_dropin.py --no-coda --uid Replay   # the baseline
"""

from __future__ import annotations

import argparse
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs.utils import step_mdp
from torchrl.objectives import SoftUpdate
from tqdm.auto import tqdm

from torchrl_coda.checkpoint import atomic_write_json
from torchrl_coda.cli import ArgumentParser, check_vault, field_descriptions, show_default, user_errors

# --- CODA ---
from torchrl_coda import CODATransform, DiffusionConfig, TrajectoryDiffusion
from torchrl_coda.data import VaultDataset
from torchrl_coda.diffusion.sampler import HeunSamplerConfig
from torchrl_coda.diffusion.fitting import DEFAULT_FIT_STEPS
from torchrl_coda.diffusion.unet1d import UNet1DConfig
from torchrl_coda.envs import make_mamujoco_env
from torchrl_coda.envs.mamujoco_physics import mamujoco_observation_index
from torchrl_coda.modules import GRUActor, GRUActorConfig, TwinCritic, TwinCriticConfig
from torchrl_coda.objectives import MADDPGBCLoss
from torchrl_coda.utils import resolve_device

# --- CODA ---

REPO = Path(__file__).resolve().parents[1]
VAULT = REPO.parent / "shared" / "datasets" / "mamujoco" / "2halfcheetah.vlt"


@dataclass
class Config:
    """Run settings (paper Table "MADDPG + BC"; CODA: horizon 21 so 20-step windows fit).

    Args:
        vault: the vault folder, used when it exists (else random-action rollouts of the env).
        uid: the vault's dataset (``Replay``, ``Good``, ``Medium``, ``Poor``).
        coda: mix CODA's policy-guided synthetic windows into every batch (``--no-coda``: the baseline).
        updates: gradient updates of MADDPG+BC.
        batch_size: windows per batch.
        seq_len: window length L, the GRU's training window.
        lr: Adam learning rate of the actor and the critics.
        tau: soft target update rate τ.
        diffusion_steps: fit steps of the diffusion model (the library's default fit length,
            ``DEFAULT_FIT_STEPS``).
        diffusion_width: U-Net width of the diffusion model (``UNet1DConfig``'s default: the realistic
            generator's; the paper's is 16).
        sampler_steps: Heun steps of the sampler.
        ratio: synthetic fraction α of each batch.
        refresh_every: updates between regenerations of the synthetic pool.
        num_trajectories: windows generated per regeneration.
        guidance_scale: λ of the policy guidance toward the current actor.
        eval_episodes: evaluation episodes at the end (0: no evaluation).
        random_episodes: random-action episodes of the fallback dataset (vault absent).
        random_episode_len: steps per fallback episode.
        seed: seed of the networks, the data sampling and the generation.
        device: learner and diffusion model device (``cpu``, ``cuda``, ``auto``); the buffer stays on CPU.
    """

    vault: str = str(VAULT)  # used when it exists
    uid: str = "Replay"
    coda: bool = True
    updates: int = 5000
    batch_size: int = 256  # windows per batch
    seq_len: int = 20  # L, the GRU's training window
    lr: float = 3e-4
    tau: float = 0.005
    diffusion_steps: int = DEFAULT_FIT_STEPS
    diffusion_width: int = UNet1DConfig().dim
    sampler_steps: int = 40
    ratio: float = 0.5  # alpha, synthetic fraction of each batch
    refresh_every: int = 1000
    num_trajectories: int = 1000
    guidance_scale: float = 0.6
    eval_episodes: int = 3
    random_episodes: int = 20  # fallback dataset when the vault is absent
    random_episode_len: int = 200
    seed: int = 0
    device: str = "cpu"  # learner and diffusion model ("cuda", "auto"); the buffer stays on CPU

    @classmethod
    def quick(cls, **kw) -> "Config":
        base = dict(updates=20, batch_size=16, seq_len=5, diffusion_steps=30, sampler_steps=8,
                    refresh_every=10, num_trajectories=32, eval_episodes=0, random_episodes=4,
                    random_episode_len=50)
        base.update(kw)
        return cls(**base)


def random_rollouts(episodes: int, length: int, seed: int) -> TensorDict:
    """Flat ``[episodes * length]`` transitions of uniform random joint actions (with ``"episode"`` ids).

    Only the keys of the data layout are kept (a vault's fields): the env's per-step diagnostics
    (``("agent", "info", ...)``, ``("agent", "episode_reward")``) are dropped, since the diffusion model
    does not generate them and CODA's synthetic rows could not fill them.
    """
    env = make_mamujoco_env(seed=seed, max_steps=length)
    parts = []
    extras = [(*pre, "agent", k) for pre in ((), ("next",)) for k in ("info", "episode_reward")]
    for k in range(episodes):
        ro = env.rollout(length, break_when_any_done=True).exclude(*extras)
        ro.set("episode", torch.full((ro.shape[0],), k))
        parts.append(ro)
    env.close()
    return torch.cat(parts)


def offline_buffer(cfg: Config) -> tuple[TensorDictReplayBuffer, str]:
    """The offline dataset as a replay buffer of ``[batch_size, seq_len]`` windows."""
    if Path(cfg.vault).exists():
        data = VaultDataset(cfg.vault, cfg.uid, batch_size=cfg.batch_size, slice_len=cfg.seq_len)
        return data, f"vault:{Path(cfg.vault).name}/{cfg.uid}"
    td = random_rollouts(cfg.random_episodes, cfg.random_episode_len, cfg.seed)
    sampler = SliceSampler(slice_len=cfg.seq_len, traj_key="episode", strict_length=True,
                           output_layout="batch_time")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(td.shape[0]), sampler=sampler,
                                batch_size=cfg.batch_size * cfg.seq_len)
    rb.extend(td)
    return rb, f"random rollouts ({cfg.random_episodes} x {cfg.random_episode_len} steps)"


@torch.no_grad()
def evaluate(actor: GRUActor, episodes: int, seed: int) -> list[float]:
    """Undiscounted team return of the deterministic actor, stepping its GRU through each episode."""
    env = make_mamujoco_env(seed=seed)
    returns = []
    for _ in range(episodes):
        td, h, ret = env.reset(), None, 0.0
        while True:
            action, h = actor.forward_step(td["agent", "observation"], h)
            td["agent", "action"] = action
            td = env.step(td)
            ret += float(td["next", "agent", "reward"][0, 0])
            if bool(td["next", "done"].any()):
                break
            td = step_mdp(td)
        returns.append(ret)
    env.close()
    return returns


def main(cfg: Config, out: str | None) -> dict:
    torch.manual_seed(cfg.seed)
    t0 = time.perf_counter()
    data, source = offline_buffer(cfg)
    probe = data.sample()
    n_agents, obs_dim = probe["agent", "observation"].shape[-2:]
    act_dim, state_dim = probe["agent", "action"].shape[-1], probe["state"].shape[-1]
    t_data = time.perf_counter() - t0

    actor = GRUActor(GRUActorConfig(n_agents, obs_dim, act_dim))
    critic = TwinCritic(TwinCriticConfig(state_dim, n_agents, act_dim))
    device = resolve_device(cfg.device)
    actor, critic = actor.to(device), critic.to(device)
    loss = MADDPGBCLoss(actor, critic)
    opt_critic = torch.optim.Adam(list(loss.qvalue_network_params.values(True, True)), lr=cfg.lr)
    opt_actor = torch.optim.Adam(list(loss.actor_network_params.values(True, True)), lr=cfg.lr)
    updater = SoftUpdate(loss, tau=cfg.tau)

    t_fit = 0.0
    if cfg.coda:
        # --- CODA ---
        t1 = time.perf_counter()
        # the realistic defaults, observations derived from the generated state by MaMuJoCo's map
        model = TrajectoryDiffusion.from_data(data, DiffusionConfig(
            horizon=cfg.seq_len + 1, unet=UNet1DConfig(dim=cfg.diffusion_width),
            sampler=HeunSamplerConfig(num_steps=cfg.sampler_steps)), device=device,
            observation_index=mamujoco_observation_index())
        model.fit(steps=cfg.diffusion_steps, generator=torch.Generator().manual_seed(cfg.seed))
        CODATransform(model, actor, ratio=cfg.ratio, refresh_every=cfg.refresh_every,
                      num_trajectories=cfg.num_trajectories, guidance_scale=cfg.guidance_scale,
                      generator=torch.Generator().manual_seed(cfg.seed)).attach(data)
        t_fit = time.perf_counter() - t1
        # --- CODA ---

    q_losses, a_losses, synthetic = [], [], []
    t2 = time.perf_counter()
    bar = tqdm(range(cfg.updates), desc="MADDPG+BC" + (" + CODA" if cfg.coda else ""))
    for step in bar:
        batch = data.sample().to(device)
        out_td = loss(batch)
        opt_critic.zero_grad(set_to_none=True)
        opt_actor.zero_grad(set_to_none=True)
        (out_td["loss_qvalue"] + out_td["loss_actor"]).backward()
        opt_critic.step()
        opt_actor.step()
        updater.step()
        q_losses.append(out_td["loss_qvalue"].item())
        a_losses.append(out_td["loss_actor"].item())
        if "synthetic" in batch.keys():
            synthetic.append(float(batch["synthetic"].float().mean()))
        if step % 50 == 0:
            bar.set_postfix(q=f"{q_losses[-1]:.3f}", actor=f"{a_losses[-1]:.3f}")
    t_train = time.perf_counter() - t2

    result = {
        "config": asdict(cfg),
        "dataset": source,
        "coda": cfg.coda,
        "losses": {"qvalue": q_losses, "actor": a_losses},
        "synthetic_fraction_mean": (sum(synthetic) / len(synthetic)) if synthetic else 0.0,
        "timings_s": {"data": t_data, "diffusion_fit_and_setup": t_fit, "train": t_train,
                      "updates_per_s": cfg.updates / t_train if t_train > 0 else math.nan},
    }
    if cfg.eval_episodes > 0:
        t3 = time.perf_counter()
        returns = evaluate(actor.cpu(), cfg.eval_episodes, cfg.seed + 1000)
        result["eval_returns"] = returns
        result["eval_return_mean"] = sum(returns) / len(returns)
        result["timings_s"]["eval"] = time.perf_counter() - t3
        print(f"evaluation return over {len(returns)} episodes: {result['eval_return_mean']:.1f}")
    if out is not None:
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        atomic_write_json(out, result)
        print(f"wrote {out}")
    return result


def parse_args(argv=None) -> tuple[Config, str | None]:
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny settings, no evaluation (< 60 s)")
    p.add_argument("--no-coda", action="store_true", help="the same loop without CODA")
    p.add_argument("--out", default=None, help="JSON with losses and timings (default: none, not written)")
    descriptions, quick = field_descriptions(Config), Config.quick()
    for name, field in Config.__dataclass_fields__.items():
        if name == "coda":
            continue
        shown = show_default(field.default)
        if getattr(quick, name) != field.default:
            shown += f"; with --quick: {show_default(getattr(quick, name))}"
        p.add_argument(f"--{name.replace('_', '-')}", type=type(field.default), default=None,
                       help=f"{descriptions.get(name, '')} (default: {shown})".strip().replace("%", "%%"))
    args = p.parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if k in Config.__dataclass_fields__ and v is not None}
    overrides["coda"] = not args.no_coda
    cfg = Config.quick(**overrides) if args.quick else Config(**overrides)
    try:
        if Path(cfg.vault).exists():  # (an absent vault is the fallback to random rollouts)
            check_vault(cfg.vault, cfg.uid, uid_flag="--uid")
        resolve_device(cfg.device)  # fail before any work if e.g. CUDA is absent
    except ValueError as err:
        p.error(str(err))
    return cfg, args.out


if __name__ == "__main__":
    with user_errors():  # a vault with truncated files: one line, not a traceback
        main(*parse_args())
