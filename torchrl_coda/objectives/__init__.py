"""Offline multi-agent losses: BRUD MADDPG over TorchRL's DDPGLoss, MADDPG+BC on recurrent windows, BC."""

from torchrl_coda.objectives.maddpg import MADDPGLoss, brud_splice  # noqa: E402
from torchrl_coda.objectives.maddpg_bc import BCLoss, MADDPGBCConfig, MADDPGBCLoss, make_target_updater  # noqa: E402
from torchrl_coda.objectives.passthrough import PassThrough  # noqa: E402

__all__ = [
    "BCLoss",
    "MADDPGBCConfig",
    "MADDPGBCLoss",
    "MADDPGLoss",
    "PassThrough",
    "brud_splice",
    "make_target_updater",
]
