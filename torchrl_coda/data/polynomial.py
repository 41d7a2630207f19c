"""Offline datasets for the polynomial games from named behaviour distributions (DESIGN §7).

Behaviours (joint actions ``(a_x, a_y)``, always clipped to the action bounds):

- ``"uniform"``: uniform on ``[low, high]²`` (full coverage, centred).
- ``"gaussian"``: centred Gaussian ``N(0, diag(std²))``.
- ``"offset_gaussian"``: Gaussian ``N(mean, diag(std²))`` (``mean`` defaults to ``(0.3, -0.2)``).
- ``"mixture"``: mixture of Gaussians ``Σ w_k N(μ_k, diag(s_k²))`` (``components``).

Datasets are TorchRL transition TensorDicts, batch ``[n]``, with the layout of
:mod:`torchrl_coda.data.keys` (one step per episode: ``("next", "done"|"terminated")`` True, truncated False).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_coda.data.keys import TransitionKeys

BEHAVIOURS: tuple[str, ...] = ("uniform", "gaussian", "offset_gaussian", "mixture")


@dataclass(frozen=True)
class PolynomialDatasetConfig:
    """Behaviour distribution and size of a polynomial-game dataset.

    Args:
        behaviour: one of ``BEHAVIOURS``.
        size: number of transitions (paper: 4000 transitions sampled).
        mean: Gaussian mean ``(μ_x, μ_y)``; ``None`` gives ``(0, 0)`` for ``"gaussian"`` and
            ``(0.3, -0.2)`` for ``"offset_gaussian"``.
        std: Gaussian std ``(s_x, s_y)`` (before clipping).
        components: mixture components ``((w, (μ_x, μ_y), (s_x, s_y)), ...)``; weights are normalised.
            Default: two blobs at ``±(0.5, -0.5)``, i.e. mass on the anti-diagonal.
        low: lower action bound (clip).
        high: upper action bound (clip).
    """

    behaviour: str = "uniform"
    size: int = 4000
    mean: tuple[float, float] | None = None
    std: tuple[float, float] = (0.4, 0.4)
    components: Sequence[tuple[float, tuple[float, float], tuple[float, float]]] = (
        (0.5, (0.5, -0.5), (0.2, 0.2)),
        (0.5, (-0.5, 0.5), (0.2, 0.2)),
    )
    low: float = -1.0
    high: float = 1.0


def sample_behaviour_actions(
    config: PolynomialDatasetConfig = PolynomialDatasetConfig(),
    n: int | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Joint actions from a behaviour distribution.

    Args:
        config: the behaviour.
        n: number of samples (default ``config.size``).
        generator: RNG.

    Returns:
        ``[n, 2]`` float32 joint actions in ``[low, high]``.
    """
    n = config.size if n is None else n
    b = config.behaviour
    if b == "uniform":
        a = config.low + (config.high - config.low) * torch.rand(n, 2, generator=generator)
    elif b in ("gaussian", "offset_gaussian"):
        mean = config.mean if config.mean is not None else ((0.0, 0.0) if b == "gaussian" else (0.3, -0.2))
        a = torch.tensor(mean) + torch.tensor(config.std) * torch.randn(n, 2, generator=generator)
    elif b == "mixture":
        w = torch.tensor([float(c[0]) for c in config.components])
        mu = torch.tensor([c[1] for c in config.components], dtype=torch.float32)
        sd = torch.tensor([c[2] for c in config.components], dtype=torch.float32)
        k = torch.multinomial(w / w.sum(), n, replacement=True, generator=generator)
        a = mu[k] + sd[k] * torch.randn(n, 2, generator=generator)
    else:
        raise ValueError(f"unknown behaviour {b!r}; expected one of {BEHAVIOURS}")
    return a.clamp(config.low, config.high).float()


def transitions_from_actions(
    actions: torch.Tensor, reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], keys: TransitionKeys = TransitionKeys(state=None)
) -> TensorDict:
    """One-step transitions of a polynomial game for given joint actions.

    Args:
        actions: ``[n, 2]`` joint actions.
        reward_fn: ``R(a_x, a_y)``.
        keys: key layout (group ``"agent"``).

    Returns:
        TensorDict ``[n]`` with ``("agent", "observation"|"action")`` ``[n, 2, 1]``,
        ``("next", "agent", "observation"|"reward")`` ``[n, 2, 1]``, root and per-agent done flags.
    """
    n = actions.shape[0]
    a = actions.reshape(n, 2, 1).float()
    r = reward_fn(a[:, 0, 0], a[:, 1, 0]).float().reshape(n, 1, 1).expand(n, 2, 1).clone()
    obs = torch.zeros(n, 2, 1)
    f1 = torch.zeros(n, 1, dtype=torch.bool)
    f2 = torch.zeros(n, 2, 1, dtype=torch.bool)
    g = keys.group
    td = TensorDict(
        {
            g: {"observation": obs, "action": a, "done": f2, "terminated": f2.clone(), "truncated": f2.clone()},
            "done": f1,
            "terminated": f1.clone(),
            "truncated": f1.clone(),
            "next": {
                g: {
                    "observation": obs.clone(),
                    "reward": r,
                    "done": ~f2,
                    "terminated": ~f2,
                    "truncated": f2.clone(),
                },
                "done": ~f1,
                "terminated": ~f1,
                "truncated": f1.clone(),
            },
        },
        batch_size=[n],
    )
    return td


def uniform_batch_sampler(data: TensorDictBase) -> Callable[[int, torch.Generator | None], TensorDictBase]:
    """A ``data_source(batch_size, generator)`` drawing batches uniformly with replacement from ``data``.

    The returned callable is what :func:`torchrl_coda.train.polynomial.train_bias_actor` consumes; a
    diffusion-augmented source only needs the same signature.
    """

    def sample(batch_size: int, generator: torch.Generator | None = None) -> TensorDictBase:
        idx = torch.randint(0, data.shape[0], (batch_size,), generator=generator)
        return data[idx]

    return sample
