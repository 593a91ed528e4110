"""Joint-velocity and joint-acceleration smoothness (linear residuals: exact in the QP)."""
from __future__ import annotations

import torch
from torch import Tensor, nn

from torchtraj.optim.problem import Problem
from torchtraj.optim.terms.base import AutogradTerm, Rows, _positive

__all__ = ["JointVelocity", "JointAcceleration"]


class _Difference(AutogradTerm):
    """Finite differences of the trajectory, weighted per joint: `sqrt(w_j) * (Δ^order q)_t,j`.

    Weights are kept as `log_weight` (an `nn.Parameter`), so learning keeps them positive.
    """

    order = 1

    def __init__(self, weight=1.0, n: int | None = None, learnable: bool = True, coeff: float = 1.0):
        super().__init__("cost", coeff=coeff)
        w = _positive("weight", weight, n).log()
        if learnable:
            self.log_weight = nn.Parameter(w)
        else:
            self.register_buffer("log_weight", w)

    @property
    def weight(self) -> Tensor:
        """Per-joint weights `(n,)` (or a scalar)."""
        return self.log_weight.exp()

    def _stencil(self) -> list[float]:
        return [-1.0, 1.0] if self.order == 1 else [1.0, -2.0, 1.0]

    def residuals(self, traj: Tensor, problem: Problem) -> Tensor:
        B, T, n = traj.shape
        c = self._stencil()
        k = len(c)
        S = max(T - k + 1, 0)
        d = sum(ci * traj[:, i : i + S] for i, ci in enumerate(c))  # (B, S, n)
        sw = self.weight.to(traj).sqrt().expand(n)  # (n,)
        return (d * sw).reshape(B, S * n)

    def linearize(self, traj: Tensor, problem: Problem) -> Rows:
        B, T, n = traj.shape
        c = torch.tensor(self._stencil(), dtype=traj.dtype, device=traj.device)  # (k,)
        k = c.shape[0]
        S = max(T - k + 1, 0)
        with torch.no_grad():
            value = self.scaled_residuals(traj, problem).reshape(-1)  # (B*S*n,)
            sw = self.weight.to(traj).sqrt().expand(n) * self.row_scale  # (n,)
            eye = torch.eye(n, dtype=traj.dtype, device=traj.device)  # (n, n)
            # row (step s, joint j) depends on joint j of waypoints s .. s+k-1 with stencil c
            jac = c[None, :, None] * (sw[:, None] * eye)[:, None, :]  # (n, k, n)
            jac = jac.expand(B * S, n, k, n).reshape(B * S * n, k, n)
            t0 = torch.arange(S, device=traj.device)[:, None] + torch.arange(k, device=traj.device)  # (S, k)
            time = t0[:, None, :].expand(S, n, k).reshape(1, S * n, k).expand(B, S * n, k).reshape(-1, k)
            batch = torch.arange(B, device=traj.device).repeat_interleave(S * n)
        return Rows(batch, value, time, jac, key=torch.arange(B * S * n, device=traj.device))


class JointVelocity(_Difference):
    """Joint-velocity smoothness: `sum_t sum_j w_j (q[t+1, j] - q[t, j])^2`.

    Args:
        weight: a scalar or per-joint weights `(n,)` (positive).
        n: number of joints (expands a scalar weight to per-joint weights).
        learnable: keep the weights as an `nn.Parameter`.
        coeff: multiplier of the whole cost.
    """

    order = 1


class JointAcceleration(_Difference):
    """Joint-acceleration smoothness: `sum_t sum_j w_j (q[t+1, j] - 2 q[t, j] + q[t-1, j])^2`."""

    order = 2
