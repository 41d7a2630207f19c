"""Physics: what the simulator says of each transition of a window (DESIGN §4 "Realism is measured").

For every step t of a window whose successor is known, the simulator is put in the window's
state ``s_t``, stepped with its joint action ``a_t``, and its next state and reward are compared
with the window's own ``s_{t+1}`` and ``r_t``::

    state error   e_t,d = (s_sim,t+1,d - s_t+1,d) / std_d     (std of the data's state, per dim)
    reward error  r_sim,t - r_t                                (reward units)

Real windows give 0 up to float32 rounding (the floor); the simulator only judges, it never
generates or repairs a window.

Which dimensions a figure averages (:func:`scored_dims`): the headline ``state_error`` is the RMS
over the *kinematic* dimensions (``qpos``/``qvel``: all 17 of HalfCheetah's, the first 27 of
Ant's) that vary in the data. Ant's 78 contact forces are outputs of a step and get their own
figure (``contact_error_rms``, judged against "the state stays where it is"); a dimension that is
constant in the data (a body that never touches anything) has no std to be measured in, and is
reported by its largest absolute error instead (``constant_abs_error_max``, raw units).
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
    diff = sim_next - nxt.cpu()
    return {"state_error": diff / state_std.double().cpu(), "state_abs_error": diff,
            "reward_error": sim_reward - reward.cpu(), "transitions": int(flat.shape[0])}


def scored_dims(constant: torch.Tensor, kinematic_dim: int | None = None) -> dict[str, torch.Tensor]:
    """``{"kinematic", "contact", "constant"}`` boolean masks ``[S]`` over the state's dimensions.

    Args:
        constant: ``[S]`` bool, the dimensions constant in the data (:attr:`RealismReference.state_constant`).
        kinematic_dim: leading qpos/qvel entries (``MuJoCoSimulator.kinematic_dim``; ``None``: all).
    """
    constant = constant.bool().cpu()
    kinematic = torch.arange(constant.numel()) < (constant.numel() if kinematic_dim is None else kinematic_dim)
    return {"kinematic": kinematic & ~constant, "contact": ~kinematic & ~constant, "constant": constant}


def summarise_physics(errors: dict, reward_std: float, constant: torch.Tensor | None = None,
                      kinematic_dim: int | None = None) -> dict:
    """The physics section: state error RMS / median / p99 over the kinematic dims that vary, its
    largest per-dim RMS, per-dim RMS (``None`` for constant dims), contact forces apart, the constant
    dims' largest absolute error, and the reward's error and bias (:func:`scored_dims`)."""
    e, r = errors["state_error"], errors["reward_error"]
    if e.shape[0] == 0:
        raise ValueError("no transition of the windows has a known successor: nothing to re-simulate")
    dims = scored_dims(torch.zeros(e.shape[1], dtype=torch.bool) if constant is None else constant, kinematic_dim)
    kin = e[:, dims["kinematic"]]
    per_transition = kin.pow(2).mean(-1).sqrt()
    per_dim = e.pow(2).mean(0).sqrt()
    kin_dims = dims["kinematic"].nonzero().flatten()
    worst = int(kin_dims[per_dim[kin_dims].argmax()])
    reward_rms = float(r.pow(2).mean().sqrt())
    out = {
        "state_error_rms": float(kin.pow(2).mean().sqrt()),
        "state_error_median": float(per_transition.median()),
        "state_error_p99": float(torch.quantile(per_transition, 0.99)),
        "state_error_per_dim": [None if c else float(v) for v, c in zip(per_dim, dims["constant"])],
        "state_error_max_dim": float(per_dim[worst]),
        "state_error_worst_dim": worst,
        "reward_error_rms": reward_rms,
        "reward_error_rel": reward_rms / reward_std,
        # mean of (window's reward - simulator's): > 0 when synthetic rewards are too high
        "reward_bias_rel": float(-r.mean()) / reward_std,
        "transitions": errors["transitions"],
    }
    if bool(dims["contact"].any()):
        out["contact_error_rms"] = float(e[:, dims["contact"]].pow(2).mean().sqrt())
    if bool(dims["constant"].any()):
        out["constant_dims"] = int(dims["constant"].sum())
        out["constant_abs_error_max"] = float(errors["state_abs_error"][:, dims["constant"]].abs().max())
    return out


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
        constant: ``[S]`` bool, dims constant in the data (left out, as the report leaves them;
            ``None``: none). Only the simulator's kinematic dims are scored, as in the report.
    """

    def __init__(self, simulator, layout, state_std: torch.Tensor, constant: torch.Tensor | None = None):
        if not layout.state_dim:
            raise ValueError("physics realism needs a layout with a global state (state_dim > 0)")
        self.simulator, self.layout, self.state_std = simulator, layout, state_std
        constant = torch.zeros(layout.state_dim, dtype=torch.bool) if constant is None else constant
        self.scored = scored_dims(constant, getattr(simulator, "kinematic_dim", None))["kinematic"]

    def _squared(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``([B, H] squared error per step (mean over dims; 0 where unknown), [B, H] valid)``."""
        windows = self.layout.from_channels(x)
        valid = known_successor(windows).cpu()  # [B, H]
        err = physics_errors(windows, self.simulator, self.state_std, self.layout.keys)["state_error"]
        per_step = torch.zeros(valid.shape, dtype=torch.float64)
        per_step[valid] = err[:, self.scored].pow(2).mean(-1)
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
