"""The configuration of one MaMuJoCo offline run: ``MaMuJoCoTrainConfig``, its arm name and run folder.

:class:`MaMuJoCoTrainConfig` names one (dataset, method, learner, seed) run of
:func:`~torchrl_coda.train.mamujoco.train_mamujoco` and validates its fields; :func:`arm_name` and
:func:`run_dir` place the run in ``<out_dir>/<scenario>/<dataset>/<arm>/seed<k>``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from torchrl_coda.data.datasets import DEFAULT_VAULT
from torchrl_coda.data.normalization import NORMALIZERS
from torchrl_coda.diffusion.config import LR_SCHEDULES, DiffusionConfig
from torchrl_coda.diffusion.fitting import DEFAULT_FIT_STEPS
from torchrl_coda.envs.mamujoco import SCENARIOS

__all__ = ["METHODS", "LEARNERS", "SAMPLING_PRECISIONS", "DIFFUSION_OBSERVATIONS", "ADAPTIVE_RULES", "MaMuJoCoTrainConfig",
           "arm_name", "is_adaptive", "run_dir"]

METHODS = ("none", "diffusion", "coda")
LEARNERS = ("maddpg_bc", "bc")
SAMPLING_PRECISIONS = ("float32", "bfloat16")  # DiffusionConfig.autocast None / "bfloat16"
DIFFUSION_OBSERVATIONS = ("derived", "channels")
#: ``guidance_scale`` values that choose λ per round -> their ``AdaptiveScale.rule``
#: (:func:`~torchrl_coda.train.mamujoco.diffusion.adaptive_scale`)
ADAPTIVE_RULES = {"auto": "max", "auto-knee": "knee"}
#: the library's defaults, which the ``diffusion_*`` and ``sampler_*`` fields read (one place holds them)
_DIFFUSION = DiffusionConfig()


@dataclass
class MaMuJoCoTrainConfig:
    """One (dataset, method, learner, seed) run. Defaults: paper / OG-MARL values, CPU budget.

    Args:
        vault: vault folder (``<vault_name>.vlt``).
        dataset: vault uid (``Replay``, ``Good``, ``Medium``, ``Poor``).
        scenario: named MaMuJoCo scenario of :data:`~torchrl_coda.envs.mamujoco.SCENARIOS`.
        method: ``"none"``, ``"diffusion"`` (unguided synthetic data) or ``"coda"`` (policy-guided).
        learner: ``"maddpg_bc"`` or ``"bc"`` (BC term alone).
        updates: gradient updates (the budget knob).
        batch_size: windows per batch (OG-MARL: 32-64).
        seq_len: window length L (OG-MARL: 20).
        actor_lr: Adam learning rate of the actor (3e-4).
        critic_lr: Adam learning rate of the critics (3e-4).
        alpha: TD3+BC coefficient α (2.5).
        eval_every: updates between evaluations (and one at the end).
        eval_episodes: episodes per evaluation (paper: 10).
        eval_seed: seed of the first evaluation episode (episode k uses ``eval_seed + k``; the same
            episodes at every evaluation and for every run).
        final_eval_episodes: episodes of the evaluation at the last update (default 100, seeds
            ``eval_seed + k`` as above: its first ``eval_episodes`` are the intermediate evaluations'
            episodes, and every arm and seed plays the same ones), enough to resolve a few per cent
            between arms; every episode's return is in the run's summary. ``eval_episodes=0`` turns
            every evaluation off, this one included; ``final_eval_episodes=0`` plays ``eval_episodes`` at the end too.
        env_max_steps: evaluation episode length (the task's time limit: 1000).
        log_every: updates between logged training scalars.
        checkpoint_every: updates between checkpoints.
        seed: seed of the networks' initialisation, of batch sampling and of generation.
        device: learner and diffusion device (``"cpu"``, ``"cuda"``, ``"auto"``).
        threads: torch intra-op threads of this run.
        out_dir: root of the run folders (``<out_dir>/<scenario>/<dataset>/<arm>/seed<k>``, :func:`run_dir`:
            4Ant Replay and 2HalfCheetah Replay are different datasets).
        diffusion_path: the fitted model (default ``<out_dir>/<scenario>/diffusion/<dataset>.pt``).
        diffusion_fit_steps: fit steps when the model has to be fitted (default
            :data:`~torchrl_coda.diffusion.fitting.DEFAULT_FIT_STEPS`, 8000, the realism ablation's
            choice, ``docs/realism.md``; the paper's "10,000 training epochs" on a GPU).
        diffusion_batch_size: windows per fit step (``DiffusionConfig().batch_size``, 256; paper: 1000).
        diffusion_lr: Adam learning rate of the fit (``DiffusionConfig().lr``, 1e-3).
        diffusion_lr_schedule: ``"cosine"`` (``DiffusionConfig``'s default: decays to 0 over the fit;
            the ablation's choice: better coverage of rare behaviour) or ``"constant"`` (the paper's).
        diffusion_p_mean: EDM's P_mean, the mean of the training ``ln sigma`` (``EDMLossConfig``'s
            default, -0.5). EDM's -1.2 is set for data of std 0.5; the z-scored windows have std ~1, and
            -0.5 = -1.2 + ln 2 trains at the same noise levels relative to the data.
        diffusion_width: U-Net width (``UNet1DConfig``'s default, 96). The paper's "U-Net embedding 16"
            learns little joint structure on 2HalfCheetah (one-step state error 1.47 data std); 96 is the
            realism ablation's choice (64 until it: 0.226 std on Replay and 0.291 on Poor, against 0.19
            and 0.24 at 96).
        diffusion_observations: ``"derived"``: generate state, actions and reward, and derive each
            agent's observation from the state by MaMuJoCo's observation map (consistent by
            construction); ``"channels"``: generate observations as channels of their own (the paper's).
        diffusion_normalizer: ``"standard"`` (``DiffusionConfig``'s default: per-channel z-score, the
            ablation's choice), ``"step"`` (each channel in the smaller of its std and its one-step
            change's), ``"step_sqrt"`` (the geometric mean of the std and that) or ``"cdf"`` (the
            paper's CDF + logit normaliser).
        diffusion_held_out_episodes: episodes of the vault left out of the fit (evenly spread): the
            validation loss, the realism reference's held-out windows and its novelty floor.
        diffusion_realism_every: fit steps between validation loss + realism report (``0``: off).
        diffusion_realism_windows: unguided windows of each realism report during the fit.
        sampler_steps: Heun steps (``HeunSamplerConfig``'s default; paper: 40).
        sampler_churn_max: S_max of the sampler's churn: stochastic steps only below this noise level
            (``HeunSamplerConfig``'s default, 5; EDM / the paper's samplers: 50). Lower keeps the
            high-noise steps, where a window's mode is chosen, deterministic (better coverage of rare
            behaviour), and still corrects the low-noise ones (physics); the realism ablation's choice,
            ``docs/realism.md``.
        ratio: synthetic fraction α of each batch (paper Algorithm 2's mix ratio).
        refresh_every: updates between generation rounds.
        pool_size: windows generated per round (paper: 1000).
        guidance_scale: λ of policy guidance, a number, or an adaptive choice per round judged by the
            simulator's one-step state error (:func:`~torchrl_coda.train.mamujoco.diffusion.adaptive_scale`):
            ``"auto"`` (the most on-policy admissible λ) or ``"auto-knee"`` (the smallest admissible λ with
            half of that likelihood gain), see :data:`ADAPTIVE_RULES`.
        sampling_precision: ``"float32"`` or ``"bfloat16"``: the diffusion network's forwards when
            this run generates (``DiffusionConfig.autocast``; for GPUs). The shared model is fitted
            in float32 whichever run fits it.
    """

    vault: str = DEFAULT_VAULT
    dataset: str = "Replay"
    scenario: str = "2halfcheetah"
    method: str = "none"
    learner: str = "maddpg_bc"
    updates: int = 20_000
    batch_size: int = 32
    seq_len: int = 20
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha: float = 2.5
    eval_every: int = 5000
    eval_episodes: int = 10
    eval_seed: int = 10_000
    final_eval_episodes: int = 100
    env_max_steps: int = 1000
    log_every: int = 100
    checkpoint_every: int = 1000
    seed: int = 0
    device: str = "cpu"
    threads: int = 1
    out_dir: str = "runs/mamujoco"
    diffusion_path: str = ""
    diffusion_fit_steps: int = DEFAULT_FIT_STEPS
    diffusion_batch_size: int = _DIFFUSION.batch_size
    diffusion_lr: float = _DIFFUSION.lr
    diffusion_lr_schedule: str = _DIFFUSION.lr_schedule
    diffusion_p_mean: float = _DIFFUSION.loss.P_mean
    diffusion_width: int = _DIFFUSION.unet.dim
    diffusion_observations: str = "derived"
    diffusion_normalizer: str = _DIFFUSION.normalizer
    diffusion_held_out_episodes: int = 5
    diffusion_realism_every: int = 500
    diffusion_realism_windows: int = 200
    sampler_steps: int = _DIFFUSION.sampler.num_steps
    sampler_churn_max: float = _DIFFUSION.sampler.S_max
    ratio: float = 0.5
    refresh_every: int = 2000
    pool_size: int = 1000
    guidance_scale: str = "0.6"
    sampling_precision: str = "float32"

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.learner not in LEARNERS:
            raise ValueError(f"learner must be one of {LEARNERS}, got {self.learner!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {sorted(SCENARIOS)}, got {self.scenario!r}")
        for name in ("updates", "batch_size", "seq_len", "eval_every", "log_every", "checkpoint_every",
                     "refresh_every", "pool_size", "threads", "sampler_steps", "diffusion_width", "env_max_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.sampler_churn_max > 0:
            raise ValueError(f"sampler_churn_max must be > 0, got {self.sampler_churn_max}")
        if self.diffusion_observations not in DIFFUSION_OBSERVATIONS:
            raise ValueError(f"diffusion_observations must be one of {DIFFUSION_OBSERVATIONS}, "
                             f"got {self.diffusion_observations!r}")
        if self.diffusion_lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"diffusion_lr_schedule must be one of {LR_SCHEDULES}, got {self.diffusion_lr_schedule!r}")
        if self.diffusion_normalizer not in NORMALIZERS:
            raise ValueError(f"diffusion_normalizer must be one of {NORMALIZERS}, got {self.diffusion_normalizer!r}")
        for name in ("diffusion_held_out_episodes", "diffusion_realism_every", "diffusion_realism_windows"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("eval_episodes", "final_eval_episodes"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.ratio <= 1.0:
            raise ValueError(f"ratio must be in [0, 1], got {self.ratio}")
        if self.sampling_precision not in SAMPLING_PRECISIONS:
            raise ValueError(f"sampling_precision must be one of {SAMPLING_PRECISIONS}, got {self.sampling_precision!r}")
        if not is_adaptive(self.guidance_scale):
            try:
                scale = float(self.guidance_scale)
            except ValueError:
                raise ValueError(f"guidance_scale must be a number or one of {sorted(ADAPTIVE_RULES)}, "
                                 f"got {self.guidance_scale!r}") from None
            if not (math.isfinite(scale) and scale >= 0):
                raise ValueError(f"guidance_scale must be finite and >= 0, got {scale}")

    @property
    def name(self) -> str:
        """The run's arm: ``<learner>-<method>``, and for CODA its guidance scale (``maddpg_bc-coda-auto``)."""
        return arm_name(self.learner, self.method, self.guidance_scale)

    def model_path(self) -> Path:
        """``diffusion_path``, or ``<out_dir>/<scenario>/diffusion/<dataset>.pt``: one model per dataset of a scenario."""
        if self.diffusion_path:
            return Path(self.diffusion_path)
        return Path(self.out_dir) / self.scenario / "diffusion" / f"{self.dataset}.pt"


def is_adaptive(guidance_scale: str | float) -> bool:
    """Whether a ``guidance_scale`` (or an arm's λ part) chooses λ per round (:data:`ADAPTIVE_RULES`)."""
    return str(guidance_scale) in ADAPTIVE_RULES


def arm_name(learner: str, method: str, guidance_scale: str | float = "0.6") -> str:
    """``<learner>-<method>``; CODA arms add their λ (``"auto"``, ``"auto-knee"`` or a number as ``%g``), so two
    λ never share a run folder or a summary cell. Unconditional diffusion samples at λ = 0 whatever the field says."""
    if method != "coda":
        return f"{learner}-{method}"
    scale = str(guidance_scale) if is_adaptive(guidance_scale) else f"{float(guidance_scale):g}"
    return f"{learner}-{method}-{scale}"


def run_dir(cfg: MaMuJoCoTrainConfig) -> Path:
    """``<out_dir>/<scenario>/<dataset>/<arm>/seed<k>`` (the arm: :func:`arm_name`). The scenario keys the
    folder because a vault's dataset names repeat across scenarios (4Ant Replay is not 2HalfCheetah Replay)."""
    return Path(cfg.out_dir) / cfg.scenario / cfg.dataset / cfg.name / f"seed{cfg.seed}"
