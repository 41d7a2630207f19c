"""Trajectory data: TorchRL transitions <-> diffusion channels, normalisation, datasets."""

from torchrl_coda.data.polynomial import (  # noqa: E402
    PolynomialDatasetConfig,
    make_polynomial_dataset,
    sample_behaviour_actions,
    transitions_from_actions,
    uniform_batch_sampler,
)
