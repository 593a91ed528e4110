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

quadratically convergent while the active set holds. The matrix costs (2b+1)·n Hessian-vector
products (`build_kkt`), the right-hand side one gradient: between two builds the steps reuse the
last matrix (chord steps, linear convergence at a rate of the order of the distance moved, about
1e-3 here) while each contracts the residual tenfold, and a fresh matrix is built otherwise
(measured from the default SCO's stopping point: 2 builds and 4 steps to 1e-15). Rows keep their identity (the same pairs,
`Term.row_values`), violated rows keep their fixed ℓ1 slope, weakly active and inactive rows stay
out. After the steps the classification is checked: an inactive or weakly active row that became
violated, or an active multiplier that became negative, means the active set changed within the
step (the solution map is not smooth there): `consistent` is False for that problem, and the next
round (of ``rounds``) steps from the round's start toward its Newton point only as far as the first
such change, changes the class of that row alone, and runs Newton again from there
(`_step_to_first_change`: a primal-dual active-set step cut at its first blocking row). A row that
an adjacent piece of its pair implies (`_shared_point_rows`) does not enter in that piece's place,
and a Newton round that diverges stops (`DIVERGED`).

Legend: P problems, T waypoints, F free waypoints, n joints, N = F·n, M active rows (padded).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from torchtraj._backward.active_set import RowClasses, active_bounds, classify_rows, lagrangian
from torchtraj._backward.system import build_kkt, solve_kkt

__all__ = ["PolishResult", "polish"]

# a Newton round whose KKT residual exceeds max(DIVERGED · its start's residual, 1) is diverging
# (measured on the goal-network scene: rounds on corrected active sets went to 1e3-1e7 in 2-4
# matrices): it stops there, and the problem's polish with it
DIVERGED = 1e4


@dataclass(frozen=True)
class PolishResult:
    """Outcome of `polish` for P problems.

    Attributes:
        traj: (P, T, n) polished trajectories (unchanged where not polished).
        multipliers: per term, (R,) multipliers with the active rows' Newton updates.
        residual: (P,) max |∇ₓLag| and |c_A| at the polished point.
        residual0: (P,) the same at the given point (before the Newton steps).
        rows: per term, the `Rows` with their values at the polished point (used problems).
        consistent: (P,) bool, the active set is the same at the polished point.
        polished: (P,) bool, the problems that were polished.
    """

    traj: Tensor
    multipliers: list
    residual: Tensor
    consistent: Tensor
    polished: Tensor
    residual0: Tensor | None = None
    rows: list | None = None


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


def _first_order(problem, terms, rows, classes: RowClasses, use: Tensor, x_star: Tensor):
    """∇ₓLag (P, F, n) and the active rows' values (R_A,) with their problem (R_A,), in the
    order `build_kkt` lays them out, from first derivatives only (no Hessian)."""
    with torch.enable_grad():
        x = problem.free_part(x_star).detach().requires_grad_(True)  # (P, F, n)
        L, cA, prob = lagrangian(problem.assemble(x), problem, terms, rows, classes, use)
        gL = torch.autograd.grad(L, x, allow_unused=True)[0] if L.requires_grad else None
    gL = torch.zeros_like(x) if gL is None else gL.detach()
    return gL, cA.detach(), prob


def _residual(gL: Tensor, cA: Tensor, prob: Tensor, free: Tensor, bounds: Tensor, target: Tensor) -> Tensor:
    """(P,) max of |∇ₓLag| off the held joint limits (along one, its multiplier absorbs ∇ₓLag),
    |c_A| and the held limits' distance to their bound."""
    P = gL.shape[0]
    res = torch.where(bounds, torch.zeros_like(gL), gL).abs().reshape(P, -1).amax(1)
    if cA.numel():
        res = torch.maximum(res, torch.zeros(P, dtype=res.dtype, device=res.device).scatter_reduce(
            0, prob.to(res.device), cA.abs().to(res), "amax"))
    gap = torch.where(bounds, (target - free).abs(), torch.zeros_like(gL)).reshape(P, -1).amax(1)
    return torch.maximum(res, gap)


def _newton(problem, terms, rows, classes: RowClasses, use: Tensor, x_star: Tensor, bounds: Tensor, target: Tensor,
            iterations: int, max_steps: int):
    """Newton / chord steps on the KKT conditions of the active set ``classes`` (module doc).

    A problem whose residual rises above ``max(DIVERGED * residual0, 1)`` stops there (Newton is
    diverging from its start: further matrices would be built for nothing).
    Returns (x (P, T, n), multipliers per term, residual before (P,), residual after (P,),
    diverged (P,) bool)."""
    P, T, n = x_star.shape
    F = len(problem.free_times)
    lam = [l.clone() for l in classes.lam]
    order = _active_order(terms, rows, classes, use)
    tol_stop = 1e-13  # round-off of |∇ₓLag| and |c_A| at these problems' scales (measured 1e-15 to 1e-14)
    residual = residual0 = prev = None
    diverged = torch.zeros(P, dtype=torch.bool, device=use.device)
    kkt, builds = None, 0
    for step in range(max_steps + 1):
        cls = RowClasses(lam, classes.active, classes.weak)
        gL, cA, _prob = _first_order(problem, terms, rows, cls, use, x_star)  # (P, F, n), (R_A,)
        free = problem.free_part(x_star)
        residual = _residual(gL, cA, _prob, free, bounds, target) * use
        if residual0 is None:
            residual0 = residual
        diverged |= use & (residual > torch.clamp(DIVERGED * residual0, min=1.0))
        left = use & (residual > tol_stop) & ~diverged
        if not bool(left.any()) or step == max_steps:
            break
        # chord steps (the KKT matrix of the last build) while they contract the residual by 10
        # or more; a fresh Newton matrix (the exact Hessian at the current point) otherwise
        slow = prev is not None and bool((left & (residual > 0.1 * prev)).any())
        if kkt is None or slow:
            if builds == iterations:
                break
            with torch.enable_grad():
                # H from colored Hessian-vector products where the rows are banded (2b+1 of them
                # per joint instead of F), assembled dense: the Newton system has r_y ≠ 0
                kkt = build_kkt(problem, terms, rows, cls, use, x_star, bounds, solver="auto", dense_max=1 << 62)
            builds += 1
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
        w, y, _deg = solve_kkt(kkt, -gL.reshape(P, -1), r_y)
        w = w * left[:, None, None]
        x_star = problem.assemble(free + w).detach()
        y = y * left[:, None]
        y_rows = y[kkt.prob, kkt.slot] if cA.numel() else cA
        offset = 0
        for ti, idx in enumerate(order):
            if idx.numel():
                lam[ti] = lam[ti].clone()
                lam[ti][idx] += y_rows[offset: offset + idx.numel()].to(lam[ti])
                offset += idx.numel()
        prev = residual
    return x_star, lam, residual0, residual, diverged


def _shared_point_rows(rows, v: Tensor) -> Tensor:
    """(R,) bool: continuous collision rows (`CollisionTermRows` pieces) implied by an adjacent
    piece of the same pair: the row's closest point (at the SCO's point) is the fine point its
    sub-segment shares with the pair's next (s = 1) or previous (s = 0) sub-segment, that piece is
    a row too, and its value ``v`` is at least the row's.

    The swept minimum over the adjacent piece is at most its value at the shared point, so while
    the closest point stays there the adjacent row bounds this one; when both become active they
    are the same constraint met twice (the same sphere at the same pose: a singular KKT matrix).
    Measured on the goal-network scene: such pairs (pieces 26 and 27 of the hand) made Newton on
    the corrected active sets stall at residual 5e-3 to 1e-2 and the active-set steps cycle."""
    cont = getattr(rows, "continuous", None)
    out = torch.zeros(len(rows), dtype=torch.bool, device=v.device)
    if cont is None or len(cont) == 0:
        return out
    Rd = 0 if rows.discrete is None else len(rows.discrete)
    is_c = rows.key >= Rd
    kk = (rows.key - Rd).clamp_min(0)
    piece, alpha = cont.time[kk], cont.alpha[kk]  # (R,) fine sub-segment, share of its start
    at_end, at_start = is_c & (alpha <= 0), is_c & (alpha >= 1)
    pair = ((rows.batch * 4096 + cont.link[kk]) * 8192 + cont.other[kk] + 4096) * 65536  # (R,)
    code = torch.where(is_c, pair + piece, torch.full_like(pair, -1))
    want = pair + torch.where(at_end, piece + 1, piece - 1)
    order = torch.argsort(code)
    pos = torch.searchsorted(code[order], want).clamp_max(len(rows) - 1)
    nb = order[pos]  # (R,) the adjacent piece's row where it exists
    found = (at_end | at_start) & (code[nb] == want)
    return found & (v[nb] >= v)


def _step_to_first_change(problem, terms, rows, classes: RowClasses, lam: list, use: Tensor, x_from: Tensor,
                          x_to: Tensor, add: list, drop: list, active_tol: float):
    """The primal-dual active-set step from ``x_from`` (multipliers ``classes.lam``) toward the Newton
    point ``x_to`` (multipliers ``lam``) of the set ``classes``, cut at the first change of that set.

    Along the segment ``x(α) = x_from + α (x_to - x_from)``, ``λ(α) = λ_from + α (λ_to - λ_from)``
    (α ∈ [0, 1] per problem), a row of ``add`` (inactive at ``x_from``, violated at ``x_to``) enters
    where its value crosses ``active_tol`` and a row of ``drop`` (active, with a negative multiplier
    at ``x_to``) leaves where its multiplier crosses 0 (both interpolated linearly between the two
    ends). The step stops at the first of them; only the rows at that α change class, the others
    keep theirs, and the next Newton round starts there (not from the SCO's point again: measured
    on the goal-network scene, Newton from the SCO's point on the set corrected by every change at
    once diverged to 1e3-1e7).

    Returns (x (P, T, n), the new `RowClasses`)."""
    P = x_from.shape[0]
    alpha = torch.ones(P, dtype=x_from.dtype, device=x_from.device)
    cross = []
    with torch.no_grad():
        for term, r, lm, lf, ad, dr in zip(terms, rows, lam, classes.lam, add, drop):
            if len(r) == 0 or term.kind != "ineq" or not bool((ad | dr).any()):
                cross.append(None)
                continue
            v0 = term.row_values(x_from, problem, r).detach().to(x_from)  # (R,)
            v1 = term.row_values(x_to, problem, r).detach().to(x_from)
            a_add = ((active_tol - v0) / (v1 - v0).clamp_min(1e-300)).clamp(0, 1)
            lf, lm = lf.to(x_from), lm.to(x_from)
            a_drop = (lf / (lf - lm).clamp_min(1e-300)).clamp(0, 1)
            a = torch.where(ad, a_add, torch.where(dr, a_drop, torch.ones_like(v0)))  # (R,)
            alpha = alpha.scatter_reduce(0, r.batch.to(alpha.device), a.to(alpha), "amin")
            cross.append((a, ad | dr))
    free0, free1 = problem.free_part(x_from), problem.free_part(x_to)
    x = problem.assemble(free0 + alpha[:, None, None] * (free1 - free0)).detach()
    new_lam, new_active, new_weak = [], [], []
    for term, r, lm, lf, act, weak, c in zip(terms, rows, lam, classes.lam, classes.active, classes.weak, cross):
        if c is None:
            new_lam.append(lm if term.kind != "cost" else lf), new_active.append(act), new_weak.append(weak)
            continue
        a, candidate = c
        at = alpha.to(a)[r.batch.to(a.device)]  # (R,)
        lf_ = lf.to(a)
        mid = lf_ + at * (lm.to(a) - lf_)
        first = use[r.batch] & candidate & (a <= at * (1 + 1e-12))  # the rows that change at the step's end
        enter, leave = first & ~act, first & act
        new_active.append((act | enter) & ~leave)
        new_lam.append(torch.where(enter | leave, torch.zeros_like(mid), mid).to(lf))
        new_weak.append(weak & ~enter)
    return x, RowClasses(new_lam, new_active, new_weak)


def polish(problem, terms, traj: Tensor, rows, multipliers, use: Tensor, active_tol: float = 1e-6,
           multiplier_tol: float = 1e-7, iterations: int = 4, lower: Tensor | None = None,
           upper: Tensor | None = None, max_steps: int = 12, rounds: int = 3) -> PolishResult:
    """Newton steps on the KKT conditions of each used problem's active set (see the module doc).

    Args:
        problem: the `Problem` of the P problems (its tensors: the solve's inputs).
        terms: the terms of the solve; rows, multipliers: `SCOResult.rows` / `.multipliers`.
        traj: (P, T, n) the SCO solutions.
        use: (P,) bool, the problems to polish (converged ones).
        active_tol, multiplier_tol: as `AdjointSettings`.
        iterations: most KKT matrices built (exact Hessian at the current point: Newton steps,
            quadratic convergence; 0: only the residual is measured).
        max_steps: most steps in all: between two builds the steps reuse the last matrix
            (chord steps, one first-order evaluation each) while each contracts the residual by 10.
        lower, upper: (n,) joint limits (default the problem's robot's).
        rounds: most active sets tried (each correction starts Newton at the first change of the
            set on the way to the last round's Newton point).
    """
    robot = problem.robot
    lower = robot.lower if lower is None else lower
    upper = robot.upper if upper is None else upper
    x_star = traj.detach().clone()
    P, T, n = x_star.shape
    times = problem.free_times
    F = len(times)
    classes = classify_rows(terms, rows, multipliers, active_tol, multiplier_tol)
    free0 = problem.free_part(x_star)
    lo, hi = lower.to(free0), upper.to(free0)
    bounds = active_bounds(free0, lo, hi, active_tol) & use[:, None, None]  # (P, F, n)
    target = torch.where((free0 - lo).abs() <= (hi - free0).abs(), lo.expand_as(free0), hi.expand_as(free0))
    x0, residual0, run = x_star, None, use
    residual = torch.zeros(P, dtype=x_star.dtype, device=x_star.device)
    diverged = torch.zeros_like(use)
    for _round in range(rounds):
        # a round runs the problems whose active set changed in the last one (`run`); the others
        # keep their Newton point, multipliers and residual
        x_star, lam, res0, res, div = _newton(problem, terms, rows, classes, run, x0, bounds, target, iterations,
                                              max_steps)
        residual = torch.where(run, res, residual)
        diverged |= div
        residual0 = res0 if residual0 is None else residual0
        # the active set at the Newton point: an inactive row that became violated joins it, an
        # active row whose multiplier became negative leaves it (a primal-dual active-set step,
        # taken below only as far as its first change)
        consistent = torch.ones(P, dtype=torch.bool)
        changed, adds, drops = False, [], []
        with torch.no_grad():
            for term, r, lm, act in zip(terms, rows, lam, classes.active):
                if len(r) == 0 or term.kind == "cost":
                    adds.append(torch.zeros_like(act)), drops.append(torch.zeros_like(act))
                    continue
                v = term.row_values(x_star, problem, r).detach()  # (R,)
                violated = r.value > active_tol
                add = ~act & ~violated & (v > active_tol) & use[r.batch]
                drop = act & (lm < 0) & use[r.batch] if term.kind == "ineq" else torch.zeros_like(act)
                if term.kind == "eq":
                    add = act & (v.abs() > active_tol)  # an equality that does not hold: no fix here
                bad = add | drop
                if bool(bad.any()):
                    consistent[r.batch[bad]] = False
                    changed |= term.kind == "ineq"
                # (a row implied by an adjacent piece that is violated as much does not enter: the
                # adjacent one does; the consistency above counts it all the same)
                ineq = term.kind == "ineq"
                adds.append(add & ineq & ~_shared_point_rows(r, v)), drops.append(drop & ineq)
            # a joint limit that was not held must still hold (Newton moves every free coordinate)
            free = problem.free_part(x_star)
            out = ((free < lo - active_tol) | (free > hi + active_tol)).reshape(P, -1).any(1)
            consistent &= ~out.cpu() & torch.isfinite(free).reshape(P, -1).all(1).cpu() & ~diverged.cpu()
        # the problems whose set changes go on; a diverged Newton round ends its problem's polish
        # (inconsistent: not kept)
        moved = torch.zeros_like(use)
        for r, a, d in zip(rows, adds, drops):
            if len(r) and bool((a | d).any()):
                moved[r.batch[a | d]] = True
        go = use & moved & ~consistent.to(use.device) & ~diverged
        if not bool(go.any()) or not changed or _round == rounds - 1:
            break
        # the next round starts at the first change of the active set on the way to this round's
        # Newton point (`_step_to_first_change`); the other problems stay where they are
        adds = [a & go[r.batch] if len(r) else a for a, r in zip(adds, rows)]
        drops = [d & go[r.batch] if len(r) else d for d, r in zip(drops, rows)]
        x_next, classes_next = _step_to_first_change(problem, terms, rows, classes, lam, go, x0, x_star, adds, drops,
                                                     active_tol)
        x0 = torch.where(go[:, None, None].to(x_star.device), x_next, x_star)
        # (the problems that do not go on keep their own set: the one their Newton point solves)
        pick = lambda new, old: [torch.where(go[r.batch], a, b) if len(r) else a  # noqa: E731
                                 for r, a, b in zip(rows, new, old)]
        classes = RowClasses(pick(classes_next.lam, lam), pick(classes_next.active, classes.active),
                             pick(classes_next.weak, classes.weak))
        run = go
    mult = [m.clone() for m in multipliers]
    for ti, (term, act) in enumerate(zip(terms, classes.active)):
        if term.kind != "cost":
            # the multipliers of the final active set; rows that left it (or never were in) 0
            touched = use[rows[ti].batch] if len(rows[ti]) else act
            mult[ti] = torch.where(act, lam[ti].to(mult[ti]), torch.where(touched & ~act & (rows[ti].value <= active_tol),
                                                                           torch.zeros_like(mult[ti]), mult[ti]))
    # the rows' values at the returned point, so that classifying them there (the backward does)
    # gives the active set the polish solved for
    with torch.no_grad():
        rows_out = [dataclasses.replace(r, value=torch.where(use[r.batch], term.row_values(x_star, problem, r).detach(),
                                                             r.value)) if len(r) else r
                    for term, r in zip(terms, rows)]
    return PolishResult(x_star, mult, residual, consistent & use, use.clone(), residual0, rows_out)
