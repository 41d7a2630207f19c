"""``PassThrough``: let TorchRL's stock losses keep critic-only inputs (``TD3BCLoss``, ``IQLLoss``)."""

from __future__ import annotations

from collections.abc import Sequence

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey


class PassThrough(TensorDictModuleBase):
    """Wrap a module so that it declares extra ``in_keys`` it does not use.

    TorchRL losses that build the critic input from ``tensordict.select(*actor.in_keys)`` (``TD3BCLoss``,
    ``IQLLoss``) then keep critic-only keys such as ``"state"``.

    Args:
        module: the wrapped TensorDict module (its parameters are this module's parameters).
        extra_in_keys: keys to add to ``in_keys``.
    """

    def __init__(self, module: TensorDictModuleBase, extra_in_keys: Sequence[NestedKey]):
        super().__init__()
        self.module = module
        extra = [k for k in extra_in_keys if k not in module.in_keys]
        self.in_keys = [*module.in_keys, *extra]
        self.out_keys = list(module.out_keys)

    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        return self.module(tensordict, *args, **kwargs)

    def get_dist(self, tensordict: TensorDictBase, *args, **kwargs):
        """Delegates to the wrapped ``ProbabilisticActor`` (used by ``IQLLoss``)."""
        return self.module.get_dist(tensordict, *args, **kwargs)
