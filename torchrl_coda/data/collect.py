"""Moved to :mod:`torchrl_coda.train.dataset_generator.collect` (the MATD3 dataset generator is a training loop).

Kept for one release so that ``python -m torchrl_coda.data.collect ...`` and old imports still work;
it warns and forwards to the new module.
"""

import warnings

from torchrl_coda.train.dataset_generator.collect import *  # noqa: F401,F403 (the deprecated re-export)
from torchrl_coda.train.dataset_generator.collect import main

warnings.warn("torchrl_coda.data.collect moved to torchrl_coda.train.dataset_generator.collect; "
              "the old name goes in the next release",
              DeprecationWarning, stacklevel=2)

if __name__ == "__main__":
    main()
