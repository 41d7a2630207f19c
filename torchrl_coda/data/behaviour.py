"""Moved to :mod:`torchrl_coda.train.dataset_generator.behaviour` (the MATD3 learner of the dataset generator).

Kept for one release so that old imports still work; it warns and re-exports.
"""

import warnings

from torchrl_coda.train.dataset_generator.behaviour import *  # noqa: F401,F403 (the deprecated re-export)

warnings.warn("torchrl_coda.data.behaviour moved to torchrl_coda.train.dataset_generator.behaviour; "
              "the old name goes in the next release",
              DeprecationWarning, stacklevel=2)
