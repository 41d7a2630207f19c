"""Offline multi-agent losses (BRUD MADDPG over TorchRL DDPGLoss)."""

from torchrl_coda.objectives.maddpg import MADDPGLoss, brud_splice  # noqa: E402
from torchrl_coda.objectives.maddpg_bc import MADDPGBCConfig, MADDPGBCLoss, PassThrough, make_target_updater  # noqa: E402

__all__ = [
    "MADDPGBCConfig",
    "MADDPGBCLoss",
    "MADDPGLoss",
    "PassThrough",
    "brud_splice",
    "make_target_updater",
]
