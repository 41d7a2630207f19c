"""Shaping synthetic rows for a learner's batches: valid transitions, cuts after terminals, key matching.

Used by :class:`~torchrl_coda.replay.transforms.CODATransform` and
:class:`~torchrl_coda.collectors.coda.CODACollector` (re-exported by
:mod:`torchrl_coda.replay.synthetic`).
"""

from __future__ import annotations

from typing import Mapping

import torch
from tensordict import TensorDictBase

from torchrl_coda.data.trajectories import MASK

LOSS_MASK = ("collector", "mask")  # TorchRL's validity mask, read by stock losses (loss_mask_key="auto")
IS_INIT = "is_init"


def after_terminal(windows: TensorDictBase) -> torch.Tensor:
    """``[n, L]`` bool: the steps of synthetic windows that come *after* a terminal step.

    A generated window is one trajectory of the model; where it terminates at step ``t < L - 1``,
    steps ``t + 1, ...`` continue with no reset (the model never saw a step after a terminal in
    its training windows), so they are not transitions of any episode.
    """
    n, length = windows.shape[:2]
    term = windows.get(("next", "terminated")).reshape(n, length, -1).any(-1)
    return (term.long().cumsum(1) - term.long()) > 0


def cut_after_terminal(windows: TensorDictBase) -> TensorDictBase:
    """Mark the steps after a synthetic terminal in ``[n, L]`` windows (in place; returns them).

    Sets ``("collector", "mask")`` ``[n, L, 1]`` False on them (TorchRL's validity mask: stock
    losses such as ``TD3BCLoss`` and ``IQLLoss`` leave such positions out of their reduction, as
    does :class:`~torchrl_coda.objectives.MADDPGBCLoss`) and ``"is_init"`` True on the first of
    them (a recurrent actor restarts its hidden state there). Steps up to the terminal keep mask
    True (with ``"mask"`` present, its value: the last step has no known successor).
    """
    after = after_terminal(windows)
    first = after.clone()
    first[:, 1:] &= ~after[:, :-1]
    keep = ~after
    if MASK in windows.keys():
        keep = keep & windows.get(MASK).reshape(after.shape).bool()
    windows.set(LOSS_MASK, keep.unsqueeze(-1))
    windows.set(IS_INIT, first.unsqueeze(-1))
    return windows


def valid_transitions(windows: TensorDictBase) -> TensorDictBase:
    """Flatten ``[n, H]`` windows to the ``[M]`` transitions whose next step is known.

    A step is kept where ``"mask"`` is True (its successor is in the window) or where it
    terminates (its successor is irrelevant), and dropped where it comes after a terminal of
    its window (:func:`after_terminal`); the ``"mask"`` key and the window bookkeeping of
    :func:`cut_after_terminal` are dropped.
    """
    after = after_terminal(windows).reshape(-1)
    flat = windows.reshape(-1)
    keep = (flat.get(MASK).reshape(-1) | flat.get(("next", "terminated")).reshape(-1).bool()) & ~after
    drop = [k for k in (MASK, IS_INIT, LOSS_MASK) if k in flat.keys(True)]
    out = flat[keep].exclude(*drop)
    if "collector" in out.keys() and not list(out.get("collector").keys()):
        out = out.exclude("collector")
    return out


DONE_FLAGS = ("done", "terminated", "truncated")


def _key(key) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)


def _known_fill(key: tuple, rows: TensorDictBase, have: set, dst: torch.Tensor) -> bool:
    """Fill ``dst`` (synthetic rows of a bookkeeping key the model does not generate); False if unknown."""
    leaf = key[-1]
    if leaf in ("index", "index_generation", "anchor_index") or key == ("episode",):
        dst.fill_(-1)  # no storage slot / no episode of the dataset
    elif leaf in ("priority_weight", "validity_mask"):
        dst.fill_(1)
    elif leaf == "td_error" or key in (("next_missing",), (IS_INIT,), ("next", IS_INIT)):
        dst.zero_()  # a synthetic step's successor is known; not an episode start
    elif key[0] == "collector":
        if leaf == "mask":
            dst.fill_(True)
        elif leaf == "slice_end":
            dst.zero_()
            if rows.batch_dims >= 2:
                dst[:, -1] = True  # each synthetic window is one slice
            else:
                dst.fill_(True)
        elif leaf == "traj_ids":
            dst.fill_(-1)
        else:
            dst.zero_()
    elif key[0] != "next" and leaf in DONE_FLAGS:
        dst.zero_()  # done flags of the current step (root or per agent): no synthetic step is a reset
    elif len(key) == 3 and key[0] == "next" and leaf in DONE_FLAGS and ("next", leaf) in have:
        src = rows.get(("next", leaf))  # per-agent copy of the root flag
        dst.copy_(src.unsqueeze(-2).to(dst.dtype).expand_as(dst))
    elif len(key) == 2 and key[0] == "next" and leaf in DONE_FLAGS:
        per_agent = [k for k in have if len(k) == 3 and k[0] == "next" and k[2] == leaf]
        if per_agent:  # root flag from the per-agent copies
            src = rows.get(per_agent[0])
            dst.copy_(src.reshape(*src.shape[: rows.batch_dims], -1).any(-1, keepdim=True).to(dst.dtype)
                      .expand_as(dst))
        elif leaf == "done" and {("next", "terminated"), ("next", "truncated")} <= have:
            dst.copy_((rows.get(("next", "terminated")) | rows.get(("next", "truncated"))).to(dst.dtype)
                      .expand_as(dst))
        else:
            return False
    else:
        return False
    return True


def conform_to(rows: TensorDictBase, like: TensorDictBase, fill: Mapping | None = None) -> TensorDictBase:
    """Give synthetic ``rows`` exactly the keys, nesting and dtypes of a template batch.

    Keys of ``like`` that ``rows`` has are copied (cast to the template's dtype and broadcast
    to its per-row shape); keys of ``rows`` absent from ``like`` are dropped. Keys the model
    does not generate are filled as follows, and any other one is an error naming it (give its
    value in ``fill``):

    ========================================================  ==============================================
    ``fill[key]`` (explicit)                                  that value, broadcast
    ``"index"`` (any ``(..., "index")``), ``"index_generation"``,
    ``"anchor_index"``, ``"episode"``                         -1: no storage slot, no dataset episode
    ``"priority_weight"``, ``"validity_mask"``                1 (not importance-weighted; valid)
    ``"td_error"``, ``"next_missing"``, ``"is_init"``,
    ``("next", "is_init")`` (TorchRL's ``InitTracker``)       0 / False (the successor is known, no reset)
    ``("collector", "mask")``                                 True (steps after a terminal: see
                                                              :func:`cut_after_terminal`)
    ``("collector", "slice_end")``                            True at a window's last step (one slice each)
    ``("collector", "traj_ids")``                             -1; other ``("collector", ...)`` keys: 0
    ``"done"`` / ``"terminated"`` / ``"truncated"`` of the
    current step (root or ``(group, flag)``)                  False (no synthetic step is a reset)
    ``("next", group, flag)`` for those flags                 the root ``("next", flag)``, per agent
    ``("next", flag)``                                        any over the per-agent copies (``"done"``:
                                                              ``terminated | truncated``)
    ========================================================  ==============================================

    ``("next", "state")`` and ``("next", group, "observation")`` are copied when the model
    produces them (it does: the next step of the window); a template with them and a model
    without them is an error. Used where synthetic rows meet real ones in one batch
    (``torch.cat`` needs equal keys).

    Args:
        rows: synthetic rows, batch ``[*R]`` (e.g. ``[M]`` transitions or ``[n, H]`` windows).
        like: a non-empty template batch ``[*B]`` (e.g. one offline sample).
        fill: ``{key: value}`` for keys the model does not generate (e.g.
            ``{("next", "reward"): 0.0}``), overriding the rules above.

    Returns:
        A new TensorDict of batch ``[*R]`` with ``like``'s structure.

    Raises:
        ValueError: a key of ``like`` that the model does not generate, with no rule and no fill.
    """
    if like.numel() == 0:
        raise ValueError("the template batch (like=) is empty")
    fill = {_key(k): v for k, v in (fill or {}).items()}
    out = like.reshape(-1)[0].expand(*rows.batch_size).clone()
    have = {_key(k) for k in rows.keys(True, True)}
    unknown = []
    for key in out.keys(True, True):
        k = _key(key)
        dst = out.get(key)
        if k in fill:
            dst.copy_(torch.as_tensor(fill[k], device=dst.device).to(dst.dtype).expand_as(dst))
        elif k in have:
            dst.copy_(rows.get(key).to(dst.dtype).expand_as(dst))
        elif not _known_fill(k, rows, have, dst):
            unknown.append(key)
    if unknown:
        raise ValueError(
            f"the batch has key(s) {unknown} that the diffusion model does not generate (it generates "
            f"{sorted(map(str, rows.keys(True, True)))}); synthetic rows cannot fill them: give their value "
            f"explicitly, e.g. fill={{{unknown[0]!r}: 0.0}} (CODATransform(..., fill=...) / "
            "CODACollector(..., fill=...)), or exclude them from the buffer's data"
        )
    if rows.batch_dims and rows.names[-1] == "time":
        out.refine_names(*rows.names)
    return out
