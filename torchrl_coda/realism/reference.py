"""``RealismReference``: what windows are judged against, computed once from the data.

It holds the fit data's per-dimension state std (the unit of every state error) and which
dimensions are constant (no unit: judged by their absolute error), the per-step reward std,
"the state stays where it is" and "an unrelated state" as one-step predictions of the held-out
windows (the scale of the errors), the data's lag-1 autocorrelations, step sizes and marginals, a bank of training
windows and the held-out windows' nearest-neighbour distances to it (the novelty scale), and,
where the env has one, the observation map (checked on the data when the reference is built).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from torchrl_coda.data.keys import TransitionKeys
from torchrl_coda.data.trajectories import episode_ends, window_starts
from torchrl_coda.realism.statistics import (
    lag1_autocorrelation,
    lag1_within_windows,
    nearest_neighbour_distance,
    observation_mismatch,
    step_std,
)


def cut_windows(transitions: TensorDictBase, horizon: int, max_windows: int | None = None) -> TensorDictBase:
    """Length-``horizon`` windows ``[n, H]`` inside episodes of flat transitions ``[T]``.

    With ``max_windows`` the starts are evenly spaced over all valid ones (deterministic).
    """
    starts = window_starts(episode_ends(transitions), horizon)
    if starts.numel() == 0:
        raise ValueError(f"no window of H = {horizon} fits inside an episode of these transitions")
    if max_windows is not None and starts.numel() > max_windows:
        starts = starts[torch.linspace(0, starts.numel() - 1, max_windows).round().long()]
    idx = starts[:, None] + torch.arange(horizon)
    return transitions[idx.reshape(-1)].reshape(idx.shape)


def window_features(windows: TensorDictBase, keys: TransitionKeys, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """``[n, H, D]`` standardised per-step features: state | joint action | team reward."""
    parts = [windows.get(keys.action).flatten(-2), windows.get(keys.reward)[..., 0].mean(-1, keepdim=True)]
    if keys.state is not None and keys.state in windows.keys():
        parts.insert(0, windows.get(keys.state))
    x = torch.cat([p.double().cpu() for p in parts], -1)
    return (x - mean) / std


def check_map_fits(index: list, obs: torch.Tensor, state_dim: int, keys: TransitionKeys) -> None:
    """``ValueError`` naming the field when an observation map ``[N][O]`` has another shape than the data's
    observations ``[T, N, O]`` or points past their state (e.g. a 4Ant vault read with 2HalfCheetah's map)."""
    rows = [len(r) for r in index]
    n, o = obs.shape[-2], obs.shape[-1]
    if len(rows) != n or set(rows) != {o} or max(max(r) for r in index) >= state_dim:
        raise ValueError(
            f"the observation map is [{len(rows)}][{max(rows)}] over a state of at least "
            f"{max(max(r) for r in index) + 1} entries, but field {keys.observation!r} is [N={n}, O={o}] with a "
            f"state of {state_dim}: pass the map of the env that made the data "
            "(mamujoco_observation_index(scenario, agent_conf), e.g. ('Ant', '4x2') for 4Ant)"
        )


def naive_squared_errors(windows: TensorDictBase, keys: TransitionKeys, state_std: torch.Tensor) -> dict:
    """Per-dim mean squared one-step error ``[S]`` (data std) of two guesses on real windows, for scale."""
    state, nxt = windows.get(keys.state).double().cpu(), windows.get(keys.next_state).double().cpu()
    known = torch.ones(windows.shape, dtype=torch.bool)
    if "next_missing" in windows.keys():
        known = ~windows.get("next_missing").reshape(windows.shape).bool().cpu()
    state, nxt = state[known], nxt[known]
    shuffled = nxt[torch.roll(torch.arange(nxt.shape[0]), nxt.shape[0] // 2)]
    sq = lambda e: (e / state_std).pow(2).mean(0)  # noqa: E731
    return {"state_stays": sq(nxt - state), "unrelated_state": sq(nxt - shuffled)}


@dataclass
class RealismReference:
    """Statistics of the real data for :func:`~torchrl_coda.realism.report.realism_report`.

    Build it with :meth:`from_transitions`. Attributes are tensors over the feature channels
    ``state | joint action | team reward`` (``feature_*``) or the state dims (``state_*``).
    """

    horizon: int
    keys: TransitionKeys
    state_std: torch.Tensor
    reward_std: float
    feature_mean: torch.Tensor
    feature_std: torch.Tensor
    feature_names: list
    data_lag1: torch.Tensor
    data_lag1_within: torch.Tensor
    data_step_std: torch.Tensor
    data_marginals: torch.Tensor
    bank: torch.Tensor
    held_out_nn: torch.Tensor
    held_out_windows: TensorDictBase
    observation_index: list | None = None
    state_constant: torch.Tensor | None = None
    naive_sq_error: dict | None = None
    data_window_returns: torch.Tensor | None = None

    def __post_init__(self):
        if self.state_constant is None:
            self.state_constant = torch.zeros(self.state_std.numel(), dtype=torch.bool)

    @classmethod
    def from_transitions(cls, fit: TensorDictBase, held_out: TensorDictBase, horizon: int, *,
                         observation_index: list | None = None, keys: TransitionKeys | None = None,
                         bank_windows: int = 20_000, statistic_windows: int = 5000,
                         held_out_windows: int = 1000) -> "RealismReference":
        """The reference of a dataset split into fit and held-out episodes (flat ``[T]`` each).

        Args:
            fit: the transitions the model is fitted on.
            held_out: episodes the model never sees (the novelty floor and the report's real windows).
            horizon: H of the windows to judge.
            observation_index: the env's observation map ``[N][O]`` (e.g.
                :func:`~torchrl_coda.envs.mamujoco_physics.mamujoco_observation_index`); it must
                hold on ``fit`` (checked), else ``ValueError``. ``None``: no consistency check.
            keys: field names.
            bank_windows: training windows the novelty distance searches.
            statistic_windows: data windows of the temporal statistics.
            held_out_windows: held-out windows kept for the report.
        """
        keys = keys or TransitionKeys()
        if keys.state is None or keys.state not in fit.keys():
            raise KeyError(f"the realism reference needs the global state {keys.state or 'state'!r} in the data")
        state = fit.get(keys.state).double().cpu()
        constant = (state == state[:1]).all(0)
        state_std = state.std(0).clamp_min(1e-6)
        reward = fit.get(keys.reward)[..., 0].mean(-1).double()
        if observation_index is not None:
            check_map_fits(observation_index, fit.get(keys.observation), state.shape[-1], keys)
            err = observation_mismatch(fit.get(keys.observation).double().cpu(), state, observation_index, state_std)
            if float(err.abs().max()) > 1e-4:
                worst = int(err.abs().max(0).values.argmax())
                raise ValueError(
                    f"the observation map does not hold for the data: field {keys.observation!r} entry "
                    f"{worst} (agent {worst // len(observation_index[0])}) differs from its state entry by "
                    f"up to {float(err.abs().max()):.3g} std; pass the map of the env that made the data"
                )
        windows = cut_windows(fit, horizon, max(bank_windows, statistic_windows))
        n_act = windows.get(keys.action).shape[-2] * windows.get(keys.action).shape[-1]
        names = [f"state[{d}]" for d in range(state.shape[-1])] + [f"action[{j}]" for j in range(n_act)] + ["reward"]
        raw = window_features(windows, keys, torch.zeros(len(names)), torch.ones(len(names)))
        mean, std = raw.reshape(-1, raw.shape[-1]).mean(0), raw.reshape(-1, raw.shape[-1]).std(0).clamp_min(1e-6)
        feats = (raw - mean) / std
        stats = feats[torch.linspace(0, feats.shape[0] - 1, min(statistic_windows, feats.shape[0])).long()]
        bank = feats[torch.linspace(0, feats.shape[0] - 1, min(bank_windows, feats.shape[0])).long()]
        held = cut_windows(held_out, horizon, held_out_windows)
        held_feats = window_features(held, keys, mean, std)
        return cls(
            horizon=horizon, keys=keys, state_std=state_std, reward_std=float(reward.std()),
            feature_mean=mean, feature_std=std, feature_names=names,
            data_lag1=lag1_autocorrelation(stats), data_lag1_within=lag1_within_windows(stats),
            data_step_std=step_std(stats),
            data_marginals=stats.reshape(-1, stats.shape[-1]),
            bank=bank.flatten(1).float(),
            held_out_nn=nearest_neighbour_distance(held_feats.flatten(1), bank.flatten(1)),
            held_out_windows=held, observation_index=observation_index, state_constant=constant,
            naive_sq_error=naive_squared_errors(held, keys, state_std),
            data_window_returns=(stats[..., -1] * std[-1] + mean[-1]).sum(1),  # Σ_t team reward of each window
        )

    def naive_errors(self, dims: torch.Tensor) -> dict:
        """RMS one-step error (data std) over ``dims`` ``[S]`` bool of "the state stays where it is"
        (``s_{t+1} = s_t``) and "an unrelated state" (``s_{t+1}`` of another held-out window)."""
        return {k: float(v[dims].mean().sqrt()) for k, v in self.naive_sq_error.items()}

    @property
    def state_dim(self) -> int:
        return int(self.state_std.numel())
