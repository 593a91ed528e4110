"""Pontryagin's discrete-time maximum principle: the gradient of the total cost by costates.

For ``J(U) = Σ_{t<T} l(x_t, u_t) + q_T(x_T)`` with ``x_{t+1} = f(x_t, u_t)``::

    λ_T = ∂q_T/∂x (x_T),   λ_t = l_x + f_xᵀ λ_{t+1},   ∂J/∂u_t = l_u + f_uᵀ λ_{t+1}.

Batched over problems; the rollout runs without a graph and the Jacobians come from
one batched evaluation at the rolled-out points, so memory is O(B T n²) and no autograd
graph through time is ever built. Legend: ``B`` problems, ``T`` steps, ``n`` states,
``m`` controls.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchtraj.control._checks import check_controls, check_problem, check_x0
from torchtraj.control.costs import Cost
from torchtraj.control.dynamics import Dynamics

__all__ = ["CostateGradient", "rollout", "costate_gradient", "costates"]


@dataclass
class CostateGradient:
    """``cost (B,)``, ``grad (B,T,m) = ∂J/∂U``, states ``X (B,T+1,n)``, costates ``lam (B,T+1,n)``."""

    cost: Tensor
    grad: Tensor
    X: Tensor
    lam: Tensor


def rollout(dynamics: Dynamics, x0: Tensor, U: Tensor) -> Tensor:
    """States ``X (B, T+1, n)`` from ``x0 (B, n)`` and ``U (B, T, m)`` (keeps autograd if enabled)."""
    xs, x = [x0], x0
    for t in range(U.shape[1]):
        x = dynamics(x, U[:, t])  # (B, n)
        xs.append(x)
    return torch.stack(xs, 1)


def costates(fx: Tensor, fu: Tensor, lx: Tensor, lu: Tensor, qx: Tensor) -> tuple[Tensor, Tensor]:
    """Costate recursion from precomputed derivatives.

    Args:
        fx ``(B,T,n,n)``, fu ``(B,T,n,m)``, lx ``(B,T,n)``, lu ``(B,T,m)``, qx ``(B,n)``.

    Returns:
        ``lam (B, T+1, n)`` and ``grad (B, T, m)``.
    """
    T = fx.shape[1]
    lam, lams, grads = qx, [qx], []
    for t in reversed(range(T)):
        grads.append(lu[:, t] + (fu[:, t].transpose(-1, -2) @ lam.unsqueeze(-1)).squeeze(-1))  # (B, m)
        lam = lx[:, t] + (fx[:, t].transpose(-1, -2) @ lam.unsqueeze(-1)).squeeze(-1)  # (B, n)
        lams.append(lam)
    return torch.stack(lams[::-1], 1), torch.stack(grads[::-1], 1)


def costate_gradient(dynamics: Dynamics, cost: Cost, x0: Tensor, U: Tensor) -> CostateGradient:
    """Total cost and its gradient w.r.t. the controls by the costate (adjoint) pass.

    Args:
        dynamics: a :class:`Dynamics`.
        cost: a :class:`Cost`.
        x0: initial states ``(B, n)``.
        U: controls ``(B, T, m)``, ``T >= 1``.

    Returns:
        :class:`CostateGradient`, all tensors detached (equal to autograd through the rollout).
    """
    if not isinstance(dynamics, Dynamics):
        raise TypeError(f"dynamics: expected a torchtraj.control.Dynamics, received {type(dynamics).__name__}")
    if not isinstance(cost, Cost):
        raise TypeError(f"cost: expected a torchtraj.control.Cost, received {type(cost).__name__}")
    check_x0(x0, dynamics.n_state)
    check_controls(U, x0.shape[0], dynamics.n_control, like=x0)
    check_problem(dynamics, cost, x0, U.detach())
    return unchecked_costate_gradient(dynamics, cost, x0, U)


def unchecked_costate_gradient(dynamics: Dynamics, cost: Cost, x0: Tensor, U: Tensor) -> CostateGradient:
    """:func:`costate_gradient` without the input checks (for solvers that checked once)."""
    with torch.no_grad():
        U = U.detach()
        X = rollout(dynamics, x0.detach(), U)  # (B, T+1, n)
        J = cost.total(X, U)  # (B,)
    fx, fu = dynamics.jacobians(X[:, :-1], U)  # (B,T,n,n), (B,T,n,m)
    lx, lu = _running_gradients(cost, X[:, :-1], U)
    qx = _terminal_gradient(cost, X[:, -1])
    lam, grad = costates(fx, fu, lx, lu, qx)
    return CostateGradient(cost=J, grad=grad, X=X, lam=lam)


def _running_gradients(cost: Cost, X: Tensor, U: Tensor) -> tuple[Tensor, Tensor]:
    with torch.enable_grad():
        X, U = X.detach().requires_grad_(True), U.detach().requires_grad_(True)
        out = cost.running(X, U).sum()
        if not out.requires_grad:
            return torch.zeros_like(X), torch.zeros_like(U)
        gx, gu = torch.autograd.grad(out, (X, U), allow_unused=True)
    return (torch.zeros_like(X) if gx is None else gx), (torch.zeros_like(U) if gu is None else gu)


def _terminal_gradient(cost: Cost, xT: Tensor) -> Tensor:
    with torch.enable_grad():
        xT = xT.detach().requires_grad_(True)
        out = cost.terminal(xT).sum()
        if not out.requires_grad:
            return torch.zeros_like(xT)
        (g,) = torch.autograd.grad(out, (xT,), allow_unused=True)
    return torch.zeros_like(xT) if g is None else g
