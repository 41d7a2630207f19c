"""BRUD theory for the polynomial games from dataset moments (paper appendix, after Tilbury et al.).

Offline BRUD updates agent *x* against teammate actions from the dataset:
``∇_θx J = E_{a_y ~ D}[∂R/∂a_x(θx, a_y)]`` (eq. brud_poly_update_x), and symmetrically for *y*.

- Multiplication: the field is the constant ``(ā_y, ā_x)`` (eq. constant_field_multiplication).
- Twin peaks: the fixed point is ``θx* = C ā_y / (2A + 2B(ā_y² + σ_y²))`` (eq. twinpeaks_fixed_point),
  with ``σ`` the *population* std, i.e. ``E[a_y²] = ā_y² + σ_y²``.

Every function takes the dataset as a transition TensorDict (``("agent", "action")`` ``[n, 2, 1]``) or a
tensor of joint actions ``[n, 2]`` / ``[n, 2, 1]``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_coda.data.keys import TransitionKeys


def joint_actions(data: TensorDictBase | torch.Tensor, keys: TransitionKeys = TransitionKeys()) -> torch.Tensor:
    """The ``[n, 2]`` joint actions of a dataset (TensorDict or tensor)."""
    a = data.get(keys.action) if isinstance(data, TensorDictBase) else torch.as_tensor(data)
    if a.dim() >= 3 and a.shape[-1] == 1:
        a = a.squeeze(-1)
    return a.reshape(-1, a.shape[-1])


def brud_field_multiplication(data: TensorDictBase | torch.Tensor) -> tuple[float, float]:
    """BRUD gradient field of ``R = a_x a_y``: ``(ā_y, ā_x)``, independent of θ.

    Returns:
        ``(∇_θx J, ∇_θy J) = (mean a_y, mean a_x)`` over the dataset.
    """
    a = joint_actions(data).double()
    return a[:, 1].mean().item(), a[:, 0].mean().item()


def brud_fixed_point_twin_peaks(
    data: TensorDictBase | torch.Tensor, A: float = 1.0, B: float = 4.0, C: float = 5.0
) -> tuple[float, float]:
    """BRUD fixed point of twin peaks from dataset moments (eq. twinpeaks_fixed_point).

    Returns:
        ``(θx*, θy*)`` with ``θx* = C ā_y / (2A + 2B(ā_y² + σ_y²))`` and symmetrically for ``θy*``.
    """
    a = joint_actions(data).double()
    m = a.mean(0)
    var = a.var(0, unbiased=False)
    tx = C * m[1] / (2 * A + 2 * B * (m[1] ** 2 + var[1]))
    ty = C * m[0] / (2 * A + 2 * B * (m[0] ** 2 + var[0]))
    return tx.item(), ty.item()


def brud_gradient(reward, theta, data: TensorDictBase | torch.Tensor) -> torch.Tensor:
    """The BRUD gradient ``(E_D[∂R/∂a_x(θx, a_y)], E_D[∂R/∂a_y(a_x, θy)])`` of any game, by autograd.

    Args:
        reward: ``R(a_x, a_y)`` (e.g. ``PolynomialGame.reward``).
        theta: ``(θx, θy)``.
        data: the dataset (or a batch).

    Returns:
        ``[2]`` float64 tensor.
    """
    a = joint_actions(data).double()
    t = torch.as_tensor(theta, dtype=torch.float64).detach().clone().requires_grad_(True)
    n = a.shape[0]
    obj = reward(t[0].expand(n), a[:, 1]).mean() + reward(a[:, 0], t[1].expand(n)).mean()
    (g,) = torch.autograd.grad(obj, t)
    return g


def joint_gradient(reward, theta) -> torch.Tensor:
    """The on-policy (joint) gradient ``∇R(θx, θy)`` (eq. grad_online_mult in general form)."""
    t = torch.as_tensor(theta, dtype=torch.float64).detach().clone().requires_grad_(True)
    (g,) = torch.autograd.grad(reward(t[0], t[1]), t)
    return g
