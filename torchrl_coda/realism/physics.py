"""Physics: what the simulator says of each transition of a window (DESIGN §4 "Realism is measured").

For every step t of a window whose successor is known, the simulator is put in the window's
state ``s_t``, stepped with its joint action ``a_t``, and its next state and reward are compared
with the window's own ``s_{t+1}`` and ``r_t``::

    state error   e_t,d = (s_sim,t+1,d - s_t+1,d) / std_d     (std of the data's state, per dim)
    reward error  r_sim,t - r_t                                (reward units)

Real windows give 0 up to float32 rounding (the floor); the simulator only judges, it never
generates or repairs a window.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_coda.data.keys import TransitionKeys
from torchrl_coda.data.trajectories import MASK
from torchrl_coda.data.vault import NEXT_MISSING


def known_successor(windows: TensorDictBase) -> torch.Tensor:
    """``[n, H]`` bool: the steps whose next state is known (synthetic ``"mask"``, real ``"next_missing"``)."""
    valid = torch.ones(windows.shape, dtype=torch.bool, device=windows.device)
    if MASK in windows.keys():
        valid &= windows.get(MASK).reshape(windows.shape).bool()
    if NEXT_MISSING in windows.keys():
        valid &= ~windows.get(NEXT_MISSING).reshape(windows.shape).bool()
    return valid


def require_state(windows: TensorDictBase, keys: TransitionKeys) -> None:
    """Raise ``KeyError`` naming the field when windows have no global state (physics needs it)."""
    for key in (keys.state, keys.next_state):
        if key is None or key not in windows.keys(True):
            raise KeyError(
                f"the realism report's physics needs the global state {key or 'state'!r} (and its "
                "('next', state)) in the windows; generate windows from a model with a state "
                "channel, or run the report without a simulator"
            )


def physics_errors(windows: TensorDictBase, simulator, state_std: torch.Tensor,
                   keys: TransitionKeys | None = None) -> dict:
    """One-step re-simulation of every transition with a known successor.

    Args:
        windows: ``[n, H]`` transitions (state, actions, ``("next", state)``, rewards).
        simulator: a :class:`~torchrl_coda.envs.mamujoco_physics.MuJoCoSimulator` (anything with
            ``step(state [m, S], action [m, N, A]) -> (next_state, reward)``).
        state_std: ``[S]`` per-dimension std of the data's state (the error's unit).
        keys: field names (default group ``"agent"``, state ``"state"``).

    Returns:
        ``{"state_error": [m, S] errors in std units, "reward_error": [m] in reward units,
        "transitions": m}`` (float64 tensors).
    """
    keys = keys or TransitionKeys()
    require_state(windows, keys)
    flat = windows.reshape(-1)[known_successor(windows).reshape(-1)]
    state, nxt = flat.get(keys.state).double(), flat.get(keys.next_state).double()
    action = flat.get(keys.action).double()
    reward = flat.get(keys.reward).double()[..., 0].mean(-1)  # the team reward (copied per agent)
    result = simulator.step(state, action)
    sim_next = torch.as_tensor(result.next_state, dtype=torch.float64)
    sim_reward = torch.as_tensor(result.reward, dtype=torch.float64)
    err = (sim_next - nxt.cpu()) / state_std.double().cpu()
    return {"state_error": err, "reward_error": sim_reward - reward.cpu(), "transitions": int(flat.shape[0])}


def summarise_physics(errors: dict, reward_std: float) -> dict:
    """RMS, median and p99 of the state error (over dims and transitions), per-dim RMS, reward error."""
    e, r = errors["state_error"], errors["reward_error"]
    if e.shape[0] == 0:
        raise ValueError("no transition of the windows has a known successor: nothing to re-simulate")
    per_transition = e.pow(2).mean(-1).sqrt()
    rms = float(e.pow(2).mean().sqrt())
    reward_rms = float(r.pow(2).mean().sqrt())
    return {
        "state_error_rms": rms,
        "state_error_median": float(per_transition.median()),
        "state_error_p99": float(torch.quantile(per_transition, 0.99)),
        "state_error_per_dim": e.pow(2).mean(0).sqrt().tolist(),
        "reward_error_rms": reward_rms,
        "reward_error_rel": reward_rms / reward_std,
        "transitions": errors["transitions"],
    }


class PhysicsRealism:
    """Per-trajectory physics mismatch of channels, the adaptive guidance scale's realism check.

    A callable ``channels [B, C, H] (original units) -> [B]``: each trajectory's RMS one-step
    state error (data std, over its transitions with a known successor and all dims), the
    :data:`~torchrl_coda.replay.adaptive_scale.Realism` interface that
    :class:`~torchrl_coda.replay.adaptive_scale.AdaptiveScale` takes (``realism=``).

    Args:
        simulator: a :class:`~torchrl_coda.envs.mamujoco_physics.MuJoCoSimulator`.
        layout: the model's channel layout (reads the windows out of the channels).
        state_std: ``[S]`` per-dimension std of the data's state.
    """

    def __init__(self, simulator, layout, state_std: torch.Tensor):
        if not layout.state_dim:
            raise ValueError("physics realism needs a layout with a global state (state_dim > 0)")
        self.simulator, self.layout, self.state_std = simulator, layout, state_std

    def _squared(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``([B, H] squared error per step (mean over dims; 0 where unknown), [B, H] valid)``."""
        windows = self.layout.from_channels(x)
        valid = known_successor(windows).cpu()  # [B, H]
        err = physics_errors(windows, self.simulator, self.state_std, self.layout.keys)["state_error"]
        per_step = torch.zeros(valid.shape, dtype=torch.float64)
        per_step[valid] = err.pow(2).mean(-1)
        return per_step, valid

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        per_step, valid = self._squared(x)
        return (per_step.sum(1) / valid.sum(1).clamp_min(1)).sqrt().to(x.device, x.dtype)

    def batch(self, x: torch.Tensor) -> float:
        """The batch's RMS one-step state error over all its transitions and dims: the realism
        report's ``state_error`` (``state_error_rms``), so a probe is judged on the report's scale.

        The mean of the per-trajectory RMS (``self(x).mean()``) is lower by Jensen's inequality
        (8 % on 16 unguided 64-window probes of the Replay model, ``benchmarks/probe_realism.py``;
        about 11 % over the comparison's Replay refreshes): compared with a threshold defined on the
        report's number it lets through batches the report fails.
        """
        per_step, valid = self._squared(x)
        return float((per_step.sum() / valid.sum().clamp_min(1)).sqrt())
