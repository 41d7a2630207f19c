"""The paper's "CDF normaliser": per-channel empirical-CDF uniformisation, then logit.

Forward, per channel c (paper App. "Ensuring diffusion occurs in unconstrained space")::

    u = F_c(x)                      piecewise-linear empirical CDF through K knots
    z = logit(u)                    u in [u_0, u_{K-1}] = [1/(2T), 1 - 1/(2T)]: never +-inf

Inverse: ``x = F_c^{-1}(sigmoid(z))`` with ``sigmoid(z)`` clipped to ``[u_0, u_{K-1}]``, so the
inverse lands in ``[min_c, max_c]`` of the training data: bounded variables (actions in
[-1, 1], terminal flags in {0, 1}) keep their bounds exactly. The inverse is piecewise linear
in ``u`` and therefore differentiable almost everywhere, which policy guidance relies on.
The K knot levels are evenly spaced between the ``(rank - 1/2)/T`` plotting positions of the
smallest and largest sample; tied values (e.g. flags) map to the middle of their CDF step.
"""

from __future__ import annotations

import torch
from torch import nn


def _interp(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor, right: bool) -> torch.Tensor:
    """Batched piecewise-linear interpolation. ``x [C, M]``, ``xp, fp [C, K]`` -> ``[C, M]``."""
    k = xp.shape[-1]
    if k == 1:
        return fp.expand_as(x)
    idx = torch.searchsorted(xp, x.contiguous(), right=right).clamp(1, k - 1)
    x0, x1 = xp.gather(-1, idx - 1), xp.gather(-1, idx)
    f0, f1 = fp.gather(-1, idx - 1), fp.gather(-1, idx)
    span = x1 - x0
    w = torch.where(span > 0, (x - x0) / torch.where(span > 0, span, 1), 0).clamp(0, 1)
    return f0 + w * (f1 - f0)


def _check_fit_data(data: torch.Tensor, num_channels: int, name: str) -> None:
    """The checks of a normaliser's ``fit``: flat ``[T, C]``, not empty, finite (``ValueError`` naming what is wrong)."""
    if data.ndim != 2 or data.shape[1] != num_channels:
        raise ValueError(f"{name}.fit expects [T, {num_channels}] data, got {list(data.shape)}")
    if data.shape[0] == 0:
        raise ValueError(f"{name}.fit got an empty dataset (T = 0)")
    if not torch.isfinite(data).all():
        bad = (~torch.isfinite(data)).any(0).nonzero().flatten().tolist()
        raise ValueError(f"{name}.fit: non-finite values in channels {bad}")


class CDFNormalizer(nn.Module):
    """Per-channel empirical CDF + logit normaliser for ``[..., C, H]`` or ``[..., C]`` tensors.

    Args:
        num_channels: C.
        num_knots: K, the number of CDF knots kept per channel (quantiles of the data).
        channel_dim: which axis holds the channels in :meth:`forward` / :meth:`inverse`
            (``-2`` for ``[B, C, H]`` trajectories).
    """

    def __init__(self, num_channels: int, num_knots: int = 1024, channel_dim: int = -2):
        super().__init__()
        if num_knots < 2:
            raise ValueError(f"num_knots must be >= 2, got {num_knots}")
        self.num_knots = num_knots
        self.channel_dim = channel_dim
        self.register_buffer("knots", torch.zeros(num_channels, num_knots, dtype=torch.float64))
        self.register_buffer(
            "levels",
            torch.linspace(0.25, 0.75, num_knots, dtype=torch.float64).expand(num_channels, -1).clone(),
        )
        self.register_buffer("fitted", torch.tensor(False))

    @property
    def num_channels(self) -> int:
        return self.knots.shape[0]

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> "CDFNormalizer":
        """Fit on flat data ``[T, C]``.

        Raises:
            ValueError: on an empty input, a wrong channel count or non-finite values.
        """
        _check_fit_data(data, self.num_channels, "CDFNormalizer")
        t = data.shape[0]
        k = self.num_knots
        # knot levels: K evenly spaced plotting positions from 1/(2T) to 1 - 1/(2T); the knots are
        # the data's quantiles there (linear interpolation between order statistics)
        levels = torch.linspace(0.5 / t, 1 - 0.5 / t, k, dtype=torch.float64)
        sorted_data = data.to(torch.float64).sort(dim=0).values.T  # [C, T]
        pos = (levels * t - 0.5).clamp(0, t - 1)
        lo = pos.floor().long()
        hi = (lo + 1).clamp(max=t - 1)
        frac = pos - lo
        knots = sorted_data[:, lo] * (1 - frac) + sorted_data[:, hi] * frac
        levels = levels.expand(self.num_channels, -1)
        self.knots.copy_(knots.to(self.knots.dtype))
        self.levels.copy_(levels.to(self.levels.dtype))
        self.fitted.fill_(True)
        return self

    def _to_rows(self, x: torch.Tensor, num_channels: int | None = None) -> tuple[torch.Tensor, tuple]:
        num_channels = num_channels or self.num_channels
        cd = self.channel_dim % x.ndim
        if x.shape[cd] != num_channels:
            raise ValueError(
                f"expected {num_channels} channels on dim {self.channel_dim}, got shape "
                f"{list(x.shape)}"
            )
        moved = x.movedim(cd, 0)
        return moved.reshape(num_channels, -1), (cd, moved.shape)

    @staticmethod
    def _from_rows(rows: torch.Tensor, info: tuple) -> torch.Tensor:
        cd, shape = info
        return rows.reshape(shape).movedim(0, cd)

    def _check_fitted(self):
        if not bool(self.fitted):
            raise RuntimeError("CDFNormalizer is not fitted: call fit(data) first")

    def cdf(self, x: torch.Tensor) -> torch.Tensor:
        """Uniformise: ``x -> u`` in ``[u_0, u_{K-1}]`` (ties map to their CDF step's middle)."""
        self._check_fitted()
        rows, info = self._to_rows(x)
        knots, levels = self.knots.to(rows.dtype), self.levels.to(rows.dtype)
        u = 0.5 * (_interp(rows, knots, levels, True) + _interp(rows, knots, levels, False))
        return self._from_rows(u, info)

    def inverse_cdf(self, u: torch.Tensor, channels: slice | None = None) -> torch.Tensor:
        """``u -> x`` in ``[min, max]`` of the training data, differentiable in ``u``.

        The knot levels are evenly spaced, so the segment of ``u`` is found by index arithmetic
        (no search): this is the hot path of policy guidance.

        Args:
            u: uniformised values with the channels on ``channel_dim``.
            channels: optional slice of the normaliser's channels that ``u`` holds.
        """
        self._check_fitted()
        knots, levels = self.knots, self.levels
        if channels is not None:
            knots, levels = knots[channels], levels[channels]
        rows, info = self._to_rows(u, knots.shape[0])
        knots, levels = knots.to(rows.dtype), levels.to(rows.dtype)
        lo, hi = levels[:, :1], levels[:, -1:]
        k = knots.shape[1]
        pos = (torch.minimum(torch.maximum(rows, lo), hi) - lo) * ((k - 1) / (hi - lo))
        i0 = pos.detach().floor().long().clamp(0, k - 2)
        x0, x1 = knots.gather(1, i0), knots.gather(1, i0 + 1)
        return self._from_rows(x0 + (pos - i0) * (x1 - x0), info)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise: ``z = logit(F(x))`` (computed in float64, returned in ``x``'s dtype)."""
        return torch.logit(self.cdf(x.double())).to(x.dtype)

    def inverse(self, z: torch.Tensor, channels: slice | None = None) -> torch.Tensor:
        """Denormalise: ``x = F^{-1}(sigmoid(z))`` (float64 inside, so the data's bounds are hit
        exactly; returned in ``z``'s dtype). ``channels`` selects a slice of the channels."""
        return self.inverse_cdf(torch.sigmoid(z.double()), channels).to(z.dtype)


#: the units a StandardNormalizer can measure a channel in
STANDARD_UNITS = ("std", "step", "step_sqrt")


class StandardNormalizer(nn.Module):
    """Per-channel affine normaliser ``z = (x - mean_c) / std_c``, the ablation against the CDF one.

    The CDF normaliser makes every channel's marginal Gaussian, but bends the near-linear links
    between channels (a position moves by its velocity times ``dt``) into non-linear ones; an
    affine map keeps them linear. Same interface as :class:`CDFNormalizer` (``fit``, ``forward``,
    ``inverse(z, channels)``, ``fitted``). Its inverse does not clip to the data's range: callers
    that need bounds (the sampler's action channels) clamp. A channel that is constant in the data
    (a contact force of a body that never touches anything) is ``constant``: its inverse is that
    value exactly, whatever the network outputs.

    With ``unit="step"`` a channel's unit is the smaller of its std and the std of its one-step
    change ``x_{t+1} - x_t`` within episodes (``fit(data, steps=...)``). A channel that moves little
    per step against its spread (HalfCheetah's root height and pitch: 0.39 and 0.14 of their std in
    the Replay vault) is then larger in the network's units, so an error of the same size in those
    units is that much smaller in the data's. The simulator is most sensitive to exactly those entries
    (``benchmarks/physics_sensitivity.py``). ``unit="step_sqrt"`` caps that magnification at its square
    root: the unit is the geometric mean ``sqrt(std * min(std, step std))`` (pitch x2.7 instead of x7.1
    on Replay), a middle way between the z-score and the step unit.

    Args:
        num_channels: C.
        channel_dim: which axis holds the channels (``-2`` for ``[B, C, H]`` trajectories).
        min_std: floor on a channel's std (a constant channel, e.g. ``terminated`` in HalfCheetah).
        unit: ``"std"`` (z-score), ``"step"`` (the smaller of the std and the one-step change's) or
            ``"step_sqrt"`` (the geometric mean of the std and the ``"step"`` unit).
    """

    def __init__(self, num_channels: int, channel_dim: int = -2, min_std: float = 1e-3, unit: str = "std"):
        super().__init__()
        if unit not in STANDARD_UNITS:
            raise ValueError(f"StandardNormalizer unit must be one of {list(STANDARD_UNITS)}, got {unit!r}")
        self.channel_dim, self.min_std, self.unit = channel_dim, min_std, unit
        self.register_buffer("mean", torch.zeros(num_channels, dtype=torch.float64))
        self.register_buffer("std", torch.ones(num_channels, dtype=torch.float64))
        self.register_buffer("constant", torch.zeros(num_channels, dtype=torch.bool))
        self.register_buffer("fitted", torch.tensor(False))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints written before constant channels were recorded have no "constant": none were
        state_dict.setdefault(prefix + "constant", torch.zeros_like(self.constant))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def num_channels(self) -> int:
        return self.mean.shape[0]

    @torch.no_grad()
    def fit(self, data: torch.Tensor, steps: torch.Tensor | None = None) -> "StandardNormalizer":
        """Fit on flat data ``[T, C]`` (same errors as :meth:`CDFNormalizer.fit`).

        Args:
            data: the transitions' channels.
            steps: ``[M, C]`` one-step changes ``x_{t+1} - x_t`` within episodes; required with
                ``unit="step"`` or ``"step_sqrt"`` (``ValueError`` without), ignored with ``unit="std"``.
        """
        _check_fit_data(data, self.num_channels, "StandardNormalizer")
        d = data.to(torch.float64)
        self.mean.copy_(d.mean(0))
        std = d.std(0, correction=0)
        if self.unit != "std":
            if steps is None or steps.ndim != 2 or steps.shape[1] != self.num_channels or steps.shape[0] < 2:
                raise ValueError(
                    f"StandardNormalizer(unit={self.unit!r}) needs steps [M >= 2, C={self.num_channels}] (one-step changes "
                    f"within episodes), got {None if steps is None else list(steps.shape)}"
                )
            step = steps.to(torch.float64).std(0, correction=0)
            unit = torch.where(step > self.min_std, torch.minimum(std, step), std)
            std = unit if self.unit == "step" else (std * unit).sqrt()
        self.constant.copy_((d == d[:1]).all(0))
        self.std.copy_(std.clamp_min(self.min_std))
        self.fitted.fill_(True)
        return self

    def _affine(self, x: torch.Tensor, channels: slice | None):
        if not bool(self.fitted):
            raise RuntimeError("StandardNormalizer is not fitted: call fit(data) first")
        mean, std = self.mean, self.std
        if channels is not None:
            mean, std = mean[channels], std[channels]
        cd = self.channel_dim % x.ndim
        if x.shape[cd] != mean.shape[0]:
            raise ValueError(f"expected {mean.shape[0]} channels on dim {self.channel_dim}, got shape {list(x.shape)}")
        shape = [1] * x.ndim
        shape[cd] = -1
        return mean.to(x.dtype).reshape(shape), std.to(x.dtype).reshape(shape)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mean, std = self._affine(x, None)
        return (x - mean) / std

    def inverse(self, z: torch.Tensor, channels: slice | None = None) -> torch.Tensor:
        """``x = mean + std * z`` (``mean`` exactly on constant channels); ``channels`` selects a slice."""
        mean, std = self._affine(z, channels)
        x = mean + std * z
        constant = self.constant if channels is None else self.constant[channels]
        if bool(constant.any()):
            x = torch.where(constant.reshape(std.shape), mean.expand_as(x), x)
        return x


#: the normalisers a ``DiffusionConfig`` can name
NORMALIZERS = ("cdf", "standard", "step", "step_sqrt")
#: those whose fit needs the data's one-step changes (``fit(data, steps=...)``)
STEP_NORMALIZERS = ("step", "step_sqrt")


def make_normalizer(kind: str, num_channels: int, num_knots: int = 1024) -> nn.Module:
    """The normaliser named ``kind`` (``"cdf"``: the paper's; ``"standard"``: affine z-score;
    ``"step"``: affine, each channel in the smaller of its std and its one-step change's;
    ``"step_sqrt"``: affine, the geometric mean of the std and the ``"step"`` unit)."""
    if kind == "cdf":
        return CDFNormalizer(num_channels, num_knots)
    if kind == "standard":
        return StandardNormalizer(num_channels)
    if kind in STEP_NORMALIZERS:
        return StandardNormalizer(num_channels, unit=kind)
    raise ValueError(f"unknown normalizer {kind!r}; choose one of {list(NORMALIZERS)}")
