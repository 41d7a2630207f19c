"""torchrl_coda: CODA (Coordination via On-Policy Diffusion) for TorchRL."""
__version__ = "0.1.0.dev0"
