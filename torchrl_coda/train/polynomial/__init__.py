"""The polynomial-game experiment (paper Fig. 1-2).

* :mod:`~torchrl_coda.train.polynomial.bias_actor`: the training loop of the bias actor
  (:func:`train_bias_actor`, :class:`BiasTrainConfig`), re-exported here as before;
* :mod:`~torchrl_coda.train.polynomial.games`: the experiment as a library (every method, seeds:
  :func:`~torchrl_coda.train.polynomial.games.run_game`), what ``examples/polynomial_games.py`` runs.
"""

from torchrl_coda.train.polynomial.bias_actor import (
    BiasTrainConfig,
    BiasTrainResult,
    largest_return_drop,
    train_bias_actor,
    updates_to_optimum,
)

__all__ = ["BiasTrainConfig", "BiasTrainResult", "largest_return_drop", "train_bias_actor", "updates_to_optimum"]
