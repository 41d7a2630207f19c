"""Replay-buffer transform that mixes policy-tilted synthetic transitions into batches."""
