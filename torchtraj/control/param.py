"""Compact control representations ``U = g(t, w) = Φ w`` and their gradients.

A parametrization holds a basis ``Φ (T, K)`` (a buffer): ``U (B,T,m) = Φ w`` for weights
``w (B,K,m)``, and ``∂J/∂w = Φᵀ ∂J/∂U`` by the chain rule through the costate gradient.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from torchtraj.control._checks import check_horizon

__all__ = ["ControlParametrization", "PiecewiseConstantControl", "BSplineControl", "ChebyshevControl"]


class ControlParametrization(nn.Module):
    """Linear control parametrization from a basis ``(T, K)``."""

    def __init__(self, basis: Tensor):
        super().__init__()
        if not isinstance(basis, Tensor) or basis.dim() != 2:
            raise ValueError(f"basis: expected a tensor of shape (T, K), received {getattr(basis, 'shape', basis)}")
        self.register_buffer("basis", basis)

    @property
    def horizon(self) -> int:
        return self.basis.shape[0]

    @property
    def n_weights(self) -> int:
        return self.basis.shape[1]

    def _check_w(self, w: Tensor) -> None:
        if not isinstance(w, Tensor) or w.dim() != 3 or w.shape[1] != self.n_weights:
            raise ValueError(f"w: expected shape (B, {self.n_weights}, m), received {tuple(getattr(w, 'shape', ()))}")

    def forward(self, w: Tensor) -> Tensor:
        """Controls ``U (B, T, m)`` from weights ``w (B, K, m)``."""
        self._check_w(w)
        return self.basis.to(w) @ w  # (B, T, m)

    def grad(self, dJdU: Tensor) -> Tensor:
        """``∂J/∂w = Φᵀ ∂J/∂U``: ``(B, T, m) -> (B, K, m)``."""
        return self.basis.to(dJdU).transpose(0, 1) @ dJdU

    def fit(self, U: Tensor) -> Tensor:
        """Least-squares weights ``(B, K, m)`` for controls ``U (B, T, m)``."""
        Phi = self.basis.to(U)
        return torch.linalg.lstsq(Phi.expand(U.shape[0], *Phi.shape), U).solution


class PiecewiseConstantControl(ControlParametrization):
    """One weight per step (identity basis): the plain ``U``."""

    def __init__(self, horizon: int, dtype: torch.dtype = torch.float64):
        super().__init__(torch.eye(check_horizon(horizon), dtype=dtype))


def _bspline_basis(T: int, K: int, degree: int, dtype) -> Tensor:
    """Clamped uniform B-spline basis with ``K`` control points at ``T`` sample times (Cox-de Boor)."""
    inner = torch.linspace(0.0, 1.0, K - degree + 1, dtype=dtype)
    knots = torch.cat([inner[:1].repeat(degree), inner, inner[-1:].repeat(degree)])  # (K + degree + 1,)
    s = torch.linspace(0.0, 1.0, T, dtype=dtype)
    N = ((s[:, None] >= knots[None, :-1]) & (s[:, None] < knots[None, 1:])).to(dtype)  # degree 0
    N[s >= 1.0, K - 1] = 1.0  # right end belongs to the last span
    N[s >= 1.0, K:] = 0.0
    for p in range(1, degree + 1):
        left_den = knots[p:-1] - knots[: -p - 1]
        right_den = knots[p + 1:] - knots[1:-p]
        left = torch.where(left_den > 0, (s[:, None] - knots[None, : -p - 1]) / left_den.clamp_min(1e-300), 0.0)
        right = torch.where(right_den > 0, (knots[None, p + 1:] - s[:, None]) / right_den.clamp_min(1e-300), 0.0)
        N = left * N[:, :-1] + right * N[:, 1:]
    return N[:, :K]  # (T, K)


class BSplineControl(ControlParametrization):
    """Clamped uniform B-spline with ``n_control_points`` weights of ``degree`` over the horizon."""

    def __init__(self, horizon: int, n_control_points: int, degree: int = 3, dtype: torch.dtype = torch.float64):
        T = check_horizon(horizon)
        if not degree >= 0 or not n_control_points > degree:
            raise ValueError(f"n_control_points, degree: expected n_control_points > degree >= 0, "
                             f"received {n_control_points}, {degree}")
        super().__init__(_bspline_basis(T, int(n_control_points), int(degree), dtype))


class ChebyshevControl(ControlParametrization):
    """Chebyshev polynomials ``T_0 .. T_{order}`` on the horizon mapped to ``[-1, 1]``."""

    def __init__(self, horizon: int, order: int, dtype: torch.dtype = torch.float64):
        T = check_horizon(horizon)
        if order < 0:
            raise ValueError(f"order: expected >= 0, received {order}")
        s = torch.linspace(-1.0, 1.0, T, dtype=dtype)
        cols = [torch.ones_like(s), s]
        for _ in range(2, order + 1):
            cols.append(2 * s * cols[-1] - cols[-2])
        super().__init__(torch.stack(cols[: order + 1], -1))  # (T, order+1)
