"""Training loop of the bias actor on a polynomial game (paper Table "MADDPG configuration").

Plain SGD on ``loss(batch)["loss_actor"]`` with gradient-norm clipping and projection of θ onto the action
bounds after every step. The data source is any callable ``data_source(batch_size, generator) -> TensorDict``
(e.g. :func:`torchrl_coda.data.polynomial.uniform_batch_sampler`, or a diffusion-augmented source).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule

from torchrl_coda.modules.actors import BiasActor


@dataclass(frozen=True)
class BiasTrainConfig:
    """Optimisation settings (paper: SGD, lr 0.1, gradient clip 1.0, batch 64).

    Args:
        steps: number of updates.
        batch_size: batch size.
        lr: SGD learning rate.
        clip: max gradient norm (``None``: no clipping).
    """

    steps: int = 300
    batch_size: int = 64
    lr: float = 0.1
    clip: float | None = 1.0


@dataclass
class BiasTrainResult:
    """Trajectory of a training run.

    Attributes:
        thetas: ``[steps + 1, N * A]`` θ before the first and after every update.
        returns: ``[steps + 1]`` ``R(θ)`` of the deterministic policy (NaN when no reward is given).
        losses: ``[steps]`` actor losses.
    """

    thetas: torch.Tensor
    returns: torch.Tensor
    losses: torch.Tensor


def train_bias_actor(
    actor: BiasActor,
    loss: LossModule,
    data_source: Callable[[int, torch.Generator | None], TensorDictBase],
    config: BiasTrainConfig = BiasTrainConfig(),
    *,
    reward: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    generator: torch.Generator | None = None,
    callback: Callable[[int, BiasActor], None] | None = None,
) -> BiasTrainResult:
    """Train ``actor`` with ``loss`` (e.g. :class:`~torchrl_coda.objectives.MADDPGLoss`).

    Args:
        actor: the bias actor (the module whose parameters ``loss`` was built on).
        loss: a loss whose output has ``"loss_actor"``.
        data_source: ``(batch_size, generator) -> TensorDict`` batch.
        config: optimisation settings.
        reward: ``R(a_x, a_y)`` used to record the policy's return (optional).
        generator: RNG passed to ``data_source``.
        callback: called as ``callback(step, actor)`` after each update (e.g. to refresh synthetic data).

    Returns:
        :class:`BiasTrainResult`.
    """
    params = [p for p in actor.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=config.lr)

    def ret() -> float:
        if reward is None:
            return float("nan")
        t = actor.theta.clamp(actor.config.low, actor.config.high)
        with torch.no_grad():
            return float(reward(t[0], t[1]))

    thetas, returns, losses = [actor.theta], [ret()], []
    for step in range(config.steps):
        batch = data_source(config.batch_size, generator)
        opt.zero_grad(set_to_none=True)
        value = loss(batch)["loss_actor"]
        value.backward()
        if config.clip is not None:
            torch.nn.utils.clip_grad_norm_(params, config.clip)
        opt.step()
        actor.project_()
        thetas.append(actor.theta)
        returns.append(ret())
        losses.append(value.detach())
        if callback is not None:
            callback(step, actor)
    return BiasTrainResult(torch.stack(thetas), torch.tensor(returns), torch.stack(losses))


def updates_to_optimum(returns, optimal_return: float, tol: float = 1e-3) -> int | None:
    """The first update after which ``|R(θ) - R*| <= tol`` (``None``: never).

    Args:
        returns: ``[steps + 1]`` returns before the first and after every update
            (:attr:`BiasTrainResult.returns`); index ``t`` is "after ``t`` updates".
        optimal_return: ``R*``.
        tol: tolerance (default 1e-3).
    """
    r = torch.as_tensor(returns, dtype=torch.float64)
    hit = ((r - optimal_return).abs() <= tol).nonzero()
    return int(hit[0]) if hit.numel() else None


def largest_return_drop(returns) -> float:
    """``max_t (max_{s <= t} R_s - R_t)``: how far the return ever fell below its best so far.

    A smooth path to the optimum gives about 0 (SGD noise); a pool that goes stale shows as
    drops after refreshes.
    """
    r = torch.as_tensor(returns, dtype=torch.float64)
    return float((torch.cummax(r, 0).values - r).max()) if r.numel() else 0.0
