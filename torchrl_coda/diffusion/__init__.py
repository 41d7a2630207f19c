"""EDM diffusion over joint multi-agent trajectories (Karras et al., 2022): one config per component."""

from torchrl_coda.diffusion.config import DiffusionConfig  # noqa: E402
from torchrl_coda.diffusion.cfg import CFGDenoiser  # noqa: E402
from torchrl_coda.diffusion.guidance import PolicyGuidance, guidance_schedule  # noqa: E402
from torchrl_coda.diffusion.loss import EDMLossConfig  # noqa: E402
from torchrl_coda.diffusion.model import TrajectoryDiffusion  # noqa: E402
from torchrl_coda.diffusion.sampler import HeunSamplerConfig, heun_sampler  # noqa: E402
from torchrl_coda.diffusion.unet1d import TemporalUNet1D, UNet1DConfig  # noqa: E402

__all__ = [
    "CFGDenoiser",
    "DiffusionConfig",
    "EDMLossConfig",
    "HeunSamplerConfig",
    "PolicyGuidance",
    "TemporalUNet1D",
    "TrajectoryDiffusion",
    "UNet1DConfig",
    "guidance_schedule",
    "heun_sampler",
]
