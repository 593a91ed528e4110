"""The term interface: `Rows` (linearized rows), `Term` (two methods) and `AutogradTerm`.

The contract (see `torchtraj.optim.terms`):

- `Term.linearize(traj, problem) -> Rows`: the rows at a point, with values, Jacobian blocks and a
  `key` that names each row in the term's own enumeration;
- `Term.row_values(traj, problem, rows) -> (R,)`: the values of those same rows at any `traj`,
  differentiable in `traj` and in everything the problem and the term are made of (the backward
  pass differentiates it twice).

`coeff` is applied by the term to what it returns for a cost (rows scaled by `sqrt(coeff)`, so
the cost is `coeff * sum r^2`): the SCO, the adjoint and the unrolled backward see the scaled
rows and need no knowledge of it. For eq/ineq terms `coeff` is the ℓ1 weight the SCO puts on
the rows (`coeff * mu` for constraints, `coeff` for exact-penalty costs); their values stay in
their own units (the violation is measured on them).
"""
from __future__ import annotations

import abc
import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor, nn

from torchtraj.optim.problem import Problem

__all__ = ["Rows", "Term", "AutogradTerm", "autograd_rows", "TERM_KINDS"]

TERM_KINDS = ("cost", "eq", "ineq")


@dataclass
class Rows:
    """Linearized rows of one term, flat over the batch (R rows).

    Attributes:
        batch: (R,) long, the problem of each row.
        value: (R,) residual / constraint value at the linearization point.
        time: (R, k) long, the waypoints each row depends on.
        jac: (R, k, n) derivative of the value with respect to those waypoints.
        key: (R,) long, each row's index in the term's enumeration of its rows at the
            linearization point (`AutogradTerm`: the flat index into ``residuals (B, m)``;
            `Collision`: the index into its pair tables). `Term.row_values` reads it.

    Subclasses may add fields that hold the term's enumeration (tables indexed by `key`);
    `select` keeps them whole and subsets the per-row fields above.
    """

    batch: Tensor
    value: Tensor
    time: Tensor
    jac: Tensor
    key: Tensor

    def __post_init__(self):
        if not isinstance(self.key, Tensor) or self.key.dtype != torch.long or self.key.shape != self.batch.shape:
            got = tuple(self.key.shape) if isinstance(self.key, Tensor) else type(self.key).__name__
            raise TypeError(f"Rows.key: expected a long tensor of shape (R,) = {tuple(self.batch.shape)}, got {got}")

    def __len__(self) -> int:
        return self.value.shape[0]

    def select(self, index: Tensor) -> "Rows":
        """The rows picked by a bool mask or a LongTensor of row indices (same class, tables kept)."""
        if index.dtype == torch.bool:
            index = torch.nonzero(index).flatten()
        return dataclasses.replace(self, batch=self.batch[index], value=self.value[index], time=self.time[index],
                                   jac=self.jac[index], key=self.key[index])


class Term(nn.Module, abc.ABC):
    """Base class of all terms: implement `linearize` and `row_values` (or use `AutogradTerm`).

    Args:
        kind: "cost", "eq" or "ineq".
        constraint: eq/ineq only: a constraint (penalty escalated) or an exact-penalty cost.
        coeff: cost: the cost is ``coeff * sum r^2`` (rows scaled by ``sqrt(coeff)`` by the term);
            eq/ineq: the ℓ1 weight (of mu for constraints, the penalty itself for costs).
    """

    def __init__(self, kind: str, constraint: bool = True, coeff: float = 1.0):
        super().__init__()
        if kind not in TERM_KINDS:
            raise ValueError(f"kind: expected one of {TERM_KINDS}, got {kind!r}")
        if isinstance(coeff, bool) or not (isinstance(coeff, (int, float)) and coeff > 0 and math.isfinite(coeff)):
            raise ValueError(f"coeff: expected a positive finite number, got {coeff!r}")
        self.kind = kind
        self.constraint = bool(constraint) and kind != "cost"
        self.coeff = float(coeff)

    @property
    def row_scale(self) -> float:
        """What the term multiplies its raw rows by: ``sqrt(coeff)`` for a cost, 1 otherwise."""
        return math.sqrt(self.coeff) if self.kind == "cost" else 1.0

    @abc.abstractmethod
    def linearize(self, traj: Tensor, problem: Problem) -> Rows:
        """The rows at `traj (B, T, n)`: values and Jacobian blocks (detached), and their keys."""

    @abc.abstractmethod
    def row_values(self, traj: Tensor, problem: Problem, rows: Rows) -> Tensor:
        """`(R,)` the values of the rows `rows` (from `linearize`) at `traj`, differentiable in
        `traj`, the problem's tensors and the term's parameters."""

    def select_rows(self, rows: Rows, mask: Tensor) -> Rows:
        """The rows picked by a bool `mask (R,)` (kept for callers of the previous interface)."""
        return rows.select(mask)


class AutogradTerm(Term):
    """A term given by one batched torch function: implement `residuals`; rows by autograd.

    `residuals(traj (B, T, n), problem) -> (B, m)` must be differentiable; every one of its m
    entries is a row (cost rows are scaled by ``sqrt(coeff)``, see `Term`).
    """

    @abc.abstractmethod
    def residuals(self, traj: Tensor, problem: Problem) -> Tensor:
        """`(B, m)` values of the term for trajectories `(B, T, n)`; differentiable."""

    def scaled_residuals(self, traj: Tensor, problem: Problem) -> Tensor:
        """`(B, m)` the residuals times `row_scale` (what the rows hold)."""
        r = self.residuals(traj, problem)
        s = self.row_scale
        return r if s == 1.0 else r * s

    def linearize(self, traj: Tensor, problem: Problem) -> Rows:
        """Rows by autograd of `scaled_residuals` (one Jacobian over the whole trajectory)."""
        return autograd_rows(lambda x: self.scaled_residuals(x, problem), traj)

    def row_values(self, traj: Tensor, problem: Problem, rows: Rows) -> Tensor:
        r = self.scaled_residuals(traj, problem)  # (B, m)
        return r.reshape(-1)[rows.key]


def autograd_rows(fn: Callable[[Tensor], Tensor], traj: Tensor) -> Rows:
    """Rows of a batched function `fn: (B, T, n) -> (B, m)` by autograd (problems independent)."""
    B, T, n = traj.shape
    x = traj.detach()
    with torch.enable_grad():
        v = fn(x)  # (B, m)
        if v.dim() != 2 or v.shape[0] != B:
            raise ValueError(f"a term's residuals must have shape (B, m) = ({B}, m), got {tuple(v.shape)}")
        m = v.shape[1]
        if m == 0 or B == 0:
            jac = x.new_zeros(m, B, T, n)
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
