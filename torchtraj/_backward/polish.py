"""Newton polish of an SCO solution on its active set (a tight reference for finite differences).

Why: TrajOpt's QP holds the constraints linearized and the costs' Gauss-Newton Hessian only. At a
solution with curved active constraints (collision rows, a pose goal) the step the QP proposes
slides along the linearized constraint, which the true constraint penalizes to second order; the
ℓ1 merit then rejects steps until the trust box is tiny, and the loop ends on
``min_trust_box_size`` with the point stationary to only about 1e-7 (measured on the bundled
MotionBenchMaker problems: a re-solve warm-started at the solution, with the same inputs, moves
it by 2.5e-7; differences at eps 1e-5 are then wrong by 1e-2 relative).

The fix used here is Newton's method on the KKT conditions of the same active set, with the exact
Hessian of the Lagrangian (the one the adjoint builds, `torchtraj._backward.system`):

    [H  J_Aᵀ] [dx]   [-∇ₓLag(x, λ)]        x ← x + dx,   λ_A ← λ_A + dλ
    [J_A  0 ] [dλ] = [-c_A(x)     ]

quadratically convergent while the active set holds. Rows keep their identity (the same pairs,
`Term.row_values`), violated rows keep their fixed ℓ1 slope, weakly active and inactive rows stay
out. After the steps the classification is checked: an inactive or weakly active row that became
violated, or an active multiplier that became negative, means the active set changed within the
step (the solution map is not smooth there): `consistent` is False for that problem.

Legend: P problems, T waypoints, F free waypoints, n joints, N = F·n, M active rows (padded).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchtraj._backward.active_set import RowClasses, active_bounds, classify_rows
from torchtraj._backward.system import build_kkt, solve_kkt

__all__ = ["PolishResult", "polish"]


@dataclass(frozen=True)
class PolishResult:
    """Outcome of `polish` for P problems.

    Attributes:
        traj: (P, T, n) polished trajectories (unchanged where not polished).
        multipliers: per term, (R,) multipliers with the active rows' Newton updates.
        residual: (P,) max |∇ₓLag| and |c_A| at the polished point.
        consistent: (P,) bool, the active set is the same at the polished point.
        polished: (P,) bool, the problems that were polished.
    """

    traj: Tensor
    multipliers: list
    residual: Tensor
    consistent: Tensor
    polished: Tensor


def _active_order(terms, rows, classes: RowClasses, use: Tensor) -> list:
    """Per term, the row indices of its active rows in the order `lagrangian` returns them."""
    out = []
    for term, r, lam, act in zip(terms, rows, classes.lam, classes.active):
        if len(r) == 0 or term.kind == "cost":
            out.append(torch.zeros(0, dtype=torch.long))
            continue
        sel = use[r.batch] & ((lam != 0) | act)
        idx = torch.nonzero(sel).flatten()
        out.append(idx[act[idx]])
    return out


def polish(problem, terms, traj: Tensor, rows, multipliers, use: Tensor, active_tol: float = 1e-6,
           multiplier_tol: float = 1e-7, iterations: int = 4, lower: Tensor | None = None,
           upper: Tensor | None = None) -> PolishResult:
    """Newton steps on the KKT conditions of each used problem's active set (see the module doc).

    Args:
        problem: the `Problem` of the P problems (its tensors: the solve's inputs).
        terms: the terms of the solve; rows, multipliers: `SCOResult.rows` / `.multipliers`.
        traj: (P, T, n) the SCO solutions.
        use: (P,) bool, the problems to polish (converged ones).
        active_tol, multiplier_tol: as `AdjointSettings`.
        iterations: Newton steps (quadratic convergence: 3-4 reach round-off from 1e-7).
        lower, upper: (n,) joint limits (default the problem's robot's).
    """
    robot = problem.robot
    lower = robot.lower if lower is None else lower
    upper = robot.upper if upper is None else upper
    x_star = traj.detach().clone()
    P, T, n = x_star.shape
    times = problem.free_times
    F = len(times)
    classes = classify_rows(terms, rows, multipliers, active_tol, multiplier_tol)
    lam = [l.clone() for l in classes.lam]
    free0 = problem.free_part(x_star)
    lo, hi = lower.to(free0), upper.to(free0)
    bounds = active_bounds(free0, lo, hi, active_tol) & use[:, None, None]  # (P, F, n)
    target = torch.where((free0 - lo).abs() <= (hi - free0).abs(), lo.expand_as(free0), hi.expand_as(free0))
    order = _active_order(terms, rows, classes, use)
    residual = torch.zeros(P, dtype=x_star.dtype)
    for _ in range(iterations + 1):
        cls = RowClasses(lam, classes.active, classes.weak)
        with torch.enable_grad():
            kkt = build_kkt(problem, terms, rows, cls, use, x_star, bounds, solver="dense")
        gL = kkt.grad_lag.detach()  # (P, F, n)
        cA = kkt.c_active.detach()  # (R_A,)
        free = problem.free_part(x_star)
        M = kkt.J.shape[1]
        r_y = free.new_zeros(P, M)
        if cA.numel():
            r_y[kkt.prob, kkt.slot] = -cA
        # held joint limits: rows after the active ones, in `with_bounds` order
        M_c = M - int(bounds.reshape(P, -1).sum(1).max()) if bool(bounds.any()) else M
        if bool(bounds.any()):
            pb, tb, jb = torch.nonzero(bounds, as_tuple=True)
            k = torch.cumsum(bounds.reshape(P, -1).long(), 1).reshape(P, F, n)[pb, tb, jb] - 1
            r_y[pb, M_c + k] = (target - free)[pb, tb, jb]
        res_c = torch.zeros(P, dtype=x_star.dtype)
        if cA.numel():
            res_c = res_c.scatter_reduce(0, kkt.prob, cA.abs(), "amax")
        residual = torch.maximum(gL.abs().reshape(P, -1).amax(1), res_c) * use
        if _ == iterations:
            break
        w, y, _deg = solve_kkt(kkt, -gL.reshape(P, -1), r_y)
        w = w * use[:, None, None]
        x_star = problem.assemble(free + w).detach()
        y_rows = y[kkt.prob, kkt.slot] if cA.numel() else cA
        offset = 0
        for ti, idx in enumerate(order):
            if idx.numel():
                lam[ti] = lam[ti].clone()
                lam[ti][idx] += y_rows[offset: offset + idx.numel()].to(lam[ti])
                offset += idx.numel()
    # consistency of the active set at the polished point
    consistent = torch.ones(P, dtype=torch.bool)
    with torch.no_grad():
        for term, r, lm, act, weak in zip(terms, rows, lam, classes.active, classes.weak):
            if len(r) == 0 or term.kind == "cost":
                continue
            v = term.row_values(x_star, problem, r).detach()  # (R,)
            violated = r.value > active_tol
            bad = (~act & ~violated & (v > active_tol)) | (act & (lm < 0))
            if term.kind == "eq":
                bad = act & (v.abs() > active_tol)
            if bool(bad.any()):
                consistent[r.batch[bad]] = False
    mult = [m.clone() for m in multipliers]
    for ti, (term, act) in enumerate(zip(terms, classes.active)):
        if term.kind != "cost" and bool(act.any()):
            mult[ti] = torch.where(act, lam[ti].to(mult[ti]), mult[ti])
    return PolishResult(x_star, mult, residual, consistent & use, use.clone())
