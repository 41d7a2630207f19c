"""CODACollector: a TorchRL collector of synthetic, policy-guided transitions."""
