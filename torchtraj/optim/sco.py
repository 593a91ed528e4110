"""TrajOpt's sequential convex optimization (ℓ1 penalty, trust region), batched over problems.

Per problem (Schulman et al. 2014, §III, Algorithm 1), with merit
`f(x) + mu * sum|h(x)| + mu * sum max(g(x), 0)`:

    repeat (penalty loop, at most `max_merit_increases` times):
        repeat (SQP loop, at most `max_iter` accepted steps in all):
            convexify at x: quadratic costs exact / Gauss-Newton, h and g linearized
            repeat (trust-region loop):
                solve the QP in the box |dx| <= s (and the joint limits)     (torchtraj.optim.l1qp)
                model improvement < min_approx_improve        -> inner loop converged
                ratio = true improvement / model improvement
                ratio > improve_ratio_threshold: accept x += dx, s *= trust_expand; break
                else s *= trust_shrink; s < min_trust_box  -> inner loop converged
                (retry_clipped: the next tries are dx clipped to the shrunken boxes, without a QP)
        constraints violated by at most cnt_tolerance -> CONVERGED, else mu *= merit_increase_ratio

Each problem runs this as a state machine (`_Start`: its x, s, mu, phase and status) whose named
transitions are `_accept`, `_shrink`, `_inner_converged` (-> `_raise_penalty` or `_finish`) and
`_finish`. One global step advances every running problem by one QP; all QPs of a step are
solved together (`BatchQPSolver`, proxsuite `solve_in_parallel`, each warm-started from its
previous solve) and all candidate points of a step are evaluated together (one batched call per
term). Finished problems leave the loop.

One change to TrajOpt's trust-region loop (`SCOSettings.retry_clipped`, on by default): a rejected
step is tried again clipped to the shrunken box (and the joint limits), a point that needs a
convexification but no QP, and again clipped to the next smaller box while it is refused; a QP at
the same point is solved again only once the model predicts (almost) nothing for the clipped step.
The ℓ1 QPs are nearly bang-bang (a third of the step's variables on the box), so the clipped step
is close to the smaller box's QP solution: each clipped step that passes is a QP saved, each one
refused a convexification that the smaller box's QP step would have needed too.

Three additions to TrajOpt's loop, all off when `solve` gets no `check` (and `abandon_after=0`):

- First-feasible stop. A start whose point satisfies the model's constraints (violation <=
  cnt_tolerance) is a *candidate*; `check` (the planner passes the exact validator) judges the
  candidates of each step together. The first point that passes is kept; the start then
  *polishes* (goes on minimizing the costs) for at most `polish_iters` accepted steps, and its
  final point is checked again: if it fails, the start goes back to the kept point. A start that
  stops before convergence gets `Status.FEASIBLE` (its point is valid but not a KKT point).
- Racing: starts with the same `group` (the starts of one planning problem) stop as
  `Status.CANCELLED` as soon as one of them passes the check (or, with `race_grace`, once they
  have not passed it within that many more QPs).
- Abandonment: a start that has not passed the check and whose constraint violation has not
  halved within its last `abandon_after` iterations (a refused clipped retry counting
  `retry_weight` of one) stops as `Status.ABANDONED` (measured on MBM: half of all QPs went to
  starts that never became feasible); so does one whose violation made no progress at all (no new
  lowest value, by `STALL_GAIN`) within its last `stall_after` iterations (off by default), one
  whose violation has not changed at all in its first `stuck_after` iterations (it never moved off
  its initial trajectory), or one that would raise its penalty for the `abandon_raises`-th time
  (off by default).

Two refinements of the first: `check_violation` also makes points the model calls nearly
feasible candidates (for a check that is the whole acceptance test behind a conservative model;
a refused one is re-checked only after its violation halved), and `polish_tol` ends the polish
at the first accepted step that gains less than that fraction of the merit (`polish_rejects` at
its k-th rejected step; `polish_shrink_ratio` is its trust box factor on a rejection). `SCOResult.work`
counts, per problem, the QPs, convexifications, checks and accepted steps of the search to the
first valid point, of the polish after it, and of the attempts that failed.

Nothing depends on wall time or on the other problems of the batch: every decision of a problem
(steps accepted, checks, stops) uses its own numbers only. Results are reproducible to rounding,
not bitwise: proxsuite's solutions of one QP vary by up to ~1e-11 between runs (Eigen's
alignment-dependent vector paths, `torchtraj.optim.qp.proxsuite_batch`), and batched torch
operations may round differently at other batch sizes. A start stopped before convergence
(`Status.FEASIBLE`) does not contract these differences the way convergence does: repeated calls
returned points up to 2.8e-6 rad apart (measured). tests/test_sco.py and tests/test_planner.py
check that statuses, steps, QP counts and chosen seeds are identical and trajectories agree to 1e-5.
"""
from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import torch
from torch import Tensor

from torchtraj.optim.l1qp import Convexification, build_l1qp
from torchtraj.optim.problem import Problem
from torchtraj.optim.qp import (
    BatchQPSolver,
    QPSettings,
    available_solvers,
    settings_options,
    solve_qpsolvers,
)
from torchtraj.optim.terms import Term

__all__ = ["Status", "SCOSettings", "SCOResult", "SCOSolver"]


# the relative decrease of a start's lowest violation that counts as progress for `stall_after`
STALL_GAIN = 0.01


# a constraint row with a zero Jacobian on the free waypoints is kept only while violated by more
# than this (rows relaxed to a fixed pose's clearance sit at 0 up to round-off: left out as before)
_STUCK_ROW_TOL = 1e-9


class Status(enum.IntEnum):
    """Outcome of one problem (or one start of a multi-start problem)."""

    CONVERGED = 0  # constraints satisfied, model improvement below tolerance
    ITERATION_LIMIT = 1  # max_iter reached
    PENALTY_LIMIT = 2  # constraints still violated after max_merit_increases penalty increases
    QP_FAILED = 3  # a convex subproblem could not be solved
    INVALID_START = 4  # the start is outside the joint limits or in collision
    INVALID_GOAL = 5  # the goal is outside the joint limits or in collision
    RUNNING = 6  # internal to `SCOSolver.solve` (the input value "to be solved"); never returned
    FEASIBLE = 7  # stopped at a point that passed `check`, before convergence (polish budget spent)
    ABANDONED = 8  # no progress toward feasibility within `abandon_after` QPs
    CANCELLED = 9  # another start of the same group passed `check` first
    # a spare row, held for `solve`'s refill (input only): it runs no QP until a refill gives it an
    # initial trajectory; returned only for a spare row that no refill used
    WAITING = 10


# TrajOpt's constants, from joschu/trajopt src/sco/optimizers.cpp (BasicTrustRegionSQP's
# parameter defaults, the code of Schulman et al. 2014; the same values in tesseract's
# trajopt_sco BasicTrustRegionSQPParameters and trajopt_sqp SQPParameters): improve_ratio_threshold 0.25, min_trust_box_size 1e-4,
# min_approx_improve 1e-4, min_approx_improve_frac -inf, max_iter 50, trust_shrink_ratio 0.1,
# trust_expand_ratio 1.5, cnt_tolerance 1e-4, max_merit_coeff_increases 5,
# merit_coeff_increase_ratio 10, initial_merit_error_coeff 10, initial trust_box_size 1e-1.
@dataclass(frozen=True)
class SCOSettings:
    """TrajOpt's defaults (Schulman et al. 2014, trajopt/sco/optimizers.cpp), plus the stopping rules.

    Attributes (TrajOpt's): max_iter, max_merit_increases, initial_merit_coeff,
        merit_increase_ratio, trust_box_size, trust_expand_ratio, trust_shrink_ratio,
        min_trust_box_size, min_approx_improve, min_approx_improve_frac,
        improve_ratio_threshold, cnt_tolerance (see the module docstring).
    Attributes (this package's):
        polish_iters: accepted steps a start may take after its first point that passed `check`
            (smoothing the path), before it stops with `Status.FEASIBLE`; None: no budget (it
            polishes to convergence, within max_iter). `Planner` uses 10 for None with
            ``backward="none"`` (the adjoint is exact at a KKT point only).
        abandon_after: a start that has not passed `check` stops (`Status.ABANDONED`) when its
            constraint violation has not halved within its last `abandon_after` iterations (QPs
            and the clipped retries of `retry_clipped`, a refused retry counting `retry_weight`
            of one); 0: never (and then no stall rule either).
        stall_after: ... and also when its violation has made no progress at all within its last
            `stall_after` QPs (its lowest value not lowered by `STALL_GAIN` of itself); 0: off.
        refill_stall_after: the same stall rule for the starts a `solve` refill gave (the later
            initial trajectories of a problem whose first ones stopped without a valid point);
            where both apply, the smaller positive one counts; 0 or None: off (`Planner` uses
            `torchtraj.planner.REFILL_STALL_AFTER` for None in its racing calls).
        abandon_raises: a start that has not passed `check` also stops (`Status.ABANDONED`) where
            it would raise its penalty for the abandon_raises-th time (its trust box collapsed that
            often at a point the model calls infeasible); 0 or None: off (and with abandon_after=0).
            Exempt: the starts a `solve` refill gives with stall False (`Planner`: the roadmap's
            paths). `Planner` uses `torchtraj.planner.ABANDON_RAISES` for None in its racing calls.
        race_grace: QPs the other searching starts of a group may still run after one of its starts
            passed `check`, if their costs (the merit without the constraint rows) are lower than
            the passing point's; one that passes within them is kept too (and polishes), the others
            stop as `Status.CANCELLED`; 0 or None: they all stop at once (`Planner` uses
            `torchtraj.planner.RACE_GRACE` for None in its racing calls).
        polish_tol: a polishing start also stops (`Status.FEASIBLE`) after an accepted step that
            lowered its merit by less than this fraction of the merit (diminishing returns); 0: off.
        polish_shrink_ratio: the trust box factor of a rejected step while polishing (after the
            first point that passed `check`); None: trust_shrink_ratio, as in the search.
        polish_rejects: a polishing start also stops (`Status.FEASIBLE`, at its last accepted
            point) at its this-many-th rejected step (a QP and a convexification that gained
            nothing); None: no such limit.
        retry_clipped: after a rejected step, the trust box shrinks as in TrajOpt's loop, but the
            next try is that step clipped to the shrunken box (and the joint limits), without a QP,
            accepted by the same ratio test (its model improvement as the prediction); a refused
            clipped step shrinks the box again and is clipped again. A QP is solved at the same
            point again only once the model predicts less than min_approx_improve for the clipped
            step (then in the current box). The clipped step is feasible for the smaller box's ℓ1 QP
            and, the QPs being nearly bang-bang, close to its solution; False: TrajOpt's loop (a QP
            after every rejection).
        stuck_after: a start that has not passed `check` also stops (`Status.ABANDONED`) after
            this many iterations (counted as in `abandon_after`) in which its violation has not
            changed at all, by `STALL_GAIN` of its value after its first iteration, up or down:
            it never moved off a violated initial trajectory. Exempt: patient starts (as for
            `abandon_raises`), model-feasible ones; 0: off (and with abandon_after=0).
        retry_weight: what a refused clipped retry counts for in the windows of `abandon_after`
            and of the stall rules, a QP or an accepted retry (a step) counting 1. A refused retry
            costs a convexification where a QP iteration costs a QP and a convexification (about
            half the work), and the refused retries of one rejection follow each other down the
            shrinking boxes where TrajOpt's loop solves one QP per box; 1: every iteration counts
            1 (the rule of `retry_clipped` before this setting).
        check_violation: a searching start's point is a candidate for `check` when the model's
            largest constraint violation there is at most this (None: cnt_tolerance, a point the
            model calls feasible); after a failed check, its next candidate must have at most
            half the violation of the refused point (or be model-feasible). For a check that is
            the whole acceptance test of a conservative model (the planner's exact validator
            behind the sphere cover), see `Planner`.
        qp: the `QPSettings` of the QP layer.
    """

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
    polish_iters: Optional[int] = None
    abandon_after: int = 10
    # off by default. Measured with the planner's defaults on MBM, 25 problems per family, side by
    # side with main: stall_after=5 cut the global SCO steps per call (box 44 -> 27, cage 44 -> 32,
    # numbers 1..49) and the QPs per problem (cage 28.6 -> 24.6) at the same successes, but the
    # first pair of more problems stopped unsolved, so more of them paid for the roadmap seed
    # (box 51..99: a call 8.7 -> 10.7 s; table_under_pick 10.4 -> 10.0 s): a time gain only where the
    # roadmap is cheap. See planner.REFILL_WIDTH.
    stall_after: int = 0
    # the stall rule (as stall_after) for the starts a refill gave (a problem's later seeds); None:
    # off here, the planner's racing calls use planner.REFILL_STALL_AFTER for None
    refill_stall_after: Optional[int] = None
    # None: off here; the planner's racing calls use planner.ABANDON_RAISES for None
    abandon_raises: Optional[int] = None
    check_violation: Optional[float] = None
    # None: 0 here; the planner's racing calls use planner.RACE_GRACE for None
    race_grace: Optional[int] = None
    polish_tol: float = 0.0
    # None (trust_shrink_ratio, TrajOpt's 0.1) by default. Measured with the planner's defaults on
    # MBM box, cage, bookshelf_small (10 problems each, numbers 1..49; QPs per problem and median /
    # mean path of the successes, the same 28 of 30 valid): None 22.5 QPs, 4.97 / 5.17 rad; 0.3:
    # 24.2, 4.98 / 5.04; 0.5: 27.7, 4.79 / 4.94 (polish QPs box 6.4 -> 14.5, SCO steps per call box
    # 15 -> 22, bookshelf_small 31 -> 40). With 0.1 about 40% of the polish QPs are rejected steps
    # and the step after one is 10x smaller, so polish_tol mostly ends the polish there; ending the
    # polish at its first rejected step instead gave 18.5 QPs, 4.99 / 5.35 rad.
    polish_shrink_ratio: Optional[float] = None
    # None (no limit) by default; measured with polish_shrink_ratio above
    polish_rejects: Optional[int] = None
    # True by default. Measured with the planner's defaults on MBM box, cage, bookshelf_small,
    # table_under_pick (10 problems each, numbers 1..49), base TrajOpt's loop: QPs per problem 20.0 ->
    # 15.2, convexifications 22.9 -> 23.0, proxsuite iterations 0.83x, cage/0001 solved (39 -> 40 of
    # 40). One clipped try per rejection (then the QP of the smaller box): 16.5 QPs, 23.7
    # convexifications (after a refused clipped step that QP's step passed in 27% of the cases). Of
    # the first clipped tries 55% passed (21% where the shrunken box was below 2e-3, the trust box
    # collapsing at an infeasible point); not trying there gave 17.2 QPs at the same convexifications.
    # Confirmed, all 7 families x 10 against TrajOpt's loop: 1..49 69 -> 70 valid, QPs 14.6 -> 11.0,
    # convexifications 17.1 -> 17.0, median path 4.711 -> 4.720 rad (mean 4.845 -> 4.805); 51..99 70 -> 70,
    # QPs 15.1 -> 11.2, convexifications 17.6 -> 17.8, median path 4.537 -> 4.542 (mean 4.652 -> 4.627);
    # proxsuite iterations 0.82-0.84x, its CPU time 0.8x (the QPs saved were the cheaper re-solves).
    retry_clipped: bool = True
    # 0.5 by default (the work of a refused retry, a convexification, against a QP iteration's QP and
    # convexification). Counting every iteration 1 (1.0) lost Fetch box/0001 (its starts ABANDONED; the
    # start that passes needs 17 QPs of slow progress). Measured with the planner's defaults on MBM, all
    # 7 families x 10, side by side with 1.0: 1..49 70 -> 70 valid, QPs per problem 10.99 -> 11.26
    # (failed attempts 5.07 -> 5.31), median path 4.736 -> 4.736 rad; 51..99 70 -> 70, 11.24 -> 11.54
    # (5.57 -> 5.89), 4.542 -> 4.542; Fetch box 2/3 -> 3/3. Every clipped retry at 0.5 (accepted ones
    # too): 1..49 11.59 QPs; counting QPs only (the retries 0, last session, on main): 12.3 QPs.
    retry_weight: float = 0.5
    # 4 by default. Many starts that never pass never move: on MBM (the planner's defaults, all 7
    # families x 10, numbers 1..49) 28 starts were ABANDONED after 7.9 QPs each on average, 13 of them
    # with a violation unchanged to 1% from their first QP on (the trust box collapsing at the initial
    # trajectory), while every start that passed `check` after more than one QP had changed its
    # violation within its first 3. Side by side with 0 (off): 1..49 70 -> 70 valid, QPs per problem
    # 11.26 -> 9.84 (failed attempts 5.31 -> 3.77), convexifications 17.5 -> 15.1, median path 4.736 ->
    # 4.736 rad (69 of 70 paths the same); 51..99 70 -> 70, 11.54 -> 9.43 (5.89 -> 3.94), 4.542 ->
    # 4.542; roadmap calls 18 -> 19 and 19 -> 22 (pairs that stop sooner reach the roadmap seed more
    # often); Fetch box 3/3, 36.0 -> 28.0 QPs per problem. User CPU of one run each, 51..99, load ~3.5:
    # main 00ff7be 44.5 s, 4: 43.2 s, 6: 44.4 s, 0: 54.2 s. stuck_after=6: 1..49 10.27 QPs, 18 roadmap
    # calls; 51..99 10.13 QPs, 20 roadmap calls, the same successes.
    stuck_after: int = 4
    # eps_*_inf: the ℓ1 QPs are feasible by construction; proxsuite's default 1e-4 gave false
    # primal-infeasibility verdicts on them (measured), so the detection is made strict.
    # warm_start="primal_dual": `update()` + previous result keeps the final proximal parameters
    # and took more iterations than a cold start on these QPs (benchmarks/qp.py)
    # Measured (s5, the planner's own QP sequence, box + cage, 3 problems each: 206 QPs, ~78
    # variables and ~8 rows after the presolve, replayed, CPU time): 2.2-3.0 ms and 21.5 iterations
    # per QP median, about 0.1 ms an iteration; no proxsuite setting tried lowered it: eps_abs 1e-6,
    # check_duality_gap off, warm_start "previous", default_rho 1e-4, default_mu_in 1e-2,
    # compute_preconditioner off, nb_iterative_refinement 2, the objective rescaled (x sqrt(scale),
    # unscaled, x10, x0.1) all within +-10% (noise) or slower; default_mu_in 1 and mu_update_factor
    # 0.01 5-15x slower; "none" (cold) 1.6x slower. OSQP (polish on, presolved QPs): 3-7 ms, and
    # 22-35% unsolved at eps_abs 1e-5..1e-7. (s7) What did pay: written warm starts pass leftover
    # multipliers as zeros (`QPSettings.warm_dual_tol`, default): proxsuite adds every nonzero one to
    # its factorization; 0.85x proxsuite CPU, floor from the exact solution 1.36 -> 0.86 ms per QP.
    qp: QPSettings = field(default_factory=lambda: QPSettings(backend="dense", eps_abs=1e-7, num_threads=1,
                                                              warm_start="primal_dual",
                                                              eps_primal_inf=1e-8, eps_dual_inf=1e-8))

    def __post_init__(self):
        for name in ("max_iter", "max_merit_increases", "polish_iters", "abandon_after", "stall_after",
                     "refill_stall_after", "polish_rejects", "abandon_raises", "race_grace", "stuck_after"):
            if getattr(self, name) is not None and int(getattr(self, name)) < 0:
                raise ValueError(f"SCOSettings.{name}: expected >= 0, got {getattr(self, name)}")
        if not (np.isfinite(self.polish_tol) and self.polish_tol >= 0):
            raise ValueError(f"SCOSettings.polish_tol: expected a finite number >= 0, got {self.polish_tol}")
        if self.check_violation is not None and not self.check_violation >= 0:
            raise ValueError(f"SCOSettings.check_violation: expected None or >= 0, got {self.check_violation}")
        for name in ("initial_merit_coeff", "trust_box_size", "min_trust_box_size", "cnt_tolerance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SCOSettings.{name}: expected > 0, got {getattr(self, name)}")
        if not (np.isfinite(self.retry_weight) and self.retry_weight > 0):
            raise ValueError(f"SCOSettings.retry_weight: expected a finite number > 0, got {self.retry_weight}")
        if self.polish_rejects is not None and int(self.polish_rejects) < 1:
            raise ValueError(f"SCOSettings.polish_rejects: expected None or >= 1, got {self.polish_rejects}")
        if self.polish_shrink_ratio is not None and not 0 < self.polish_shrink_ratio < 1:
            raise ValueError(f"SCOSettings.polish_shrink_ratio: expected None or in (0, 1), got {self.polish_shrink_ratio}")
        if not 0 < self.trust_shrink_ratio < 1 or not self.trust_expand_ratio >= 1:
            raise ValueError("SCOSettings: expected 0 < trust_shrink_ratio < 1 <= trust_expand_ratio")


@dataclass
class SCOResult:
    """Per-problem outcome of `SCOSolver.solve` (B problems).

    Attributes:
        traj: (B, T, n) final trajectories (for a start that passed `check`: a point that passed).
        status: (B,) long, `Status` values.
        iterations: (B,) accepted SQP steps leading to `traj` (= len(steps[b])).
        qp_solves: (B,) QPs solved by that problem (all its trust-region attempts, without the
            final QP at the solution), of its last initial trajectory.
        qp_solves_all: (B,) QPs of all its initial trajectories (with `refill`).
        attempts: (B,) initial trajectories it ran (1 + refills).
        merit: (B,) final merit (at the final mu).
        violation: (B,) largest constraint violation.
        mu: (B,) final penalty coefficient.
        trust: (B,) final trust box (at least min_trust_box_size; the box of the final QP).
        valid: (B,) bool: `traj` passed `check` (all False without a check).
        checks: (B,) long: how many points of the problem were given to `check`.
        history: per problem, the merit after each accepted step (the first entry: the start).
        steps: per problem, `(trust box s, mu)` of each accepted step, in order (to replay the
            accepted iterations, e.g. for `backward="unroll"`); `(s, mu, c)` for a step that was the
            solution of the QP in box s clipped to box c (`SCOSettings.retry_clipped`).
        init: (B, T, n) the initial trajectories (the last one of a refilled problem).
        rows: per term, its `Rows` at the final trajectories (the whole batch); [] when
            `solve(final=False)` (then `SCOSolver.at_solution` computes them).
        multipliers: per term, `(R,)` multipliers of those rows from the final QP (zeros for
            cost terms and for problems whose final QP was skipped, see `SCOSolver.solve`); sign
            convention of the Lagrangian `f + λᵀ c` (λ >= 0 for active `g <= 0`).
        timings: seconds: "terms" (term evaluation), "qp_build", "qp" (solves), "check",
            "total".
        work: per problem, counts of what its initial trajectories cost, split by where it went
            (`WORK_KEYS`: "<what>_<where>" with what in qps, lins (convexifications), checks and
            where in "search" (the attempt that passed `check`, up to its first passing point),
            "polish" (the same attempt after it), "failed" (attempts that never passed: abandoned,
            cancelled, limits, refused)); `(B,)` long tensors.
        retries: (B,) long: clipped steps tried instead of a QP (`SCOSettings.retry_clipped`) by its
            last initial trajectory; an SCO iteration is a QP or such a retry.
    """

    traj: Tensor
    status: Tensor
    iterations: Tensor
    qp_solves: Tensor
    qp_solves_all: Tensor
    attempts: Tensor
    merit: Tensor
    violation: Tensor
    mu: Tensor
    trust: Tensor
    valid: Tensor
    checks: Tensor
    history: list
    steps: list
    init: Tensor
    rows: list
    multipliers: list
    timings: dict
    work: dict = field(default_factory=dict)
    retries: Optional[Tensor] = None


WORK_KEYS = tuple(f"{w}_{p}" for w in ("qps", "lins", "checks", "steps") for p in ("search", "polish", "failed"))


def _window(weights: list, k: float) -> int:
    """Start index of the shortest suffix of ``weights`` whose sum reaches ``k`` (the last `k`
    iterations of an abandonment window, `SCOSettings.retry_weight`); 0 where none leaves an earlier
    entry to compare with (with weights of 1: ``len(weights) - k`` once ``len(weights) > k``)."""
    acc = 0.0
    for i in range(len(weights) - 1, 0, -1):
        acc += weights[i]
        if acc >= k:
            return i
    return 0


def _tally(work: dict, b: int, p: "_Start") -> None:
    """Add start p's counts (one initial trajectory of row b) to `work` (lists per key)."""
    total = (p.qp_solves, p.lins, p.checks, len(p.steps))
    if p.kept is None:
        parts = {"failed": total}
    else:
        parts = {"search": p.at_kept, "polish": tuple(t - k for t, k in zip(total, p.at_kept))}
    for where, counts in parts.items():
        for what, c in zip(("qps", "lins", "checks", "steps"), counts):
            work[f"{what}_{where}"][b] += c


@dataclass
class _Start:
    """The loop state of one problem (one start)."""

    status: Status
    s: float  # trust box
    mu: float  # penalty coefficient
    lin: Optional[Convexification] = None  # convexification at the current point
    merit: float = 0.0
    increases: int = 0  # penalty increases so far
    qp_solves: int = 0
    cap: int = 0  # inequality rows of its QP slot (grows in steps of 16, never shrinks)
    history: list = field(default_factory=list)  # merit after each accepted step
    steps: list = field(default_factory=list)  # (s, mu) of each accepted step
    violations: list = field(default_factory=list)  # violation at the current point after each iteration
    weights: list = field(default_factory=list)  # each iteration's weight in the abandonment windows
    checked: bool = False  # the current point has been given to `check`
    checks: int = 0
    # the point that passed `check` (None while searching): (x (F, n), merit, len(steps), lin)
    kept: Optional[tuple] = None
    polish_left: int = 0
    lins: int = 0  # convexifications (term evaluations at a point) of this start
    refused: float = float("inf")  # model violation at its last point that failed `check`
    at_kept: tuple = (0, 0, 0, 0)  # (qp_solves, lins, checks, len(steps)) when its point first passed `check`
    refilled: bool = False  # given by a refill (`SCOSettings.refill_stall_after`)
    patient: bool = False  # given by a refill with stall False: exempt from `SCOSettings.abandon_raises`
    grace: Optional[int] = None  # QPs left to pass `check` once another start of its group passed
    rejects: int = 0  # rejected steps since its point first passed `check` (`SCOSettings.polish_rejects`)
    # `SCOSettings.retry_clipped`: (clipped step (N,), its model improvement, the rejected QP's box) to try next
    retry: Optional[tuple] = None
    retries: int = 0  # clipped steps tried (QP-free iterations)

    @property
    def running(self) -> bool:
        return self.status == Status.RUNNING


def _solve_qps(solver: BatchQPSolver, qps: list, slots: list) -> list:
    """Solve warm-started with proxsuite; a QP that fails is solved again cold, then by an
    interior-point solver through qpsolvers (Clarabel, else OSQP) if one is installed.

    Measured on MotionBenchMaker problems: proxsuite 0.8 returns false primal-infeasibility
    verdicts on some of these (feasible by construction) ℓ1 QPs, warm and cold, mostly
    once the trust region is small; Clarabel solves them. This path (`torchtraj.optim.qp.
    qpsolvers_backend`) is the production fallback of the SCO, not a comparison tool.
    """
    results = solver.solve(qps, slots=slots)
    retry = [i for i, r in enumerate(results) if not r.solved]
    if retry:
        solver.reset([slots[i] for i in retry])
        for i, r in zip(retry, solver.solve([qps[i] for i in retry], slots=[slots[i] for i in retry])):
            results[i] = r
    retry = [i for i, r in enumerate(results) if not r.solved]
    fallback = [name for name in ("clarabel", "osqp") if name in available_solvers()] if retry else []
    if retry and fallback:
        st = solver.settings
        opts = settings_options(fallback[0], st.eps_abs, st.eps_rel, st.max_iter)
        for i in retry:
            results[i] = solve_qpsolvers(qps[i], fallback[0], **opts)
    return results


class SCOSolver:
    """The batched SCO loop. Stateless between calls except the settings."""

    def __init__(self, settings: SCOSettings | None = None):
        self.settings = settings or SCOSettings()

    # ------------------------------------------------------------------ convexification
    @staticmethod
    def _linearize(problem: Problem, terms: list[Term], free: Tensor):
        """Rows of every term at the trajectories assembled from `free (B, F, n)`; per-problem
        `Convexification`s and the terms' `Rows`."""
        traj = problem.assemble(free)
        B, T, n = traj.shape
        times = problem.free_times
        N = len(times) * n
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
            value = rows.value.detach().double().cpu().numpy()
            # rows on fixed waypoints only (e.g. a collision row at the start) are constants: left out;
            # a violated constraint row that reaches a free waypoint stays even where its Jacobian is
            # zero there (a stationary point of the constraint: h = q² + 1 at q = 0), so the merit and
            # the violation see it and the loop cannot call the point feasible
            keep = np.any(dense != 0, axis=1)
            if term.kind != "cost" and R:
                violated = (value > _STUCK_ROW_TOL) if term.kind == "ineq" else (np.abs(value) > _STUCK_ROW_TOL)
                free_time = np.isin(rows.time.cpu().numpy(), np.asarray(times)).any(axis=1)
                keep |= violated & free_time
            keep = np.flatnonzero(keep)
            keep = keep[np.argsort(batch[keep], kind="stable")]  # grouped by problem, row order kept
            per_b = np.split(keep, np.cumsum(np.bincount(batch[keep], minlength=B))[:-1])
            blocks[term.kind].append((ti, dense, per_b, value))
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
            lins.append(Convexification(
                cost_jac=c[0], cost_res=c[1],
                eq_jac=e[0], eq_val=e[1], eq_coeff=e[2], eq_is_constraint=e[3],
                ineq_jac=i[0], ineq_val=i[1], ineq_coeff=i[2], ineq_is_constraint=i[3],
                eq_source=e[4], ineq_source=i[4]))
        return lins, all_rows

    @staticmethod
    def _qp(lin: Convexification, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, s: float, mu: float, cap: int = 0):
        """The ℓ1 QP (`torchtraj.optim.l1qp.build_l1qp`) of one problem as a numpy `QPProblem`."""
        we, wi = lin.weights(mu)
        return build_l1qp(lin.cost_jac, lin.cost_res, lin.eq_jac, lin.eq_val, we, lin.ineq_jac, lin.ineq_val, wi,
                          x, lo, hi, s, pad_to=cap).to_problem()

    # ------------------------------------------------------------------ transitions
    def _finish(self, p: _Start, status: Status) -> None:
        """Leave the loop with `status`."""
        p.status = status

    def _raise_penalty(self, p: _Start) -> None:
        """mu *= merit_increase_ratio (the trust box reopened to at least 1.5 x its minimum)."""
        st = self.settings
        p.mu *= st.merit_increase_ratio
        p.increases += 1
        p.s = max(p.s, st.min_trust_box_size / st.trust_shrink_ratio * 1.5)
        p.merit = p.lin.merit(p.mu)

    def _inner_converged(self, p: _Start) -> None:
        """The trust-region loop converged: CONVERGED if feasible, else raise mu (or give up)."""
        st = self.settings
        if p.lin.violation() <= st.cnt_tolerance:
            self._finish(p, Status.CONVERGED)
        elif p.increases >= st.max_merit_increases:
            self._finish(p, Status.PENALTY_LIMIT)
        elif self._collapsed(p):
            self._finish(p, Status.ABANDONED)
        else:
            self._raise_penalty(p)

    def _accept(self, p: _Start, lin: Convexification, merit: float, qp_box: float | None = None) -> None:
        """Take the step: the new point's convexification, a larger trust box. ``qp_box``: the step
        was the solution of the QP in that box, clipped to the current one (`SCOSettings.retry_clipped`)."""
        st = self.settings
        gain = (p.merit - merit) / max(abs(p.merit), 1e-300)  # relative merit decrease of the step
        p.steps.append((float(p.s), float(p.mu)) if qp_box is None else (float(qp_box), float(p.mu), float(p.s)))
        p.lin, p.merit = lin, merit
        p.history.append(float(merit))
        p.s *= st.trust_expand_ratio
        p.checked = False
        if p.kept is not None:
            p.polish_left -= 1
            if p.polish_left <= 0 or gain < st.polish_tol:
                self._finish(p, Status.FEASIBLE)
                return
        if len(p.steps) >= st.max_iter:
            self._finish(p, Status.ITERATION_LIMIT)

    def _shrink(self, p: _Start) -> None:
        """Reject the step: a smaller trust box (the inner loop ends below its minimum)."""
        st = self.settings
        if p.kept is not None:
            p.rejects += 1
            if st.polish_rejects is not None and p.rejects >= st.polish_rejects:
                self._finish(p, Status.FEASIBLE)  # at its last accepted point, checked next
                return
        polishing = p.kept is not None and st.polish_shrink_ratio is not None
        p.s *= st.polish_shrink_ratio if polishing else st.trust_shrink_ratio
        if p.s < st.min_trust_box_size:
            self._inner_converged(p)

    def _offer_retry(self, p: _Start, dx: np.ndarray, box: float, x: np.ndarray, lo: np.ndarray,
                     hi: np.ndarray) -> None:
        """After the rejection of step ``dx (N,)`` of the QP in trust box ``box`` at ``x (N,)`` (the box
        already shrunk to ``p.s``): its next try is ``dx``
        clipped to the new box and the joint limits (the bounds of `torchtraj.optim.l1qp.build_l1qp`),
        if the model predicts at least min_approx_improve for it (`SCOSettings.retry_clipped`)."""
        st = self.settings
        ub = np.minimum(hi - x, p.s)
        lb = np.minimum(np.maximum(lo - x, -p.s), ub)
        clipped = np.minimum(np.maximum(dx, lb), ub)
        improve = p.merit - p.lin.model(clipped, p.mu)
        if improve >= st.min_approx_improve and improve / max(abs(p.merit), 1e-300) >= st.min_approx_improve_frac:
            p.retry = (clipped, improve, box)

    def _candidate(self, p: _Start) -> bool:
        """Whether a searching start's current point goes to `check` (`SCOSettings.check_violation`).

        A model-feasible point always does (TrajOpt's own test). With ``check_violation`` above
        cnt_tolerance, a point the model still calls infeasible does too when its violation is
        within check_violation, the first time, and then each time it has at most half the
        violation of the last refused point: a check is worth several convexifications, so an
        infeasible start is re-checked only after it has made progress."""
        st = self.settings
        v = p.lin.violation()
        if v <= st.cnt_tolerance:
            return True
        limit = st.cnt_tolerance if st.check_violation is None else st.check_violation
        return v <= limit and v <= 0.5 * p.refused

    def _collapsed(self, p: _Start) -> bool:
        """Not passed `check`, and its next penalty increase would be its abandon_raises-th
        (`SCOSettings.abandon_raises`). Measured with the planner's defaults on MBM box, cage and
        bookshelf_small (10 problems each, numbers 1..49): of the 29 starts that passed, 27 did
        without a penalty increase and 2 after one; of the 60 that never passed, 15 raised their
        penalty 2-4 times, a collapse every ~2 QPs (the trust box reopened at 1.5e-3), and ran 155
        of the failed attempts' 393 QPs."""
        k = self.settings.abandon_raises
        return bool(k) and self.settings.abandon_after > 0 and p.kept is None and not p.patient \
            and p.increases + 1 >= k

    def _hopeless(self, p: _Start) -> bool:
        """Not passed `check`, and the violation has not halved within the last `abandon_after`
        iterations (a refused clipped retry counting `retry_weight` of one), or has not been lowered
        at all (by `STALL_GAIN`) within the last `stall_after`, or has not changed at all within the
        first `stuck_after` (`_stuck`)."""
        k, j = self.settings.abandon_after, self.settings.stall_after
        r = self.settings.refill_stall_after
        if p.refilled and r:
            j = min(j, r) if j > 0 else r
        v = p.violations
        if k <= 0 or p.kept is not None:
            return False
        w = p.weights + [1.0] * (len(v) - len(p.weights))  # entries without a weight: QPs
        i = _window(w, k)
        if i and min(v[i:]) > 0.5 * min(v[:i]):
            return True
        # no progress at all: a rejected step leaves the point (and its violation) as it was, an
        # accepted one that lowers the violation by less than STALL_GAIN is noise, not a direction
        i = _window(w, j) if j > 0 else 0
        if i and min(v[i:]) > (1.0 - STALL_GAIN) * min(v[:i]):
            return True
        return self._stuck(p, w)

    def _stuck(self, p: _Start, w: list) -> bool:
        """A start (not a patient one) whose violation has not changed at all (by `STALL_GAIN` of
        its first value, up or down) in its first `SCOSettings.stuck_after` iterations: its point
        never moved off a violated initial trajectory (`retry_weight` counting as in the windows)."""
        m, v = self.settings.stuck_after, p.violations
        if not m or not v or p.patient or v[0] <= self.settings.cnt_tolerance or sum(w) < m:
            return False
        return max(abs(x - v[0]) for x in v) <= STALL_GAIN * v[0]

    # ------------------------------------------------------------------ at the solution
    def _at_solution(self, problem, terms, X, mus, trust, final_of, caps, timings, solver):
        """Rows of all problems at X, and the multipliers of the final QP of the problems `final_of`."""
        B, F, n = X.shape
        N = F * n
        robot = problem.robot
        lo = np.tile(robot.lower.detach().double().cpu().numpy(), F)
        hi = np.tile(robot.upper.detach().double().cpu().numpy(), F)
        t0 = time.perf_counter()
        lins, rows = self._linearize(problem, terms, X)
        timings["terms"] += time.perf_counter() - t0
        Xn = X.detach().double().cpu().numpy().reshape(B, N)
        t0 = time.perf_counter()
        qps = [self._qp(lins[b], Xn[b], lo, hi, trust[b], mus[b], caps[b]) for b in final_of]
        timings["qp_build"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        final = _solve_qps(solver, qps, list(final_of)) if final_of else []
        timings["qp"] += time.perf_counter() - t0
        multipliers = [torch.zeros(len(r), dtype=torch.float64) for r in rows]
        for b, res in zip(final_of, final):
            if not res.solved:
                continue
            scale = lins[b].objective_scale(mus[b])  # the QP's multipliers are those of the scaled objective
            for src, lam in ((lins[b].eq_source, res.y * scale), (lins[b].ineq_source, res.z * scale)):
                offset = 0
                for ti, sel in src:
                    multipliers[ti][torch.as_tensor(sel)] = torch.as_tensor(lam[offset : offset + sel.size])
                    offset += sel.size
        dt, dev = X.dtype, X.device
        return rows, [m.to(dtype=dt, device=dev) for m in multipliers], lins

    def at_solution(self, problem: Problem, terms: list[Term], traj: Tensor, mu: Tensor, trust: Tensor) -> tuple:
        """Rows of every term at ``traj (B, T, n)`` and the multipliers of the final QP there
        (penalty ``mu (B,)``, trust box ``trust (B,)``): what `solve` returns in `rows` and
        `multipliers` (used after `solve(final=False)`, e.g. for the kept starts of a multi-start
        plan). Returns ``(rows, multipliers, merit (B,), violation (B,), timings)``."""
        timings = {"terms": 0.0, "qp_build": 0.0, "qp": 0.0}
        X = problem.free_part(traj).detach()
        mus, boxes = mu.tolist(), trust.tolist()
        caps = [0] * X.shape[0]
        rows, mult, lins = self._at_solution(problem, terms, X, mus, boxes, list(range(X.shape[0])), caps, timings,
                                             BatchQPSolver(self.settings.qp))
        dt, dev = traj.dtype, traj.device
        merit = torch.tensor([lin.merit(m) for lin, m in zip(lins, mus)], dtype=dt, device=dev)
        violation = torch.tensor([lin.violation() for lin in lins], dtype=dt, device=dev)
        return rows, mult, merit, violation, timings

    # ------------------------------------------------------------------ the loop
    def solve(self, problem: Problem, terms: list[Term], init: Tensor, status: Tensor | None = None,
              group: Tensor | None = None, check: Callable[[Tensor, Tensor], Tensor] | None = None,
              final: bool = True, refill: Callable[[list], dict] | None = None,
              check_stopped: bool = False, mu0: Tensor | None = None) -> SCOResult:
        """Optimize every problem of the batch from `init (B, T, n)`.

        Args:
            problem: the batch of problems.
            terms: cost and constraint terms.
            init: (B, T, n) initial trajectories (their start and fixed end are overwritten).
            status: optional (B,) initial statuses; problems not RUNNING are left as they are.
            group: optional (B,) long: problems of one group are starts of the same planning
                problem; once one passes `check`, the group's others stop (CANCELLED).
            check: optional acceptance test, ``check(index (k,) long, traj (k, T, n)) -> (k,) bool``
                (e.g. the exact validator); given the model-feasible candidates of each step.
                With a check, the final QP at the solution (multipliers) is solved only for the
                problems that passed it and for the groups where none passed.
            final: compute the rows and multipliers at the solution (False: `rows` and
                `multipliers` are empty lists, see `at_solution`).
            refill: optional ``refill(rows: list[int]) -> {row: traj (T, n)}`` (or ``{row: (traj,
                stall)}``, stall False: that start keeps the first starts' rules, not
                `SCOSettings.refill_stall_after`): called with the
                problems that stopped without passing `check` (abandoned, limits, failed QP, or
                converged and refused) while no start of their group has passed; a problem given
                a new initial trajectory starts over from it (fresh trust box, penalty, history).
                Rows given as `Status.WAITING` are offered too (never checked, never run before a
                refill gives them a trajectory; their `attempts` count from 0).
            check_stopped: also give `check` the last point of a start that stopped without a
                model-feasible point (abandoned, limits), once, while its group is unsolved
                (before a refill replaces it). For a check that is the whole acceptance test (the
                planner's exact validator): the model's constraints are then only a means to it.
            mu0: optional (B,) initial penalty coefficient of each problem (a continuation that
                resumes at a known penalty); default `SCOSettings.initial_merit_coeff` for all.
                Refilled starts begin at the same per-problem value.
        """
        st = self.settings
        t_all = time.perf_counter()
        timings = {"terms": 0.0, "qp_build": 0.0, "qp": 0.0, "check": 0.0}
        B, T, n = init.shape
        robot = problem.robot
        X = problem.free_part(init).detach().clone()  # (B, F, n)
        F = X.shape[1]
        N = F * n
        lo = np.tile(robot.lower.detach().double().cpu().numpy(), F)  # (N,)
        hi = np.tile(robot.upper.detach().double().cpu().numpy(), F)
        stat0 = [Status.RUNNING] * B if status is None else [Status(int(v)) for v in status.cpu().tolist()]
        grp = list(range(B)) if group is None else [int(v) for v in group.cpu().tolist()]
        if mu0 is None:
            mus0 = [st.initial_merit_coeff] * B
        else:
            mus0 = torch.as_tensor(mu0).detach().double().cpu().reshape(-1).tolist()
            if len(mus0) != B or not all(math.isfinite(m) and m > 0 for m in mus0):
                raise ValueError(f"mu0 must hold {B} finite positive penalty coefficients, got {mus0}")
        P = [_Start(status=stat0[b], s=st.trust_box_size, mu=mus0[b]) for b in range(B)]
        inits = init.detach().clone()
        qp_all = [0] * B  # QPs of all initial trajectories of a problem (refills included)
        attempts = [0 if s0 == Status.WAITING else 1 for s0 in stat0]

        t0 = time.perf_counter()
        lins, _ = self._linearize(problem, terms, X)
        timings["terms"] += time.perf_counter() - t0
        work = {k: [0] * B for k in WORK_KEYS}
        for p, lin in zip(P, lins):
            p.lin, p.merit = lin, lin.merit(p.mu)
            p.lins += 1
            p.history.append(float(p.merit))
            if p.running and st.max_iter == 0:
                self._finish(p, Status.ITERATION_LIMIT)
        solver = BatchQPSolver(st.qp)

        def run_checks() -> None:
            """Give `check` the candidates: searching starts at an unchecked model-feasible point,
            and polishing starts that just finished away from their kept point."""
            if check is None:
                return
            cand = []
            solved = {grp[b] for b in range(B) if P[b].kept is not None}
            for b, p in enumerate(P):
                if p.checked or p.status in (Status.INVALID_START, Status.INVALID_GOAL, Status.QP_FAILED, Status.WAITING):
                    continue
                if p.kept is None and p.status != Status.CANCELLED and self._candidate(p):
                    cand.append(b)
                elif p.kept is not None and not p.running:
                    cand.append(b)
                elif check_stopped and p.kept is None and not p.running and p.status != Status.CANCELLED \
                        and grp[b] not in solved:
                    # a start stopped (abandoned, limits) without a model-feasible point: its last
                    # point is checked once before a refill replaces it. The sphere model is
                    # conservative (d_safe and the cover's excess), so a point it rejects may be
                    # exactly free: on MBM cage, 6 of 8 starts from roadmap paths were abandoned
                    # at model violations 0.001-0.023 at exactly valid points, which the refill
                    # then threw away (the planner's final check only sees the kept best start)
                    cand.append(b)
            if not cand:
                return
            t0 = time.perf_counter()
            idx = torch.tensor(cand, device=X.device)
            ok = check(idx, problem.select(idx).assemble(X[idx]).detach()).cpu().tolist()
            timings["check"] += time.perf_counter() - t0
            for b, good in zip(cand, ok):
                p = P[b]
                p.checked, p.checks = True, p.checks + 1
                if p.kept is None and good:
                    p.kept = (X[b].clone(), p.merit, len(p.steps), p.lin)
                    p.at_kept = (p.qp_solves, p.lins, p.checks, len(p.steps))
                    p.polish_left = st.max_iter + 1 if st.polish_iters is None else st.polish_iters
                    if p.running and p.polish_left == 0:
                        self._finish(p, Status.FEASIBLE)
                    elif not p.running and p.status != Status.CONVERGED:
                        p.status = Status.FEASIBLE  # valid, stopped by a limit before convergence
                    cost = p.lin.merit(0.0)  # the costs alone (no constraint rows) at the passing point
                    for c, q in enumerate(P):  # racing: the other starts of the group stop
                        if c != b and grp[c] == grp[b] and q.running and q.kept is None and q.grace is None:
                            if st.race_grace and q.lin.merit(0.0) < cost:
                                q.grace = st.race_grace  # ... after their grace QPs (`SCOSettings.race_grace`)
                            else:
                                self._finish(q, Status.CANCELLED)
                elif p.kept is None:
                    p.refused = p.lin.violation()
                elif p.kept is not None and not good:  # the polished point failed: back to the kept one
                    x, merit, k, lin = p.kept
                    X[b] = x
                    p.merit, p.lin = merit, lin
                    del p.steps[k:], p.history[k + 1:]
                    p.status = Status.FEASIBLE
                elif p.kept is not None and p.status not in (Status.CONVERGED, Status.FEASIBLE):
                    p.status = Status.FEASIBLE  # valid, stopped by a limit before convergence

        run_checks()
        timings["steps"] = 0  # global steps of the loop (one QP per running start each)
        while True:
            act = [b for b in range(B) if P[b].running]
            if not act:
                break
            timings["steps"] += 1
            Xn = X.detach().double().cpu().numpy().reshape(B, N)
            t0 = time.perf_counter()
            retry = [b for b in act if P[b].retry is not None]  # QP-free: a rejected step clipped
            act_qp = [b for b in act if P[b].retry is None]
            for b in act_qp:
                P[b].cap = max(P[b].cap, -(-P[b].lin.ineq_jac.shape[0] // 16) * 16)
            qps = [self._qp(P[b].lin, Xn[b], lo, hi, P[b].s, P[b].mu, P[b].cap) for b in act_qp]
            timings["qp_build"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            results = _solve_qps(solver, qps, act_qp) if act_qp else []
            timings["qp"] += time.perf_counter() - t0
            cand, steps, approx, boxes = [], [], [], []
            for b in retry:
                p = P[b]
                dx, improve, box = p.retry
                p.retry, p.retries = None, p.retries + 1
                cand.append(b)
                steps.append(dx)
                approx.append(improve)
                boxes.append(box)
            for b, res in zip(act_qp, results):
                p = P[b]
                p.qp_solves += 1
                if not res.solved:
                    self._finish(p, Status.QP_FAILED if p.kept is None else Status.FEASIBLE)
                    continue
                dx = res.x[:N]
                improve = p.merit - p.lin.model(dx, p.mu)
                if improve < st.min_approx_improve or improve / max(abs(p.merit), 1e-300) < st.min_approx_improve_frac:
                    self._inner_converged(p)
                    continue
                cand.append(b)
                steps.append(dx)
                approx.append(improve)
                boxes.append(None)
            weight = {}  # an iteration's weight in the abandonment windows: 1, a refused retry less
            if cand:
                idx = torch.tensor(cand)
                step = torch.tensor(np.stack(steps)).reshape(len(cand), F, n).to(X)
                Xc = X[idx] + step
                t0 = time.perf_counter()
                new_lins, _ = self._linearize(problem.select(idx.to(X.device)), terms, Xc)
                timings["terms"] += time.perf_counter() - t0
                for k, b in enumerate(cand):
                    p = P[b]
                    p.lins += 1
                    new_merit = new_lins[k].merit(p.mu)
                    if (p.merit - new_merit) / approx[k] > st.improve_ratio_threshold:
                        X[b] = Xc[k]
                        self._accept(p, new_lins[k], new_merit, boxes[k])
                    else:  # rejected: a smaller box, and (retry_clipped) the same step clipped to it next
                        box, raises = p.s if boxes[k] is None else boxes[k], p.increases
                        if boxes[k] is not None:  # a refused clipped retry (`SCOSettings.retry_weight`)
                            weight[b] = st.retry_weight
                        self._shrink(p)
                        if st.retry_clipped and p.running and p.increases == raises:  # the inner loop goes on
                            self._offer_retry(p, steps[k], box, Xn[b], lo, hi)
            for b in act:
                p = P[b]
                p.violations.append(p.lin.violation())
                p.weights.append(weight.get(b, 1.0))
                if p.running and self._hopeless(p):
                    self._finish(p, Status.ABANDONED)
                elif p.grace is not None and p.kept is None:
                    p.grace -= 1
            run_checks()
            for p in P:  # the racing starts whose grace ran out without passing `check`
                if p.running and p.kept is None and p.grace is not None and p.grace <= 0:
                    self._finish(p, Status.CANCELLED)
            if refill is not None:
                solved = {grp[b] for b in range(B) if P[b].kept is not None}
                done = [b for b in range(B) if not P[b].running and P[b].kept is None and grp[b] not in solved
                        and P[b].status not in (Status.INVALID_START, Status.INVALID_GOAL, Status.CANCELLED)
                        and (check is None or P[b].status == Status.WAITING or P[b].checked
                             or not self._candidate(P[b]))]
                new = refill(done) if done else {}
                if new:
                    rows_new = sorted(new)
                    # a value (traj, False): a start the refill stall rule leaves alone
                    stall = {b: not isinstance(v, tuple) or bool(v[1]) for b, v in new.items()}
                    new = {b: v[0] if isinstance(v, tuple) else v for b, v in new.items()}
                    for b in rows_new:
                        inits[b] = new[b].to(inits)
                        _tally(work, b, P[b])
                        qp_all[b] += P[b].qp_solves
                        attempts[b] += 1
                        P[b] = _Start(status=Status.RUNNING, s=st.trust_box_size, mu=mus0[b], cap=P[b].cap,
                                      refilled=stall[b], patient=not stall[b])
                    idx = torch.tensor(rows_new, device=X.device)
                    X[idx] = problem.free_part(inits[idx]).to(X)
                    solver.reset(rows_new)
                    t0 = time.perf_counter()
                    new_lins, _ = self._linearize(problem.select(idx), terms, X[idx])
                    timings["terms"] += time.perf_counter() - t0
                    for b, lin in zip(rows_new, new_lins):
                        P[b].lin, P[b].merit = lin, lin.merit(P[b].mu)
                        P[b].lins += 1
                        P[b].history.append(float(P[b].merit))
                    run_checks()

        # the final convexification and QP at the solution: rows and multipliers for the backward pass
        valid = [p.kept is not None for p in P]
        trust = [max(p.s, st.min_trust_box_size) for p in P]
        if final:
            if check is None:
                final_of = list(range(B))
            else:
                solved_groups = {grp[b] for b in range(B) if valid[b]}
                final_of = [b for b in range(B) if valid[b] or grp[b] not in solved_groups]
            rows, multipliers, lins = self._at_solution(problem, terms, X, [p.mu for p in P], trust, final_of,
                                                         [p.cap for p in P], timings, solver)
        else:
            rows, multipliers, lins = [], [], [p.lin for p in P]
        timings["total"] = time.perf_counter() - t_all
        dev, dt = init.device, init.dtype
        for b, p in enumerate(P):
            _tally(work, b, p)
        return SCOResult(
            traj=problem.assemble(X).detach(),
            status=torch.tensor([int(p.status) for p in P], device=dev),
            iterations=torch.tensor([len(p.steps) for p in P], device=dev),
            qp_solves=torch.tensor([p.qp_solves for p in P], device=dev),
            qp_solves_all=torch.tensor([q + p.qp_solves for q, p in zip(qp_all, P)], device=dev),
            attempts=torch.tensor(attempts, device=dev),
            merit=torch.tensor([lin.merit(p.mu) for lin, p in zip(lins, P)], dtype=dt, device=dev),
            violation=torch.tensor([lin.violation() for lin in lins], dtype=dt, device=dev),
            mu=torch.tensor([p.mu for p in P], dtype=dt, device=dev),
            trust=torch.tensor(trust, dtype=dt, device=dev),
            valid=torch.tensor(valid, dtype=torch.bool, device=dev),
            checks=torch.tensor([p.checks for p in P], device=dev),
            history=[p.history for p in P],
            steps=[p.steps for p in P],
            init=inits,
            rows=rows,
            multipliers=multipliers,
            timings=timings,
            work={k: torch.tensor(v, device=dev) for k, v in work.items()},
            retries=torch.tensor([p.retries for p in P], device=dev),
        )
