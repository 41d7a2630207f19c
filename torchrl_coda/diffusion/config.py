"""``DiffusionConfig``: everything that defines a trajectory diffusion model, with paper defaults."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from torchrl_coda.data.normalization import NORMALIZERS
from torchrl_coda.diffusion.loss import EDMLossConfig
from torchrl_coda.diffusion.precision import check_autocast
from torchrl_coda.diffusion.sampler import HeunSamplerConfig
from torchrl_coda.diffusion.unet1d import UNet1DConfig


#: learning-rate schedules of a fit (``TrajectoryDiffusion.learning_rate``)
LR_SCHEDULES = ("constant", "cosine")


@dataclass
class DiffusionConfig:
    """Everything that defines a trajectory diffusion model (paper App. "Diffusion Models").

    Attributes:
        horizon: H, time steps per trajectory (MaMuJoCo 20, polynomial games 1).
        unet: denoiser architecture (width 16, 2 levels, kernel 3 by default).
        loss: training-noise distribution (P_mean -1.2, P_std 1.2).
        sampler: EDM Algorithm 2 settings (40 steps, sigma in [0.002, 80], rho 7).
        sigma_data: std of the normalised data; ``None`` estimates it from the data at fit.
        cond_dim: size of the CFG condition (0: unconditional model).
        cond_dropout: probability of dropping the condition in training (paper 0.1).
        lr: Adam learning rate (paper 1e-3 MaMuJoCo, 1e-2 polynomial games).
        lr_schedule: ``"constant"`` (the paper's) or ``"cosine"``: ``lr * (1 + cos(pi k / K)) / 2``
            at step k of a fit to K steps (a function of the step, so a resumed fit follows it).
        batch_size: training batch (paper 1000).
        grad_clip: max gradient norm (``None``: no clipping).
        ema_decay: decay of the weight EMA used for sampling.
        num_knots: CDF knots per channel.
        normalizer: ``"cdf"`` (the paper's CDF + logit normaliser) or ``"standard"`` (per-channel
            z-score, which keeps linear links between channels linear).
        state_differences: generate each window's first state and its one-step state differences
            ``(z_t - z_{t-1}) / sd`` instead of the states (normalised units;
            :mod:`torchrl_coda.data.state_differences`); the physics ``s_{t+1} - s_t`` is then
            what the network outputs. Needs a state.
        sample_batch_size: trajectories per sampler call (bounds memory).
        trace_sampling: replay the sampler's denoiser calls from a TorchScript trace for batches of
            ``trace_min_batch`` trajectories or more (bit-equal outputs, less Python per call;
            :mod:`torchrl_coda.diffusion.traced`). ``False``: call the module.
        trace_min_batch: smallest traced batch (a trace costs about two forwards to record).
        autocast: ``None`` (float32 throughout) or ``"bfloat16"``: the network's forwards in
            sampling and fitting under ``torch.autocast`` with that dtype; weights, loss, sampler
            state and guidance stay float32 (:mod:`torchrl_coda.diffusion.precision`). For GPUs
            and CPUs with bfloat16 matrix units; slower than float32 on CPUs without them.
            Sampling under autocast is not traced.
    """

    horizon: int = 20
    unet: UNet1DConfig = field(default_factory=UNet1DConfig)
    loss: EDMLossConfig = field(default_factory=EDMLossConfig)
    sampler: HeunSamplerConfig = field(default_factory=HeunSamplerConfig)
    sigma_data: float | None = None
    cond_dim: int = 0
    cond_dropout: float = 0.1
    lr: float = 1e-3
    lr_schedule: str = "constant"
    batch_size: int = 1000
    grad_clip: float | None = 1.0
    ema_decay: float = 0.999
    num_knots: int = 1024
    normalizer: str = "cdf"
    state_differences: bool = False
    sample_batch_size: int = 4096
    trace_sampling: bool = True
    trace_min_batch: int = 256
    autocast: str | None = None

    def __post_init__(self):
        if self.horizon < 1:
            raise ValueError(f"DiffusionConfig.horizon must be >= 1, got {self.horizon}")
        if not 0.0 <= self.cond_dropout < 1.0:
            raise ValueError(f"DiffusionConfig.cond_dropout must be in [0, 1), got {self.cond_dropout}")
        if self.sigma_data is not None and not self.sigma_data > 0:
            raise ValueError(f"DiffusionConfig.sigma_data must be > 0 or None, got {self.sigma_data}")
        check_autocast(self.autocast)
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"DiffusionConfig.lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if self.normalizer not in NORMALIZERS:
            raise ValueError(f"DiffusionConfig.normalizer must be 'cdf' or 'standard', got {self.normalizer!r}")
        for name in ("lr", "batch_size", "sample_batch_size", "trace_min_batch"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DiffusionConfig.{name} must be > 0, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "DiffusionConfig":
        """Build from a (possibly nested) dict, e.g. a checkpoint's or a JSON file's config.

        Raises:
            TypeError: an unknown (e.g. mistyped) key, naming it and listing the known keys,
                or a value of the wrong type, naming the field.
        """
        nested = {"unet": UNet1DConfig, "loss": EDMLossConfig, "sampler": HeunSamplerConfig}
        if not isinstance(d, dict):
            raise TypeError(f"DiffusionConfig.from_dict expects a dict, got {type(d).__name__}")
        d = dict(d)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise TypeError(f"unknown DiffusionConfig keys {unknown}; known keys: {sorted(known)}")
        for name, sub in nested.items():
            if isinstance(d.get(name), dict):
                sub_known = {f.name for f in dataclasses.fields(sub)}
                bad = sorted(set(d[name]) - sub_known)
                if bad:
                    raise TypeError(f"unknown DiffusionConfig.{name} keys {bad}; known: {sorted(sub_known)}")
                _check_value_types(sub, d[name], f"DiffusionConfig.{name}")
                d[name] = sub(**d[name])
            elif name in d and not isinstance(d[name], sub):
                raise TypeError(
                    f"DiffusionConfig.{name} must be a dict or a {sub.__name__}, got "
                    f"{type(d[name]).__name__}"
                )
        _check_value_types(cls, d, "DiffusionConfig")
        if isinstance(d.get("unet"), UNet1DConfig):
            d["unet"].dim_mults = tuple(d["unet"].dim_mults)
        return cls(**d)


_SCALAR_TYPES = {"int": (int,), "float": (int, float), "bool": (bool,), "str": (str,)}


def _check_value_types(cls, d: dict, prefix: str) -> None:
    """Raise a ``TypeError`` naming the field if a scalar entry of ``d`` has the wrong type."""
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        v, t = d[f.name], str(f.type).replace(" ", "")
        optional = t.endswith("|None")
        base = t[: -len("|None")] if optional else t
        if v is None and optional:
            continue
        if base in _SCALAR_TYPES:
            ok = isinstance(v, _SCALAR_TYPES[base]) and (base == "bool" or not isinstance(v, bool))
        elif base.startswith("tuple[int"):
            ok = isinstance(v, (list, tuple)) and all(isinstance(i, int) for i in v)
        else:
            continue
        if not ok:
            want = base + (" or None" if optional else "")
            raise TypeError(f"{prefix}.{f.name} must be {want}, got {v!r} ({type(v).__name__}); fix its value")
