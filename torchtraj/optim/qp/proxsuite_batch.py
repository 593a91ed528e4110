"""proxsuite driver of the QP layer: `BatchQPSolver`, one warm-started QP per problem slot.

How proxsuite 0.8 is driven (measured here, see benchmarks/qp.py):

- ``dense.VectorQP`` returns a *copy* of a whole QP on every element access (about 30 ms
  for a 354-variable trajectory QP, more than a warm solve) and ``BatchQP.insert`` copies
  too, so neither can keep QPs across iterations cheaply. ``dense.BatchQP`` /
  ``sparse.BatchQP`` hand out references through ``init_qp_in_place`` and ``get``; they
  take no box argument, so the box goes in as ``n`` extra inequality rows ``[C; I]``
  (proxsuite's dense box is the same rows internally; ``z_box`` is read off those rows).
  The dense factorization is then proxsuite's ``Automatic`` choice, reported per problem in
  ``QPResult.backend`` (``PrimalDualLDLT`` on the trajectory QPs of the benchmark).
- Warm start: when a call has the same slots with the same dimensions (and, sparse, the
  same sparsity pattern) as the previous call, each QP is ``update()``-d in place and solved
  with ``WARM_START_WITH_PREVIOUS_RESULT``. Otherwise the batch is rebuilt and each slot's
  previous ``(x, y, z)`` (same dimensions) or else the problem's ``x0`` is written into
  ``results`` before solving with ``WARM_START``. This sidesteps the trap of
  ``solve(x, y, z)``, which rejects duals that include the box rows.
- Infinite bounds go to proxsuite as +-1e20 (``PROXSUITE_INF``).
- ``solve_in_parallel`` sets OpenMP's thread count process-wide (proxsuite's doing; measured:
  ``torch.get_num_threads()`` went from 2 to 1 after one call): `BatchQPSolver.solve` restores
  torch's intra-op thread count after each call.
- Not bitwise reproducible: the same QP solved from two copies of its arrays gave solutions
  up to 7e-12 apart (Eigen's vectorized paths depend on where proxsuite's internal buffers
  start in memory; aligning the inputs did not change it, measured). Far below eps_abs; the
  SCO's decisions were identical in every repeat measured (tests/test_sco.py).
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import scipy.sparse as sp
import torch

from torchtraj.optim.qp.clarabel_backend import solve_clarabel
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


def _placeholder(H, g, A, b, C, lo, hi):
    """A trivially solvable QP of the same dimensions, for a slot whose init failed."""
    eye = sp.identity(g.shape[0], format="csc") if sp.issparse(H) else np.eye(g.shape[0])
    return eye, 0 * g, 0 * A, 0 * b, 0 * C, 0 * lo - PROXSUITE_INF, 0 * hi + PROXSUITE_INF


def _same_pattern(a, b) -> bool:
    return all(pa[0] == pb[0] and np.array_equal(pa[1], pb[1]) and np.array_equal(pa[2], pb[2])
               for pa, pb in zip(a, b))


class BatchQPSolver:
    """Solves batches of `QPProblem` with proxsuite, one warm-started QP per problem slot.

    (``QPSettings.backend = "clarabel"`` or ``"qpsolvers:<name>"`` route the same call to
    those solvers instead, one QP after another, cold.)

    A *slot* is the identity of a problem across SCO iterations (e.g. its index in the
    planning batch): slot ``k`` is warm-started from the last solve of slot ``k``. All QPs
    of one `solve` call go through one ``solve_in_parallel``. One QP failing (infeasible,
    iteration limit, solver error) gives that problem a status; it never raises for the
    batch. Bad input (wrong types, shapes, NaN) raises ValueError/TypeError.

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
        self._batch = None      # proxsuite BatchQP of the last call (holds the QPs)
        self._keys = None       # [(slot, n, me, mi)] of the last call, in batch order
        self._patterns = None   # sparse backend: sparsity patterns of the last call
        self._memory = {}       # slot -> ((n, me, mi), x, y, z incl. box rows), finite only

    def reset(self, slots: Optional[Sequence[int]] = None) -> None:
        """Forget warm-start data: of all slots (None) or of the given ones."""
        if slots is None:
            self._memory.clear()
        else:
            for k in slots:
                self._memory.pop(int(k), None)
        self._batch = self._keys = self._patterns = None

    def _matrices(self, p: QPProblem):
        cf, lf, uf = p.stacked()
        b = np.clip(p.b, -PROXSUITE_INF, PROXSUITE_INF)
        if self.settings.backend == "sparse":
            return sp.csc_matrix(np.triu(p.H)), p.g, sp.csc_matrix(p.A), b, sp.csc_matrix(cf), lf, uf
        return p.H, p.g, p.A, b, cf, lf, uf

    def _configure(self, qp, guess):
        s, st = self.settings, qp.settings
        st.eps_abs, st.eps_rel, st.max_iter = s.eps_abs, s.eps_rel, s.max_iter
        st.eps_primal_inf, st.eps_dual_inf = s.eps_primal_inf, s.eps_dual_inf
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
        from proxsuite import proxqp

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
        mod = proxqp.sparse if s.backend == "sparse" else proxqp.dense
        results = [None] * len(problems)
        live = []
        for i, p in enumerate(problems):
            if p.bounds_consistent(s.bound_tol):
                live.append(i)
            else:  # l > u or lbox > ubox: infeasible without running the solver
                results[i] = unsolved(p, QPStatus.PRIMAL_INFEASIBLE, s.backend)
                self._memory.pop(slots[i], None)
        if not live:
            return results
        data = [self._matrices(problems[i]) for i in live]
        keys = [(slots[i],) + problems[i].dims for i in live]
        patterns = ([(_pattern(d[0]), _pattern(d[2]), _pattern(d[4])) for d in data]
                    if s.backend == "sparse" else None)
        reuse = (s.warm_start == "previous" and self._batch is not None and keys == self._keys
                 and all(k[0] in self._memory for k in keys)
                 and (patterns is None or all(map(_same_pattern, patterns, self._patterns))))
        failed, starts = set(), []
        if reuse:
            batch = self._batch
            for j, (H, g, A, b, C, lo, hi) in enumerate(data):
                qp = batch.get(j)
                self._configure(qp, proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT)
                try:
                    qp.update(H=H, g=g, A=A, b=b, C=C, l=lo, u=hi)
                except (ValueError, RuntimeError):
                    failed.add(j)
                starts.append("previous")
        else:
            self._batch = self._keys = self._patterns = None
            batch = mod.BatchQP(len(live))
            for j, ((H, g, A, b, C, lo, hi), key) in enumerate(zip(data, keys)):
                qp = batch.init_qp_in_place(key[1], key[2], key[3] + key[1])
                warm = s.warm_start != "none"
                mem = self._memory.get(key[0]) if warm else None
                x0 = problems[live[j]].x0 if warm else None
                if mem is not None and mem[0] == key[1:]:
                    guess, start = proxqp.InitialGuess.WARM_START, "primal_dual"
                elif x0 is not None:
                    guess, start = proxqp.InitialGuess.WARM_START, "primal"
                else:
                    guess, start = proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS, "cold"
                self._configure(qp, guess)
                try:
                    qp.init(H, g, A, b, C, lo, hi)
                except (ValueError, RuntimeError):
                    failed.add(j)
                    qp.init(*_placeholder(H, g, A, b, C, lo, hi))
                if start == "primal_dual":
                    qp.results.x[:], qp.results.y[:], qp.results.z[:] = mem[1], mem[2], mem[3]
                elif start == "primal":
                    qp.results.x[:] = x0
                    qp.results.y[:], qp.results.z[:] = 0.0, 0.0
                starts.append(start)
        # solve_in_parallel sets the OpenMP thread count of the whole process (torch's too, when
        # they share libgomp, as the PyPI wheels do): torch's count is put back after it
        torch_threads = torch.get_num_threads()
        mod.solve_in_parallel(batch, num_threads=s.num_threads)
        if torch.get_num_threads() != torch_threads:
            torch.set_num_threads(torch_threads)
        self._batch, self._keys, self._patterns = batch, keys, patterns
        for j, i in enumerate(live):
            results[i] = self._read(batch.get(j), problems[i], keys[j], starts[j], j in failed)
        return results

    def _read(self, qp, problem: QPProblem, key, start: str, failed: bool) -> QPResult:
        n, me, mi = key[1:]
        res, info = qp.results, qp.results.info
        x, y, z = np.array(res.x), np.array(res.y), np.array(res.z)
        status = QPStatus.FAILED if failed else _STATUS_BY_NAME.get(info.status.name, QPStatus.FAILED)
        finite = np.isfinite(x).all() and np.isfinite(y).all() and np.isfinite(z).all()
        if not finite:
            status = QPStatus.FAILED
        if finite and not failed:
            self._memory[key[0]] = (key[1:], x, y, z)
        else:
            self._memory.pop(key[0], None)
            self._batch = None  # never warm-start from garbage: rebuild next call
        backend = self.settings.backend
        if backend == "dense":
            backend += ":" + qp.which_dense_backend().name
        return QPResult(x, y, z[:mi], z[mi:], status, int(info.iter), 1e-6 * info.solve_time,
                        1e-6 * info.setup_time, start, backend)
