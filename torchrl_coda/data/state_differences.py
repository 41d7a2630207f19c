"""Window coordinates that generate one-step state differences instead of states.

With ``DiffusionConfig(state_differences=True)`` the network does not see each window's states
``z_0 .. z_{H-1}`` (normalised) but its first state and its scaled one-step differences::

    d_0 = z_0                                   the window's first state
    d_t = (z_t - z_{t-1}) / sd_c     t >= 1     sd_c: std of one-step differences of channel c

so the physics a learner consumes, ``s_{t+1} - s_t`` given ``(s_t, a_t)``, is what the model
generates, in units of its own spread. The map is linear and exactly invertible
(``z_t = d_0 + sd_c * sum_{u <= t} d_u``); every other channel passes through. It acts on
normalised ``[B, C, H]`` windows, after the per-channel normaliser, so the normalisers stay
per-channel and unchanged.

:class:`WindowCodec` chains the normaliser and these coordinates behind the normaliser's interface
(``forward(x)``, ``inverse(z, channels)``), which is what the sampler and policy guidance read.
"""

from __future__ import annotations

import torch
from torch import nn


class StateDifferences(nn.Module):
    """``[B, C, H]`` normalised windows <-> (first state, scaled one-step differences).

    Args:
        state: the state channels' slice of the layout.
        min_std: floor of a channel's difference std (a constant channel has none).
    """

    def __init__(self, state: slice, min_std: float = 1e-3):
        super().__init__()
        self.start, self.stop, self.min_std = state.start, state.stop, min_std
        self.register_buffer("diff_std", torch.ones(state.stop - state.start, dtype=torch.float64))
        self.register_buffer("fitted", torch.tensor(False))

    @torch.no_grad()
    def fit(self, windows: torch.Tensor) -> "StateDifferences":
        """Fit ``sd_c`` on normalised windows ``[W, C, H]`` (``H >= 2``; differences never cross an episode)."""
        if windows.ndim != 3 or windows.shape[-1] < 2:
            raise ValueError(f"StateDifferences.fit needs windows [W, C, H >= 2], got {list(windows.shape)}")
        diffs = windows[:, self.start:self.stop].double().diff(dim=-1)
        self.diff_std.copy_(diffs.transpose(0, 1).reshape(diffs.shape[1], -1).std(1, correction=0).clamp_min(self.min_std))
        self.fitted.fill_(True)
        return self

    def _state_part(self, channels: slice | None, num: int) -> tuple[slice, torch.Tensor] | None:
        """The state channels inside ``channels`` (local slice of the input, their ``sd``), or ``None``."""
        lo, hi = (0, num) if channels is None else (channels.start or 0, channels.stop)
        a, b = max(lo, self.start), min(hi, self.stop)
        if a >= b:
            return None
        return slice(a - lo, b - lo), self.diff_std[a - self.start:b - self.start]

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """``[B, C, H]`` normalised windows -> coordinates (state channels differenced)."""
        part = self._state_part(None, z.shape[1])
        if part is None:
            return z
        sl, sd = part
        out = z.clone()
        s = z[:, sl]
        out[:, sl, 1:] = (s[..., 1:] - s[..., :-1]) / sd.to(z.dtype).view(1, -1, 1)
        return out

    def inverse(self, d: torch.Tensor, channels: slice | None = None) -> torch.Tensor:
        """Coordinates ``[B, C', H]`` (``channels``: which of the C channels they hold) -> normalised windows."""
        part = self._state_part(channels, d.shape[1])
        if part is None:
            return d
        sl, sd = part
        s = d[:, sl]
        steps = torch.cat([s[..., :1], s[..., 1:] * sd.to(d.dtype).view(1, -1, 1)], dim=-1)
        return torch.cat([d[:, :sl.start], steps.cumsum(-1), d[:, sl.stop:]], dim=1)


class WindowCodec(nn.Module):
    """The normaliser followed by window coordinates, behind the normaliser's interface.

    ``forward(x [B, C, H]) = coords(normalizer(x))``; ``inverse(z, channels) =
    normalizer.inverse(coords.inverse(z, channels), channels)``. Holds references (not copies) to
    the model's own modules.
    """

    def __init__(self, normalizer: nn.Module, coords: StateDifferences):
        super().__init__()
        self.normalizer, self.coords = normalizer, coords

    @property
    def fitted(self) -> torch.Tensor:
        return self.normalizer.fitted

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.coords(self.normalizer(x))

    def inverse(self, z: torch.Tensor, channels: slice | None = None) -> torch.Tensor:
        return self.normalizer.inverse(self.coords.inverse(z, channels), channels)


__all__ = ["StateDifferences", "WindowCodec"]
