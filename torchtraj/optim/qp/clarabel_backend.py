"""Clarabel (interior point, sparse) called directly: the fastest solver measured on the
trajectory QPs of benchmarks/qp.py, with per-problem statuses and iteration counts.

Problem given to Clarabel: ``min 1/2 x^T H x + g^T x`` s.t. ``A x + s = b, s in {0}`` and
``G x + s = h, s >= 0`` (`one_sided_rows`). Its duals satisfy ``H x + g + A^T y + G^T w = 0``
with ``w >= 0``, which maps onto this package's convention unchanged for ``y`` and through
`rows_dual` for ``z, z_box``. An interior-point method gives no warm start and multipliers of
weakly active rows that are small but not exactly zero.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from torchtraj.optim.qp.problem import QPProblem, QPResult, QPStatus, unsolved
from torchtraj.optim.qp.qpsolvers_backend import one_sided_rows, rows_dual

_STATUS_BY_NAME = {
    "Solved": QPStatus.SOLVED,
    "PrimalInfeasible": QPStatus.PRIMAL_INFEASIBLE,
    "AlmostPrimalInfeasible": QPStatus.PRIMAL_INFEASIBLE,
    "DualInfeasible": QPStatus.DUAL_INFEASIBLE,
    "AlmostDualInfeasible": QPStatus.DUAL_INFEASIBLE,
    "MaxIterations": QPStatus.MAX_ITER,
    "MaxTime": QPStatus.MAX_ITER,
    "AlmostSolved": QPStatus.MAX_ITER,  # reduced accuracy: not reported as solved
}


def solve_clarabel(problem: QPProblem, eps_abs: float, eps_rel: float, max_iter: int) -> QPResult:
    """Solve one QP with Clarabel; never raises for a solver failure.

    Args:
        problem: the `QPProblem`.
        eps_abs: feasibility and absolute gap tolerance; eps_rel: relative gap tolerance
            (at least eps_abs is used).
        max_iter: iteration limit.

    Returns:
        `QPResult` (start "cold", backend "clarabel").
    """
    import clarabel

    if not problem.bounds_consistent():
        return unsolved(problem, QPStatus.PRIMAL_INFEASIBLE, "clarabel")
    n, me, mi = problem.dims
    G, h, up, dn = one_sided_rows(problem, sparse=True)
    M = sp.vstack([sp.csc_matrix(problem.A), G], format="csc")   # (me + len(h), n)
    cones = ([clarabel.ZeroConeT(me)] if me else []) + ([clarabel.NonnegativeConeT(len(h))] if len(h) else [])
    st = clarabel.DefaultSettings()
    st.verbose, st.max_iter = False, max_iter
    st.tol_feas, st.tol_gap_abs, st.tol_gap_rel = eps_abs, eps_abs, max(eps_rel, eps_abs)
    t0 = time.perf_counter()
    try:
        solver = clarabel.DefaultSolver(sp.csc_matrix(np.triu(problem.H)), problem.g, M,
                                        np.concatenate([problem.b, h]), cones, st)
        sol = solver.solve()
    except Exception:  # noqa: BLE001 - any solver error becomes a status, by contract
        return unsolved(problem, QPStatus.FAILED, "clarabel")
    wall = time.perf_counter() - t0
    status = _STATUS_BY_NAME.get(str(sol.status).split(".")[-1], QPStatus.FAILED)
    x, w = np.asarray(sol.x, dtype=np.float64), np.asarray(sol.z, dtype=np.float64)
    if not (np.isfinite(x).all() and np.isfinite(w).all()):
        status = QPStatus.FAILED
    zrows = rows_dual(w[me:], up, dn, mi + n)
    return QPResult(x, w[:me].copy(), zrows[:mi], zrows[mi:], status, int(sol.iterations),
                    float(sol.solve_time), wall - float(sol.solve_time), "cold", "clarabel")
