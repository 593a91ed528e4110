"""Other QP solvers on the same subproblems, through qpsolvers' one interface.

`solve_qpsolvers` turns a `QPProblem` into ``qpsolvers.Problem`` (two-sided rows and the
box as one-sided rows ``G x <= h``, infinite sides dropped, so every solver sees the same
finite data), calls ``qpsolvers.solve_problem`` and maps the duals back to this package's
sign convention (``H x + g + A^T y + C^T z + z_box = 0``). Only installed solvers are
available (``qpsolvers.available_solvers``); OSQP and Clarabel install from PyPI as
``osqp`` and ``clarabel``.
"""
from __future__ import annotations

import time
import warnings

import numpy as np
import scipy.sparse as sp

from torchtraj.optim.qp.problem import QPProblem, QPResult, QPStatus, unsolved


def one_sided_rows(problem: QPProblem, sparse: bool):
    """Inequality rows and box as ``G x <= h`` with infinite sides dropped.

    Returns:
        (G, h, up, dn): G is ``[R[up]; -R[dn]]`` for ``R = [C; I]`` (CSC if `sparse`),
        ``up``/``dn`` index the rows of R with a finite upper/lower side. A dual ``w >= 0`` of
        ``G x <= h`` maps back to ``z_R = scatter(up, w[:len(up)]) - scatter(dn, w[len(up):])``.
    """
    n = problem.dims[0]
    lo = np.concatenate([problem.l, problem.lbox])                # (mi + n,)
    hi = np.concatenate([problem.u, problem.ubox])                # (mi + n,)
    up, dn = np.flatnonzero(np.isfinite(hi)), np.flatnonzero(np.isfinite(lo))
    if sparse:
        rows = sp.vstack([sp.csr_matrix(problem.C), sp.identity(n, format="csr")], format="csr")
        G = sp.vstack([rows[up], -rows[dn]], format="csc")
    else:
        rows = np.vstack([problem.C, np.eye(n)])                   # (mi + n, n)
        G = np.vstack([rows[up], -rows[dn]])
    return G, np.concatenate([hi[up], -lo[dn]]), up, dn


def rows_dual(w: np.ndarray, up: np.ndarray, dn: np.ndarray, size: int) -> np.ndarray:
    """Multipliers of ``G x <= h`` (w >= 0) back to signed multipliers of ``[C; I]``."""
    z = np.zeros(size)
    np.add.at(z, up, w[:len(up)])
    np.add.at(z, dn, -w[len(up):])
    return z


def available_solvers() -> list:
    """Names accepted by `solve_qpsolvers` (the installed qpsolvers backends)."""
    import qpsolvers

    return sorted(qpsolvers.available_solvers)


def settings_options(solver: str, eps_abs: float, eps_rel: float, max_iter: int) -> dict:
    """qpsolvers keyword options giving `solver` the tolerances of a `QPSettings`."""
    if solver == "clarabel":
        return {"tol_feas": eps_abs, "tol_gap_abs": eps_abs, "tol_gap_rel": max(eps_rel, eps_abs),
                "max_iter": max_iter}
    if solver == "osqp":
        return {"eps_abs": eps_abs, "eps_rel": eps_rel, "max_iter": 50 * max_iter, "polishing": True}
    if solver == "proxqp":
        return {"eps_abs": eps_abs, "eps_rel": eps_rel, "max_iter": max_iter}
    return {}


def solve_qpsolvers(problem: QPProblem, solver: str, **options) -> QPResult:
    """Solve one QP with a qpsolvers backend; never raises for a solver failure.

    Args:
        problem: the `QPProblem`.
        solver: a name from `available_solvers()` (e.g. "osqp", "clarabel", "proxqp").
        **options: solver options passed through (e.g. ``eps_abs=1e-6`` for OSQP).

    Returns:
        `QPResult` with status SOLVED or FAILED (qpsolvers does not tell the reason),
        ``iterations = -1`` and ``solve_time`` the wall time of the call.
    """
    import qpsolvers

    if not isinstance(problem, QPProblem):
        raise TypeError(f"problem: expected QPProblem, got {type(problem).__name__}")
    names = available_solvers()
    if solver not in names:
        raise ValueError(f"solver: expected one of {names}, got {solver!r}")
    if not problem.bounds_consistent():
        return unsolved(problem, QPStatus.PRIMAL_INFEASIBLE, "qpsolvers:" + solver)
    n, me, mi = problem.dims
    sparse = solver in qpsolvers.sparse_solvers
    G, h, up, dn = one_sided_rows(problem, sparse)
    conv = sp.csc_matrix if sparse else np.asarray
    qp = qpsolvers.Problem(conv(problem.H), problem.g, G if len(h) else None, h if len(h) else None,
                           conv(problem.A) if me else None, problem.b if me else None)
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():  # the returned status carries the solver's complaint
            warnings.simplefilter("ignore")
            sol = qpsolvers.solve_problem(qp, solver=solver, **options)
    except Exception:  # noqa: BLE001 - any solver error becomes a status, by contract
        sol = None
    wall = time.perf_counter() - t0
    if sol is None or not sol.found or sol.x is None or not np.all(np.isfinite(sol.x)):
        return unsolved(problem, QPStatus.FAILED, "qpsolvers:" + solver)
    zg = np.zeros(len(h)) if sol.z is None else np.asarray(sol.z)
    zrows = rows_dual(zg, up, dn, mi + n)
    y = np.zeros(me) if sol.y is None else np.asarray(sol.y, dtype=np.float64)
    return QPResult(np.asarray(sol.x, dtype=np.float64), y, zrows[:mi], zrows[mi:],
                    QPStatus.SOLVED, -1, wall, 0.0, "cold", "qpsolvers:" + solver)
