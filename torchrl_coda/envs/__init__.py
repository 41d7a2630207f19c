"""Environments: polynomial games and MaMuJoCo, as TorchRL envs."""
