"""Offline multi-agent losses (BRUD MADDPG over TorchRL DDPGLoss)."""
