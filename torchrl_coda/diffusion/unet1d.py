"""1-D temporal U-Net denoiser network over ``[B, C, H]`` trajectories (paper, App. Hyperparameters).

Convolutions run over time (kernel 3). A noise-level embedding, a learned positional embedding
and an optional condition embedding are fused in one latent space and injected into every
block through learned linear projections. Any horizon works, ``H = 1`` included: down-sampling
is a stride-2 convolution and up-sampling restores the skip's exact length.

Inside, activations are kept time-major (``[B, L, W]``): a temporal convolution is one matmul
over the ``k`` stacked time shifts, and normalisation is a per-step LayerNorm over channels.
On CPUs this is several times faster than ``Conv1d`` + ``GroupNorm`` at these small widths,
and for ``L = 1`` the convolution reduces to its centre tap.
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
        kernel_size: temporal convolution kernel (odd).
        emb_dim: width of the fused noise/position/condition embedding (``None``: ``dim``,
            the paper's "condition embedding dimension").
    """

    dim: int = 16
    dim_mults: tuple[int, ...] = (1, 2)
    kernel_size: int = 3
    emb_dim: int | None = None

    def __post_init__(self):
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"UNet1DConfig.kernel_size must be odd and >= 1, got {self.kernel_size}")
        if self.dim < 1 or not self.dim_mults:
            raise ValueError("UNet1DConfig needs dim >= 1 and at least one level in dim_mults")


class TemporalConv(nn.Module):
    """Convolution over time on time-major input: ``[B, L, W_in] -> [B, ceil(L/stride), W_out]``.

    Same-padded with zeros; the ``k`` shifted copies are stacked on the channel axis and mixed
    by one linear layer (weights ``[W_out, k * W_in]``, tap-major).
    """

    def __init__(self, width_in: int, width_out: int, kernel_size: int = 3, stride: int = 1):
        super().__init__()
        self.width_in, self.kernel_size, self.stride = width_in, kernel_size, stride
        self.linear = nn.Linear(kernel_size * width_in, width_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k, s, length = self.kernel_size, self.stride, x.shape[1]
        if k == 1 or length == 1:  # only the centre tap sees data
            w = self.linear.weight.narrow(1, (k // 2) * self.width_in, self.width_in)
            return F.linear(x[:, ::s], w, self.linear.bias)
        w = self.linear.weight.view(-1, k, self.width_in).transpose(1, 2)  # [W_out, W_in, k]
        out = F.conv1d(x.transpose(1, 2), w, self.linear.bias, stride=s, padding=k // 2)
        return out.transpose(1, 2)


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
    """``Norm-SiLU-Conv`` twice with the fused embedding added in between, plus a residual path.

    The embedding enters as ``W_e e + W_p p_t``: a per-sample projection of the noise/condition
    embedding ``e [B, E]`` and a per-step projection of the positional table ``p [L, E]``.
    """

    def __init__(self, width_in: int, width_out: int, emb_dim: int, kernel_size: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(width_in)
        self.conv1 = TemporalConv(width_in, width_out, kernel_size)
        self.emb_proj = nn.Linear(emb_dim, width_out)
        self.pos_proj = nn.Linear(emb_dim, width_out, bias=False)
        self.norm2 = nn.LayerNorm(width_out)
        self.conv2 = TemporalConv(width_out, width_out, kernel_size)
        self.skip = nn.Linear(width_in, width_out) if width_in != width_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = h + (self.emb_proj(emb)[:, None] + self.pos_proj(pos))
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
        dim, k = config.dim, config.kernel_size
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
        self.pos_emb = nn.Parameter(torch.randn(horizon, emb_dim) * 0.02)
        # sequence length at each level (stride-2 down-sampling between levels)
        self.lengths = [horizon]
        for _ in widths[1:]:
            self.lengths.append((self.lengths[-1] - 1) // 2 + 1)

        self.inp = TemporalConv(channels, widths[0], k)
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        w_prev = widths[0]
        for level, w in enumerate(widths):
            self.down.append(ResBlock1D(w_prev, w, emb_dim, k))
            last = level == len(widths) - 1
            self.downsample.append(nn.Identity() if last else TemporalConv(w, w, k, stride=2))
            w_prev = w
        self.mid = ResBlock1D(w_prev, w_prev, emb_dim, k)
        self.up = nn.ModuleList()
        self.upconv = nn.ModuleList()
        for level in reversed(range(len(widths))):
            w = widths[level]
            self.up.append(ResBlock1D(w_prev + w, w, emb_dim, k))
            self.upconv.append(TemporalConv(w, widths[level - 1], k) if level > 0 else nn.Identity())
            w_prev = widths[level - 1] if level > 0 else w
        self.out_norm = nn.LayerNorm(widths[0])
        self.out = TemporalConv(widths[0], channels, k)
        nn.init.zeros_(self.out.linear.weight)
        nn.init.zeros_(self.out.linear.bias)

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

    def _positions(self) -> list[torch.Tensor]:
        """The learned positional table average-pooled to each level's length, ``[L_l, E]``."""
        table = self.pos_emb
        out = [table]
        for length in self.lengths[1:]:
            out.append(F.adaptive_avg_pool1d(table.T[None], length)[0].T)
        return out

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
        pos = self._positions()
        h = self.inp(x.transpose(1, 2))
        skips = []
        for level, (block, down) in enumerate(zip(self.down, self.downsample)):
            h = block(h, emb, pos[level])
            skips.append(h)
            h = down(h)
        h = self.mid(h, emb, pos[-1])
        for i, (block, upconv) in enumerate(zip(self.up, self.upconv)):
            level = len(self.up) - 1 - i
            h = block(torch.cat([h, skips.pop()], dim=-1), emb, pos[level])
            h = upconv(h)
            if level > 0:  # nearest up-sampling to the next level's length
                idx = torch.arange(self.lengths[level - 1], device=h.device) * h.shape[1]
                h = h[:, idx // self.lengths[level - 1]]
        return self.out(F.silu(self.out_norm(h))).transpose(1, 2)
