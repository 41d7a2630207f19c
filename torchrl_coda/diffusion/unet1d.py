"""1-D temporal U-Net denoiser network over ``[B, C, H]`` trajectories (paper, App. Hyperparameters).

Convolutions run over time (kernel 3). A noise-level embedding, a learned positional embedding
and an optional condition embedding are fused in one latent space and injected into every
block through learned linear projections. Any horizon works, ``H = 1`` included: down-sampling
is a stride-2 convolution and up-sampling restores the skip's exact length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class UNet1DConfig:
    """Architecture of the temporal U-Net.

    Attributes:
        dim: base width ("U-Net embedding": 32 for polynomial games, 16 for MaMuJoCo).
        dim_mults: width multiplier of each resolution level ("U-Net blocks": 2 levels).
        kernel_size: temporal convolution kernel.
        emb_dim: width of the fused noise/position/condition embedding (``None``: ``dim``,
            the paper's "condition embedding dimension").
        groups: GroupNorm groups (clipped to divide each width).
    """

    dim: int = 16
    dim_mults: tuple[int, ...] = (1, 2)
    kernel_size: int = 3
    emb_dim: int | None = None
    groups: int = 8


def _norm(width: int, groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(math.gcd(width, groups), width)


class FourierNoiseEmbedding(nn.Module):
    """Sinusoidal features of ``c_noise`` (``[B] -> [B, dim]``)."""

    def __init__(self, dim: int, max_period: float = 10_000.0):
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half) / max(half, 1))
        self.register_buffer("freqs", freqs, persistent=False)
        self.dim = dim

    def forward(self, c_noise: torch.Tensor) -> torch.Tensor:
        args = c_noise[:, None].float() * self.freqs[None]
        emb = torch.cat([args.cos(), args.sin()], dim=-1)
        if self.dim % 2:
            emb = F.pad(emb, (0, 1))
        return emb


class ResBlock1D(nn.Module):
    """``GN-SiLU-Conv`` twice with the fused embedding added in between, plus a residual path.

    The embedding enters as ``W_e e + W_p p_t``: a per-sample projection of the noise/condition
    embedding ``e [B, E]`` and a per-time projection of the positional table ``p [E, L]``.
    """

    def __init__(self, width_in: int, width_out: int, emb_dim: int, kernel_size: int, groups: int):
        super().__init__()
        pad = kernel_size // 2
        self.norm1 = _norm(width_in, groups)
        self.conv1 = nn.Conv1d(width_in, width_out, kernel_size, padding=pad)
        self.emb_proj = nn.Linear(emb_dim, width_out)
        self.pos_proj = nn.Linear(emb_dim, width_out, bias=False)
        self.norm2 = _norm(width_out, groups)
        self.conv2 = nn.Conv1d(width_out, width_out, kernel_size, padding=pad)
        self.skip = nn.Conv1d(width_in, width_out, 1) if width_in != width_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = h + self.emb_proj(emb)[:, :, None] + self.pos_proj(pos.transpose(0, 1)).transpose(0, 1)
        h = self.conv2(F.silu(self.norm2(h)))
        return h + self.skip(x)


class TemporalUNet1D(nn.Module):
    """The raw network ``F(x; c_noise, y)`` of EDM for trajectories.

    Args:
        channels: C, the number of trajectory channels.
        horizon: H, the number of time steps (sets the learned positional table).
        cond_dim: size of the condition ``y`` (0: unconditional only).
        config: architecture.

    Shapes:
        ``x [B, C, H]``, ``c_noise [B]``, ``cond [B, cond_dim]``, ``cond_mask [B]`` -> ``[B, C, H]``.
    """

    def __init__(
        self, channels: int, horizon: int, cond_dim: int = 0, config: UNet1DConfig | None = None
    ):
        super().__init__()
        config = config or UNet1DConfig()
        if channels < 1 or horizon < 1:
            raise ValueError(f"channels and horizon must be >= 1, got {channels}, {horizon}")
        self.channels, self.horizon, self.cond_dim = channels, horizon, cond_dim
        dim, k, g = config.dim, config.kernel_size, config.groups
        emb_dim = config.emb_dim or dim
        widths = [dim * m for m in config.dim_mults]

        self.noise_emb = nn.Sequential(
            FourierNoiseEmbedding(emb_dim),
            nn.Linear(emb_dim, emb_dim),
            nn.SiLU(),
            nn.Linear(emb_dim, emb_dim),
        )
        self.cond_emb = (
            nn.Sequential(nn.Linear(cond_dim, emb_dim), nn.SiLU(), nn.Linear(emb_dim, emb_dim))
            if cond_dim > 0
            else None
        )
        self.pos_emb = nn.Parameter(torch.randn(emb_dim, horizon) * 0.02)

        self.inp = nn.Conv1d(channels, widths[0], k, padding=k // 2)
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        w_prev = widths[0]
        for level, w in enumerate(widths):
            self.down.append(ResBlock1D(w_prev, w, emb_dim, k, g))
            last = level == len(widths) - 1
            self.downsample.append(
                nn.Identity() if last else nn.Conv1d(w, w, k, stride=2, padding=k // 2)
            )
            w_prev = w
        self.mid = ResBlock1D(w_prev, w_prev, emb_dim, k, g)
        self.up = nn.ModuleList()
        self.upconv = nn.ModuleList()
        for level in reversed(range(len(widths))):
            w = widths[level]
            self.up.append(ResBlock1D(w_prev + w, w, emb_dim, k, g))
            self.upconv.append(
                nn.Conv1d(w, widths[level - 1], k, padding=k // 2) if level > 0 else nn.Identity()
            )
            w_prev = widths[level - 1] if level > 0 else w
        self.out_norm = _norm(widths[0], g)
        self.out = nn.Conv1d(widths[0], channels, k, padding=k // 2)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def _embedding(
        self, c_noise: torch.Tensor, cond: torch.Tensor | None, cond_mask: torch.Tensor | None
    ) -> torch.Tensor:
        emb = self.noise_emb(c_noise)
        if cond is not None:
            if self.cond_emb is None:
                raise ValueError("this network was built with cond_dim=0 and takes no condition")
            if cond.shape != (c_noise.shape[0], self.cond_dim):
                raise ValueError(
                    f"cond must have shape [B, {self.cond_dim}] = [{c_noise.shape[0]}, "
                    f"{self.cond_dim}], got {list(cond.shape)}"
                )
            ce = self.cond_emb(cond.to(emb.dtype))
            if cond_mask is not None:
                ce = ce * cond_mask.to(ce.dtype)[:, None]
            emb = emb + ce
        return F.silu(emb)

    def forward(
        self,
        x: torch.Tensor,
        c_noise: torch.Tensor,
        cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if x.ndim != 3 or x.shape[1] != self.channels or x.shape[2] != self.horizon:
            raise ValueError(
                f"expected x of shape [B, {self.channels}, {self.horizon}], got {list(x.shape)}"
            )
        emb = self._embedding(c_noise, cond, cond_mask)
        pos = self.pos_emb
        h = self.inp(x)
        skips = []
        for block, down in zip(self.down, self.downsample):
            h = block(h, emb, pos)
            skips.append(h)
            h = down(h)
            if h.shape[-1] != pos.shape[-1]:
                pos = F.adaptive_avg_pool1d(pos[None], h.shape[-1])[0]
        h = self.mid(h, emb, pos)
        for block, upconv in zip(self.up, self.upconv):
            skip = skips.pop()
            if h.shape[-1] != skip.shape[-1]:
                h = F.interpolate(h, size=skip.shape[-1], mode="nearest")
                pos = F.adaptive_avg_pool1d(self.pos_emb[None], skip.shape[-1])[0]
            h = block(torch.cat([h, skip], dim=1), emb, pos)
            h = upconv(h)
        return self.out(F.silu(self.out_norm(h)))
