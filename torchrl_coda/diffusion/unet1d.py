"""1-D temporal U-Net denoiser network over ``[B, C, H]`` trajectories (paper, App. Hyperparameters).

Convolutions run over time (kernel 3). A noise-level embedding, a learned positional embedding
and an optional condition embedding are fused in one latent space and injected into every
block through learned linear projections (``UNet1DConfig.attention_heads`` adds self-attention over
time after the middle block). Any horizon works, ``H = 1`` included: down-sampling
is a stride-2 convolution and up-sampling restores the skip's exact length.

The forward is written for small widths on CPUs, where a forward is dominated not by its
FLOPs but by the passes over memory around them. It keeps the same maths as the plain
formulation (``benchmarks/reference_unet.py`` holds it; the tests compare the two) with:

* one layout throughout: activations are time-major ``[B, L, W]`` and every temporal
  convolution reads and writes them as channels-last images (:func:`temporal_conv`), so no
  transpose copies surround the convolutions;
* the LayerNorm inside each residual block computed from already-centred input: the block's
  first convolution and its embedding projections have their output channels centred
  (``W - mean_c W``), so they produce ``h - mean_c(h)`` directly, and the variance is one
  matrix-vector product (:func:`centred_norm_silu`; the LayerNorm kernel is slow on rows of
  16 or 32 channels);
* biases folded into as few passes as possible (per-step + per-sample embedding terms added in
  place; the skip's bias joins the second convolution's; a learned skip is one ``addmm``);
* SiLU in place, up-sampling written straight into the skip concatenation, and the weight-only
  tensors of all this (centred weights, positional terms, summed biases) cached between calls
  when no gradient is needed (:meth:`TemporalUNet1D._folded`);
* with :meth:`TemporalUNet1D.preconditioned`, EDM's ``c_in``/``c_skip``/``c_out`` folded into
  the first and last layers (:class:`~torchrl_coda.diffusion.precond.EDMPrecond` uses it).

When the weights need gradients (fitting), the forward takes the variants that are cheaper to
differentiate: LayerNorm's own kernel (it ignores the channel mean, so no centring), SiLU and
adds out of place (in-place ops on the convolutions' views would copy in the backward), one
``cat`` for the up-sampling, and on the CPU the convolutions as one matrix product of the stacked
time shifts (:data:`CPU_TRAINING_CONV`: in a profile conv2d's backward took twice its FLOP share).
Parameter names and shapes are unchanged, so every checkpoint keeps loading; outputs equal the plain formulation's to float rounding (about 1e-7 relative).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class UNet1DConfig:
    """Architecture of the temporal U-Net.

    Attributes:
        dim: base width. Default 96, the MaMuJoCo realism ablation's (``docs/realism.md``; 64
            before): the paper's "U-Net embedding" (32 for polynomial games, 16 for MaMuJoCo,
            :meth:`~torchrl_coda.diffusion.config.DiffusionConfig.paper`) learns little joint
            structure over 49 MaMuJoCo channels.
        dim_mults: width multiplier of each resolution level ("U-Net blocks": 2 levels).
        kernel_size: temporal convolution kernel (odd).
        emb_dim: width of the fused noise/position/condition embedding (``None``: ``dim``,
            the paper's "condition embedding dimension").
        attention_heads: heads of a self-attention block over time after the middle block
            (:class:`TemporalSelfAttention`; 0, the default: none, a convolution-only U-Net as
            the paper's). It must divide the middle block's width.
    """

    dim: int = 96
    dim_mults: tuple[int, ...] = (1, 2)
    kernel_size: int = 3
    emb_dim: int | None = None
    attention_heads: int = 0

    def __post_init__(self):
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"UNet1DConfig.kernel_size must be odd and >= 1, got {self.kernel_size}")
        if self.dim < 1 or not self.dim_mults:
            raise ValueError("UNet1DConfig needs dim >= 1 and at least one level in dim_mults")
        width = self.dim * self.dim_mults[-1]
        if self.attention_heads < 0 or (self.attention_heads and width % self.attention_heads):
            raise ValueError(f"UNet1DConfig.attention_heads must be >= 0 and divide the middle width {width}, "
                             f"got {self.attention_heads}")


#: how :func:`temporal_conv` runs on the CPU when a gradient is needed (fitting): ``"im2col"``, the
#: stacked time shifts times the weight (:class:`_ShiftedLinear`: its backward is two matrix products,
#: a fit step of the width-96 network 1.14 x faster than with conv2d's, ``benchmarks/fit_step.py``),
#: or ``"conv2d"`` (the sampling path's kernel). Without a gradient, under autocast
#: (``DiffusionConfig.autocast``) and on other devices, conv2d.
CPU_TRAINING_CONV = "im2col"


def temporal_conv(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, kernel_size: int, stride: int = 1
) -> torch.Tensor:
    """Same-padded convolution over time of time-major input, without layout copies.

    ``out[b, t] = bias + sum_j weight[:, j W_in : (j + 1) W_in] @ x[b, stride t + j - k // 2]``
    (zeros outside ``[0, L)``). ``x [B, L, W_in]`` (contiguous) is read as the channels-last
    image ``[B, W_in, 1, L]`` and the tap-major weight ``[W_out, k * W_in]`` as the channels-last
    kernel ``[W_out, W_in, 1, k]``: both are views, ``conv2d`` runs its native channels-last
    kernel and its channels-last result is the time-major ``[B, ceil(L / stride), W_out]``.
    For ``k = 1`` or ``L = 1`` only the centre tap sees data: one linear layer. On the CPU with a
    gradient needed, the same sum runs as one matrix product of the stacked shifts
    (:data:`CPU_TRAINING_CONV`, :class:`_ShiftedLinear`).
    """
    w_in = x.shape[2]
    if kernel_size == 1 or x.shape[1] == 1:
        w = weight.narrow(1, (kernel_size // 2) * w_in, w_in)
        return F.linear(x[:, ::stride], w, bias)
    if (CPU_TRAINING_CONV == "im2col" and x.device.type == "cpu" and not torch.is_autocast_enabled("cpu")
            and (_needs_grad(x) or _needs_grad(weight) or (bias is not None and _needs_grad(bias)))):
        return _ShiftedLinear.apply(x, weight, bias, kernel_size, stride)
    w = weight.view(weight.shape[0], 1, kernel_size, w_in).permute(0, 3, 1, 2)
    y = F.conv2d(x.unsqueeze(1).permute(0, 3, 1, 2), w, bias, stride=(1, stride), padding=(0, kernel_size // 2))
    return y.permute(0, 2, 3, 1).flatten(1, 2)


def _tap_range(j: int, kernel_size: int, stride: int, length: int, out_len: int) -> tuple[int, int, int]:
    """Output steps ``[lo, hi)`` whose tap ``j`` reads inside ``[0, length)``, and the first input step read."""
    shift = j - kernel_size // 2  # output step t reads input step stride t + shift
    lo = (max(0, -shift) + stride - 1) // stride  # the first t with stride t + shift >= 0
    hi = min(out_len, (length - 1 - shift) // stride + 1) if length - 1 - shift >= 0 else 0
    return lo, max(hi, lo), stride * lo + shift


class _ShiftedLinear(torch.autograd.Function):
    """:func:`temporal_conv` as ``cols @ W^T + b``, ``cols [B, L_out, k W_in]`` the stacked time shifts.

    The backward is two matrix products (``dW = g^T cols``, ``dcols = g W``) and ``k`` shifted
    adds of ``dcols`` into ``dx``: on the CPU cheaper than conv2d's backward on these
    channels-last views (``benchmarks/fit_step.py``). Saves ``cols`` (``k`` times the input) instead of
    the input.
    """

    @staticmethod
    def forward(ctx, x, weight, bias, kernel_size: int, stride: int):
        b, length, w_in = x.shape
        out_len = (length - 1) // stride + 1
        cols = x.new_empty(b, out_len, kernel_size, w_in)
        ranges = [_tap_range(j, kernel_size, stride, length, out_len) for j in range(kernel_size)]
        for j, (lo, hi, first) in enumerate(ranges):
            cols[:, :lo, j].zero_()
            cols[:, hi:, j].zero_()
            if hi > lo:
                cols[:, lo:hi, j] = x[:, first: first + stride * (hi - lo - 1) + 1: stride]
        flat = cols.view(b * out_len, kernel_size * w_in)
        y = torch.addmm(bias, flat, weight.t()) if bias is not None else torch.mm(flat, weight.t())
        ctx.save_for_backward(flat, weight)
        ctx.shape, ctx.ranges, ctx.stride, ctx.has_bias = (b, length, w_in, out_len, kernel_size), ranges, stride, bias is not None
        return y.view(b, out_len, weight.shape[0])

    @staticmethod
    def backward(ctx, grad):
        flat, weight = ctx.saved_tensors
        b, length, w_in, out_len, kernel_size = ctx.shape
        g = grad.reshape(b * out_len, weight.shape[0])
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        grad_x = grad_w = grad_b = None
        if need_w:
            grad_w = torch.mm(g.t(), flat)
        if need_b and ctx.has_bias:
            grad_b = g.sum(0)
        if need_x:
            dcols = torch.mm(g, weight).view(b, out_len, kernel_size, w_in)
            grad_x = grad.new_zeros(b, length, w_in)
            for j, (lo, hi, first) in enumerate(ctx.ranges):
                if hi > lo:
                    grad_x[:, first: first + ctx.stride * (hi - lo - 1) + 1: ctx.stride] += dcols[:, lo:hi, j]
        return grad_x, grad_w, grad_b, None, None


class TemporalConv(nn.Module):
    """Convolution over time on time-major input: ``[B, L, W_in] -> [B, ceil(L/stride), W_out]``.

    Same-padded with zeros. The weights are those of one linear layer over the ``k`` stacked
    time shifts (``linear.weight [W_out, k * W_in]``, tap-major); :func:`temporal_conv` runs it.
    """

    def __init__(self, width_in: int, width_out: int, kernel_size: int = 3, stride: int = 1):
        super().__init__()
        self.width_in, self.kernel_size, self.stride = width_in, kernel_size, stride
        self.linear = nn.Linear(kernel_size * width_in, width_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return temporal_conv(x, self.linear.weight, self.linear.bias, self.kernel_size, self.stride)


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


def _needs_grad(t: torch.Tensor) -> bool:
    return torch.is_grad_enabled() and t.requires_grad


def _add(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a + b``, in place into ``a`` without autograd (under autograd an in-place add on the
    convolutions' channels-last views would make the backward copy through the views)."""
    return a + b if _needs_grad(a) or _needs_grad(b) else a.add_(b)


def norm_silu(x: torch.Tensor, norm: nn.LayerNorm) -> torch.Tensor:
    """``SiLU(LayerNorm(x))`` over the channel (last) axis (the SiLU in place without autograd)."""
    y = F.layer_norm(x, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
    return F.silu(y, inplace=not _needs_grad(y))


def centred_norm_silu(c: torch.Tensor, norm: nn.LayerNorm) -> torch.Tensor:
    """``SiLU(LayerNorm(h))`` from the centred ``c = h - mean_c(h)`` (``[..., W]``).

    LayerNorm divides the centred input by ``sqrt(mean_c(c^2) + eps)``; with ``c`` given, that
    variance is one matrix-vector product of ``c^2`` with ``1 / W``, and the normalised,
    affine, activated output is one ``addcmul`` and one in-place SiLU. Equal to
    ``SiLU(LayerNorm(h))`` to float rounding; without autograd the normalisation costs about
    half of the LayerNorm kernel's time on rows of 16 or 32 channels (CPU). (With autograd its
    backward is several passes where LayerNorm's is one kernel: training uses :func:`norm_silu`.)
    """
    width = c.shape[-1]
    flat = c.reshape(-1, width)
    var = torch.mm(flat.square(), flat.new_full((width, 1), 1.0 / width))  # [N, 1]
    out = torch.addcmul(norm.bias, flat * var.add_(norm.eps).rsqrt_(), norm.weight)
    return F.silu(out, inplace=not _needs_grad(out)).view(c.shape)


def _centred(w: torch.Tensor) -> torch.Tensor:
    """Weights (``[W_out, ...]``) or bias (``[W_out]``) with the mean over outputs removed."""
    return w - w.mean(0, keepdim=True)


class ResBlock1D(nn.Module):
    """``Norm-SiLU-Conv`` twice with the fused embedding added in between, plus a residual path.

    The embedding enters as ``W_e e + W_p p_t``: a per-sample projection of the noise/condition
    embedding ``e [B, E]`` and a per-step projection of the positional table ``p [L, E]``::

        h   = conv1(SiLU(norm1(x))) + W_e e + W_p p_t
        out = conv2(SiLU(norm2(h))) + skip(x)

    ``h`` is only read by ``norm2``, which removes its channel mean: the forward builds
    ``h - mean_c(h)`` directly with channel-centred ``conv1``, ``W_e`` and ``W_p`` (linear maps
    commute with centring) and normalises it with :func:`centred_norm_silu`.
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

    def folded(self, pos: torch.Tensor, centred: bool = True) -> "Folded":
        """The forward's weight-only tensors for the positional table ``pos [L, E]``.

        ``centred``: with the output channels of ``conv1``, ``W_e``, ``W_p`` and their biases
        centred (the sampling path, :func:`centred_norm_silu`); ``False`` (training: LayerNorm's
        own kernel and backward are cheaper there, and it ignores the channel mean anyway).
        """
        conv1 = self.conv1.linear
        prep = _centred if centred else _identity
        bias2 = self.conv2.linear.bias
        if isinstance(self.skip, nn.Linear):
            bias2 = bias2 + self.skip.bias
        return Folded(
            prep(conv1.weight),
            torch.addmm(prep(conv1.bias), pos, prep(self.pos_proj.weight).t()),
            prep(self.emb_proj.weight),
            prep(self.emb_proj.bias),
            bias2,
            centred,
        )

    def forward(
        self, x: torch.Tensor, emb: torch.Tensor, pos: torch.Tensor, folded: "Folded | None" = None
    ) -> torch.Tensor:
        """``x [B, L, W_in]`` (contiguous), ``emb [B, E]``, ``pos [L, E]`` -> ``[B, L, W_out]``.

        ``folded``: :meth:`folded` of ``pos``, when the caller has it already (cached).
        """
        f = folded if folded is not None else self.folded(pos, centred=not _needs_grad(self.conv1.linear.weight))
        c = temporal_conv(norm_silu(x, self.norm1), f.conv1_weight, None, self.conv1.kernel_size)
        c = _add(_add(c, F.linear(emb, f.emb_weight, f.emb_bias).unsqueeze(1)), f.per_step)  # h (- mean_c h)
        a = centred_norm_silu(c, self.norm2) if f.centred else norm_silu(c, self.norm2)
        out = temporal_conv(a, self.conv2.linear.weight, f.conv2_bias, self.conv2.kernel_size)
        if isinstance(self.skip, nn.Linear):  # (addmm, not addmm_: FlopCounterMode counts it)
            flat = torch.addmm(out.reshape(-1, out.shape[-1]), x.reshape(-1, x.shape[-1]), self.skip.weight.t())
            return flat.view(out.shape)
        return _add(out, x)


class Folded(NamedTuple):
    """Weight-only tensors of one :class:`ResBlock1D` forward (see :meth:`ResBlock1D.folded`)."""

    conv1_weight: torch.Tensor
    per_step: torch.Tensor  # [L, W]: conv1 bias + W_p p_t
    emb_weight: torch.Tensor
    emb_bias: torch.Tensor
    conv2_bias: torch.Tensor  # conv2 bias (+ skip bias)
    centred: bool

    def detach(self) -> "Folded":
        return Folded(*(t.detach() for t in self[:5]), self.centred)


class TemporalSelfAttention(nn.Module):
    """Multi-head self-attention over time, with a residual path (time-major ``[B, L, W]``)::

        out = x + W_o softmax(Q K^T / sqrt(d)) V,   [Q, K, V] = W_qkv LayerNorm(x)

    Every step reads every other step of its window in one layer, where the convolutions reach
    ``k // 2`` steps per layer. ``W_o`` starts at zero, so a new block is the identity and the
    network it joins starts as the convolution-only one.
    """

    def __init__(self, width: int, heads: int):
        super().__init__()
        if heads < 1 or width % heads:
            raise ValueError(f"TemporalSelfAttention needs heads >= 1 dividing width {width}, got {heads}")
        self.heads = heads
        self.norm = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, length, width = x.shape
        qkv = self.qkv(self.norm(x)).view(b, length, 3, self.heads, width // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each [B, heads, L, d]
        a = F.scaled_dot_product_attention(q, k, v)
        return x + self.proj(a.transpose(1, 2).reshape(b, length, width))


def _identity(t: torch.Tensor) -> torch.Tensor:
    return t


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
        self.mid_attn = TemporalSelfAttention(w_prev, config.attention_heads) if config.attention_heads else None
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
        self._fold_cache: tuple | None = None  # (parameter signature, folded weights)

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

    def _check(self, x: torch.Tensor) -> None:
        if x.ndim != 3 or x.shape[1] != self.channels or x.shape[2] != self.horizon:
            raise ValueError(
                f"expected x of shape [B, {self.channels}, {self.horizon}], got {list(x.shape)}"
            )

    def _folded(self) -> list["Folded"]:
        """Every block's :meth:`ResBlock1D.folded` (down, mid, up order).

        They depend on the weights only: without autograd they are cached and rebuilt when a
        parameter changes (its storage or its in-place version counter: optimiser and EMA
        steps, ``load_state_dict``, moves between devices).
        """
        params = list(self.parameters())
        key = None
        train = torch.is_grad_enabled() and any(p.requires_grad for p in params)
        if not train:
            try:
                key = tuple((p.data_ptr(), p._version) for p in params)
            except RuntimeError:  # parameters made in inference mode have no version counter
                key = None
        if key is not None and self._fold_cache is not None and self._fold_cache[0] == key:
            return self._fold_cache[1]
        pos = self._positions()
        blocks = [*self.down, self.mid, *self.up]
        levels = [*range(len(self.down)), len(self.down) - 1, *reversed(range(len(self.up)))]
        folded = [block.folded(pos[level], centred=not train) for block, level in zip(blocks, levels)]
        if key is not None and not torch.is_inference_mode_enabled():  # (inference tensors stay out)
            self._fold_cache = (key, [f.detach() for f in folded])
        return folded

    def _trunk(self, h: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        """Down path, middle block and up path: ``[B, H, W_0] -> SiLU(out_norm(.)) [B, H, W_0]``."""
        folded = iter(self._folded())
        skips = []
        for block, down in zip(self.down, self.downsample):
            h = block(h, emb, None, next(folded))
            skips.append(h)
            h = down(h)
        h = self.mid(h, emb, None, next(folded))
        if self.mid_attn is not None:
            h = self.mid_attn(h)
        for block, upconv in zip(self.up, self.upconv):
            h = upconv(block(_upsample_cat(h, skips.pop()), emb, None, next(folded)))
        return norm_silu(h, self.out_norm)

    def forward(
        self,
        x: torch.Tensor,
        c_noise: torch.Tensor,
        cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``F(x; c_noise, y)``, ``[B, C, H] -> [B, C, H]``."""
        self._check(x)
        emb = self._embedding(c_noise, cond, cond_mask)
        a = self._trunk(self.inp(x.transpose(1, 2).contiguous()), emb)
        return self.out(a).transpose(1, 2)

    def preconditioned(
        self,
        x: torch.Tensor,
        c_skip: torch.Tensor,
        c_out: torch.Tensor,
        c_in: torch.Tensor,
        c_noise: torch.Tensor,
        cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """EDM's ``D = c_skip x + c_out F(c_in x; c_noise, y)`` with the scalings folded in.

        The per-sample ``c_in`` scales the input while it is transposed to time-major (one
        pass instead of two); ``c_out`` scales the last convolution's ``W_0``-wide input instead
        of its ``C``-wide output (``c_out (W a + b) = W (c_out a) + c_out b``); and
        ``c_skip x + c_out b`` is one ``addcmul`` to which the convolution is added.

        Args:
            x: ``[B, C, H]`` noisy trajectories.
            c_skip, c_out, c_in, c_noise: the EDM coefficients, each ``[B]``.
            cond, cond_mask: as :meth:`forward`.

        Returns:
            The denoised ``[B, C, H]`` (contiguous).
        """
        self._check(x)
        emb = self._embedding(c_noise, cond, cond_mask)
        b, c, h = x.shape
        if torch.is_grad_enabled() and (x.requires_grad or c_in.requires_grad):  # out= has no autograd
            x_t = (x * c_in.view(-1, 1, 1)).transpose(1, 2).contiguous()
        else:
            x_t = torch.mul(x.transpose(1, 2), c_in.view(-1, 1, 1), out=x.new_empty(b, h, c))
        a = self._trunk(self.inp(x_t), emb)
        a = a.mul_(c_out.view(-1, 1, 1)) if not torch.is_grad_enabled() else a * c_out.view(-1, 1, 1)
        out = self.out.linear
        f = temporal_conv(a, out.weight, None, self.out.kernel_size).transpose(1, 2)  # c_out W a
        d = torch.addcmul(torch.outer(c_out, out.bias).unsqueeze(-1), x, c_skip.view(-1, 1, 1))
        return d.add_(f)


def _upsample_cat(h: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
    """``cat([nearest_upsample(h, L), skip], -1)`` for ``h [B, L', W_h]``, ``skip [B, L, W_s]``.

    The levels' lengths satisfy ``L' = ceil(L / 2)``, so nearest up-sampling (step ``t`` reads
    ``floor(t L' / L)``) repeats each step twice and drops the last copy when ``L`` is odd. Both
    halves are written straight into the output, with no intermediate up-sampled tensor.
    """
    b, length, w_s = skip.shape
    src, w_h = h.shape[1], h.shape[2]
    if _needs_grad(h) or _needs_grad(skip):  # slice writes are slow to differentiate: one cat
        up = h if src == length else h.unsqueeze(2).expand(b, src, 2, w_h).flatten(1, 2)[:, :length]
        return torch.cat([up, skip], -1)
    out = h.new_empty(b, length, w_h + w_s)
    top = out[..., :w_h]
    if src == length:
        top.copy_(h)
    else:  # length is 2 src or 2 src - 1
        pairs = length // 2
        top[:, : 2 * pairs].unflatten(1, (pairs, 2)).copy_(h[:, :pairs].unsqueeze(2))
        if length % 2:
            top[:, -1] = h[:, -1]
    out[..., w_h:] = skip
    return out
