"""The active set at an SCO solution and the Lagrangian the backward pass differentiates.

At a converged solution of TrajOpt's ℓ1-penalty problem every eq/ineq row of every term
(constraints and exact-penalty costs alike) falls in one of four classes, decided from its value
``v`` at x* and its multiplier ``λ`` from the final QP (sign convention ``f + λᵀc``):

==============  ==========================================  ====================================
class           rule (tol = `AdjointSettings.active_tol`)   role in the backward pass
==============  ==========================================  ====================================
active          eq: ``|v| <= tol``;                          a constraint ``c_A(x; θ) = 0`` of the
                ineq: ``λ > λ_tol`` and ``v <= tol``         KKT system, its λ in the Hessian
weakly active   ineq: ``λ <= λ_tol`` and ``|v| <= tol``      dropped (the one-sided derivative of
                                                            the branch where the row leaves the
                                                            boundary); flagged WEAKLY_ACTIVE
violated        eq: ``|v| > tol``; ineq: ``v > tol``         a smooth cost ``λ·c`` with λ fixed
                                                            (λ = ±coeff·mu, the hinge's slope)
inactive        ineq: the rest (``v < -tol``, ``λ ≈ 0``)     dropped (λ set to 0)
==============  ==========================================  ====================================

An inequality's activity is decided by its multiplier (the final QP is solved at x*: a positive
multiplier means the row binds there, even when a loosely converged x* left it a little inside);
the value tolerance only separates weakly active rows from inactive and violated ones. At a
point the SCO left to TrajOpt's tolerances that is its cnt_tolerance (1e-4); at a Newton-polished
KKT point (`torchtraj._backward.polish`, residual <= 1e-9) the planner passes a tight one per
problem (`torchtraj._backward.adjoint.KKT_POINT_TOL`): a row 60 µm inside its boundary is inactive
there, not weakly active.

Joint limits are the QP's box: a free coordinate within tol of a finite limit is held there
(a constant row of the KKT system; its multiplier does not enter the θ-derivative).

Also here: the pieces of the KKT system built by autograd from the terms' own code
(`lagrangian`, `vjp`, `active_jacobian`, `with_bounds`) and the coupling bandwidth of the rows
(`row_supports`, `rows_within`) that lets the costate sweep of `torchtraj._backward.kkt` apply.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["RowClasses", "classify_rows", "active_bounds", "lagrangian", "row_supports", "row_slots", "active_jacobian",
           "with_bounds", "rows_within", "vjp"]


@dataclass
class RowClasses:
    """Per term, `(R,)` tensors over that term's final rows.

    Attributes:
        lam: multipliers used in the Lagrangian (0 for inactive, weakly active, cost rows).
        active: bool, rows of the KKT constraint block.
        weak: bool, weakly active rows (dropped).
    """

    lam: list
    active: list
    weak: list


def classify_rows(terms, rows, multipliers, active_tol, multiplier_tol: float) -> RowClasses:
    """Classify every eq/ineq row (see the module doc); cost rows get ``lam = 0``, inactive.

    ``active_tol``: a float, or a ``(P,)`` tensor of per-problem tolerances (indexed by each
    row's problem: the planner classifies Newton-polished points, KKT points to round-off, with a
    tight one)."""
    lam_out, act_out, weak_out = [], [], []
    for term, r, lam in zip(terms, rows, multipliers):
        v = r.value.detach()  # (R,)
        lam = lam.detach().to(v)  # (R,)
        no = torch.zeros_like(v, dtype=torch.bool)
        if term.kind == "cost" or len(r) == 0:
            lam_out.append(torch.zeros_like(v))
            act_out.append(no)
            weak_out.append(no)
            continue
        if isinstance(active_tol, Tensor):
            active_tol_r = active_tol.to(v)[r.batch.to(v.device)]  # (R,)
        else:
            active_tol_r = active_tol
        near = v.abs() <= active_tol_r
        if term.kind == "eq":
            active, weak = near, no
            keep = torch.ones_like(near)  # violated eq rows keep their (fixed) multiplier
        else:
            active = (lam > multiplier_tol) & (v <= active_tol_r)
            weak = near & ~active
            keep = active | (v > active_tol_r)
        lam_out.append(torch.where(keep, lam, torch.zeros_like(lam)))
        act_out.append(active)
        weak_out.append(weak)
    return RowClasses(lam_out, act_out, weak_out)


def active_bounds(free: Tensor, lower: Tensor, upper: Tensor, tol) -> Tensor:
    """``(P, F, n)`` bool: free coordinates within ``tol`` (a float or ``(P,)`` per problem) of a
    finite joint limit."""
    if isinstance(tol, Tensor):
        tol = tol.to(free)[:, None, None]  # (P, 1, 1)
    lo = torch.isfinite(lower) & (free - lower <= tol)
    hi = torch.isfinite(upper) & (upper - free <= tol)
    return lo | hi


def _values(term, traj: Tensor, problem, rows, sel: Tensor) -> Tensor:
    """``(R',)`` values of the rows ``sel``: only those are evaluated (`Rows.select`)."""
    if bool(sel.all()):
        return term.row_values(traj, problem, rows)
    return term.row_values(traj, problem, rows.select(sel))


def lagrangian(traj: Tensor, problem, terms, rows, classes: RowClasses, use: Tensor):
    """The Lagrangian and the active-row values at ``traj``, differentiable in everything.

    Args:
        traj: (P, T, n) trajectories (its free part is the variable of the KKT system).
        problem: the `Problem` (built from the tensors gradients are wanted for).
        terms, rows: the terms and their final `Rows`.
        classes: `classify_rows` output.
        use: (P,) bool, the problems whose gradient is computed (others' rows left out).

    Returns:
        L (scalar) ``= Σ_cost Σ r² + Σ λ·c`` over the used problems,
        cA (R_A,) values of the active rows, prob (R_A,) their problem index.
    """
    L = traj.new_zeros(())
    cA, prob = [], []
    for term, r, lam, act in zip(terms, rows, classes.lam, classes.active):
        if len(r) == 0:
            continue
        keep = use[r.batch]  # (R,)
        if term.kind == "cost":
            if not keep.any():
                continue
            v = _values(term, traj, problem, r, keep)  # (R',) the used problems' rows only
            L = L + (v ** 2).sum()
            continue
        sel = keep & ((lam != 0) | act)
        if not sel.any():
            continue
        v = _values(term, traj, problem, r, sel)  # (R',) rows with a multiplier or active
        L = L + (lam[sel].to(v) * v).sum()
        a = act[sel]
        cA.append(v[a])
        prob.append(r.batch[sel][a])
    if cA:
        return L, torch.cat(cA), torch.cat(prob)
    return L, traj.new_zeros(0), torch.zeros(0, dtype=torch.long, device=traj.device)


def row_supports(terms, rows, classes: RowClasses, use: Tensor, free_times: list) -> int:
    """The coupling bandwidth in free waypoints: the largest span of the waypoints any used row
    depends on (first derivatives; the Hessian of a row is assumed supported on the same window)."""
    if not free_times:
        return 0
    first = free_times[0]
    last = free_times[-1]
    span = 0
    for term, r, lam, act in zip(terms, rows, classes.lam, classes.active):
        if len(r) == 0:
            continue
        sel = use[r.batch]
        if term.kind != "cost":
            sel = sel & ((lam != 0) | act)
        if not sel.any():
            continue
        t = r.time[sel]  # (R', k)
        nz = (r.jac[sel].abs().sum(-1) > 0) & (t >= first) & (t <= last)  # (R', k)
        if not nz.any():
            continue
        big = torch.iinfo(torch.long).max
        tmax = torch.where(nz, t, torch.full_like(t, -1)).amax(-1)
        tmin = torch.where(nz, t, torch.full_like(t, big)).amin(-1)
        ok = tmax >= 0
        if ok.any():
            span = max(span, int((tmax[ok] - tmin[ok]).max()))
    return span


def vjp(out: Tensor, x: Tensor, seeds: Tensor) -> Tensor:
    """``(S, *x.shape)``: vector-Jacobian products of ``out`` with each of ``seeds (S, *out.shape)``.

    One reverse pass per seed on the retained graph (measured faster than
    ``is_grads_batched=True``, which vmaps the double-backward graph: 0.29 s against 0.52 s for
    22 Hessian-vector products at B = 4, 1.5 s against 4.5 s at B = 16).
    """
    if seeds.shape[0] == 0 or not out.requires_grad:
        return x.new_zeros((seeds.shape[0],) + x.shape)
    g = [torch.autograd.grad(out, x, s, retain_graph=True, allow_unused=True)[0] for s in seeds]
    return x.new_zeros((seeds.shape[0],) + x.shape) if g[0] is None else torch.stack(g)


def row_slots(prob: Tensor, P: int) -> tuple[Tensor, int]:
    """Slot of each active row inside its problem ``(R_A,)`` and the largest count M_c."""
    if prob.numel() == 0:
        return prob.clone(), 0
    counts = torch.bincount(prob, minlength=P)  # (P,)
    order = torch.argsort(prob, stable=True)
    offset = torch.cumsum(counts, 0) - counts  # (P,)
    slot = torch.empty_like(prob)
    slot[order] = torch.arange(prob.numel(), device=prob.device) - offset[prob[order]]
    return slot, int(counts.max())


def active_jacobian(cA: Tensor, prob: Tensor, slot: Tensor, M_c: int, x: Tensor) -> Tensor:
    """``(P, M_c, F, n)``: rows of ∂c_A/∂x, one reverse pass per slot, batched over problems."""
    P, F, n = x.shape
    if M_c == 0:
        return x.new_zeros(P, 0, F, n)
    seeds = (slot[None, :] == torch.arange(M_c, device=x.device)[:, None]).to(x.dtype)  # (M_c, R_A)
    return vjp(cA, x, seeds).transpose(0, 1)  # (P, M_c, F, n) (problems are independent)


def with_bounds(J: Tensor, prob: Tensor, slot: Tensor, M_c: int, bounds: Tensor, P: int):
    """Append the held joint limits as unit rows; returns J (P, M, F, n), row_mask (P, M), row_time (P, M)."""
    _, _, F, n = J.shape
    mask = torch.zeros(P, M_c, dtype=torch.bool, device=J.device)
    if prob.numel():
        mask[prob, slot] = True
    nb = bounds.reshape(P, -1).sum(1)  # (P,)
    Mb = int(nb.max()) if P else 0
    if Mb:
        pb, tb, jb = torch.nonzero(bounds, as_tuple=True)
        k = torch.cumsum(bounds.reshape(P, -1).long(), 1).reshape(P, F, n)[pb, tb, jb] - 1  # (nbounds,)
        Jb = J.new_zeros(P, Mb, F, n)
        Jb[pb, k, tb, jb] = 1.0
        J = torch.cat([J, Jb], 1)
        mb = torch.arange(Mb, device=J.device)[None, :] < nb[:, None]  # (P, Mb)
        mask = torch.cat([mask, mb], 1)
    support = J.abs().sum(-1) > 0  # (P, M, F)
    idx = torch.arange(F, device=J.device)
    row_time = torch.where(support, idx, torch.full_like(idx, -1)).amax(-1) if F else torch.zeros_like(mask, dtype=torch.long)
    row_time = torch.where(mask & (row_time < 0), torch.zeros_like(row_time), row_time)  # a zero row: any block
    return J, mask, row_time


def rows_within(J: Tensor, row_mask: Tensor, row_time: Tensor, b: int) -> bool:
    """True when every real row depends only on waypoints ``row_time - b .. row_time``."""
    F = J.shape[2]
    support = J.abs().sum(-1) > 0  # (P, M, F)
    idx = torch.arange(F, device=J.device)
    first = torch.where(support, idx, torch.full_like(idx, F)).amin(-1)  # (P, M)
    return bool(((row_time - first <= b) | ~row_mask | (first == F)).all())
