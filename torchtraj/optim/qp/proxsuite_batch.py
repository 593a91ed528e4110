"""proxsuite driver of the QP layer: `BatchQPSolver`, one warm-started QP per problem slot.

How proxsuite 0.8 is driven (measured here, see benchmarks/qp.py):

- Each QP goes through the exact presolve first (`torchtraj.optim.qp.presolve`: rows that can
  never bind dropped, the ℓ1 slacks they leave and those of rows violated on the whole box
  eliminated); proxsuite solves the reduced problem and the result is expanded back. On the
  planner's QPs this took the median QP from ~118 variables and 48 rows (plus 118 box rows)
  to ~75 variables and ~5 rows.
- Dense backend: one ``dense.QP`` per problem with the box passed as proxsuite's native box
  (``l_box``/``u_box``, keyword arguments: positionally they bind as warm-start values) and
  ``DenseBackend.PrimalDualLDLT`` (``Automatic`` picks ``PrimalLDLT``, 1.5-3x slower on these
  QPs). Sparse backend: one ``sparse.QP`` per problem, the box as ``n`` identity rows
  (proxsuite's sparse QP has no box argument). ``dense.VectorQP`` copies a whole QP on each
  element access (about 30 ms at 354 variables) and ``BatchQP`` takes no box, so neither is
  used; the QPs of a call run on ``num_threads`` Python threads instead (proxsuite releases
  the GIL while solving: two threads halved the wall time of two solves, measured).
- Warm start: ``"previous"``: a slot whose reduced problem has the same dimensions (and, sparse,
  sparsity pattern) as its last one is ``update()``-d in place and solved with
  ``WARM_START_WITH_PREVIOUS_RESULT``. Otherwise (and always with ``"primal_dual"``) a new QP
  is initialized and the slot's previous full-space ``(x, y, z, z_box)`` (same full
  dimensions), restricted to the reduced problem, is written into ``results`` before solving
  with ``WARM_START``; else the problem's ``x0``; else a cold start. Writing into
  ``results`` sidesteps the trap of ``solve(x, y, z)``, which rejects duals with box rows.
  proxsuite builds the warm start's active set from ``z != 0`` and inserts each such row into the
  KKT factorization one at a time, so multipliers at the level of solver residue (``|z| <=
  QPSettings.warm_dual_tol * eps_abs``) are written as zeros (`_warm_duals`): on the planner's
  recorded QPs 88 of ~93 multipliers per QP were nonzero, of which ~37 active; filtered, the
  replayed solves took 15-20% less CPU time at the same iteration counts (benchmarks/qp.py).
- ``QPProblem.feasible`` (the ℓ1 QPs): infeasibility detection off (``eps_primal_inf =
  eps_dual_inf = 0``). With it on, proxsuite declared 3% (13% presolved) of the planner's QPs
  "primal infeasible" at ``eps_primal_inf = 1e-8``, 6% at 1e-12; with it off, 0 of 768.
- Infinite bounds go to proxsuite as +-1e20 (``PROXSUITE_INF``).
- torch's intra-op thread count is restored after each call (proxsuite's ``solve_in_parallel``
  set OpenMP's count process-wide; kept as a guard).
- Bitwise reproducible in proxsuite's portable (SSE2) build, which torchtraj loads
  (`torchtraj.optim.qp._proxsuite`): in its AVX2 / AVX-512 builds the same QP solved from two
  copies of its arrays gave solutions a few 1e-15 apart (Eigen's vectorized loops follow where
  the buffers lie in memory), which the SCO's decisions grew to 3e-10 rad between two identical
  planner calls.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Optional, Sequence

import numpy as np
import scipy.sparse as sp
import torch

from torchtraj.optim.qp._proxsuite import proxqp
from torchtraj.optim.qp.clarabel_backend import solve_clarabel
from torchtraj.optim.qp.presolve import Reduction, presolve
from torchtraj.optim.qp.problem import PROXSUITE_INF, QPProblem, QPResult, QPSettings, QPStatus, unsolved
from torchtraj.optim.qp.qpsolvers_backend import settings_options, solve_qpsolvers

_STATUS_BY_NAME = {
    "PROXQP_SOLVED": QPStatus.SOLVED,
    "PROXQP_MAX_ITER_REACHED": QPStatus.MAX_ITER,
    "PROXQP_PRIMAL_INFEASIBLE": QPStatus.PRIMAL_INFEASIBLE,
    "PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE": QPStatus.PRIMAL_INFEASIBLE,
    "PROXQP_DUAL_INFEASIBLE": QPStatus.DUAL_INFEASIBLE,
    "PROXQP_NOT_RUN": QPStatus.FAILED,
}


def _pattern(m: sp.csc_matrix):
    return m.shape, m.indptr.copy(), m.indices.copy()


def _same_pattern(a, b) -> bool:
    return all(pa[0] == pb[0] and np.array_equal(pa[1], pb[1]) and np.array_equal(pa[2], pb[2])
               for pa, pb in zip(a, b))


def _finite(a: np.ndarray) -> np.ndarray:
    """``a`` with infinite bounds as +-`PROXSUITE_INF` (``np.clip``'s values; its Python wrapper cost
    ~10 us a call, 6 calls a QP)."""
    return np.minimum(np.maximum(a, -PROXSUITE_INF), PROXSUITE_INF)


def _warm_duals(z: np.ndarray, tol: float) -> np.ndarray:
    """Multipliers ``z`` for a written warm start: entries with ``|z| <= tol`` set to 0 (a copy)."""
    return np.where(np.abs(z) > tol, z, 0.0)


class _Slot:
    """What a slot keeps between calls: its proxsuite QP (for ``update()``) and its last full-space
    solution (for a written warm start)."""

    __slots__ = ("qp", "key", "pattern", "memory")

    def __init__(self):
        self.qp = self.key = self.pattern = None
        self.memory = None  # ((n, me, mi) of the full problem, x, y, z, z_box), finite only


class BatchQPSolver:
    """Solves batches of `QPProblem` with proxsuite, one warm-started QP per problem slot.

    (``QPSettings.backend = "clarabel"`` or ``"qpsolvers:<name>"`` route the same call to
    those solvers instead, one QP after another, cold.)

    A *slot* is the identity of a problem across SCO iterations (e.g. its index in the
    planning batch): slot ``k`` is warm-started from the last solve of slot ``k``. The QPs of
    one `solve` call run on ``num_threads`` threads. One QP failing (infeasible, iteration
    limit, solver error) gives that problem a status; it never raises for the batch. Bad input
    (wrong types, shapes, NaN) raises ValueError/TypeError.

    Args:
        settings: `QPSettings` (default ``QPSettings()``).

    Example:
        >>> solver = BatchQPSolver(QPSettings(backend="dense", num_threads=2))
        >>> results = solver.solve(problems, slots=range(len(problems)))  # doctest: +SKIP
    """

    def __init__(self, settings: Optional[QPSettings] = None):
        if settings is None:
            settings = QPSettings()
        if not isinstance(settings, QPSettings):
            raise TypeError(f"settings: expected QPSettings, got {type(settings).__name__}")
        self.settings = settings
        self._slots = {}  # slot -> _Slot

    def reset(self, slots: Optional[Sequence[int]] = None) -> None:
        """Forget warm-start data: of all slots (None) or of the given ones."""
        if slots is None:
            self._slots.clear()
        else:
            for k in slots:
                self._slots.pop(int(k), None)

    def _configure(self, qp, guess, feasible: bool):
        s, st = self.settings, qp.settings
        st.eps_abs, st.eps_rel, st.max_iter = s.eps_abs, s.eps_rel, s.max_iter
        # a problem known feasible: no infeasibility verdict (module docstring)
        st.eps_primal_inf = 0.0 if feasible else s.eps_primal_inf
        st.eps_dual_inf = 0.0 if feasible else s.eps_dual_inf
        st.check_duality_gap = s.check_duality_gap
        st.eps_duality_gap_abs, st.eps_duality_gap_rel = s.eps_abs, s.eps_rel
        st.compute_timings, st.verbose, st.initial_guess = True, False, guess

    def solve(self, problems: Sequence[QPProblem], slots: Optional[Sequence[int]] = None) -> list:
        """Solve all problems together; returns one `QPResult` per problem, same order.

        Args:
            problems: sequence of B `QPProblem` (dimensions may differ).
            slots: B distinct ints naming each problem's warm-start slot; default 0..B-1.

        Returns:
            list of B `QPResult`.
        """
        if isinstance(problems, QPProblem) or not isinstance(problems, Sequence):
            raise TypeError(f"problems: expected a sequence of QPProblem, got {type(problems).__name__}")
        for i, p in enumerate(problems):
            if not isinstance(p, QPProblem):
                raise TypeError(f"problems[{i}]: expected QPProblem, got {type(p).__name__}")
        slots = list(range(len(problems))) if slots is None else [int(k) for k in slots]
        if len(slots) != len(problems) or len(set(slots)) != len(slots):
            raise ValueError(f"slots: expected {len(problems)} distinct ints, got {slots}")
        s = self.settings
        if s.backend == "clarabel":
            return [solve_clarabel(p, s.eps_abs, s.eps_rel, s.max_iter) for p in problems]
        if s.backend.startswith("qpsolvers:"):
            name = s.backend.split(":", 1)[1]
            opts = settings_options(name, s.eps_abs, s.eps_rel, s.max_iter)
            return [solve_qpsolvers(p, name, **opts) for p in problems]
        jobs = [(p, self._slots.setdefault(k, _Slot())) for p, k in zip(problems, slots)]
        torch_threads = torch.get_num_threads()
        if s.num_threads > 1 and len(jobs) > 1:
            with ThreadPoolExecutor(max_workers=min(s.num_threads, len(jobs))) as pool:
                results = list(pool.map(lambda job: self._solve_one(*job), jobs))
        else:
            results = [self._solve_one(p, slot) for p, slot in jobs]
        if torch.get_num_threads() != torch_threads:
            torch.set_num_threads(torch_threads)
        return results

    # ------------------------------------------------------------------ one problem
    def _solve_one(self, p: QPProblem, slot: _Slot) -> QPResult:
        s = self.settings
        if not p.bounds_consistent(s.bound_tol):  # l > u or lbox > ubox: infeasible, not run
            slot.qp = slot.memory = None
            return unsolved(p, QPStatus.PRIMAL_INFEASIBLE, s.backend)
        red = presolve(p) if s.presolve else None
        q = p if red is None else red.reduced
        try:
            r = self._proxsuite(q, p, red, slot)
        except (ValueError, RuntimeError):  # proxsuite refused the data: a status, never a raise
            slot.qp = slot.memory = None
            return unsolved(p, QPStatus.FAILED, s.backend)
        if red is not None:
            r = red.expand(r)
        finite = all(np.isfinite(v).all() for v in (r.x, r.y, r.z, r.z_box))
        if not finite:
            r.status = QPStatus.FAILED
            slot.qp = slot.memory = None  # never warm-start from garbage
        else:
            slot.memory = (p.dims, r.x, r.y, r.z, r.z_box)
        return r

    def _proxsuite(self, q: QPProblem, p: QPProblem, red: Optional[Reduction], slot: _Slot) -> QPResult:
        """Solve the (reduced) problem q of the full problem p in the slot's QP."""
        s = self.settings
        n, me, mi = q.dims
        if n == 0 and me == 0 and mi == 0:  # everything eliminated by the presolve
            return QPResult(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), QPStatus.SOLVED, 0, 0.0, 0.0,
                            "cold", s.backend)
        sparse = s.backend == "sparse"
        b = _finite(q.b)
        if sparse:
            C, lo, hi = q.stacked()
            data = (sp.csc_matrix(np.triu(q.H)), q.g, sp.csc_matrix(q.A), b, sp.csc_matrix(C), lo, hi)
            pattern = (_pattern(data[0]), _pattern(data[2]), _pattern(data[4]))
            box = {}
        else:
            lo, hi = _finite(q.l), _finite(q.u)
            data = (q.H, q.g, q.A, b, q.C, lo, hi)
            pattern = None
            box = {"l_box": _finite(q.lbox), "u_box": _finite(q.ubox)}
        key = (q.dims, None if red is None else (red.keep_col.tobytes(), red.keep_row.tobytes()))
        mem = slot.memory if s.warm_start != "none" and slot.memory is not None and slot.memory[0] == p.dims else None
        if (s.warm_start == "previous" and slot.qp is not None and slot.key == key and mem is not None
                and (pattern is None or _same_pattern(pattern, slot.pattern))):
            qp = slot.qp
            self._configure(qp, proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT, q.feasible)
            qp.update(*data, **box)
            start = "previous"
        else:
            if sparse:
                qp = proxqp.sparse.QP(data[0], data[2], data[4])
            else:
                qp = proxqp.dense.QP(n, me, mi, True, dense_backend=proxqp.dense.DenseBackend.PrimalDualLDLT)
            if mem is not None:
                guess, start = proxqp.InitialGuess.WARM_START, "primal_dual"
            elif q.x0 is not None and s.warm_start != "none":
                guess, start = proxqp.InitialGuess.WARM_START, "primal"
            else:
                guess, start = proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS, "cold"
            self._configure(qp, guess, q.feasible)
            slot.qp = None
            qp.init(*data, **box)
            if start == "primal_dual":
                x, y, z, z_box = mem[1:] if red is None else red.restrict(*mem[1:])
                qp.results.x[:], qp.results.y[:] = x, y
                qp.results.z[:] = _warm_duals(np.concatenate([z, z_box]), s.warm_dual_tol * s.eps_abs)
            elif start == "primal":
                qp.results.x[:] = q.x0
                qp.results.y[:], qp.results.z[:] = 0.0, 0.0
        qp.solve()
        if s.warm_start == "previous":  # kept for the next update(); else freed (~0.5 MB a QP)
            slot.qp, slot.key, slot.pattern = qp, key, pattern
        res, info = qp.results, qp.results.info
        x, y, z = np.array(res.x), np.array(res.y), np.array(res.z)
        status = _STATUS_BY_NAME.get(info.status.name, QPStatus.FAILED)
        backend = s.backend + ("" if sparse else ":PrimalDualLDLT")
        return QPResult(x, y, z[:mi], z[mi:], status, int(info.iter), 1e-6 * info.solve_time,
                        1e-6 * info.setup_time, start, backend)
