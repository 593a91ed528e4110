"""The differentiated continuation: from the planner's kept points to KKT points, then the graph.

A differentiated call plans like a plain one (the race: its valid points stopped before
convergence), and its gradient is exact only at a KKT point. `Planner._forward` therefore hands
its kept solutions to two steps here:

1. `to_kkt_points`: the race's valid points continued by TrajOpt's converging loop (`refine`
   with the planner's settings), the rows rebuilt with one row per sub-segment piece of each
   collision pair (`kink_terms`), the Newton polish on the active sets (`polish_points`), and with
   ``newton_polish="refine"`` the SCO continued with the tolerances of a KKT point where the polish
   could not finish (`refine`), then polished again: first from a penalty a few times the point's
   multipliers (`continuation_penalties`), and from TrajOpt's initial penalty where that one's
   polish does not reach a KKT point (`_low_penalty_first`); every continued or polished point the exact
   validator judges (`Judge`) replaces the SCO's only where it passes (or the SCO's failed too).
   In: the call's problem, terms, kept `SCOResult`, the search's solver, the per-problem verdicts
   and successes. Out (`KKTPoints`): the new `SCOResult`, verdicts, successes, which points were
   polished, their KKT residuals, and the validation seconds spent.
2. `differentiate`: the kept points attached to the autograd graph of the inputs
   (`differentiable_traj`), with the statuses the continuation decided (APPROXIMATE where the
   point is not a KKT point to `KKT_TOL`, a polished iteration-limited point as converged).

Stage 4 (`_backward`): imports the optimizer and collision stages only; the planner calls it.
Legend: B problems, T waypoints, n joints, k the problems of a sub-batch.
"""
from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from torchtraj._backward.adjoint import AdjointSettings, GradientReport, differentiable_traj, gradient_report
from torchtraj._backward.gradcheck import fd_settings
from torchtraj._backward.polish import polish as newton_polish_solution
from torchtraj.collision.validate import StateValidator, ValidationResult, validate
from torchtraj.collision.world import World
from torchtraj.kinematics.robot import Robot
from torchtraj.optim.problem import Problem
from torchtraj.optim.sco import SCOResult, SCOSettings, SCOSolver, Status
from torchtraj.optim.terms import Collision

__all__ = ["KKT_TOL", "REFINE_TRUST", "Judge", "KKTPoints", "to_kkt_points", "differentiate", "polish_points",
           "refine", "kink_terms", "polishable"]

# largest KKT residual (|∇ₓLag|, |c_A|) of a converged point whose gradient is exact (OK); above
# it, GradientStatus.APPROXIMATE (polished points: 1e-15 to 1e-13 measured; TrajOpt's own stopping
# points at the default tolerances 1e-3 to 4)
KKT_TOL = 1e-9
# first trust box of the SCO continued by newton_polish="refine" (`refine`): ten times
# TrajOpt's smallest (min_trust_box_size 1e-4), from a point TrajOpt's tolerances call converged
REFINE_TRUST = 1e-3
# the continuation's first penalty is this many times a problem's largest |λ| / coeff
# (`continuation_penalties`), at most TrajOpt's initial penalty
PENALTY_MARGIN = 3.0


@dataclass
class Judge:
    """The exact check of a continued or polished point: the validator on the call's world
    (collision-free between waypoints, within the joint limits) and, with a pose goal, the pose
    reached.

    Attributes:
        robot: the call's `Robot`.
        world: the call's `World` of B problems (an empty one without obstacles).
        resolution: the validator's largest link-point motion between checks (m).
        problem: the call's `Problem` (its ``pose_goal`` is checked when ``pose``).
        pose: whether the call has a pose goal.
        checker: optional `StateValidator` of ``world`` (the call's, built once for its start and
            goal check) that the validator reuses instead of building its own.
    """

    robot: Robot
    world: World
    resolution: float
    problem: Problem
    pose: bool
    checker: Optional[StateValidator] = None

    def __call__(self, idx: Tensor, traj: Tensor) -> tuple[ValidationResult, Tensor]:
        """The verdict of trajectories ``traj (k, T, n)`` of problems ``idx (k,)``: the
        `ValidationResult` and ok (k,) bool on the problems' device."""
        v = validate(self.robot, self.world, traj, resolution=self.resolution, world_index=idx, checker=self.checker)
        ok = v.valid.to(self.problem.start.device)
        if self.pose:
            ok = ok & self.problem.pose_goal.select(idx).reached(self.robot, traj[:, -1])
        return v, ok


@dataclass
class KKTPoints:
    """What `to_kkt_points` returns for a batch of B problems.

    Attributes:
        sco: the `SCOResult` at the returned points (rows and multipliers there).
        verdicts: per problem ``(ValidationResult, index in it, valid)`` of the returned point.
        success: (B,) bool, valid by the exact validator (and from a valid start and goal).
        polished: (B,) bool, where the returned point is the Newton polish's.
        kkt_res: (B,) KKT residual of the returned point (0 for problems not converged).
        changed: whether a continued or polished point replaced one (the verdicts changed).
        t_val: seconds of the exact validator spent on the polished points.
    """

    sco: SCOResult
    verdicts: list
    success: Tensor
    polished: Tensor
    kkt_res: Tensor
    changed: bool
    t_val: float


def polishable(sco: SCOResult, settings: SCOSettings) -> Tensor:
    """(B,) bool: the kept solutions the Newton polish may try to finish: converged ones, and
    feasible ones the iteration limit stopped (a KKT point may lie a few Newton steps away; such
    a point is kept only if the polish reaches KKT_TOL, and it is never continued by `refine`)."""
    limited = (sco.status == int(Status.ITERATION_LIMIT)) & (sco.violation.to(sco.status.device) <= settings.cnt_tolerance)
    return (sco.status == int(Status.CONVERGED)) | limited


def kink_terms(terms: list) -> list:
    """``terms`` with each `Collision` term replaced by a copy that keeps a row for every
    sub-segment of a pair within ``d_check`` of its closest one (``tie = d_check``: the pieces
    that the pair rule itself would keep), or ``terms`` itself when it has none to change.

    A continuous row is the min of its pair's swept distance over the sub-segments; where two
    of them are equally close that min has a kink, a point TrajOpt's loop can stop at and no
    KKT point of one smooth row. Each piece as its own row describes the same feasible set
    and makes it a regular KKT point. The copy shares everything else (model, parameters):
    its rows are the original term's rows (`Collision.row_values` reads them alike)."""
    out, changed = [], False
    for t in terms:
        if isinstance(t, Collision) and t.continuous and t.tie < t.d_check:
            t = copy.copy(t)
            t.tie = t.d_check
            changed = True
        out.append(t)
    return out if changed else terms


def polish_points(problem: Problem, terms: list, sco: SCOResult, planner_settings: SCOSettings,
                  adjoint: AdjointSettings | None, polish: bool = True, settings: SCOSettings | None = None):
    """The kept solutions Newton-polished on their active sets (converged ones, and feasible
    iteration-limited ones: `polishable`).

    Returns (sco with the polished trajectories and multipliers, polished (B,) bool: where
    the polish kept the active set, the joint limits and lowered the KKT residual, and the
    KKT residuals (before, after) (2, B), 0 for problems not converged).

    Tolerances: those of the backward (`AdjointSettings.active_tol`, default
    ``max(cnt_tolerance, 1e-6)``, and ``multiplier_tol``), so the polish solves exactly the
    system whose implicit derivative the adjoint takes. 4 Newton steps (quadratic
    convergence: from the SCO's stopping point, about 1e-3 to 1e-7 from stationary, to
    round-off). With ``polish=False`` only the residual is measured (no step). ``settings``:
    the SCO settings the points were solved with (default ``planner_settings``, the planner's)."""
    adj = adjoint or AdjointSettings()
    settings = settings or planner_settings
    tol = adj.active_tol if adj.active_tol is not None else max(settings.cnt_tolerance, 1e-6)
    dev = sco.traj.device
    # and the valid points a race stopped before convergence (Status.FEASIBLE), kept only
    # where the polish reaches KKT_TOL, like the iteration-limited ones
    feasible = (sco.status == int(Status.FEASIBLE)) & sco.valid.to(sco.status.device)
    use = (polishable(sco, planner_settings) | feasible).to(dev)
    zeros = torch.zeros(2, use.shape[0], dtype=sco.traj.dtype, device=dev)
    if not bool(use.any()):
        return sco, torch.zeros_like(use), zeros
    out = newton_polish_solution(problem, terms, sco.traj, sco.rows, sco.multipliers, use, active_tol=tol,
                                 multiplier_tol=adj.multiplier_tol, iterations=4 if polish else 0)
    res0, res1 = out.residual0.to(dev), out.residual.to(dev)
    keep = use & out.consistent.to(dev) & torch.isfinite(res1) & (res1 <= res0) if polish else torch.zeros_like(use)
    # an iteration-limited point is replaced only by a KKT point (the polish finished it);
    # one Newton cannot finish stays where the SCO stopped (NOT_CONVERGED)
    keep &= (sco.status.to(dev) == int(Status.CONVERGED)) | (res1 <= KKT_TOL)
    residual = torch.stack([torch.where(use, res0, zeros[0]), torch.where(use, res1, zeros[0])])
    return dataclasses.replace(sco, traj=out.traj.to(sco.traj), multipliers=out.multipliers, rows=out.rows), keep, residual


def refine(problem: Problem, terms: list, sco: SCOResult, rows: Tensor, timings: dict, planner_settings: SCOSettings,
           accept=None, settings: SCOSettings | None = None, mu0: Tensor | None = None):
    """The SCO continued from the trajectories of ``rows (B,) bool`` with the tolerances of a
    KKT point (`torchtraj._backward.gradcheck.fd_settings` of ``planner_settings``: max_iter 200,
    model improvement 1e-14, trust box 1e-9, constraint tolerance 1e-9, QP eps_abs 1e-12) and a
    row for every piece of a collision pair (`kink_terms`), from TrajOpt's initial penalty and a
    trust box of ten times TrajOpt's smallest (`REFINE_TRUST`: the point is converged by TrajOpt's
    tolerances, the box grows back by ``trust_expand_ratio`` per accepted step; measured on
    box, problem 0: from 0.1 the continued point was one the polish could not finish, from
    1e-3 it polished to 2e-15); the final rows and multipliers of the whole batch at the new
    trajectories. ``accept(idx (k,), traj (k, T, n)) -> (k,) bool`` decides which converged
    continued points replace the SCO's (default all). ``settings``: the continued solve's
    SCO settings instead (then with the given terms as they are; a differentiated racing
    call continues its valid points with TrajOpt's own settings first). A continuation that
    converged marks its row CONVERGED. ``timings``: the SCO's seconds ("terms", "qp_build",
    "qp") are added to it. ``mu0``: optional (B,) first penalty of each problem's continued
    solve (default the settings' ``initial_merit_coeff``). Returns (sco, refined (B,) bool: rows
    whose continued solve converged and was accepted)."""
    dev = sco.traj.device
    idx = torch.nonzero(rows).flatten()
    if settings is None:
        settings = dataclasses.replace(fd_settings(planner_settings), abandon_after=0, trust_box_size=REFINE_TRUST)
        terms = kink_terms(terms)
    solver = SCOSolver(settings)
    sub = problem.select(idx)
    res = solver.solve(sub, terms, sco.traj[idx], final=False, mu0=None if mu0 is None else mu0[idx.cpu()])
    for key in ("terms", "qp_build", "qp"):
        timings[key] += res.timings[key]
    # an iteration-limited continuation is kept too when it is feasible: the polish decides
    # whether it is a KKT point (measured on bookshelf_small, problem 0: 200 iterations
    # without TrajOpt's stop, then polished from 2.5e-3 to 2e-14)
    ok = ((res.status.to(dev) == int(Status.CONVERGED)) | (res.status.to(dev) == int(Status.ITERATION_LIMIT))) \
        & (res.violation.to(dev) <= planner_settings.cnt_tolerance)
    if accept is not None and bool(ok.any()):
        ok[ok.clone()] = accept(idx[ok], res.traj[ok].to(sco.traj))
    refined = torch.zeros_like(rows)
    refined[idx[ok]] = True
    traj, mu, trust, status = sco.traj.clone(), sco.mu.clone(), sco.trust.clone(), sco.status.clone()
    traj[idx[ok]], mu[idx[ok]], trust[idx[ok]] = res.traj[ok].to(traj), res.mu[ok].to(mu), res.trust[ok].to(trust)
    # a continuation that converged is a converged point (the race's FEASIBLE ones too)
    conv = ok & (res.status.to(dev) == int(Status.CONVERGED))
    status[idx[conv]] = int(Status.CONVERGED)
    iterations = sco.iterations.clone()
    iterations[idx[ok]] += res.iterations.to(iterations)[ok]
    qp_solves = sco.qp_solves.clone()
    qp_solves[idx] += res.qp_solves.to(qp_solves)
    # the final rows and QP multipliers of the batch, the QP at the tight tolerance (a loose
    # QP's row multipliers are off by its eps), in a box of REFINE_TRUST at least: the
    # continued solve ends on a box of 1e-9, whose bounds then take up the stationarity
    # residual in place of the rows' multipliers (measured on box: the polish from there
    # diverged or converged from run to run, by round-off in those multipliers)
    final_rows, multipliers, merit, violation, t_fin = solver.at_solution(problem, terms, traj, mu,
                                                                          trust.clamp_min(REFINE_TRUST))
    for key in ("terms", "qp_build", "qp"):
        timings[key] += t_fin[key]
    return dataclasses.replace(sco, traj=traj, mu=mu, trust=trust, status=status, rows=final_rows,
                               multipliers=multipliers, merit=merit, violation=violation, iterations=iterations,
                               qp_solves=qp_solves), refined


def to_kkt_points(problem: Problem, terms: list, sco: SCOResult, solver: SCOSolver, verdicts: list, success: Tensor,
                  plannable: Tensor, judge: Judge, *, settings: SCOSettings, adjoint: AdjointSettings | None,
                  newton_polish, racing: bool, coll, timings: dict) -> KKTPoints:
    """The kept solutions of a call taken to KKT points (the module doc's step 1).

    Args:
        problem: the call's `Problem` of B problems (detached inputs).
        terms: the call's `Term`s.
        sco: the kept starts' `SCOResult` (rows and final-QP multipliers there).
        solver: the search's `SCOSolver` (it rebuilds the rows with one row per piece).
        verdicts: per problem ``(ValidationResult, index in it, valid)``; updated in place where a
            continued or polished point replaces the SCO's.
        success: (B,) bool, the kept points' successes (a replaced one never loses its success).
        plannable: (B,) bool, valid start and valid goal.
        judge: the exact check of the new points (`Judge`).
        settings: the planner's `SCOSettings`.
        adjoint: the planner's `AdjointSettings` (tolerances of the polish).
        newton_polish: `Planner.newton_polish` (True, False, "refine").
        racing: whether the call raced (its kept valid points are continued by TrajOpt's loop first).
        coll: the call's `Collision` term (None without obstacles): a racing call's model then
            differentiates the swept closest points exactly (``exact_sweep``).
        timings: the call's timings; "polish" is set, the SCO's seconds are added.

    Returns:
        `KKTPoints`.
    """
    dev = problem.start.device
    t0 = time.perf_counter()
    if racing and coll is not None and hasattr(coll.model, "exact_sweep"):
        # the continuation, the polish and the backward differentiate the swept closest
        # points exactly (the race used the bisection)
        coll.model.exact_sweep = True

    def accept(idx: Tensor, traj: Tensor) -> Tensor:
        # a continued point replaces the SCO's where the exact validator passes it
        # (or the SCO's point did not pass either): a differentiated call never
        # loses a success to the refinement
        v, ok = judge(idx, traj)
        take = ok | ~success[idx]
        for j, b in enumerate(idx.tolist()):
            if bool(take[j]):
                verdicts[b] = (v, j, bool(ok[j]))
        return take

    if racing:
        # the race's kept valid points stopped before convergence (the first valid point,
        # then a bounded polish: Status.FEASIBLE): TrajOpt's converging loop goes on from
        # each (its own settings, no abandonment, no first-valid stop), so the polish
        # below starts from a converged point; a continued point replaces the race's only
        # where the exact validator passes it (`accept`), else the race's valid point is
        # kept and its gradient says NOT_CONVERGED. Measured on MBM cage (numbers 1..49):
        # the converging call from the straight line ended at the penalty limit where the
        # race found a valid point
        go = (sco.status.to(dev) == int(Status.FEASIBLE)) & success
        if bool(go.any()):
            sco, _ = refine(problem, terms, sco, go, timings, settings, accept,
                            settings=dataclasses.replace(settings, abandon_after=0))
    # the rows of every piece of a collision pair (`kink_terms`): a pair's distance is the
    # min over its sub-segments, and TrajOpt's loop can stop at a kink of that min (two
    # pieces equally close: measured on box, a row whose other sub-segment comes closer by
    # 3e-7 under a 1e-6 move); with one row per pair there is no KKT point there, with one
    # row per piece it is a regular one (same feasible set)
    k_terms = kink_terms(terms)
    if k_terms is not terms:
        rows_k, mult_k, _, _, t_fin = solver.at_solution(problem, k_terms, sco.traj, sco.mu, sco.trust)
        for key in ("terms", "qp_build", "qp"):
            timings[key] += t_fin[key]
        sco = dataclasses.replace(sco, rows=rows_k, multipliers=mult_k)
    polished_sco, polished, kkt_res = polish_points(problem, terms, sco, settings, adjoint, polish=newton_polish)
    refined = torch.zeros_like(polished)
    if newton_polish == "refine":
        # a converged point the polish cannot take to a KKT point (TrajOpt's loop stopped
        # far from stationary, or with the wrong active set): the SCO goes on from there
        # with the tolerances of a KKT point, then the polish again (the whole batch's
        # final rows and multipliers are rebuilt, so each problem's outcome is its own)
        final_res = torch.where(polished, kkt_res[1], kkt_res[0])
        fail = (sco.status.to(dev) == int(Status.CONVERGED)) & (final_res > KKT_TOL)
        if bool(fail.any()):
            sco, refined, polished_sco, polished, kkt_res = _low_penalty_first(problem, terms, sco, fail, verdicts,
                                                                               timings, settings, adjoint, accept)
    timings["polish"] = time.perf_counter() - t0
    if not bool((polished | refined).any()):
        return KKTPoints(sco=sco, verdicts=verdicts, success=success, polished=polished, kkt_res=kkt_res[0],
                         changed=False, t_val=0.0)
    # the exact validator judges the polished points (they moved by the SCO's distance
    # from stationarity; the refined ones were judged by `accept`); a polished one that
    # fails where the SCO's point passed is dropped
    t0 = time.perf_counter()
    idx = torch.nonzero(polished).flatten()
    if idx.numel():
        v, ok = judge(idx, polished_sco.traj[idx])
        for j, b in enumerate(idx.tolist()):
            if bool(ok[j]) or not bool(success[b]):
                verdicts[b] = (v, j, bool(ok[j]))
            else:
                polished[b] = False
    t_val = time.perf_counter() - t0
    kkt_res = torch.where(polished, kkt_res[1], kkt_res[0])
    sco = _merge_polished(sco, polished_sco, polished)
    success = torch.tensor([v is not None and v[2] for v in verdicts], dtype=torch.bool, device=dev)
    success &= plannable.to(dev)
    sco = dataclasses.replace(sco, valid=success.clone())
    return KKTPoints(sco=sco, verdicts=verdicts, success=success, polished=polished, kkt_res=kkt_res, changed=True,
                     t_val=t_val)


def continuation_penalties(terms: list, sco: SCOResult, cap: float) -> Tensor:
    """(B,) the first ℓ1 penalty of each problem's continuation (`refine`) from the multipliers
    of its final rows (``sco.rows`` / ``sco.multipliers`` of ``terms``): `PENALTY_MARGIN` times
    its largest ``|λ| / coeff`` of a constraint row, at most ``cap`` (TrajOpt's initial penalty),
    ``cap`` where none is nonzero. Exact-penalty theory: the ℓ1 merit's minimizers are the KKT
    points where ``coeff · mu > |λ|`` for every row, so a penalty a few times the multipliers
    keeps the KKT point a minimizer while the merit's kinks along the active rows stay shallow
    (with TrajOpt's 10 against multipliers of 1e-3 to 1e-1 the continued steps that slide along
    a curved active row are rejected: the ℓ1 Maratos crawl)."""
    lam = torch.zeros(sco.traj.shape[0], dtype=torch.float64)  # (B,) largest |λ| / coeff
    for t, r, m in zip(terms, sco.rows, sco.multipliers):
        if t.constraint and len(m):
            lam.scatter_reduce_(0, r.batch.cpu(), m.detach().abs().cpu().double() / t.coeff, reduce="amax")
    return torch.where(lam > 0, (PENALTY_MARGIN * lam).clamp_max(cap), torch.full_like(lam, cap))


def _refine_polish(problem, terms, sco, rows, timings, settings, adjoint, accept, mu0=None):
    """`refine` of ``rows`` (B,) bool, then `polish_points` of the batch: (sco, refined,
    polished sco, polished, residuals (2, B))."""
    sco, refined = refine(problem, terms, sco, rows, timings, settings, accept, mu0=mu0)
    # the boundary tolerance of the continued solve's points is that of its own
    # settings (cnt_tolerance 1e-9: 1e-6), not TrajOpt's 1e-4 (measured on box:
    # with 1e-4 a row 5e-5 inside its boundary, with a multiplier the tiny final
    # trust box distorts, was held active and Newton diverged from 4.5e-5)
    polished_sco, polished, kkt_res = polish_points(problem, terms, sco, settings, adjoint,
                                                    settings=fd_settings(settings))
    return sco, refined, polished_sco, polished, kkt_res


def _low_penalty_first(problem, terms, sco, fail, verdicts, timings, settings, adjoint, accept):
    """The continuation of the problems ``fail (B,) bool`` (`refine`, then the polish), first from
    the penalty of their multipliers (`continuation_penalties`), then again from TrajOpt's
    initial penalty for those whose low-penalty point the polish did not finish to a KKT point
    (from the SCO's own point: their trajectories, penalties, trust boxes, statuses, accepted
    steps and verdicts are restored; the QPs of both count). Returns what `_refine_polish` does."""
    cap = fd_settings(settings).initial_merit_coeff
    mu0 = continuation_penalties(kink_terms(terms), sco, cap)  # (B,)
    low = fail & (mu0 < cap).to(fail.device)
    if not bool(low.any()):
        return _refine_polish(problem, terms, sco, fail, timings, settings, adjoint, accept)
    saved, before = list(verdicts), sco
    sco, refined, polished_sco, polished, kkt_res = _refine_polish(problem, terms, sco, fail, timings, settings,
                                                                   adjoint, accept, mu0=mu0)
    redo = low & ~(polished & (kkt_res[1] <= KKT_TOL))
    if not bool(redo.any()):
        return sco, refined, polished_sco, polished, kkt_res
    back = redo.to(sco.traj.device)
    for b in torch.nonzero(redo).flatten().tolist():
        verdicts[b] = saved[b]
    sco = dataclasses.replace(sco, traj=torch.where(back[:, None, None], before.traj, sco.traj),
                              **{k: torch.where(back.to(getattr(sco, k).device), getattr(before, k), getattr(sco, k))
                                 for k in ("mu", "trust", "status", "iterations")})
    sco, refined_redo, polished_sco, polished, kkt_res = _refine_polish(problem, terms, sco, redo, timings, settings,
                                                                        adjoint, accept)
    return sco, (refined & ~redo) | refined_redo, polished_sco, polished, kkt_res


def _merge_polished(sco: SCOResult, polished_sco: SCOResult, polished: Tensor) -> SCOResult:
    """``sco`` with the trajectories, multipliers and row values of ``polished_sco`` where
    ``polished (B,) bool``."""
    keep = polished.to(sco.traj.device)
    traj_p = torch.where(keep[:, None, None], polished_sco.traj, sco.traj)
    mult_p = [torch.where(keep.to(m.device)[r.batch.to(m.device)], mp, m) if len(r) else m
              for r, mp, m in zip(sco.rows, polished_sco.multipliers, sco.multipliers)]
    rows_p = [dataclasses.replace(r, value=torch.where(keep.to(r.value.device)[r.batch.to(r.value.device)],
                                                       rp.value, r.value)) if len(r) else r
              for r, rp in zip(sco.rows, polished_sco.rows)]
    return dataclasses.replace(sco, traj=traj_p, multipliers=mult_p, rows=rows_p)


def differentiate(theta: Problem, terms: list, sco: SCOResult, polished: Tensor | None, kkt_res: Tensor | None,
                  settings: SCOSettings, mode: str,
                  adjoint: AdjointSettings | None) -> tuple[Tensor, Tensor, GradientReport]:
    """The kept points with a graph to the inputs (the module doc's step 2).

    Args:
        theta: the `Problem` built from the input tensors themselves (not detached).
        terms: the call's `Term`s.
        sco: the returned points' `SCOResult` (`to_kkt_points`' or the search's).
        polished, kkt_res: (B,) of `KKTPoints`, or None where the call was not continued.
        settings: the planner's `SCOSettings`.
        mode: "adjoint" or "unroll".
        adjoint: the planner's `AdjointSettings`.

    Returns:
        traj (B, T, n), the gradient status (B,) long known at the forward, and the
        `GradientReport` the backward fills.
    """
    B = sco.traj.shape[0]
    dev = theta.start.device
    # the backward's status map predates FEASIBLE / ABANDONED / CANCELLED: they are passed
    # to it as ITERATION_LIMIT, so that they get GradientStatus.NOT_CONVERGED (a stopped,
    # not converged point), never OK; PlanResult.status keeps the true values
    stopped = torch.isin(sco.status, torch.tensor([int(Status.FEASIBLE), int(Status.ABANDONED),
                                                   int(Status.CANCELLED)], device=sco.status.device))
    approximate = kkt_point = None
    if polished is not None:
        # the polished points that are KKT points to KKT_TOL: their rows are classified
        # with the tolerance of such a point, not the SCO's (`differentiable_traj`)
        kkt_point = polished.to(sco.status.device) & (kkt_res.to(sco.status.device) <= KKT_TOL)
        # a converged point that is not a KKT point to KKT_TOL (TrajOpt's tolerances
        # stopped it first and the polish did not take it to one: its active set keeps
        # changing, or Newton does not converge from there) is differentiated where it
        # stopped, and its status says the gradient is approximate (measured on box: the
        # SCO stopped with |∇ₓLag| 0.2, the optimum of its true active set 0.18 rad away);
        # so is every such point of a call without the polish (newton_polish=False: its
        # residual is measured, table_under_pick 2.8e-3), which said OK before
        approximate = (sco.status == int(Status.CONVERGED)) & (kkt_res.to(sco.status.device) > KKT_TOL)
    status_b = torch.where(stopped, torch.full_like(sco.status, int(Status.ITERATION_LIMIT)), sco.status)
    if kkt_point is not None:
        # a feasible iteration-limited point the polish took to a KKT point (to KKT_TOL) is
        # differentiated as converged: the implicit function theorem needs the KKT point,
        # not the SCO's own stop (measured on a pose goal: TrajOpt's l1 loop crawls along
        # the redundant arm's self-motion, merit -2e-9 per iteration, 200 iterations; the
        # polish finishes it); PlanResult.status keeps ITERATION_LIMIT
        status_b = torch.where(kkt_point & (status_b == int(Status.ITERATION_LIMIT)),
                               torch.full_like(status_b, int(Status.CONVERGED)), status_b)
    sco_b = dataclasses.replace(sco, status=status_b)
    # the backward fills `report`; the returned status tensor is never rewritten
    report = gradient_report()
    traj, gradient = differentiable_traj(theta, terms, sco_b, torch.arange(B, device=dev), settings, mode=mode,
                                         adjoint=adjoint, report=report, approximate=approximate, kkt_point=kkt_point)
    return traj, gradient, report
