"""``CollectConfig``: the settings of a dataset-generation run (:func:`~torchrl_coda.train.dataset_generator.collect.collect`).

The MATD3 hyper-parameters are a nested :class:`~torchrl_coda.train.dataset_generator.behaviour.MATD3Config`;
:meth:`CollectConfig.signature` is what a checkpoint and every dataset card record.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from torchrl_coda.train.dataset_generator.behaviour import MATD3Config

__all__ = ["CollectConfig"]


@dataclass
class CollectConfig:
    """Settings of a dataset-generation run.

    Args:
        out: output folder (vaults under ``<out>/<vault_name>``, checkpoint at ``<out>/checkpoint.pt``).
        scenario: MaMuJoCo task.
        agent_conf: agent partition.
        agent_obsk: observation depth.
        max_steps: episode time limit (``None``: 1000).
        vault_name: vault folder name (``None``: e.g. ``"2halfcheetah.vlt"``).
        seed: training seed (env resets, networks, noise, sampling).
        total_steps: env steps of training.
        random_steps: initial uniform-random env steps.
        frames_per_batch: env steps per collector batch.
        updates_per_step: MATD3 updates per env step (after ``random_steps``).
        eval_every: env steps between snapshot evaluations (multiple of ``frames_per_batch``).
        eval_episodes: episodes per evaluation.
        checkpoint_every: env steps per training segment / checkpoint (multiple of ``frames_per_batch``).
        episodes: episodes per snapshot dataset (Poor/Medium/Good).
        noise_sigma: dataset action noise σ.
        replay_every: keep every k-th training episode (the last of each block of k) in Replay.
        replay_episodes: Replay holds exactly this many training episodes, evenly spaced over the run and
            ending with its last complete episode (overrides ``replay_every``; for tasks whose episodes
            end early, e.g. Ant, where the number of training episodes is not known in advance).
        poor_target, medium_target: absolute eval-return targets (override the fractions).
        poor_fraction, medium_fraction: targets as a fraction of the way from the step-0 (untrained) to the
            best eval return.
        stop_after: stop after the checkpoint at this step (simulates an interruption; ``None``: no).
        progress: show a tqdm bar.
        learner: MATD3 hyper-parameters.
    """

    out: str = "datasets"
    scenario: str = "HalfCheetah"
    agent_conf: str = "2x3"
    agent_obsk: int = 1
    max_steps: int | None = None
    vault_name: str | None = None
    seed: int = 0
    total_steps: int = 25_000
    random_steps: int = 5_000
    frames_per_batch: int = 50
    updates_per_step: float = 1.0
    eval_every: int = 2_500
    eval_episodes: int = 3
    checkpoint_every: int = 5_000
    episodes: int = 10
    noise_sigma: float = 0.2
    replay_every: int = 1
    replay_episodes: int | None = None
    poor_target: float | None = None
    medium_target: float | None = None
    poor_fraction: float = 0.1
    medium_fraction: float = 0.3
    stop_after: int | None = None
    progress: bool = True
    learner: MATD3Config = field(default_factory=MATD3Config)

    def __post_init__(self):
        if self.replay_every < 1 or (self.replay_episodes is not None and self.replay_episodes < 1):
            raise ValueError(f"replay_every and replay_episodes must be >= 1, got {self.replay_every} and "
                             f"{self.replay_episodes}")
        for name in ("total_steps", "eval_every", "checkpoint_every"):
            if getattr(self, name) % self.frames_per_batch:
                raise ValueError(f"{name}={getattr(self, name)} must be a multiple of "
                                 f"frames_per_batch={self.frames_per_batch}")
        if self.vault_name is None:
            n_agents = int(self.agent_conf.split("x")[0]) if "x" in self.agent_conf else ""
            self.vault_name = f"{n_agents}{self.scenario.lower()}.vlt"

    def signature(self) -> dict:
        """The settings that determine the data (all but ``stop_after`` / ``progress``)."""
        d = dataclasses.asdict(self)
        d.pop("stop_after"), d.pop("progress")
        return d
