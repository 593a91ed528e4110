"""The term interface: `Rows` (linearized rows) and `Term` (see `torchtraj.optim.terms`)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import Tensor, nn

from torchtraj.optim.problem import Problem

__all__ = ["Rows", "Term", "autograd_rows", "TERM_KINDS"]

TERM_KINDS = ("cost", "eq", "ineq")


@dataclass
class Rows:
    """Linearized rows of one term, flat over the batch (R rows).

    Attributes:
        batch: (R,) long, the problem of each row.
        value: (R,) residual / constraint value at the linearization point.
        time: (R, k) long, the waypoints each row depends on.
        jac: (R, k, n) derivative of the value with respect to those waypoints.
        key: what the term needs to recompute the same rows (`Term.row_values`).
    """

    batch: Tensor
    value: Tensor
    time: Tensor
    jac: Tensor
    key: Any = None

    def __len__(self) -> int:
        return self.value.shape[0]


class Term(nn.Module):
    """Base class of all terms. Subclasses set `kind` and implement `residuals`.

    Args:
        kind: "cost", "eq" or "ineq".
        constraint: eq/ineq only: a constraint (penalty escalated) or an exact-penalty cost.
        coeff: multiplier of the penalty (constraints: of mu; costs: the penalty itself).
    """

    def __init__(self, kind: str, constraint: bool = True, coeff: float = 1.0):
        super().__init__()
        if kind not in TERM_KINDS:
            raise ValueError(f"kind: expected one of {TERM_KINDS}, got {kind!r}")
        if not (isinstance(coeff, (int, float)) and coeff > 0 and math.isfinite(coeff)):
            raise ValueError(f"coeff: expected a positive finite number, got {coeff!r}")
        self.kind = kind
        self.constraint = bool(constraint) and kind != "cost"
        self.coeff = float(coeff)

    def residuals(self, traj: Tensor, problem: Problem) -> Tensor:
        """`(B, m)` values of the term for trajectories `(B, T, n)`; differentiable."""
        raise NotImplementedError

    def linearize(self, traj: Tensor, problem: Problem) -> Rows:
        """Values and Jacobian rows at `traj` (default: autograd of `residuals`)."""
        return autograd_rows(lambda x: self.residuals(x, problem), traj)

    def row_values(self, traj: Tensor, problem: Problem, rows: Rows) -> Tensor:
        """`(R,)` the values of the rows `rows` at `traj`, differentiable in `traj` and parameters."""
        r = self.residuals(traj, problem)  # (B, m)
        return r.reshape(-1)[rows.key]

    def select_rows(self, rows: Rows, mask: Tensor) -> Rows:
        """The rows picked by a bool `mask (R,)`, with a key that `row_values` understands."""
        idx = torch.nonzero(mask).flatten()
        return Rows(rows.batch[idx], rows.value[idx], rows.time[idx], rows.jac[idx], key=rows.key[idx])


def autograd_rows(fn: Callable[[Tensor], Tensor], traj: Tensor) -> Rows:
    """Rows of a batched function `fn: (B, T, n) -> (B, m)` by autograd (problems independent)."""
    B, T, n = traj.shape
    x = traj.detach()
    with torch.enable_grad():
        v = fn(x)  # (B, m)
        if v.dim() != 2 or v.shape[0] != B:
            raise ValueError(f"a term's residuals must have shape (B, m) = ({B}, m), got {tuple(v.shape)}")
        m = v.shape[1]
        if m == 0:
            jac = x.new_zeros(0, B, T, n)
        else:
            jac = torch.autograd.functional.jacobian(lambda y: fn(y).sum(0), x, vectorize=True)  # (m, B, T, n)
    jac = jac.permute(1, 0, 2, 3).reshape(B * m, T, n)  # (B*m, T, n)
    batch = torch.arange(B, device=x.device).repeat_interleave(m)  # (B*m,)
    time = torch.arange(T, device=x.device).expand(B * m, T)  # (B*m, T)
    return Rows(batch, v.detach().reshape(-1), time, jac.detach(), key=torch.arange(B * m, device=x.device))


def _positive(name: str, value, n: int | None) -> Tensor:
    w = torch.as_tensor(value, dtype=torch.float64)
    if w.dim() == 0 and n is not None:
        w = w.expand(n).clone()
    if not torch.isfinite(w).all() or (w <= 0).any():
        raise ValueError(f"{name}: expected positive finite weights, got {w.tolist()}")
    return w
