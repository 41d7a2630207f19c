"""What a failed evaluation episode is: a closed-loop fixed point, and how far it lies from the data.

A deterministic actor in a deterministic simulator can lock into a *fixed point*: a state where the
actor's action holds the body still, so the state, the action and the reward stay constant for the
rest of the episode (for HalfCheetah a pose held with constant torques, every velocity 0 and the
reward ``-0.1 |a|^2`` per step). :func:`episode_anatomy` tells such an episode from one that keeps
moving, and when it locked in. :func:`nearest_row_distance` measures how far a state lies from the
nearest row of a reference set (the dataset, or a synthetic pool), in units of the data's std per
entry: a fixed point far from every row is one the learner never trained its actor or critic on.
:class:`HandoffPolicy` lets one actor drive the first steps of an episode and another the rest: when
a run's actor, handed a body already in motion, no longer stalls, its failure is in getting going.

    python examples/mamujoco_stall_anatomy.py --runs runs/grid/2halfcheetah/Replay/maddpg_bc-none/seed0 ...
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_coda.modules.gru_actor import GRUActor

__all__ = ["episode_anatomy", "nearest_row_distance", "HandoffPolicy"]


def episode_anatomy(states: torch.Tensor, tol: float = 1e-3, tail: int = 100) -> dict:
    """Whether an episode ends at a fixed point, and the step from which it stays there.

    Args:
        states: ``[T, S]`` the episode's global states, in order.
        tol: an entry "stays" when it is within ``tol`` (absolute) of the episode's last state.
        tail: the episode is ``static`` when every entry of its last ``tail`` states stays.

    Returns:
        ``{"static", "settle_step", "tail_motion", "final_state"}``: ``settle_step`` is the first step
        from which every later state stays within ``tol`` of the last one (``None`` unless static);
        ``tail_motion`` is the largest ``|s_t - s_T|`` over the last ``tail`` steps.
    """
    if states.dim() != 2 or states.shape[0] < 1:
        raise ValueError(f"states must be [T, S] with T >= 1, got shape {tuple(states.shape)}")
    if tol < 0 or tail < 1:
        raise ValueError(f"need tol >= 0 and tail >= 1, got tol={tol}, tail={tail}")
    states = states.double()
    final = states[-1]
    deviation = (states - final).abs().amax(-1)  # [T]
    tail_motion = float(deviation[-tail:].max())
    static = states.shape[0] >= tail and tail_motion <= tol
    moved = (deviation > tol).nonzero()
    settle = (int(moved[-1]) + 1 if len(moved) else 0) if static else None
    return {"static": bool(static), "settle_step": settle, "tail_motion": tail_motion, "final_state": final.tolist()}


def nearest_row_distance(points: torch.Tensor, reference: torch.Tensor, scale: torch.Tensor,
                         chunk: int = 256) -> torch.Tensor:
    """Each point's distance to its nearest reference row, RMS over entries in units of ``scale``.

    ``d(p) = min_r sqrt(mean_j ((p_j - r_j) / scale_j)^2)`` over the entries with ``scale_j > 0``
    (a constant entry has no unit and is left out).

    Args:
        points: ``[P, S]``.
        reference: ``[R, S]`` with ``R >= 1``.
        scale: ``[S]``, e.g. the data's per-entry std.
        chunk: points per block (bounds the ``[chunk, R]`` distance matrix).

    Returns:
        ``[P]`` float64 distances.
    """
    if points.dim() != 2 or reference.dim() != 2 or points.shape[-1] != reference.shape[-1]:
        raise ValueError(f"points [P, S] and reference [R, S] must share S, got {tuple(points.shape)} "
                         f"and {tuple(reference.shape)}")
    if reference.shape[0] < 1:
        raise ValueError("reference has no rows")
    if scale.shape != points.shape[-1:]:
        raise ValueError(f"scale must be [{points.shape[-1]}], got {tuple(scale.shape)}")
    keep = scale > 0
    if not bool(keep.any()):
        raise ValueError("every entry of scale is 0: no unit to measure distances in")
    unit = scale[keep].double()
    ref = reference[:, keep].double() / unit
    pts = points[:, keep].double() / unit
    out = [torch.cdist(pts[i:i + chunk], ref).amin(-1) for i in range(0, pts.shape[0], chunk)]
    return torch.cat(out) / float(keep.sum()) ** 0.5 if out else torch.zeros(0, dtype=torch.float64)


class HandoffPolicy:
    """A policy for ``env.rollout``: ``lead`` acts for the first ``steps`` steps, ``actor`` afterwards.

    Both GRUs see every observation from the episode's first step, each carrying its own hidden state,
    so at the handoff ``actor`` holds the hidden state it would have had, had it watched the episode
    from the start. ``steps = 0`` is ``actor`` alone. Call :meth:`reset` before each episode; unbatched
    envs only (one episode at a time), as the project's evaluation.
    """

    def __init__(self, lead: GRUActor, actor: GRUActor, steps: int):
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}")
        if lead.obs_key != actor.obs_key or lead.action_key != actor.action_key:
            raise ValueError("lead and actor must read and write the same keys")
        self.lead, self.actor, self.steps = lead, actor, steps
        self.reset()

    def reset(self) -> None:
        self.t, self._h_lead, self._h_actor = 0, None, None

    @torch.no_grad()
    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims:
            raise ValueError("HandoffPolicy runs one unbatched episode at a time")
        obs = tensordict.get(self.actor.obs_key)
        a_lead, self._h_lead = self.lead.forward_step(obs, self._h_lead)
        a_own, self._h_actor = self.actor.forward_step(obs, self._h_actor)
        tensordict.set(self.actor.action_key, a_lead if self.t < self.steps else a_own)
        self.t += 1
        return tensordict
