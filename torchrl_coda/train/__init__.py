"""The experiments' training code, one sub-package per job.

* :mod:`torchrl_coda.train.dataset_generator`: the MATD3 dataset generator (MaMuJoCo vaults);
* :mod:`torchrl_coda.train.mamujoco`: the MaMuJoCo experiment (runs, sweeps, summaries);
* :mod:`torchrl_coda.train.polynomial`: the polynomial-game experiment (its bias-actor loop is
  re-exported here).

The flat modules beside them (``collect``, ``mamujoco_config``, ``summary``, ...) are deprecated
re-exports of the moved code, kept for one release.
"""

from torchrl_coda.train.polynomial import (
    BiasTrainConfig,
    BiasTrainResult,
    largest_return_drop,
    train_bias_actor,
    updates_to_optimum,
)

__all__ = ["BiasTrainConfig", "BiasTrainResult", "largest_return_drop", "train_bias_actor", "updates_to_optimum"]
