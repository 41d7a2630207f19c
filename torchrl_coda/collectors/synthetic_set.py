"""The synthetic set a :class:`~torchrl_coda.collectors.coda.CODACollector` keeps in a replay buffer.

Emptying it before a new batch replaces it (paper Algorithm 2: ``D_syn`` is regenerated, not
accumulated), its share of what the buffer samples, and the offline template whose keys the rows
are given (the collector's module docstring describes the contract).
"""

from __future__ import annotations

from tensordict import TensorDictBase


def empty_synthetic_set(rb, written: int) -> None:
    """Empty the part of ``rb`` that holds the synthetic set, before a new batch replaces it.

    Args:
        rb: the replay buffer (an ``OfflineToOnlineReplayBuffer``: its online part, the offline
            part is kept).
        written: rows of the current synthetic set in ``rb`` (``0``: the collector wrote nothing yet).

    Raises:
        ValueError: the buffer holds rows the collector did not write.
    """
    target = rb.online_buffer if hasattr(rb, "online_buffer") and hasattr(rb, "offline_buffer") else rb
    held = len(target)
    if held and written == 0:
        raise ValueError(
            f"CODACollector: the replay buffer already holds {held} rows it did not write; each batch "
            "replaces the synthetic set (paper Algorithm 2) by emptying the buffer, which would delete "
            "them. Give an OfflineToOnlineReplayBuffer (its offline part is kept), a buffer for the "
            "synthetic data only, or accumulate=True to keep all batches")
    if held:
        target.empty()


def synthetic_fraction(rb, written: int) -> float:
    """The synthetic share of a sample: 1 without a buffer, ``1 - offline_fraction`` with an
    ``OfflineToOnlineReplayBuffer`` (0 while its online part is empty), else ``written / len(rb)``."""
    if rb is None:
        return 1.0
    if hasattr(rb, "offline_fraction") and hasattr(rb, "online_buffer"):
        return 1.0 - float(rb.offline_fraction) if len(rb.online_buffer) else 0.0
    return written / max(len(rb), 1)


def offline_template(replay_buffer) -> TensorDictBase:
    """One sample of an ``OfflineToOnlineReplayBuffer``'s offline part (the keys to match)."""
    try:
        return replay_buffer.offline_buffer.sample(1)
    except Exception as err:  # noqa: BLE001 - any sampler may refuse a batch of one
        raise ValueError(
            "could not draw a template sample from the offline buffer to match its keys; "
            "pass like=<one offline batch> to CODACollector"
        ) from err
