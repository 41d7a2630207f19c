"""One logging hook for every synthetic-pool refresh (``CODATransform`` and ``CODACollector``).

Every refresh writes one INFO line to the Python logger ``"torchrl_coda"`` (enable it with
``logging.basicConfig(level=logging.INFO)`` or ``logging.getLogger("torchrl_coda").setLevel(logging.INFO)``)
and, when a TorchRL :class:`~torchrl.record.loggers.Logger` is given (``logger=`` of the transform or
the collector, e.g. ``CSVLogger("run", log_dir="logs")``), these scalars at the refresh's step (the
transform's ``sample()`` count, the collector's iteration):

==============================  =====================================================================
``coda_refresh_seconds``        generation time (an adaptive-lambda probe included)
``coda_refresh_cause_<cause>``  1.0 for this refresh's cause (``first``, ``period``, ``stale``,
                                ``manual``, ``restored``): one series per cause
``coda_refresh``                the 1-based refresh count
``coda_pool_log_likelihood``    the new pool's on-policy log-likelihood, nats per action entry
                                (``RefreshSchedule.last_refresh["log_likelihood"]``; only with
                                policy guidance)
``coda_synthetic_fraction``     the fraction of each batch that is synthetic (transform: the rows
                                replaced in the batch that triggered the refresh; collector: see
                                :class:`~torchrl_coda.collectors.coda.CODACollector`)
``coda_guidance_scale``         the lambda used (chosen per round with ``guidance_scale="auto"``;
                                only with policy guidance)
==============================  =====================================================================
"""

from __future__ import annotations

import logging

LOGGER = logging.getLogger("torchrl_coda")


def refresh_scalars(refresh: dict, round_: dict | None, synthetic_fraction: float | None) -> dict[str, float]:
    """The scalars logged for one refresh (see the module docstring); ``None`` values are left out.

    Args:
        refresh: ``RefreshSchedule.last_refresh``.
        round_: ``SyntheticSource.last_round`` of the same refresh (or ``None``).
        synthetic_fraction: the synthetic share of the data the learner sees.
    """
    out = {
        "coda_refresh": float(refresh["refresh"]),
        "coda_refresh_seconds": float(refresh["seconds"]),
        f"coda_refresh_cause_{refresh['cause']}": 1.0,
    }
    if refresh.get("log_likelihood") is not None:
        out["coda_pool_log_likelihood"] = float(refresh["log_likelihood"])
    if synthetic_fraction is not None:
        out["coda_synthetic_fraction"] = float(synthetic_fraction)
    lam = None if round_ is None else round_.get("guidance_scale")
    if lam is not None:
        out["coda_guidance_scale"] = float(lam)
    return out


def report_refresh(owner: str, refresh: dict, round_: dict | None, *, logger=None,
                   synthetic_fraction: float | None = None) -> dict[str, float]:
    """Log one refresh: an INFO line on ``"torchrl_coda"`` and the scalars on a TorchRL ``logger``.

    Args:
        owner: who refreshed (``"CODATransform"``, ``"CODACollector"``), for the log line.
        refresh: ``RefreshSchedule.last_refresh``.
        round_: ``SyntheticSource.last_round``.
        logger: a TorchRL ``Logger`` (anything with ``log_scalar(name, value, step)``), or ``None``.
        synthetic_fraction: the synthetic share of the data the learner sees.

    Returns:
        The scalars (also when no ``logger`` is given).
    """
    scalars = refresh_scalars(refresh, round_, synthetic_fraction)
    ll = refresh.get("log_likelihood")
    lam = None if round_ is None else round_.get("guidance_scale")
    LOGGER.info(
        "%s: synthetic pool refresh %d at step %d (cause %s) in %.2f s%s%s%s",
        owner, refresh["refresh"], refresh["step"], refresh["cause"], refresh["seconds"],
        "" if ll is None else f", pool log-likelihood {ll:.4f} nats/entry",
        "" if lam is None else f", lambda {lam:g}",
        "" if synthetic_fraction is None else f", synthetic fraction {synthetic_fraction:.3f}",
    )
    if logger is not None:
        for name, value in scalars.items():
            logger.log_scalar(name, value, step=int(refresh["step"]))
    return scalars


def report_start(owner: str, n: int, cause: str) -> None:
    """The log line before a (possibly long) generation, so the first ``sample()`` does not look hung."""
    LOGGER.info("%s: generating %d synthetic trajectories (cause %s)...", owner, n, cause)
