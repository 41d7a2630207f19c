"""``DiffusionConfig``: everything that defines a trajectory diffusion model.

The defaults are the generator that passes the MaMuJoCo realism checks (``docs/realism.md``):
width 96, the z-score normaliser, a cosine learning-rate decay, ``P_mean`` -0.5, churn below
sigma 5, batches of 256 windows, fitted for :data:`~torchrl_coda.diffusion.fitting.DEFAULT_FIT_STEPS`
(8000) steps. :meth:`DiffusionConfig.paper` gives the paper's settings (width 16, the CDF
normaliser, a constant rate, ``P_mean`` -1.2, ``S_max`` 50, batches of 1000).
"""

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

    The defaults are the realistic generator of ``docs/realism.md`` (for MaMuJoCo it also derives
    the observations from the state: ``TrajectoryDiffusion.from_data(..., observation_index=...)``);
    :meth:`paper` gives the paper's settings.

    Attributes:
        horizon: H, time steps per trajectory (MaMuJoCo 20, polynomial games 1).
        unet: denoiser architecture (width 96, 2 levels, kernel 3 by default; paper: width 16).
        loss: training-noise distribution (P_mean -0.5, P_std 1.2 by default; paper: P_mean -1.2).
        sampler: EDM Algorithm 2 settings (40 steps, sigma in [0.002, 80], rho 7, churn below
            sigma 5 by default; paper: below 50).
        sigma_data: std of the normalised data; ``None`` estimates it from the data at fit.
        cond_dim: size of the CFG condition (0: unconditional model).
        cond_dropout: probability of dropping the condition in training (paper 0.1).
        lr: Adam learning rate (paper 1e-3 MaMuJoCo, 1e-2 polynomial games).
        lr_schedule: ``"cosine"`` (default): ``lr * (1 + cos(pi k / K)) / 2`` at step k of a fit
            to K steps (a function of the step, so a resumed fit follows it), or ``"constant"``
            (the paper's).
        batch_size: training batch (default 256; paper 1000).
        grad_clip: max gradient norm (``None``: no clipping).
        ema_decay: decay of the weight EMA used for sampling.
        num_knots: CDF knots per channel.
        normalizer: ``"standard"`` (default: per-channel z-score, which keeps linear links
            between channels linear), ``"step"`` (affine as well, each channel in the smaller of
            its std and the std of its one-step change: channels that move little per step, such
            as a root's height and pitch, are magnified), ``"step_sqrt"`` (that magnification
            capped at its square root: the geometric mean of the std and the ``"step"`` unit) or
            ``"cdf"`` (the paper's CDF + logit normaliser).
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
    lr_schedule: str = "cosine"
    batch_size: int = 256
    grad_clip: float | None = 1.0
    ema_decay: float = 0.999
    num_knots: int = 1024
    normalizer: str = "standard"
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
            raise ValueError(f"DiffusionConfig.normalizer must be one of {list(NORMALIZERS)}, got {self.normalizer!r}")
        for name in ("lr", "batch_size", "sample_batch_size", "trace_min_batch"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DiffusionConfig.{name} must be > 0, got {getattr(self, name)}")

    @classmethod
    def paper(cls, **overrides) -> "DiffusionConfig":
        """The paper's settings (App. "Diffusion Models"), which the defaults depart from.

        Width 16, the CDF normaliser, a constant learning rate of 1e-3, ``P_mean`` -1.2, churn
        up to ``S_max`` 50 and batches of 1000 windows; every other field as the defaults. The
        paper fits for 10,000 steps: pass ``fit(steps=10_000)``.

        Args:
            **overrides: fields to set instead. ``unet`` / ``loss`` / ``sampler`` given as a dict
                update the paper's sub-config (``paper(unet={"dim": 32})`` keeps its other
                entries); given as a config object they replace it whole (its own defaults are
                the new ones: ``UNet1DConfig(dim=32)`` is the paper's, ``HeunSamplerConfig(
                num_steps=20)`` churns below sigma 5, not 50).

        Returns:
            The config, validated as any other.

        Raises:
            TypeError: an unknown field, as :meth:`from_dict`.
        """
        sub = {"unet": UNet1DConfig(dim=16), "loss": EDMLossConfig(P_mean=-1.2),
               "sampler": HeunSamplerConfig(S_max=50.0)}
        for name, value in overrides.items():
            if name in sub and isinstance(value, dict):
                overrides[name] = dataclasses.asdict(sub[name]) | value
        return cls.from_dict({**sub, "normalizer": "cdf", "lr_schedule": "constant", "lr": 1e-3,
                              "batch_size": 1000, **overrides})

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


def as_written_now(d: dict) -> dict:
    """A saved config dict (a checkpoint's, a fit record's) as :meth:`DiffusionConfig.to_dict` writes it now.

    A field added after the dict was saved takes its default, which is what the saved model was built
    with: new fields default to the behaviour before them (e.g. ``unet.attention_heads`` 0). A dict that
    does not parse is returned as it is, to be compared (and reported) as such.
    """
    try:
        return DiffusionConfig.from_dict(d).to_dict()
    except (TypeError, ValueError):
        return d
