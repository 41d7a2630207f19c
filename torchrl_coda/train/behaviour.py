"""Moved to :mod:`torchrl_coda.train.dataset_generator.behaviour` (the train package's rooms: one sub-package per job).

Kept for one release so that old imports still work;
it warns and re-exports the new module (its private names too, through ``__getattr__``).
"""

import importlib as _importlib
import warnings

from torchrl_coda.train.dataset_generator.behaviour import *  # noqa: F401,F403 (the deprecated re-export)

_new = _importlib.import_module("torchrl_coda.train.dataset_generator.behaviour")

warnings.warn("torchrl_coda.train.behaviour moved to torchrl_coda.train.dataset_generator.behaviour; "
              "the old name goes in the next release",
              DeprecationWarning, stacklevel=2)


def __getattr__(name):
    return getattr(_new, name)
