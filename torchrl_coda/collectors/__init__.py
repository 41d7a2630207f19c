"""CODACollector: a TorchRL collector of synthetic, policy-guided transitions."""

from torchrl_coda.collectors.coda import CODACollector, CODACollectorConfig  # noqa: E402

__all__ = ["CODACollector", "CODACollectorConfig"]
