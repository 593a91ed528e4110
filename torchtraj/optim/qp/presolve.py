"""Exact presolve of one `QPProblem`: rows that can never bind and ℓ1 slack columns eliminated.

The SCO's ℓ1 QPs (`torchtraj.optim.l1qp`) carry one slack column ``t_i`` per inequality row
``G_i dx - t_i <= -g_i`` (plus never-active padding rows). Inside the trust box most rows
cannot change sign (measured on the planner's MBM QPs at T = 12: of 51 rows per QP on
average, 24 can never be violated, 3 are violated everywhere in the box, 8 are undecided), and
every one of them costs proxsuite active-set changes and refactorizations. Two classic
presolve rules (Gould & Toint 2004, "Preprocessing for quadratic programming"; Andersen &
Andersen 1995) remove them without changing the minimizer or the multipliers:

1. Redundant row. With the box ``lbox <= x <= ubox``, row i's activity ``C_i x`` lies in
   ``[amin_i, amax_i]``, ``amin_i = Σ_j min(C_ij lbox_j, C_ij ubox_j)`` (``amax`` with max).
   If ``l_i <= amin_i`` and ``amax_i <= u_i`` the row holds at every box point: it is dropped
   and its multiplier is ``z_i = 0`` (complementarity; it never binds).
2. Empty column. A column with no quadratic term and no nonzero left in any row (e.g. the slack
   of a dropped row) is a 1-D linear program ``min g_j x_j`` over its box: ``x_j = lbox_j``
   when ``g_j > 0`` (``ubox_j`` when ``g_j < 0``), and stationarity
   ``g_j + z_box_j = 0`` gives ``z_box_j = -g_j``.
3. Implied-free column singleton. Column j (no quadratic term, no equality entry) appears only
   in row i, one-sided ``a_i(x) + c x_j <= u_i`` with ``c < 0``, and costs ``g_j > 0``. The
   row forces ``x_j >= (a_i(x) - u_i) / |c|``; if that bound, over the box, never falls below
   ``lbox_j`` nor rises above ``ubox_j`` (activity bounds of ``a_i`` without column j), the box
   of x_j never binds, so at the optimum the cost pushes x_j down onto the row:
   ``x_j = (a_i(x) - u_i) / |c|`` (the ℓ1 slack of a row violated everywhere in the box).
   Substituting adds ``g_j / |c| · C_i`` to the other columns' linear cost (constant dropped);
   the row and column leave the problem; stationarity in x_j (box inactive,
   ``z_box_j = 0``) gives ``g_j + c z_i = 0``, i.e. ``z_i = g_j / |c|``.

The reduced problem's solution, expanded by `Reduction.expand`, satisfies the full problem's
KKT conditions with the same accuracy: for kept columns the reduced stationarity is the full
one (the substituted rows' ``z_i C_i`` is exactly the added cost), the eliminated entries are
exact (the activity bounds are rounded floating-point sums: a row whose bound is reached only at
a corner of the box, to rounding, may be taken as never binding). One pass of 1 -> 2 -> 3 is done
(it is all the ℓ1 QP structure needs); equality rows, and the slacks of two-sided rows, are left
to the solver.
"""
from __future__ import annotations

from dataclasses import dataclass
import numpy as np

from torchtraj.optim.qp.problem import QPProblem, QPResult


def _bounded_product(M: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row activity bounds of ``M x`` over ``lo <= x <= hi`` (``0 · inf = 0``): (min (m,), max (m,))."""
    if np.isfinite(lo).all() and np.isfinite(hi).all():
        # centre and radius of the box: M x in [M c - |M| r, M c + |M| r], two matrix-vector products
        c, r = M @ (0.5 * (lo + hi)), np.abs(M) @ (0.5 * (hi - lo))
        return c - r, c + r
    nz = M != 0
    a, b = np.where(nz, M * np.where(nz, lo, 0.0), 0.0), np.where(nz, M * np.where(nz, hi, 0.0), 0.0)
    return np.minimum(a, b).sum(1), np.maximum(a, b).sum(1)


@dataclass
class Reduction:
    """The reduced problem and what is needed to map its solution back (see the module docstring).

    Attributes:
        reduced: the reduced `QPProblem` (columns ``keep_col``, inequality rows ``keep_row``).
        keep_col (n,), keep_row (mi,): bool masks of the full problem's columns and rows kept.
        fixed (n,): bool, empty columns fixed at ``fixed_x``; fixed_x (n,): their values.
        sub_row, sub_col: (s,) int, substituted rows and their singleton columns (paired).
        sub_coef: (s,) the (negative) coefficients ``C[sub_row, sub_col]``.
    """

    problem: QPProblem
    reduced: QPProblem
    keep_col: np.ndarray
    keep_row: np.ndarray
    fixed: np.ndarray
    fixed_x: np.ndarray
    sub_row: np.ndarray
    sub_col: np.ndarray
    sub_coef: np.ndarray

    @property
    def trivial(self) -> bool:
        """True when nothing was removed (the reduced problem is the problem)."""
        return self.reduced is self.problem

    def restrict(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, z_box: np.ndarray) -> tuple:
        """A full-space point (x (n,), y (me,), z (mi,), z_box (n,)) restricted to the reduced space,
        x projected onto the reduced box (a warm start from the previous trust box: 1 iteration
        fewer at the median on the planner's QPs, measured)."""
        xr = np.minimum(np.maximum(x[self.keep_col], self.reduced.lbox), self.reduced.ubox)
        return xr, y, z[self.keep_row], z_box[self.keep_col]

    def expand(self, r: QPResult) -> QPResult:
        """The full problem's `QPResult` from the reduced problem's (same status, counts, times)."""
        if self.trivial:
            return r
        p = self.problem
        n, _, mi = p.dims
        x = np.zeros(n)
        x[self.keep_col] = r.x
        x[self.fixed] = self.fixed_x[self.fixed]
        z = np.zeros(mi)
        z[self.keep_row] = r.z
        z_box = np.zeros(n)
        z_box[self.keep_col] = r.z_box
        z_box[self.fixed] = -p.g[self.fixed]
        if self.sub_row.size:
            # x_j = (a_i(x) - u_i) / |c|; a_i(x) = C_i x with x_j still 0 (j is in no other row)
            act = p.C[self.sub_row] @ x  # (s,)
            x[self.sub_col] = (act - p.u[self.sub_row]) / -self.sub_coef
            z[self.sub_row] = p.g[self.sub_col] / -self.sub_coef
        return QPResult(x, r.y, z, z_box, r.status, r.iterations, r.solve_time, r.setup_time, r.start, r.backend)


def presolve(p: QPProblem) -> Reduction:
    """Apply the three rules of the module docstring once; exact (minimizer and multipliers kept)."""
    n, me, mi = p.dims
    C, lb, ub = p.C, p.lbox, p.ubox
    amin, amax = _bounded_product(C, lb, ub)
    # rule 1: rows that hold on the whole box
    keep_row = ~((amin >= p.l) & (amax <= p.u))  # (mi,)
    no_h = ~(p.H != 0).any(0)  # (n,) no quadratic term
    no_eq = ~(p.A != 0).any(0) if me else np.ones(n, dtype=bool)
    Ck = C[keep_row] != 0  # (mk, n)
    nnz = Ck.sum(0)  # (n,) entries left in kept rows
    linear = no_h & no_eq
    # rule 2: empty columns (a 1-D LP over the box; left to the solver when unbounded)
    empty = linear & (nnz == 0) & (((p.g > 0) & np.isfinite(lb)) | ((p.g < 0) & np.isfinite(ub)) | (p.g == 0))
    fixed_x = np.where(p.g > 0, lb, np.where(p.g < 0, ub, np.where(np.isfinite(lb), lb, np.where(np.isfinite(ub), ub, 0.0))))
    # rule 3: implied-free column singletons with a positive cost in a one-sided (<= u) row
    rows_k = np.flatnonzero(keep_row)
    cand = np.flatnonzero(linear & (nnz == 1) & (p.g > 0))
    sub_row = sub_col = np.zeros(0, dtype=np.int64)
    sub_coef = np.zeros(0)
    if cand.size:
        i = rows_k[Ck[:, cand].argmax(0)]  # (k,) the column's one kept row
        c = C[i, cand]
        ok = (c < 0) & np.isneginf(p.l[i]) & np.isfinite(p.u[i])
        i, j, c = i[ok], cand[ok], c[ok]
        i, first = np.unique(i, return_index=True)  # one substituted column per row
        j, c = j[first], c[first]
        if i.size:
            Ci = C[i].copy()
            Ci[np.arange(i.size), j] = 0.0
            amin_o, amax_o = _bounded_product(Ci, lb, ub)  # a_i(x) without column j
            with np.errstate(invalid="ignore"):
                t_lo, t_hi = (amin_o - p.u[i]) / -c, (amax_o - p.u[i]) / -c
            ok = (t_lo >= lb[j]) & (t_hi <= ub[j])
            sub_row, sub_col, sub_coef = i[ok], j[ok], c[ok]
    fixed = empty
    keep_col = ~fixed
    keep_col[sub_col] = False
    keep_row[sub_row] = False
    if keep_col.all() and keep_row.all():
        return Reduction(p, p, keep_col, keep_row, fixed, fixed_x, sub_row, sub_col, sub_coef)
    g = p.g.copy()
    if sub_row.size:
        g += C[sub_row].T @ (p.g[sub_col] / -sub_coef)  # (n,) the substituted slacks' cost
    kc, kr = np.flatnonzero(keep_col), np.flatnonzero(keep_row)  # integer takes: 2-4x faster than np.ix_ masks
    reduced = QPProblem.trusted(
        H=p.H.take(kc, 0).take(kc, 1), g=g[kc], lbox=lb[kc], ubox=ub[kc],
        A=p.A.take(kc, 1), b=p.b, C=C.take(kr, 0).take(kc, 1), l=p.l[kr], u=p.u[kr],
        x0=None if p.x0 is None else p.x0[kc], feasible=p.feasible)
    return Reduction(p, reduced, keep_col, keep_row, fixed, fixed_x, sub_row, sub_col, sub_coef)

