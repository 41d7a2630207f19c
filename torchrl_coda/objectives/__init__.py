"""Offline multi-agent losses (BRUD MADDPG over TorchRL DDPGLoss)."""

from torchrl_coda.objectives.maddpg import MADDPGLoss, brud_splice  # noqa: E402
