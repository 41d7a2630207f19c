"""torchrl_coda: CODA (Coordination via On-Policy Diffusion) for TorchRL.

The main objects::

    TrajectoryDiffusion, DiffusionConfig   # EDM diffusion over joint multi-agent trajectories
    PolicyGuidance, CFGDenoiser            # CODA policy guidance, classifier-free guidance
    CODATransform                          # replay-buffer transform: mix synthetic data in
    CODACollector                          # TorchRL collector of synthetic transitions
"""

__version__ = "0.1.0.dev0"

from torchrl_coda.collectors.coda import CODACollector, CODACollectorConfig  # noqa: E402
from torchrl_coda.data.normalization import CDFNormalizer  # noqa: E402
from torchrl_coda.data.trajectories import TrajectoryLayout  # noqa: E402
from torchrl_coda.diffusion.cfg import CFGDenoiser  # noqa: E402
from torchrl_coda.diffusion.guidance import PolicyGuidance, guidance_schedule  # noqa: E402
from torchrl_coda.diffusion.model import DiffusionConfig, TrajectoryDiffusion  # noqa: E402
from torchrl_coda.replay.synthetic import SyntheticConfig, SyntheticSource  # noqa: E402
from torchrl_coda.replay.transforms import CODATransform  # noqa: E402

__all__ = [
    "CDFNormalizer",
    "CFGDenoiser",
    "CODACollector",
    "CODACollectorConfig",
    "CODATransform",
    "DiffusionConfig",
    "PolicyGuidance",
    "SyntheticConfig",
    "SyntheticSource",
    "TrajectoryDiffusion",
    "TrajectoryLayout",
    "guidance_schedule",
]
