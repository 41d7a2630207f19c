"""Statistics of windows against the data: observation map, time structure, marginals, novelty.

All distances are in units of the data's per-channel std, so one number reads the same on every
channel. Windows are ``[n, H, D]`` tensors of one kind (state, actions, reward), already read out
of their TensorDicts by :mod:`torchrl_coda.realism.report`.

* consistency: ``o_t^i - state_t[index_i]`` (MaMuJoCo's observation map, see
  :func:`~torchrl_coda.envs.mamujoco_physics.mamujoco_observation_index`), RMS;
* lag-1 autocorrelation per channel, pooled over windows: ``corr(x_t, x_{t+1})``, and within
  windows (each window's mean removed); step sizes: the std of ``x_{t+1} - x_t``;
* 1-D Wasserstein distance per channel: ``W1 = int |F^-1(u) - G^-1(u)| du`` on a grid of quantiles;
* novelty: each window's Euclidean distance (flattened over time and channels, std units) to
  its nearest training window; a model that copies its data scores ~0, held-out real windows
  give the scale a new real window has.
"""

from __future__ import annotations

import torch

from torchrl_coda.data.trajectories import map_observations


def observation_mismatch(obs: torch.Tensor, state: torch.Tensor, index: list, state_std: torch.Tensor) -> torch.Tensor:
    """``[..., N * O]`` mismatch of observations with their state entries, in std units of those entries.

    Args:
        obs: ``[..., N, O]`` observations.
        state: ``[..., S]`` states.
        index: the observation map ``[N][O]`` (``-1``: a zero pad).
        state_std: ``[S]`` per-dimension std of the data's state.
    """
    # a pad entry (-1) maps to 0 and is scaled by 1: the std vector padded with a one
    scale = map_observations(state_std.to(state.device, state.dtype), index).masked_fill(
        torch.tensor(index, device=state.device).reshape(-1) < 0, 1.0)
    return (obs.reshape(*obs.shape[:-2], -1).to(state.dtype) - map_observations(state, index)) / scale


def lag1_autocorrelation(x: torch.Tensor) -> torch.Tensor:
    """``[D]`` lag-1 autocorrelation of windows ``[n, H, D]`` (pooled over windows and steps)."""
    a, b = x[:, :-1].reshape(-1, x.shape[-1]).double(), x[:, 1:].reshape(-1, x.shape[-1]).double()
    a, b = a - a.mean(0), b - b.mean(0)
    den = (a.pow(2).mean(0) * b.pow(2).mean(0)).sqrt().clamp_min(1e-12)
    return (a * b).mean(0) / den


def lag1_within_windows(x: torch.Tensor) -> torch.Tensor:
    """``[D]`` lag-1 autocorrelation of windows ``[n, H, D]`` after removing each window's own mean:
    the step-to-step structure alone (the pooled :func:`lag1_autocorrelation` also reads the spread
    of the window means)."""
    return lag1_autocorrelation(x - x.mean(1, keepdim=True))


def step_std(x: torch.Tensor) -> torch.Tensor:
    """``[D]`` std of the one-step change ``x_{t+1} - x_t`` of windows ``[n, H, D]``."""
    return (x[:, 1:] - x[:, :-1]).reshape(-1, x.shape[-1]).double().std(0)


def wasserstein_1d(x: torch.Tensor, y: torch.Tensor, levels: int = 1000) -> torch.Tensor:
    """``[D]`` W1 between the per-channel marginals of ``x [m, D]`` and ``y [k, D]`` (quantile grid)."""
    u = (torch.arange(levels, dtype=torch.float64) + 0.5) / levels
    qx = torch.quantile(x.double().cpu(), u, dim=0)
    qy = torch.quantile(y.double().cpu(), u, dim=0)
    return (qx - qy).abs().mean(0)


def nearest_neighbour_distance(queries: torch.Tensor, bank: torch.Tensor, chunk: int = 256) -> torch.Tensor:
    """``[m]`` Euclidean distance of each row of ``queries [m, F]`` to its nearest row of ``bank [k, F]``."""
    bank = bank.float()
    bank_sq = bank.pow(2).sum(-1)
    out = []
    for lo in range(0, queries.shape[0], chunk):
        q = queries[lo : lo + chunk].float()
        d2 = q.pow(2).sum(-1, keepdim=True) + bank_sq[None] - 2 * q @ bank.T
        out.append(d2.min(-1).values.clamp_min(0).sqrt())
    return torch.cat(out) if out else queries.new_zeros(0)
