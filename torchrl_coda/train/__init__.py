"""Small reusable training loops."""

from torchrl_coda.train.polynomial import (
    BiasTrainConfig,
    BiasTrainResult,
    largest_return_drop,
    train_bias_actor,
    updates_to_optimum,
)

__all__ = ["BiasTrainConfig", "BiasTrainResult", "largest_return_drop", "train_bias_actor", "updates_to_optimum"]
