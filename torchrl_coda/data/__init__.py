"""Trajectory data: TorchRL transitions <-> diffusion channels, normalisation, datasets."""
