"""``CODACollectorConfig``: the sizes and refresh settings of a :class:`~torchrl_coda.collectors.coda.CODACollector`.

The collector builds one from its keyword arguments (``collector.config``), validating them here.
"""

from __future__ import annotations

from dataclasses import dataclass

from torchrl_coda.replay.adaptive_scale import AdaptiveScale, resolve_guidance_scale


@dataclass
class CODACollectorConfig:
    """Sizes of a :class:`CODACollector`.

    Attributes:
        frames_per_batch: requested transitions per batch; a batch has
            ``ceil(frames_per_batch / H)`` windows of ``H`` steps.
        total_frames: stop after this many frames (``-1``: never stop).
        guidance_scale: lambda of :class:`PolicyGuidance` (paper: 0.6 to 1.0 on MaMuJoCo), or
            ``"auto"`` / an :class:`~torchrl_coda.replay.adaptive_scale.AdaptiveScale`: lambda chosen
            per batch (one generation round) from a probe of a log grid.
        schedule: guidance schedule name (default ``"cosine"``, see ``guidance_schedule``).
        cfg_scale: CFG weight ``w`` when a ``condition`` is used (paper: 1.0).
        refresh_every: generate a new batch once the last one is this many iterations old
            (default 1: every iteration; ``None``: only when stale).
        stale_nats: also generate when the last batch's mean log-likelihood per action entry
            under the current policy has fallen by more than this since its generation
            (``None``: off).
        stale_check_every: iterations between staleness checks (one actor forward each).
        stale_probe: windows of the batch in the staleness probe.
        accumulate: with a replay buffer, keep every batch written (``False``, the default:
            each new batch replaces the synthetic set, paper Algorithm 2).
    """

    frames_per_batch: int
    total_frames: int = -1
    guidance_scale: float | str | AdaptiveScale = 1.0
    schedule: str = "cosine"
    cfg_scale: float = 1.0
    refresh_every: int | None = 1
    stale_nats: float | None = None
    stale_check_every: int = 1
    stale_probe: int = 64
    accumulate: bool = False

    def __post_init__(self):
        if self.frames_per_batch < 1:
            raise ValueError(f"frames_per_batch must be >= 1, got {self.frames_per_batch}")
        if self.total_frames == 0 or self.total_frames < -1:
            raise ValueError(f"total_frames must be > 0 or -1 (endless), got {self.total_frames}")
        resolve_guidance_scale(self.guidance_scale)  # a number, "auto" or an AdaptiveScale
        if self.refresh_every is not None and self.refresh_every < 1:
            raise ValueError(f"refresh_every must be >= 1 or None, got {self.refresh_every}")
