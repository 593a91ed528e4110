"""`UserTerm`: any torch function of the trajectory as a cost or constraint."""
from __future__ import annotations

from typing import Callable

from torch import Tensor, nn

from torchtraj.optim.problem import Problem
from torchtraj.optim.terms.base import AutogradTerm

__all__ = ["UserTerm"]


class UserTerm(AutogradTerm):
    """Any torch function of the trajectory as a term, linearized with autograd.

    Args:
        fn: `fn(traj (B, T, n), problem) -> (B, m)` (may use this module's parameters, or
            modules passed as `modules`).
        kind: "cost" (residuals r, cost ``coeff * sum r^2``), "eq" or "ineq".
        constraint, coeff: as in `Term` (for a cost, the rows are scaled by ``sqrt(coeff)``).
        modules: optional `nn.Module`s whose parameters `fn` uses (registered, so they are
            found by `.parameters()` and moved by `.to()`).
    """

    def __init__(self, fn: Callable[[Tensor, Problem], Tensor], kind: str = "cost", constraint: bool = True,
                 coeff: float = 1.0, modules: dict | None = None):
        super().__init__(kind, constraint=constraint, coeff=coeff)
        if not callable(fn):
            raise TypeError(f"fn: expected a callable (traj, problem) -> (B, m), got {type(fn).__name__}")
        self.fn = fn
        self.extra = nn.ModuleDict(modules or {})

    def residuals(self, traj: Tensor, problem: Problem) -> Tensor:
        return self.fn(traj, problem)
