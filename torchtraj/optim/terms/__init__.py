"""Cost and constraint terms of a trajectory optimization problem (TrajOpt's building blocks).

A term is an `nn.Module` (its weights can be `nn.Parameter`s and learned) of one of three kinds:

- ``"cost"``: residuals `r (B, m)`, contributing `sum r^2` (a quadratic in the QP: exact for
  linear residuals such as smoothness, Gauss-Newton otherwise);
- ``"eq"``: values `h (B, m)` with `h = 0`;
- ``"ineq"``: values `g (B, m)` with `g <= 0`.

eq/ineq terms are constraints (`constraint=True`: ℓ1 penalty `mu * coeff * |h|` or
`mu * coeff * max(g, 0)` in the merit, mu escalated by the SCO loop, counted in the violation)
or exact-penalty costs (`constraint=False`: `coeff * |h|` / `coeff * max(g, 0)`, never escalated).

Every term supplies two things:

- `residuals(traj, problem)` -> `(B, m)`: a plain, differentiable torch function of the whole
  trajectory `(B, T, n)` and of everything the problem is built from; the backward pass
  differentiates it (`row_values`), so any term written in torch is differentiable for free.
- `linearize(traj, problem)` -> `Rows`: values and Jacobian rows at `traj`. The default uses
  autograd on `residuals`; terms with structure (smoothness, collision) override it.
"""
from __future__ import annotations

# the interface
from torchtraj.optim.terms.base import TERM_KINDS, Rows, Term, autograd_rows

# terms
from torchtraj.optim.terms.collision import Collision
from torchtraj.optim.terms.goals import JointGoalCost, PoseGoal
from torchtraj.optim.terms.smoothness import JointAcceleration, JointVelocity
from torchtraj.optim.terms.user import UserTerm

__all__ = [
    # the interface
    "Rows",
    "Term",
    "autograd_rows",
    "TERM_KINDS",
    # terms
    "JointVelocity",
    "JointAcceleration",
    "JointGoalCost",
    "PoseGoal",
    "Collision",
    "UserTerm",
]
