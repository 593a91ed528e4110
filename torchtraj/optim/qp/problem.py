"""QP data types of the batched QP layer: problem, settings, status, result.

Every QP of the batch is, in dense float64 numpy::

    minimize    1/2 x^T H x + g^T x
    subject to  A x = b                 (me rows, me may be 0)
                l <= C x <= u           (mi rows, mi may be 0; +-inf allowed)
                lbox <= x <= ubox       (always present: trust region and joint limits)

Multiplier sign convention (proxsuite's, kept for every solver here, checked by a KKT test)::

    H x + g + A^T y + C^T z + z_box = 0,
    z_i > 0 where the upper bound u_i is active, z_i < 0 where l_i is active, 0 otherwise;
    z_box likewise for ubox / lbox.

So ``y`` and ``z`` are the multipliers of the Lagrangian ``f + y^T (A x - b) + z^T (C x - .)``.
"""
from __future__ import annotations

import dataclasses
import enum
from typing import Optional

import numpy as np
import scipy.sparse as sp

PROXSUITE_INF = 1e20
_BACKENDS = ("dense", "sparse", "clarabel")
_WARM_STARTS = ("previous", "primal_dual", "none")


class QPStatus(enum.IntEnum):
    """Outcome of one QP (proxsuite's ``QPSolverOutput`` mapped; qpsolvers: solved/failed)."""

    SOLVED = 0
    MAX_ITER = 1
    PRIMAL_INFEASIBLE = 2
    DUAL_INFEASIBLE = 3
    FAILED = 4


@dataclasses.dataclass(frozen=True)
class QPSettings:
    """Solver settings shared by all QPs of a `BatchQPSolver`.

    Attributes:
        backend: "dense" or "sparse" (proxsuite backend); "clarabel" (Clarabel called
            directly, one QP after another, cold: fastest on the trajectory QPs measured, see
            benchmarks/qp.py); or "qpsolvers:<name>" (e.g.
            "qpsolvers:clarabel"): each QP solved in turn by that solver through qpsolvers,
            cold, with these tolerances (`settings_options`); num_threads and warm_start
            do not apply, and a failure of any kind is reported as FAILED.
        eps_abs: absolute primal/dual residual tolerance.
        eps_rel: relative tolerance (proxsuite's default 0).
        max_iter: outer iteration limit per QP.
        num_threads: threads solving the QPs of one `solve` call concurrently (>= 1; proxsuite
            releases the GIL while it solves).
        warm_start: how each slot reuses its previous solve (see `torchtraj.optim.qp.proxsuite_batch`):
            "previous": same dimensions -> ``update()`` + ``WARM_START_WITH_PREVIOUS_RESULT``
            (keeps the factorization and the final proximal parameters); "primal_dual":
            always re-init and write the previous (x, y, z) or ``x0`` as a ``WARM_START``
            (fresh proximal parameters); "none": every QP cold.
        eps_primal_inf: primal infeasibility detection tolerance.
        eps_dual_inf: dual infeasibility detection tolerance.
        bound_tol: ``l > u + bound_tol`` (or lbox > ubox) is reported infeasible unsolved.
        check_duality_gap: also require the duality gap below eps_abs (+ eps_rel scaled).
            proxsuite's default (off) stops on primal and dual residuals only and can return
            a point that is not complementary (measured: x off the active bound by 1.3e-5
            with eps_abs = 1e-9); the multipliers the backward pass uses need it on.
        presolve: remove rows that can never bind and eliminate the ℓ1 slack columns they
            leave before proxsuite solves (`torchtraj.optim.qp.presolve`; exact: the same
            minimizer and multipliers). Applies to the proxsuite backends.
        warm_dual_tol: a written warm start (``warm_start="primal_dual"``) passes the previous
            inequality and box multipliers with ``|z| <= warm_dual_tol * eps_abs`` as exact zeros.
            proxsuite takes every nonzero ``z`` of a warm start as an active constraint and adds
            its row to the KKT factorization one by one; a solve leaves residues down to 1e-58
            on inactive rows (on the planner's QPs 88 of ~93 multipliers were nonzero, ~37 of
            them active). 0 passes them all as they are.
    """

    backend: str = "dense"
    eps_abs: float = 1e-6
    eps_rel: float = 0.0
    max_iter: int = 1000
    num_threads: int = 1
    warm_start: str = "previous"
    eps_primal_inf: float = 1e-4
    eps_dual_inf: float = 1e-4
    bound_tol: float = 1e-12
    check_duality_gap: bool = True
    presolve: bool = True
    warm_dual_tol: float = 1e-3

    def __post_init__(self):
        if self.backend not in _BACKENDS and not str(self.backend).startswith("qpsolvers:"):
            raise ValueError(f"QPSettings.backend: expected one of {_BACKENDS} or 'qpsolvers:<solver>', "
                             f"got {self.backend!r}")
        if self.warm_start not in _WARM_STARTS:
            raise ValueError(f"QPSettings.warm_start: expected one of {_WARM_STARTS}, got {self.warm_start!r}")
        for name in ("eps_abs", "eps_rel", "eps_primal_inf", "eps_dual_inf", "bound_tol", "warm_dual_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"QPSettings.{name}: expected a finite number >= 0, got {v!r}")
        if not isinstance(self.presolve, bool):
            raise ValueError(f"QPSettings.presolve: expected a bool, got {self.presolve!r}")
        for name in ("max_iter", "num_threads"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"QPSettings.{name}: expected an int >= 1, got {v!r}")


def _array(name, value, shape, allow_inf=False):
    """float64 C-contiguous copy of `value`, checked against `shape`."""
    if sp.issparse(value):
        value = value.toarray()
    if isinstance(value, (str, bytes)):
        raise TypeError(f"QPProblem.{name}: expected a numpy array, got {type(value).__name__}")
    try:
        arr = np.array(value, dtype=np.float64, order="C")
    except (TypeError, ValueError) as err:
        raise TypeError(f"QPProblem.{name}: expected a numeric array, got {type(value).__name__}") from err
    if arr.shape != shape:
        raise ValueError(f"QPProblem.{name}: expected shape {shape}, got {arr.shape}")
    bad = np.isnan(arr) if allow_inf else ~np.isfinite(arr)
    if bad.any():
        raise ValueError(f"QPProblem.{name}: expected {'no NaN' if allow_inf else 'finite values'}, "
                         f"got {int(bad.sum())} bad entries")
    return arr


@dataclasses.dataclass
class QPProblem:
    """One QP (see the module docstring); arrays are converted to float64 and checked.

    Args:
        H: (n, n) symmetric positive semidefinite Hessian.
        g: (n,) linear cost.
        A, b: (me, n), (me,) equality rows; None for me = 0.
        C, l, u: (mi, n), (mi,), (mi,) inequality rows; None for mi = 0; l/u may be +-inf.
        lbox, ubox: (n,) box bounds; may be +-inf.
        x0: optional (n,) primal warm start, used when the slot has no previous solve of the
            same dimensions.
        feasible: True when the problem is known to be feasible (e.g. the SCO's ℓ1 QPs, feasible
            by construction through their slacks): proxsuite's infeasibility detection is then
            switched off for it (measured: with it on, proxsuite declared up to 13% of these
            QPs "primal infeasible", at any eps_primal_inf down to 1e-12; benchmarks/qp.py).
    """

    H: np.ndarray
    g: np.ndarray
    lbox: np.ndarray
    ubox: np.ndarray
    A: Optional[np.ndarray] = None
    b: Optional[np.ndarray] = None
    C: Optional[np.ndarray] = None
    l: Optional[np.ndarray] = None
    u: Optional[np.ndarray] = None
    x0: Optional[np.ndarray] = None
    feasible: bool = False

    @classmethod
    def trusted(cls, **fields) -> "QPProblem":
        """A problem from arrays already checked (float64, right shapes, e.g. parts of a checked
        problem): the checks and copies of the constructor are skipped (the presolve's use)."""
        obj = cls.__new__(cls)
        for f in dataclasses.fields(cls):
            setattr(obj, f.name, fields.get(f.name, f.default))
        return obj

    def __post_init__(self):
        n = np.shape(self.g)[0] if np.ndim(self.g) == 1 else -1
        if n < 0:
            raise ValueError(f"QPProblem.g: expected a 1-D array (n,), got shape {np.shape(self.g)}")
        self.g = _array("g", self.g, (n,))
        self.H = _array("H", self.H, (n, n))
        if not np.allclose(self.H, self.H.T, rtol=1e-10, atol=1e-12):
            raise ValueError("QPProblem.H: expected a symmetric matrix, got max |H - H^T| = "
                             f"{np.abs(self.H - self.H.T).max():.3g}")
        self.lbox = _array("lbox", self.lbox, (n,), allow_inf=True)
        self.ubox = _array("ubox", self.ubox, (n,), allow_inf=True)
        me = 0 if self.A is None else np.shape(self.A)[0]
        if (self.A is None) != (self.b is None):
            raise ValueError("QPProblem.A/b: expected both or neither, got only one")
        self.A = _array("A", np.zeros((0, n)) if self.A is None else self.A, (me, n))
        self.b = _array("b", np.zeros(0) if self.b is None else self.b, (me,))
        mi = 0 if self.C is None else np.shape(self.C)[0]
        self.C = _array("C", np.zeros((0, n)) if self.C is None else self.C, (mi, n))
        inf = np.full(mi, np.inf)
        self.l = _array("l", -inf if self.l is None else self.l, (mi,), allow_inf=True)
        self.u = _array("u", inf if self.u is None else self.u, (mi,), allow_inf=True)
        if self.x0 is not None:
            self.x0 = _array("x0", self.x0, (n,))
        if not isinstance(self.feasible, (bool, np.bool_)):
            raise TypeError(f"QPProblem.feasible: expected a bool, got {type(self.feasible).__name__}")

    @property
    def dims(self) -> tuple:
        """(n, me, mi)."""
        return self.g.shape[0], self.A.shape[0], self.C.shape[0]

    def bounds_consistent(self, tol: float = 1e-12) -> bool:
        """False if some l > u or lbox > ubox (beyond tol): the QP is trivially infeasible."""
        return bool(np.all(self.l <= self.u + tol) and np.all(self.lbox <= self.ubox + tol))

    def stacked(self):
        """Inequalities with the box appended as identity rows: (C_full, l_full, u_full)."""
        n = self.g.shape[0]
        lo = np.clip(np.concatenate([self.l, self.lbox]), -PROXSUITE_INF, PROXSUITE_INF)
        hi = np.clip(np.concatenate([self.u, self.ubox]), -PROXSUITE_INF, PROXSUITE_INF)
        return np.vstack([self.C, np.eye(n)]), lo, hi


@dataclasses.dataclass
class QPResult:
    """Solution of one QP.

    Attributes:
        x: (n,) primal solution.
        y: (me,) equality multipliers; z: (mi,) inequality multipliers; z_box: (n,) box
            multipliers; signs as in the module docstring.
        status: `QPStatus`.
        iterations: solver iterations (-1 when the solver does not say).
        solve_time: seconds spent solving (proxsuite's own timing; wall time for qpsolvers).
        setup_time: seconds spent in init/update and preconditioning (0 if unknown).
        start: "previous" (update + previous result), "primal_dual", "primal", "cold",
            or "none" (not run: inconsistent bounds).
        backend: which solver/backend produced it, e.g. "dense:PrimalDualLDLT".
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    z_box: np.ndarray
    status: QPStatus
    iterations: int
    solve_time: float
    setup_time: float = 0.0
    start: str = "cold"
    backend: str = ""

    @property
    def solved(self) -> bool:
        """True for `QPStatus.SOLVED`."""
        return self.status == QPStatus.SOLVED


def kkt_residual(problem: QPProblem, result: QPResult) -> float:
    """Max-norm of the stationarity residual ``H x + g + A^T y + C^T z + z_box``."""
    p, r = problem, result
    return float(np.abs(p.H @ r.x + p.g + p.A.T @ r.y + p.C.T @ r.z + r.z_box).max())


def unsolved(problem: QPProblem, status: QPStatus, backend: str) -> QPResult:
    """A result of NaNs with `status`, for a QP that was not run."""
    n, me, mi = problem.dims
    nan = np.full
    return QPResult(nan(n, np.nan), nan(me, np.nan), nan(mi, np.nan), nan(n, np.nan),
                    status, 0, 0.0, 0.0, "none", backend)

