"""The reference network: the project's temporal U-Net and EDM preconditioning as they were
before the fast forward (torchrl_coda 0.x, commit db14fbf), frozen here unchanged.

It is what ``benchmarks/sampler.py`` drives with k-diffusion's ``sample_heun``, so that the
comparison is end to end (our sampler + our network against the reference sampler + the
reference network), and what ``tests/test_unet.py`` compares the fast forward with. Parameter
names and shapes are those of :class:`torchrl_coda.diffusion.unet1d.TemporalUNet1D` and
:class:`torchrl_coda.diffusion.precond.EDMPrecond`, so one ``state_dict`` loads into both.

Layout: activations time-major ``[B, L, W]``; every temporal convolution transposes to
``[B, W, L]`` for ``F.conv1d`` and back (the copies that the fast forward removes); per-step
``LayerNorm`` over channels, ``SiLU``; the noise/condition embedding and the learned positional
table (average-pooled per level) enter every residual block; ``D = c_skip x + c_out F(c_in x)``.

Do not edit: a change here changes the baseline of the benchmark and of the equivalence test.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class RefTemporalConv(nn.Module):
    """``[B, L, W_in] -> [B, ceil(L / stride), W_out]``; weight ``[W_out, k * W_in]`` (tap-major)."""

    def __init__(self, width_in: int, width_out: int, kernel_size: int = 3, stride: int = 1):
        super().__init__()
        self.width_in, self.kernel_size, self.stride = width_in, kernel_size, stride
        self.linear = nn.Linear(kernel_size * width_in, width_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k, s, length = self.kernel_size, self.stride, x.shape[1]
        if k == 1 or length == 1:
            w = self.linear.weight.narrow(1, (k // 2) * self.width_in, self.width_in)
            return F.linear(x[:, ::s], w, self.linear.bias)
        w = self.linear.weight.view(-1, k, self.width_in).transpose(1, 2)
        return F.conv1d(x.transpose(1, 2), w, self.linear.bias, stride=s, padding=k // 2).transpose(1, 2)


class RefFourierNoiseEmbedding(nn.Module):
    def __init__(self, dim: int, max_period: float = 10_000.0):
        super().__init__()
        half = dim // 2
        self.register_buffer("freqs", torch.exp(-math.log(max_period) * torch.arange(half) / max(half, 1)),
                             persistent=False)
        self.dim = dim

    def forward(self, c_noise: torch.Tensor) -> torch.Tensor:
        args = c_noise[:, None].float() * self.freqs[None]
        emb = torch.cat([args.cos(), args.sin()], dim=-1)
        return F.pad(emb, (0, 1)) if self.dim % 2 else emb


class RefResBlock1D(nn.Module):
    def __init__(self, width_in: int, width_out: int, emb_dim: int, kernel_size: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(width_in)
        self.conv1 = RefTemporalConv(width_in, width_out, kernel_size)
        self.emb_proj = nn.Linear(emb_dim, width_out)
        self.pos_proj = nn.Linear(emb_dim, width_out, bias=False)
        self.norm2 = nn.LayerNorm(width_out)
        self.conv2 = RefTemporalConv(width_out, width_out, kernel_size)
        self.skip = nn.Linear(width_in, width_out) if width_in != width_out else nn.Identity()

    def forward(self, x, emb, pos):
        h = self.conv1(F.silu(self.norm1(x)))
        h = h + (self.emb_proj(emb)[:, None] + self.pos_proj(pos))
        h = self.conv2(F.silu(self.norm2(h)))
        return h + self.skip(x)


class ReferenceUNet1D(nn.Module):
    """``F(x [B, C, H]; c_noise [B], cond [B, Y] | None, cond_mask [B] | None) -> [B, C, H]``.

    Args:
        channels, horizon, cond_dim: as :class:`torchrl_coda.diffusion.unet1d.TemporalUNet1D`.
        dim, dim_mults, kernel_size, emb_dim: the fields of ``UNet1DConfig`` (same defaults).
    """

    def __init__(self, channels: int, horizon: int, cond_dim: int = 0, dim: int = 16,
                 dim_mults: tuple[int, ...] = (1, 2), kernel_size: int = 3, emb_dim: int | None = None):
        super().__init__()
        self.channels, self.horizon, self.cond_dim = channels, horizon, cond_dim
        k, emb_dim = kernel_size, emb_dim or dim
        widths = [dim * m for m in dim_mults]
        self.noise_emb = nn.Sequential(RefFourierNoiseEmbedding(emb_dim), nn.Linear(emb_dim, emb_dim), nn.SiLU(),
                                       nn.Linear(emb_dim, emb_dim))
        self.cond_emb = (nn.Sequential(nn.Linear(cond_dim, emb_dim), nn.SiLU(), nn.Linear(emb_dim, emb_dim))
                         if cond_dim > 0 else None)
        self.pos_emb = nn.Parameter(torch.randn(horizon, emb_dim) * 0.02)
        self.lengths = [horizon]
        for _ in widths[1:]:
            self.lengths.append((self.lengths[-1] - 1) // 2 + 1)
        self.inp = RefTemporalConv(channels, widths[0], k)
        self.down, self.downsample = nn.ModuleList(), nn.ModuleList()
        w_prev = widths[0]
        for level, w in enumerate(widths):
            self.down.append(RefResBlock1D(w_prev, w, emb_dim, k))
            last = level == len(widths) - 1
            self.downsample.append(nn.Identity() if last else RefTemporalConv(w, w, k, stride=2))
            w_prev = w
        self.mid = RefResBlock1D(w_prev, w_prev, emb_dim, k)
        self.up, self.upconv = nn.ModuleList(), nn.ModuleList()
        for level in reversed(range(len(widths))):
            w = widths[level]
            self.up.append(RefResBlock1D(w_prev + w, w, emb_dim, k))
            self.upconv.append(RefTemporalConv(w, widths[level - 1], k) if level > 0 else nn.Identity())
            w_prev = widths[level - 1] if level > 0 else w
        self.out_norm = nn.LayerNorm(widths[0])
        self.out = RefTemporalConv(widths[0], channels, k)
        nn.init.zeros_(self.out.linear.weight)
        nn.init.zeros_(self.out.linear.bias)

    def _embedding(self, c_noise, cond, cond_mask):
        emb = self.noise_emb(c_noise)
        if cond is not None:
            ce = self.cond_emb(cond.to(emb.dtype))
            if cond_mask is not None:
                ce = ce * cond_mask.to(ce.dtype)[:, None]
            emb = emb + ce
        return F.silu(emb)

    def _positions(self):
        table = self.pos_emb
        out = [table]
        for length in self.lengths[1:]:
            out.append(F.adaptive_avg_pool1d(table.T[None], length)[0].T)
        return out

    def forward(self, x, c_noise, cond=None, cond_mask=None):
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
            if level > 0:
                idx = torch.arange(self.lengths[level - 1], device=h.device) * h.shape[1]
                h = h[:, idx // self.lengths[level - 1]]
        return self.out(F.silu(self.out_norm(h))).transpose(1, 2)


class ReferenceDenoiser(nn.Module):
    """``D(x; sigma) = c_skip x + c_out F(c_in x; c_noise)`` around :class:`ReferenceUNet1D`
    (same buffer ``sigma_data`` and parameter names as ``EDMPrecond``)."""

    def __init__(self, net: nn.Module, sigma_data: float):
        super().__init__()
        self.net = net
        self.register_buffer("sigma_data", torch.tensor(float(sigma_data)))

    def forward(self, x, sigma, cond=None, cond_mask=None):
        sigma = torch.as_tensor(sigma, dtype=x.dtype, device=x.device).reshape(-1).expand(x.shape[0])
        sd2 = self.sigma_data**2
        var = sigma**2 + sd2
        c_skip, c_out, c_in, c_noise = sd2 / var, sigma * self.sigma_data / var.sqrt(), var.rsqrt(), sigma.log() / 4
        view = (-1, 1, 1)
        return c_skip.view(view) * x + c_out.view(view) * self.net(c_in.view(view) * x, c_noise, cond, cond_mask)


def reference_denoiser_like(denoiser: nn.Module) -> ReferenceDenoiser:
    """A :class:`ReferenceDenoiser` with the architecture and weights of a project ``EDMPrecond``
    around a ``TemporalUNet1D`` (read from its attributes and its ``state_dict``)."""
    net = denoiser.net
    widths = [blk.conv2.linear.out_features for blk in net.down]
    dim = widths[0]
    ref = ReferenceUNet1D(
        net.channels, net.horizon, net.cond_dim, dim=dim, dim_mults=tuple(w // dim for w in widths),
        kernel_size=net.inp.kernel_size, emb_dim=net.pos_emb.shape[1],
    )
    out = ReferenceDenoiser(ref, float(denoiser.sigma_data))
    out.load_state_dict(denoiser.state_dict())
    return out.to(denoiser.sigma_data.device).train(denoiser.training)
