"""Priority updates that skip synthetic rows (see :meth:`CODATransform.attach`).

``TensorDictReplayBuffer.sample`` writes the sampled ``"index"`` (and the sampler's other info)
*after* the buffer's transforms have run (torchrl 0.15), so rows that ``CODATransform`` replaced by
synthetic ones carry the storage slot of the real row they replaced; a prioritised sampler's
``update_priority`` would then give real rows synthetic TD errors. :func:`guard_priorities` wraps
one buffer instance so that this cannot happen.
"""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDictBase

from torchrl_coda.data.keys import SYNTHETIC
from torchrl_coda.replay.rows import IS_INIT, LOSS_MASK

_GUARD = "_coda_priority_guard"


def _synthetic_rows(data: TensorDictBase) -> torch.Tensor | None:
    """``[B]`` bool: rows of a batch with a synthetic step (``None`` without the flag)."""
    flag = data.get(SYNTHETIC, None) if data.batch_dims else None
    if flag is None:
        return None
    return flag.reshape(data.shape[0], -1).any(-1)


def guard_priorities(rb) -> None:
    """Make a replay buffer's priority updates skip synthetic rows (idempotent).

    Wraps, on this buffer instance only, ``sample`` (``"index"`` of synthetic rows set to -1
    after the buffer writes it; a sampler's ``"is_init"`` set again after synthetic terminals),
    ``update_tensordict_priority`` (synthetic rows dropped) and
    ``update_priority`` (entries with a negative index dropped, for 1-D indices).
    """
    if getattr(rb, _GUARD, False):
        return
    sample, update_td, update = rb.sample, getattr(rb, "update_tensordict_priority", None), rb.update_priority

    @functools.wraps(sample)
    def guarded_sample(*args, **kwargs):
        out = sample(*args, **kwargs)
        data = out[0] if isinstance(out, tuple) else out
        rows = _synthetic_rows(data) if isinstance(data, TensorDictBase) else None
        if rows is None or not bool(rows.any()):
            return out
        keys = data.keys()
        if "index" in keys:
            index = data.get("index").clone()
            index[rows.to(index.device)] = -1
            data.set("index", index)
        if IS_INIT in keys and data.batch_dims == 2 and LOSS_MASK in data.keys(True):
            # a sampler's "is_init" (SliceSampler: each slice's first step) is written after the
            # transforms: restart the hidden state after a synthetic terminal again
            mask = data.get(LOSS_MASK).reshape(data.shape).bool()
            first_cut = torch.zeros_like(mask)
            first_cut[:, 1:] = mask[:, :-1] & ~mask[:, 1:]
            first_cut &= rows.to(mask.device)[:, None]
            if bool(first_cut.any()):
                is_init = data.get(IS_INIT).clone()
                is_init |= first_cut.reshape(is_init.shape).to(is_init.dtype)
                data.set(IS_INIT, is_init)
        return out

    @functools.wraps(update)
    def guarded_update(index, priority, *args, **kwargs):
        if isinstance(index, torch.Tensor) and index.ndim == 1:
            keep = index >= 0
            if not bool(keep.all()):
                priority = torch.as_tensor(priority)
                if priority.ndim and priority.shape[0] == index.shape[0]:
                    priority = priority[keep.to(priority.device)]
                index = index[keep]
                if index.numel() == 0:
                    return None
        return update(index, priority, *args, **kwargs)

    rb.sample = guarded_sample
    rb.update_priority = guarded_update
    if update_td is not None:
        @functools.wraps(update_td)
        def guarded_update_td(data, *args, **kwargs):
            rows = _synthetic_rows(data) if isinstance(data, TensorDictBase) else None
            if rows is not None and bool(rows.any()):
                if bool(rows.all()):
                    return None
                data = data[~rows.to(data.device) if data.device is not None else ~rows]
            return update_td(data, *args, **kwargs)

        rb.update_tensordict_priority = guarded_update_td
    setattr(rb, _GUARD, True)
