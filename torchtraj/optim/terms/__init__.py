"""Cost and constraint terms of a trajectory optimization problem (TrajOpt's building blocks).

A term is an `nn.Module` (its weights can be `nn.Parameter`s and learned) of one of three kinds:

- ``"cost"``: residuals `r (B, m)`, contributing `sum r^2` (a quadratic in the QP: exact for
  linear residuals such as smoothness, Gauss-Newton otherwise);
- ``"eq"``: values `h (B, m)` with `h = 0`;
- ``"ineq"``: values `g (B, m)` with `g <= 0`.

eq/ineq terms are constraints (`constraint=True`: ℓ1 penalty `mu * coeff * |h|` or
`mu * coeff * max(g, 0)` in the merit, mu escalated by the SCO loop, counted in the violation)
or exact-penalty costs (`constraint=False`: `coeff * |h|` / `coeff * max(g, 0)`, never escalated).

The contract: every term implements two methods,

- `linearize(traj, problem)` -> `Rows`: the rows at a point (values, Jacobian blocks, one `key`
  per row naming it in the term's enumeration), what the SCO convexifies;
- `row_values(traj, problem, rows)` -> `(R,)`: the values of those same rows at any trajectory,
  a plain differentiable torch function of the trajectory and of everything the problem and the
  term are made of; the backward pass differentiates it (twice), so any term written in torch is
  differentiable for free.

`AutogradTerm` derives both from one batched function `residuals(traj, problem) -> (B, m)`
(`UserTerm`, the goals and the smoothness terms are AutogradTerms; smoothness overrides
`linearize` with its known structure). `coeff` is applied by the term: a cost is
`coeff * sum r^2` (its rows come scaled by `sqrt(coeff)`), an eq/ineq term's rows get the ℓ1
weight `coeff` (times mu for constraints) in the SCO.
"""
from __future__ import annotations

# the interface
from torchtraj.optim.terms.base import TERM_KINDS, AutogradTerm, Rows, Term, autograd_rows

# terms
from torchtraj.optim.terms.collision import Collision, CollisionTermRows
from torchtraj.optim.terms.goals import JointGoalCost, PoseGoal
from torchtraj.optim.terms.smoothness import JointAcceleration, JointVelocity
from torchtraj.optim.terms.user import UserTerm

__all__ = [
    # the interface
    "Rows",
    "Term",
    "AutogradTerm",
    "autograd_rows",
    "TERM_KINDS",
    # terms
    "JointVelocity",
    "JointAcceleration",
    "JointGoalCost",
    "PoseGoal",
    "Collision",
    "CollisionTermRows",
    "UserTerm",
]
