"""The one synthetic-sampling routine shared by :class:`CODATransform` and :class:`CODACollector`.

``SyntheticSource.generate()`` draws trajectories from a :class:`TrajectoryDiffusion` for the
*current* policy (paper Algorithm 2, line "D_syn <- {tau ~ F(. | pi_phi, D_theta; lambda)}"):

* policy guidance (``guidance=PolicyGuidance(actor, scale)``): classifier guidance toward the
  live actor's log-likelihood (CODA, MaMuJoCo variant);
* classifier-free guidance (``condition=callable``): the callable returns the current
  condition ``y`` (CODA's policy descriptor, e.g. the polynomial-game actor's joint action, or a
  fixed high return for the return-conditioned baseline);
* neither: unconditional diffusion (the SynthER-style baseline).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDictBase

from torchrl_coda.data.trajectories import MASK
from torchrl_coda.diffusion.guidance import PolicyGuidance
from torchrl_coda.diffusion.model import TrajectoryDiffusion


@dataclass
class SyntheticConfig:
    """How much to generate per refresh.

    Attributes:
        num_trajectories: trajectories per refresh (paper: 1000 generated samples).
        cfg_scale: CFG weight ``w`` when a condition is used (paper: 1.0).
        use_ema: sample with the EMA weights.
    """

    num_trajectories: int = 1000
    cfg_scale: float = 1.0
    use_ema: bool = True

    def __post_init__(self):
        if self.num_trajectories < 1:
            raise ValueError(f"SyntheticConfig.num_trajectories must be >= 1, got {self.num_trajectories}")


def valid_transitions(windows: TensorDictBase) -> TensorDictBase:
    """Flatten ``[n, H]`` windows to the ``[M]`` transitions whose next step is known.

    A step is kept where ``"mask"`` is True (its successor is in the window) or where it
    terminates (its successor is irrelevant); the ``"mask"`` key is dropped.
    """
    flat = windows.reshape(-1)
    keep = flat.get(MASK).reshape(-1) | flat.get(("next", "terminated")).reshape(-1)
    return flat[keep].exclude(MASK)


class SyntheticSource:
    """Generates synthetic windows for the live policy from a trained diffusion model.

    Args:
        model: the trained :class:`TrajectoryDiffusion` (held by reference).
        guidance: policy guidance (holds the live actor by reference), or ``None``.
        condition: ``() -> y`` returning the current CFG condition ``[Y]`` or ``[n, Y]``, or
            ``None``. Exclusive with ``guidance``.
        config: sizes and CFG weight.
        generator: source of randomness (the sampler's noise).
    """

    def __init__(
        self,
        model: TrajectoryDiffusion,
        *,
        guidance: PolicyGuidance | None = None,
        condition: Callable[[], torch.Tensor] | None = None,
        config: SyntheticConfig | None = None,
        generator: torch.Generator | None = None,
    ):
        if guidance is not None and condition is not None:
            raise ValueError("give either guidance (policy guidance) or condition (CFG), not both")
        if condition is not None and model.config.cond_dim == 0:
            raise ValueError("condition= needs a conditional model (DiffusionConfig.cond_dim > 0)")
        if condition is None and model.config.cond_dim > 0:
            raise ValueError("this model is conditional (cond_dim > 0): pass condition=")
        self.model = model
        self.guidance = guidance
        self.condition = condition
        self.config = config or SyntheticConfig()
        self.generator = generator
        self.num_generated = 0

    @property
    def policy(self):
        """The live policy that guidance follows (``None`` without policy guidance)."""
        return None if self.guidance is None else self.guidance.policy

    @torch.no_grad()
    def generate_windows(self, n: int | None = None) -> TensorDictBase:
        """``[n, H]`` synthetic windows for the current policy (``"synthetic"`` True)."""
        n = n or self.config.num_trajectories
        cond = None
        if self.condition is not None:
            cond = torch.as_tensor(self.condition(), dtype=torch.float32).detach()
        windows = self.model.sample(
            n,
            guidance=self.guidance,
            cond=cond,
            cfg_scale=self.config.cfg_scale,
            generator=self.generator,
            use_ema=self.config.use_ema,
        )
        self.num_generated += n
        return windows

    def generate(self, n: int | None = None) -> TensorDictBase:
        """Synthetic transitions ``[M]`` for the current policy (valid rows of ``n`` windows)."""
        return valid_transitions(self.generate_windows(n))


def _is_index(key) -> bool:
    return key == "index" or (isinstance(key, tuple) and key[-1] == "index")


def conform_to(rows: TensorDictBase, like: TensorDictBase) -> TensorDictBase:
    """Give synthetic ``rows`` exactly the keys, nesting and dtypes of a template batch.

    Keys of ``like`` that ``rows`` has are copied (cast to the template's dtype and
    broadcast to its per-row shape); keys the model does not generate are zero-filled,
    except ``"index"`` keys, set to -1 (no storage slot); keys of ``rows`` absent from
    ``like`` are dropped. Used where synthetic rows meet real ones in one batch
    (``torch.cat`` needs equal keys).

    Args:
        rows: synthetic rows, batch ``[*R]`` (e.g. ``[M]`` transitions or ``[n, H]`` windows).
        like: a non-empty template batch ``[*B]`` (e.g. one offline sample).

    Returns:
        A new TensorDict of batch ``[*R]`` with ``like``'s structure.
    """
    if like.numel() == 0:
        raise ValueError("the template batch (like=) is empty")
    out = like.reshape(-1)[0].expand(*rows.batch_size).clone()
    have = set(rows.keys(True, True))
    for key in out.keys(True, True):
        dst = out.get(key)
        if key in have:
            dst.copy_(rows.get(key).to(dst.dtype).expand_as(dst))
        elif _is_index(key):
            dst.fill_(-1)
        else:
            dst.zero_()
    if rows.batch_dims and rows.names[-1] == "time":
        out.refine_names(*rows.names)
    return out
