"""TrajOpt's sequential convex optimization (ℓ1 penalty, trust region), batched over problems.

Per problem (Schulman et al., §III), with merit `f(x) + mu * sum|h(x)| + mu * sum max(g(x), 0)`:

    repeat (penalty loop, at most `max_merit_increases` times):
        repeat (SQP loop, at most `max_iter` accepted steps in all):
            convexify at x: quadratic costs exact / Gauss-Newton, h and g linearized
            repeat (trust-region loop):
                solve the QP in the box |dx| <= s (and the joint limits)
                model improvement < min_approx_improve        -> inner loop converged
                ratio = true improvement / model improvement
                ratio > improve_ratio_threshold: accept x += dx, s *= trust_expand; break
                else s *= trust_shrink; s < min_trust_box  -> inner loop converged
        constraints violated by at most cnt_tolerance -> CONVERGED, else mu *= merit_increase_ratio

Every problem of the batch runs this state machine with its own x, s, mu and status; one global
step advances every running problem by one QP. All QPs of a step are solved together
(`BatchQPSolver`, proxsuite `solve_in_parallel`, each warm-started from its previous solve), and
all candidate points of a step are evaluated together (one batched call per term). Finished
problems leave the loop. The QP: variables `[dx (N), t (ri), s+ (re), s- (re)]`,

    min  dx^T (J^T J) dx + 2 r^T J dx + sum w_i t_i + sum w_e (s+ + s-)
    s.t. g + G dx <= t,   h + A dx = s+ - s-,   t, s+, s- >= 0,   box on dx

with `w = coeff * mu` for constraint rows and `w = coeff` for exact-penalty cost rows.
"""
from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from torchtraj.optim.problem import Problem
from torchtraj.optim.qp import (
    BatchQPSolver,
    QPProblem,
    QPSettings,
    available_solvers,
    settings_options,
    solve_qpsolvers,
)
from torchtraj.optim.terms import Term

__all__ = ["Status", "SCOSettings", "SCOResult", "SCOSolver"]

_INF = np.inf
_SLACK_MAX = 1e4  # finite upper bound of the ℓ1 slacks (an infinite one trips proxsuite's infeasibility test)


class Status(enum.IntEnum):
    """Outcome of one problem."""

    CONVERGED = 0  # constraints satisfied, model improvement below tolerance
    ITERATION_LIMIT = 1  # max_iter reached
    PENALTY_LIMIT = 2  # constraints still violated after max_merit_increases penalty increases
    QP_FAILED = 3  # a convex subproblem could not be solved
    INVALID_START = 4  # the start is outside the joint limits or in collision
    INVALID_GOAL = 5  # the goal is outside the joint limits or in collision
    RUNNING = 6  # internal: still in the loop


@dataclass(frozen=True)
class SCOSettings:
    """TrajOpt's defaults (Schulman et al. 2014, trajopt/sco/optimizers.cpp)."""

    max_iter: int = 50
    max_merit_increases: int = 5
    initial_merit_coeff: float = 10.0
    merit_increase_ratio: float = 10.0
    trust_box_size: float = 0.1
    trust_expand_ratio: float = 1.5
    trust_shrink_ratio: float = 0.1
    min_trust_box_size: float = 1e-4
    min_approx_improve: float = 1e-4
    min_approx_improve_frac: float = -np.inf
    improve_ratio_threshold: float = 0.25
    cnt_tolerance: float = 1e-4
    # eps_*_inf: the ℓ1 QPs are feasible by construction; proxsuite's default 1e-4 gave false
    # primal-infeasibility verdicts on them (measured), so the detection is made strict.
    # warm_start="primal_dual": `update()` + previous result keeps the final proximal parameters
    # and took more iterations than a cold start on these QPs (benchmarks/qp.py)
    qp: QPSettings = field(default_factory=lambda: QPSettings(backend="dense", eps_abs=1e-7, num_threads=1,
                                                              warm_start="primal_dual",
                                                              eps_primal_inf=1e-8, eps_dual_inf=1e-8))

    def __post_init__(self):
        for name in ("max_iter", "max_merit_increases"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"SCOSettings.{name}: expected >= 0, got {getattr(self, name)}")
        for name in ("initial_merit_coeff", "trust_box_size", "min_trust_box_size", "cnt_tolerance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SCOSettings.{name}: expected > 0, got {getattr(self, name)}")
        if not 0 < self.trust_shrink_ratio < 1 or not self.trust_expand_ratio >= 1:
            raise ValueError("SCOSettings: expected 0 < trust_shrink_ratio < 1 <= trust_expand_ratio")


@dataclass
class _Lin:
    """One problem's convexification at its current point (numpy float64)."""

    J: np.ndarray  # (rc, N) residual Jacobian of the quadratic costs
    r: np.ndarray  # (rc,) residuals
    A: np.ndarray  # (re, N)
    h: np.ndarray  # (re,)
    ce: np.ndarray  # (re,) coeff
    ke: np.ndarray  # (re,) bool: constraint row
    G: np.ndarray  # (ri, N)
    g: np.ndarray  # (ri,)
    ci: np.ndarray  # (ri,)
    ki: np.ndarray  # (ri,) bool
    src_e: list  # [(term index, row indices into that term's Rows)]
    src_i: list

    def weights(self, mu: float):
        return self.ce * np.where(self.ke, mu, 1.0), self.ci * np.where(self.ki, mu, 1.0)

    def merit(self, mu: float) -> float:
        we, wi = self.weights(mu)
        return float(self.r @ self.r + we @ np.abs(self.h) + wi @ np.maximum(self.g, 0.0))

    def model(self, dx: np.ndarray, mu: float) -> float:
        we, wi = self.weights(mu)
        r = self.r + self.J @ dx
        return float(r @ r + we @ np.abs(self.h + self.A @ dx) + wi @ np.maximum(self.g + self.G @ dx, 0.0))

    def violation(self) -> float:
        v = [np.abs(self.h[self.ke]), np.maximum(self.g[self.ki], 0.0)]
        return float(max((x.max() for x in v if x.size), default=0.0))


@dataclass
class SCOResult:
    """Per-problem outcome of `SCOSolver.solve` (B problems).

    Attributes:
        traj: (B, T, n) final trajectories.
        status: (B,) long, `Status` values.
        iterations: (B,) accepted SQP steps.
        qp_solves: (B,) QPs solved.
        merit: (B,) final merit (at the final mu).
        violation: (B,) largest constraint violation.
        mu: (B,) final penalty coefficient.
        history: per problem, the merit after each accepted step (the first entry: the start).
        steps: per problem, `(trust box s, mu)` of each accepted step, in order (to replay the
            accepted iterations, e.g. for `backward="unroll"`).
        init: (B, T, n) the initial trajectories.
        rows: per term, its `Rows` at the final trajectories (the whole batch).
        multipliers: per term, `(R,)` multipliers of those rows from the final QP (zeros for
            cost terms); sign convention of the Lagrangian `f + λᵀ c` (λ >= 0 for active `g <= 0`).
        timings: seconds spent in term evaluation, QP solves, and in all.
    """

    traj: Tensor
    status: Tensor
    iterations: Tensor
    qp_solves: Tensor
    merit: Tensor
    violation: Tensor
    mu: Tensor
    history: list
    steps: list
    init: Tensor
    rows: list
    multipliers: list
    timings: dict


class SCOSolver:
    """The batched SCO loop. Stateless between calls except the settings."""

    def __init__(self, settings: SCOSettings | None = None):
        self.settings = settings or SCOSettings()

    # ------------------------------------------------------------------ convexification
    def _linearize(self, problem: Problem, terms: list[Term], free: Tensor):
        """Rows of every term at the trajectories assembled from `free (B, F, n)`; per-problem `_Lin`s."""
        traj = problem.assemble(free)
        B, T, n = traj.shape
        times = problem.free_times
        F = len(times)
        N = F * n
        all_rows = [term.linearize(traj, problem) for term in terms]
        blocks = {"cost": [], "eq": [], "ineq": []}  # per kind: (term index, dense (R, N), rows of each problem, values)
        for ti, (term, rows) in enumerate(zip(terms, all_rows)):
            R = len(rows)
            dense = torch.zeros(R, T, n, dtype=torch.float64)
            if R:
                tt = rows.time.cpu()
                dense.index_put_((torch.arange(R)[:, None].expand_as(tt), tt), rows.jac.detach().double().cpu(), accumulate=True)
            dense = dense[:, times].reshape(R, N).numpy()
            batch = rows.batch.cpu().numpy()
            # rows on fixed waypoints only (e.g. a collision row at the start) are constants: left out
            keep = np.flatnonzero(np.any(dense != 0, axis=1))
            keep = keep[np.argsort(batch[keep], kind="stable")]  # grouped by problem, row order kept
            per_b = np.split(keep, np.cumsum(np.bincount(batch[keep], minlength=B))[:-1])
            blocks[term.kind].append((ti, dense, per_b, rows.value.detach().double().cpu().numpy()))
        lins = []
        empty = np.zeros((0, N))
        for b in range(B):
            parts = {}
            for kind, items in blocks.items():
                mats, vals, coeffs, cons, src = [], [], [], [], []
                for ti, dense, per_b, value in items:
                    sel = per_b[b]
                    mats.append(dense[sel])
                    vals.append(value[sel])
                    coeffs.append(np.full(sel.size, terms[ti].coeff))
                    cons.append(np.full(sel.size, terms[ti].constraint))
                    src.append((ti, sel))
                parts[kind] = (
                    np.concatenate(mats) if mats else empty,
                    np.concatenate(vals) if vals else np.zeros(0),
                    np.concatenate(coeffs) if coeffs else np.zeros(0),
                    np.concatenate(cons) if cons else np.zeros(0, dtype=bool),
                    src,
                )
            c, e, i = parts["cost"], parts["eq"], parts["ineq"]
            lins.append(_Lin(c[0], c[1], e[0], e[1], e[2], e[3], i[0], i[1], i[2], i[3], e[4], i[4]))
        return lins, all_rows

    # ------------------------------------------------------------------ the QP
    @staticmethod
    def _qp(lin: _Lin, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, s: float, mu: float, cap: int = 0) -> QPProblem:
        """The ℓ1 QP of one problem; inequality rows padded with inactive rows up to `cap`, so that
        a slot keeps its dimensions across iterations and proxsuite can warm-start it."""
        N = lin.J.shape[1]
        re = lin.A.shape[0]
        we, wi = lin.weights(mu)
        G, gv = lin.G, lin.g
        if G.shape[0] < cap:  # padding: 0 dx - t <= 1, never active
            pad = cap - G.shape[0]
            G = np.vstack([G, np.zeros((pad, N))])
            gv = np.concatenate([gv, -np.ones(pad)])
            wi = np.concatenate([wi, np.ones(pad)])
        ri = G.shape[0]
        nv = N + ri + 2 * re
        H = np.zeros((nv, nv))
        H[:N, :N] = 2.0 * lin.J.T @ lin.J
        g = np.concatenate([2.0 * lin.J.T @ lin.r, wi, we, we])
        C = np.zeros((ri, nv))
        C[:, :N] = G
        C[:, N : N + ri] = -np.eye(ri)
        A = np.zeros((re, nv))
        A[:, :N] = lin.A
        A[:, N + ri : N + ri + re] = -np.eye(re)
        A[:, N + ri + re :] = np.eye(re)
        lbox = np.concatenate([np.maximum(lo - x, -s), np.zeros(ri + 2 * re)])
        ubox = np.concatenate([np.minimum(hi - x, s), np.full(ri + 2 * re, _SLACK_MAX)])
        lbox[:N] = np.minimum(lbox[:N], ubox[:N])  # a start outside the limits must not make it infeasible
        # objective scaled so that the largest penalty weight is 1: with weights up to mu * coeff
        # = 2e4, proxsuite declared feasible ℓ1 QPs primal infeasible (measured); the minimizer is
        # unchanged and the multipliers are scaled back by `scale` (SCOSolver._unscale)
        scale = max(1.0, float(np.max(np.concatenate([wi, we, [1.0]]))))
        H /= scale
        g /= scale
        return QPProblem(H=H, g=g, lbox=lbox, ubox=ubox, A=A if re else None, b=-lin.h if re else None,
                         C=C if ri else None, l=np.full(ri, -_INF) if ri else None, u=-gv if ri else None)

    @staticmethod
    def _solve_qps(solver: BatchQPSolver, qps: list, slots: list) -> list:
        """Solve warm-started with proxsuite; a QP that fails is solved again cold, then by an
        interior-point solver through qpsolvers (Clarabel, else OSQP) if one is installed.

        Measured on MotionBenchMaker problems: proxsuite 0.8 returns false primal-infeasibility
        verdicts on some of these (feasible by construction) ℓ1 QPs, warm and cold, mostly
        once the trust region is small; Clarabel solves them.
        """

        results = solver.solve(qps, slots=slots)
        retry = [i for i, r in enumerate(results) if not r.solved]
        if retry:
            solver.reset([slots[i] for i in retry])
            for i, r in zip(retry, solver.solve([qps[i] for i in retry], slots=[slots[i] for i in retry])):
                results[i] = r
        retry = [i for i, r in enumerate(results) if not r.solved]
        fallback = [name for name in ("clarabel", "osqp") if name in available_solvers()]
        if retry and fallback:
            st = solver.settings
            opts = settings_options(fallback[0], st.eps_abs, st.eps_rel, st.max_iter)
            for i in retry:
                results[i] = solve_qpsolvers(qps[i], fallback[0], **opts)
        return results

    # ------------------------------------------------------------------ the loop
    def solve(self, problem: Problem, terms: list[Term], init: Tensor, status: Tensor | None = None) -> SCOResult:
        """Optimize every problem of the batch from `init (B, T, n)`.

        Args:
            problem: the batch of problems.
            terms: cost and constraint terms.
            init: (B, T, n) initial trajectories (their start and fixed end are overwritten).
            status: optional (B,) initial statuses; problems not RUNNING are left as they are.
        """
        st = self.settings
        t_all = time.perf_counter()
        timings = {"terms": 0.0, "qp": 0.0}
        B, T, n = init.shape
        robot = problem.robot
        X = problem.free_part(init).detach().clone()  # (B, F, n)
        F = X.shape[1]
        N = F * n
        lo = np.tile(robot.lower.detach().double().cpu().numpy(), F)  # (N,)
        hi = np.tile(robot.upper.detach().double().cpu().numpy(), F)
        stat = np.full(B, int(Status.RUNNING)) if status is None else status.cpu().numpy().astype(int).copy()
        s = np.full(B, st.trust_box_size)
        mu = np.full(B, st.initial_merit_coeff)
        iters = np.zeros(B, dtype=int)
        nqp = np.zeros(B, dtype=int)
        increases = np.zeros(B, dtype=int)
        cap = np.zeros(B, dtype=int)

        t0 = time.perf_counter()
        lins, _ = self._linearize(problem, terms, X)
        timings["terms"] += time.perf_counter() - t0
        merit = np.array([lin.merit(m) for lin, m in zip(lins, mu)])
        history = [[float(m)] for m in merit]
        accepted = [[] for _ in range(B)]
        solver = BatchQPSolver(st.qp)

        def inner_converged(b: int) -> None:
            if lins[b].violation() <= st.cnt_tolerance:
                stat[b] = Status.CONVERGED
            elif increases[b] >= st.max_merit_increases:
                stat[b] = Status.PENALTY_LIMIT
            else:
                mu[b] *= st.merit_increase_ratio
                increases[b] += 1
                s[b] = max(s[b], st.min_trust_box_size / st.trust_shrink_ratio * 1.5)
                merit[b] = lins[b].merit(mu[b])

        for b in range(B):
            if stat[b] == Status.RUNNING and st.max_iter == 0:
                stat[b] = Status.ITERATION_LIMIT
        while True:
            act = [b for b in range(B) if stat[b] == Status.RUNNING]
            if not act:
                break
            Xn = X.detach().double().cpu().numpy().reshape(B, N)
            for b in act:  # row capacity per slot: grows in steps of 16, never shrinks
                cap[b] = max(cap[b], -(-lins[b].G.shape[0] // 16) * 16)
            qps = [self._qp(lins[b], Xn[b], lo, hi, s[b], mu[b], cap[b]) for b in act]
            t0 = time.perf_counter()
            results = self._solve_qps(solver, qps, act)
            timings["qp"] += time.perf_counter() - t0
            cand, steps, approx = [], [], []
            for b, res in zip(act, results):
                nqp[b] += 1
                if not res.solved:
                    stat[b] = Status.QP_FAILED
                    continue
                dx = res.x[:N]
                improve = merit[b] - lins[b].model(dx, mu[b])
                if improve < st.min_approx_improve or improve / max(abs(merit[b]), 1e-300) < st.min_approx_improve_frac:
                    inner_converged(b)
                    continue
                cand.append(b)
                steps.append(dx)
                approx.append(improve)
            if not cand:
                continue
            idx = torch.tensor(cand)
            step = torch.tensor(np.stack(steps)).reshape(len(cand), F, n).to(X)
            Xc = X[idx] + step
            t0 = time.perf_counter()
            new_lins, _ = self._linearize(problem.select(idx.to(X.device)), terms, Xc)
            timings["terms"] += time.perf_counter() - t0
            for k, b in enumerate(cand):
                new_merit = new_lins[k].merit(mu[b])
                ratio = (merit[b] - new_merit) / approx[k]
                if ratio > st.improve_ratio_threshold:
                    X[b] = Xc[k]
                    lins[b] = new_lins[k]
                    merit[b] = new_merit
                    history[b].append(float(new_merit))
                    accepted[b].append((float(s[b]), float(mu[b])))
                    s[b] *= st.trust_expand_ratio
                    iters[b] += 1
                    if iters[b] >= st.max_iter:
                        stat[b] = Status.ITERATION_LIMIT
                else:
                    s[b] *= st.trust_shrink_ratio
                    if s[b] < st.min_trust_box_size:
                        inner_converged(b)

        # the final convexification and QP at the solution: rows and multipliers for the backward pass
        t0 = time.perf_counter()
        lins, rows = self._linearize(problem, terms, X)
        timings["terms"] += time.perf_counter() - t0
        Xn = X.detach().double().cpu().numpy().reshape(B, N)
        qps = [self._qp(lins[b], Xn[b], lo, hi, max(s[b], st.min_trust_box_size), mu[b], cap[b]) for b in range(B)]
        t0 = time.perf_counter()
        final = self._solve_qps(solver, qps, list(range(B)))
        timings["qp"] += time.perf_counter() - t0
        multipliers = [torch.zeros(len(r), dtype=torch.float64) for r in rows]
        for b, res in enumerate(final):
            if not res.solved:
                continue
            scale = max(1.0, float(np.max(np.concatenate([*lins[b].weights(mu[b]), [1.0]]))))  # see _qp
            for src, lam in ((lins[b].src_e, res.y * scale), (lins[b].src_i, res.z * scale)):
                offset = 0
                for ti, sel in src:
                    multipliers[ti][torch.as_tensor(sel)] = torch.as_tensor(lam[offset : offset + sel.size])
                    offset += sel.size
        timings["total"] = time.perf_counter() - t_all
        dev, dt = init.device, init.dtype
        return SCOResult(
            traj=problem.assemble(X).detach(),
            status=torch.as_tensor(stat, device=dev),
            iterations=torch.as_tensor(iters, device=dev),
            qp_solves=torch.as_tensor(nqp, device=dev),
            merit=torch.tensor([lin.merit(m) for lin, m in zip(lins, mu)], dtype=dt, device=dev),
            violation=torch.tensor([lin.violation() for lin in lins], dtype=dt, device=dev),
            mu=torch.as_tensor(mu, dtype=dt, device=dev),
            history=history,
            steps=accepted,
            init=init.detach(),
            rows=rows,
            multipliers=[m.to(dtype=dt, device=dev) for m in multipliers],
            timings=timings,
        )
