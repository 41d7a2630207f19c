"""Small reusable training loops."""

from torchrl_coda.train.polynomial import BiasTrainConfig, BiasTrainResult, train_bias_actor

__all__ = ["BiasTrainConfig", "BiasTrainResult", "train_bias_actor"]
