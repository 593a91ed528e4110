"""`Planner`: TrajOpt as a `torch.nn.Module`, and its typed result `PlanResult`.

Settings in `__init__` (robot, horizon, terms, solver settings), data in `forward` (start, goal,
world, optional initial trajectories), a `PlanResult` of per-problem tensors back. Batch first:
`start (B, n)`, `traj (B, T, n)`. dtype and device follow `start`; QPs run in float64 on the CPU.
`success` comes from the exact validator (`torchtraj.validate`), never from the optimizer's model.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import time
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from torchtraj._backward.adjoint import AdjointSettings, GradientReport
from torchtraj._backward.continuation import KKT_TOL, REFINE_TRUST, Judge, differentiate, to_kkt_points  # noqa: F401
from torchtraj.collision.base import CollisionModel, make_collision_model
from torchtraj.collision.validate import StateValidator, ValidationResult, validate
from torchtraj.collision.world import World
from torchtraj.kinematics.robot import Robot
from torchtraj.optim.ik import SEED_CANDIDATES, goal_candidates
from torchtraj.optim.problem import PoseTarget, Problem
from torchtraj.optim.sco import SCOResult, SCOSettings, SCOSolver, Status
from torchtraj.optim.roadmap import RoadmapSettings, roadmap_paths
from torchtraj.optim.search import SearchOutcome, StartRows, run_search
from torchtraj.optim.seeds import via_point_seeds
from torchtraj.optim.terms import Collision, JointAcceleration, JointVelocity, PoseGoal, Term

__all__ = ["Planner", "PlanResult", "Status", "BACKWARD_MODES", "SEARCH_MODES"]

BACKWARD_MODES = ("adjoint", "unroll", "none")
# accepted steps a valid start keeps polishing its smoothness with backward="none"
# (SCOSettings.polish_iters None); measured on 35 MBM dev problems: median path
# 4.92 rad with 0, 4.80 with 3, 4.75 with 10, for 0.7x / 0.8x / 1x the term evaluations
POLISH_ITERS = 10
# ... and stops before that budget after an accepted step that lowered its merit by less than this
# fraction (SCOSettings.polish_tol; diminishing returns: the cost is the smoothness once the point is
# valid). Measured on the first half of MBM (numbers 1..49), 25 problems per family: polish QPs per
# problem 11.9 -> 6.1 (box), 11.3 -> 6.6 (table_under_pick), 10.2 -> 5.5 (cage), median path length
# 3.98 -> 4.00, 6.14 -> 6.14, 5.65 -> 5.64 rad
POLISH_TOL = 0.01
# ... and its rejected steps shrink the trust box by POLISH_SHRINK (SCOSettings.polish_shrink_ratio;
# the search keeps TrajOpt's 0.1), and its POLISH_REJECTS-th rejected step ends it
# (SCOSettings.polish_rejects). With TrajOpt's 0.1 about 40% of the polish QPs were rejected steps,
# and the 10x smaller step after one mostly ended the polish through POLISH_TOL. Measured with the
# planner's defaults (benchmarks.mbm's counts, box + cage + bookshelf_small, 10 problems each, the
# same successes: 28/30 on numbers 1..49, 29/30 on 51..99), QPs per problem / median / mean path
# of the successes (rad), 1..49 then 51..99: before 22.5 / 4.97 / 5.17 and 26.1 / 4.59 / 4.82;
# with 0.5 and 3: 20.8 / 4.85 / 5.18 and 22.7 / 4.59 / 4.84. Other pairs (1..49): 0.5 and no
# limit 27.7 / 4.79 / 4.94 (51..99: 30.7 / 4.59 / 4.71, SCO steps per call box 20 -> 32); 0.1 and
# 1 18.5 / 4.99 / 5.35 (51..99: 19.9 / 4.59 / 4.97); 0.1 and 2 20.5 / 4.98 / 5.20; 0.3, no limit
# 24.2 / 4.98 / 5.04; 0.5 and 2 19.6 / 4.99 / 5.30 (51..99: 21.3 / 4.59 / 4.90).
POLISH_SHRINK = 0.5
POLISH_REJECTS = 3
# `via_point_seeds`' length_weight of the planner's via-point seeds (m of the sphere model's summed
# penetration per rad of joint-space length beyond the straight line's): the least penetrating of 16
# candidates was mostly a large detour (MBM box, numbers 1..19: picked seeds 5.5-10.4 rad long
# against straight lines of 3.3-4.5), and the long paths of the race were via-point seeds that won
# the long way round. Measured (benchmarks.mbm --half first --per-family 10, all 7 families, side by
# side with 0): the same 69/70 valid, QPs per problem search / polish / failed 2.8 / 4.6 / 7.7 ->
# 2.6 / 4.5 / 7.5, mean path of the successes 5.03 -> 4.85 rad (median 4.70 -> 4.71), the same 18
# roadmap attempts, SCO steps per call summed over the families 129 -> 124; 0.03 gave 4.86 rad and
# the same successes; 0.3 lost cage/0013 and made 23 roadmap attempts. Held out (--half second,
# side by side with c520952, alternating): the same 70/70 valid, QPs 3.0 / 4.7 / 9.7 -> 2.6 / 4.4 /
# 8.1, roadmap attempts 23 -> 19, mean path 4.77 -> 4.65 (median 4.54 both), steps 131 -> 114
SEED_LENGTH_WEIGHT = 0.1
# (n_starts, max_starts) of a racing call (every call of search="auto" but unrolled gradients; a
# differentiated one then converges from its valid point, `Planner.search`). search="converge"
# defaults to one start (the straight line or the given init) polished to convergence.
PLANNING_STARTS = (2, 8)
SEARCH_MODES = ("auto", "race", "converge")
# which seed of a problem is the roadmap's path (`torchtraj.optim.roadmap`): with the racing
# defaults the first refill once both first starts (straight line, best via point) stopped
# without a valid point (`ROADMAP_HOLD`), so that the problems the SCO solves from its cheap seeds never pay for
# the roadmap. Measured on the 350 MBM dev problems (benchmarks/mbm.py --without-roadmap): 112
# problems reached it, it found a path for 55, and 54 of them became valid from it. -1: never.
ROADMAP_SEED = 2
# the roadmap's seed is given only once the problem's other starts stopped too (`StartRows.hold`;
# False: as soon as its first start stops). A refill is per stopped row, so without it the first of
# the two first starts to stop without a valid point got the roadmap while its sibling still ran and
# often passed a few QPs later. Measured (benchmarks.mbm --per-family 10 --solo-per-family 2, all 7
# families, side by side with False): the same successes (70/70 and 14/14 solo on both halves),
# start indices and paths (to 4e-6 rad); roadmap attempts 18 -> 15 (numbers 1..49) and 19 -> 18
# (51..99), QPs per problem 10.99 -> 10.86 and 11.24 -> 11.20; the problems that need the roadmap
# get it a few SCO steps later: steps per call bookshelf_small 19 -> 22 (1..49), cage 16 -> 17 (51..99)
ROADMAP_HOLD = True
# RoadmapSettings fields of the roadmap's first attempt (at ROADMAP_SEED; {}: its defaults).
# tree_kids=16 (measured, --half first --per-family 10, all 7 families): the same 69/70 valid but
# 14 paths found in 18 attempts against 16, no cheaper roadmap (670 against 654 ms per problem,
# loaded machine), SCO steps per call box 15 -> 19, bookshelf_small 17 -> 20
ROADMAP_BUDGET = {}
# (seed index, RoadmapSettings fields) of a second roadmap attempt, for the problems still unsolved
# at that seed (index < 0: none; it also needs ROADMAP_SEED >= 0): fresh samples (its own salt) and
# a larger budget. The roadmap is probabilistically complete: a problem it found no path for at
# one budget may have one at a larger one, and only the problems that reach the seed pay for it.
# Measured on the 5 problems of the first half of the MBM dev set (numbers 1..49) that every seed
# failed (all 8 starts abandoned in the sphere model's penetration of a thin wall or leg; every
# plain roadmap attempt found no path): with another salt, the default budget found paths for 2 of
# 5, 1024 samples and 64 tree rounds for 3 of 5, and the SCO made each found path valid.
# With REFILL_WIDTH = 4 the first refill draws seeds 2, 3, 4 at once, and a retry at 4 was paid by
# every problem that needed a refill (first half of MBM box: roadmap calls 7 -> 12, roadmap time
# +50%); at 5 it came with the next stopped start (9 calls). With the default width it stays at 4.
ROADMAP_RETRY = (4, {"samples": 1024, "tree_rounds": 64})
# rows of a racing call per problem (at most max_starts): its n_starts first starts run alone, and
# its first refill (one of them stopped without a valid point) fills the spare rows too, so the few
# problems the cheap seeds do not solve run this many seeds at once. Every global step of the SCO
# linearizes the whole batch's running starts, and an unsolved problem's chain of seeds (max_starts
# of them, 11 QPs each before abandonment) sets the call's number of steps: run 2 at a time, 8 seeds
# are 44 steps for every problem of the batch. Once the batch's easy problems are done, a few more
# rows of the hard ones cost little (eager dispatch, not arithmetic, sets a linearization's cost).
# Measured side by side with main (30e5d20), 25 problems per family, all 7 families, width 4 with
# SCOSettings.stall_after=5 and ROADMAP_RETRY at seed 5: global SCO steps per call 32.6 -> 20.1
# (numbers 1..49) and 28.7 -> 21.4 (51..99), QPs per problem 16.8 -> 15.1 and 20.4 -> 17.7, valid
# 172 -> 172 and 172 -> 171 of 175, but the calls were SLOWER: box 51..99 8.7 -> 13.8 s, table_under_
# pick 10.5 -> 18.7 s per call (quiet machine, alternating): the roadmap, not the SCO's steps, set
# the time (box: 9 -> 15 roadmap calls, 2.8 -> 9.8 s of the call's 8.6 -> 17.0 s), and every
# problem that reaches its first refill sooner and wider pays for more of them. So the default
# width is n_starts (no spare rows): 4 is worth it only with a roadmap that costs no more than a
# few SCO steps per call.
REFILL_WIDTH = 2
# SCOSettings.refill_stall_after of a racing call (for None; 0: off): a start given by a refill (a
# problem's third and later seeds, after its first two stopped without a valid point) stops as
# ABANDONED once its violation made no progress (no new lowest value by sco.STALL_GAIN) within its
# last this many QPs, besides the halving rule (abandon_after). Exempt: the first starts (so the
# problems the cheap seeds solve reach the roadmap seed no sooner) and the roadmap's seeds
# (ROADMAP_SEED, ROADMAP_RETRY[0]: paths free in the exact geometry that the SCO repairs slowly in
# the sphere model; unexempted, MBM cage/0051, solved in 79 QPs from seed 4, was abandoned at a
# stall). Measured side by side (benchmarks.mbm, 10 problems per family, all 7 families): the same
# problems valid with the same paths (68/70 on numbers 1..49, 69/70 on 51..99) and the same roadmap
# attempts (21, 26); SCO steps per call 22.1 -> 20.7 and 26.0 -> 25.1 (cage 44 -> 39 and 45 -> 39,
# bookshelf_small 36 -> 31 on 1..49, the other families unchanged); QPs of an unsolved problem 88 ->
# 74.5 and 89 -> 73. With REFILL_WIDTH 4 and the retry at seed 6 as well (no exemption): 69/70 on
# 1..49 but 67/70 on 51..99.
REFILL_STALL_AFTER = 5
# SCOSettings.abandon_raises of a racing call (for None; 0: off): a start that has not passed the
# exact check stops as ABANDONED where it would raise its penalty for the k-th time (its trust box
# collapsed k times at a point the sphere model calls infeasible); the roadmap's seeds are exempt
# (as from REFILL_STALL_AFTER). Off: measured with k = 2 (benchmarks.mbm, box + cage +
# bookshelf_small, 10 problems each, side by side with main): the same successes (28/30 on numbers
# 1..49, 29/30 on 51..99) and failed-attempt QPs per problem 13.1 -> 12.5 and 14.0 -> 12.2, but on
# 51..99 box/0051, solved by its via-point seed after two penalty increases, lost that start and
# paid one more roadmap attempt (13 -> 15 attempts; box roadmap time per problem 377 -> 820 ms,
# side by side): a time gain only once the roadmap costs no more than a few SCO steps.
ABANDON_RAISES = 0
# SCOSettings.race_grace of a racing call (for None): QPs the other searching starts of a problem
# whose costs are below the passing point's may still run, once one of its starts passed the exact
# check, to pass it too (the kept start is then the better of the valid ones, `Planner._forward`);
# 0: they stop at once. Off: measured with 4 (--half first --per-family 10, all 7 families, side by
# side with 0; SEED_LENGTH_WEIGHT 0 / 0.1): the same 69/70 valid, mean path 5.03 -> 4.94 and 4.85 ->
# 4.77 rad, median 4.70 -> 4.64 and 4.71 -> 4.70, but QPs per problem 15.1 -> 17.5 and 14.6 -> 17.2
# (the straight line often passes a few QPs after the via-point seed, on a shorter path:
# bookshelf_tall/0015 5.02 -> 3.41 rad), SCO steps per call bookshelf_tall 9 -> 11. Without the
# cost condition: 20.1 QPs per problem, box 15 -> 19 steps per call
RACE_GRACE = 0
# KKT_TOL (the largest KKT residual of a point whose gradient is OK) and REFINE_TRUST (the first
# trust box of newton_polish="refine"'s continuation) live with the continuation
# (`torchtraj._backward.continuation`)
NEWTON_POLISH = (True, False, "refine")


def _finite(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a finite number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return x


def _positive(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a finite number > 0, got {value!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    return x


def _nonnegative(name: str, value) -> float:
    x = _finite(name, value)
    if x < 0:
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    return x


def _weight(name: str, value, n: int) -> Tensor:
    """A smoothness weight as a float64 tensor, scalar or (n,), finite and >= 0 (or an error naming it)."""
    try:
        w = torch.as_tensor(value.detach() if isinstance(value, Tensor) else value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise TypeError(f"{name}: expected a number or a tensor of shape ({n},), got {type(value).__name__}") from None
    if w.dim() > 1 or (w.dim() == 1 and w.shape[0] != n):
        raise ValueError(f"{name}: expected a scalar or shape ({n},), got shape {tuple(w.shape)}")
    if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
        raise ValueError(f"{name}: expected finite weights >= 0, got {w.tolist()}")
    return value if isinstance(value, Tensor) and value.requires_grad else w


def _learnable(learn_weights: bool | None, value) -> bool:
    if learn_weights is None:
        return isinstance(value, Tensor) and value.requires_grad
    if not isinstance(learn_weights, bool):
        raise TypeError(f"learn_weights: expected True, False or None, got {learn_weights!r}")
    return learn_weights


def _follows(module: nn.Module | None, x: Tensor) -> bool:
    """Whether every floating tensor of `module` has x's dtype and device (e.g. after
    ``planner.robot.to(...)``, the collision model's own buffers may not)."""
    if module is None:
        return True
    tensors = list(module.buffers()) + list(module.parameters())
    return all(t.dtype == x.dtype and t.device == x.device for t in tensors if t.is_floating_point())


_SHARED_ROBOT = "collision.model.robot."


def _drop_shared_robot(module, state_dict, prefix, local_metadata) -> None:
    """state_dict without the second copy of the robot (the collision model's reference to it)."""
    if module.collision is not None and getattr(module.collision.model, "robot", None) is module.robot:
        for key in [k for k in state_dict if k.startswith(prefix + _SHARED_ROBOT)]:
            del state_dict[key]


def _fill_shared_robot(module, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                       error_msgs) -> None:
    """load_state_dict: the collision model's robot entries from the "robot.*" ones (one robot)."""
    if module.collision is not None and getattr(module.collision.model, "robot", None) is module.robot:
        for key in [k for k in state_dict if k.startswith(prefix + "robot.")]:
            state_dict.setdefault(prefix + _SHARED_ROBOT + key[len(prefix + "robot."):], state_dict[key])


@contextlib.contextmanager
def _thread_limits():
    """BLAS at one thread for the duration of a planner call (restored after), if threadpoolctl
    is installed.

    The planner's numpy algebra is on matrices of ~100 x 100, where BLAS threads only add
    synchronization: with OpenBLAS's default threads one 99x70 JᵀJ took 7.9 ms under load
    against 0.02 ms single-threaded (measured). torch's intra-op thread count is the user's
    (proxsuite's process-wide OpenMP change is undone by `BatchQPSolver`); proxsuite itself runs
    `SCOSettings.qp.num_threads` (1) threads.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: without it BLAS keeps its own setting
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def _rows(problem: Problem, rows: list) -> Problem:
    """The sub-batch of problems ``rows`` (a list of indices): the problem itself when that is all
    of them in order (a selection would copy the same rows)."""
    if rows == list(range(problem.batch_size)):
        return problem
    return problem.select(torch.tensor(rows, dtype=torch.long, device=problem.start.device))


def _gather_validation(verdicts: list) -> ValidationResult:
    """One `ValidationResult` from per-problem pieces ``(result, row, _)``."""
    cat = lambda name: torch.stack([getattr(v, name)[j] for v, j, _ in verdicts])  # noqa: E731
    pick = lambda name: [getattr(v, name)[j] for v, j, _ in verdicts]  # noqa: E731
    return ValidationResult(valid=cat("valid"), in_limits=cat("in_limits"), collision_free=cat("collision_free"),
                            first_time=cat("first_time"), first_s=cat("first_s"), first_pair=pick("first_pair"),
                            reason=pick("reason"), checks=cat("checks"))


@dataclass
class PlanResult:
    """What `Planner.forward` returns for a batch of B problems.

    Attributes:
        traj: (B, T, n) trajectories (the best start of each problem).
        success: (B,) bool: valid by the exact validator (collision-free between waypoints,
            within joint limits) and at the goal, from a valid start and goal.
        status: (B,) long `Status` of the optimizer for the kept start (CONVERGED: a KKT point;
            FEASIBLE: stopped valid before convergence, see `torchtraj.optim.sco`).
        iterations: (B,) accepted SQP steps and qp_solves: (B,) QPs solved, both of the kept start.
        qp_solves_all: (B,) QPs solved by all starts of the problem (replaced ones included).
        merit: (B,) final merit; violation: (B,) largest constraint violation.
        valid_start, valid_goal: (B,) bool.
        start_index: (B,) which initial trajectory was kept: 0 the straight line (or the given
            init), j >= 1 the j-th via-point seed.
        history: per problem, merit after each accepted step.
        gradient: (B,) long `torchtraj._backward.adjoint.GradientStatus` per problem known at the
            forward (OK, WEAKLY_ACTIVE, APPROXIMATE, NOT_CONVERGED, INVALID, QP_FAILED; the last
            three get a zero gradient), or None when the call is not differentiated. Never
            modified afterwards.
        gradient_report: the `GradientReport` of the call (None when not differentiated). Its
            ``status`` is None until ``loss.backward()`` runs through ``traj``; then it is
            `gradient` plus what only the backward finds (DEGENERATE: singular KKT system,
            minimum-norm solution; NONFINITE: zero gradient), the worst over repeated backwards.
            `backward_status` reads it.
        polished: (B,) bool, the kept solution was Newton-polished on its active set
            (``Planner(newton_polish=True)``), or None where no polish was tried (racing calls,
            unrolled gradients).
        kkt_residual: (B,) largest |∇ₓLag| and |c_A| on the active set at the returned point
            (after the polish; 0 for problems that did not converge), None where not measured.
        validation: the `ValidationResult` of the kept trajectories.
        sco: the `SCOResult` of the kept starts (B rows: final rows and QP multipliers at the
            kept trajectories, for the backward pass; empty lists in a racing call where no input
            and no weight requires grad, which reads neither).
        timings: seconds for the whole batch: "total", "sco" (the SCO loops), inside it "terms"
            (term rows: kinematics and collision), "qp_build", "qp" (solves), "check" (exact
            validation of candidates); "seeds"; "validate" (all exact validation, "check" included);
            "polish" (the Newton polish of a differentiated call, `newton_polish`).
    """

    traj: Tensor
    success: Tensor
    status: Tensor
    iterations: Tensor
    qp_solves: Tensor
    merit: Tensor
    violation: Tensor
    valid_start: Tensor
    valid_goal: Tensor
    start_index: Tensor
    qp_solves_all: Tensor
    history: list
    validation: object
    sco: SCOResult = field(repr=False)
    timings: dict = field(default_factory=dict)
    gradient: Tensor | None = None
    gradient_report: GradientReport | None = field(default=None, repr=False)
    polished: Tensor | None = None
    kkt_residual: Tensor | None = None

    @property
    def backward_status(self) -> Tensor | None:
        """(B,) long `GradientStatus` after the last ``loss.backward()`` (`gradient` before one;
        None when not differentiated)."""
        return None if self.gradient_report is None else self.gradient_report.final


class Planner(nn.Module):
    """Batched, differentiable trajectory optimization (TrajOpt's SCO on proxsuite).

    Args:
        robot: the `Robot`.
        n_steps: T, waypoints per trajectory (start and end included).
        collision: "spheres", "fcl", a `CollisionModel`, or None (free space).
        d_safe: safety distance (m) of the collision term; d_check: pairs beyond d_safe + d_check
            are left out.
        continuous: continuous-time collision rows (swept volume of each segment, which holds both
            of its waypoints) instead of rows at the waypoints.
        velocity_weight, acceleration_weight: per-joint (n,) or scalar smoothness weights, >= 0
            (kept as logs). Learnable (`nn.Parameter`s) when ``learn_weights`` is True, or, with
            ``learn_weights=None`` (default), when the weight given is a tensor that requires grad.
        learn_weights: see above. Non-learnable weights are buffers (they move with ``.to()``),
            so a call with plain tensor inputs builds no backward graph and plans in "race" mode.
        terms: extra `Term`s (user costs and constraints).
        settings: `SCOSettings` (TrajOpt's defaults, with the first-feasible stop, polishing
            and abandonment of `torchtraj.optim.sco`). With ``polish_iters=None`` (default) a
            valid start of a racing call polishes at most `POLISH_ITERS` steps, stopping earlier
            at a step that gains less than `POLISH_TOL` of its merit, and to convergence otherwise
            (the adjoint is exact at a KKT point only). With ``check_violation=None`` (default) a
            racing call checks points whose sphere-model violation is within ``d_safe``
            (`SCOSolver._candidate`).
        collision_coeff: coefficient of the collision penalty (times mu).
        search: how a call searches, "auto" (default), "race" or "converge".
            "race": several starts per problem race (the first whose point passes the exact
            validator stops the others), a start that stops without a point the sphere model
            calls feasible still has its last point checked once by the exact validator
            (`SCOSolver.solve`'s check_stopped: the model is conservative), a stopped start is
            replaced by the next seed, a point the model calls nearly feasible (violation within
            ``d_safe``) is checked too, and the winner polishes its smoothness up to `POLISH_ITERS`
            accepted steps, until a step gains less than `POLISH_TOL` (with
            ``SCOSettings.polish_iters=None``): the fastest and most successful way to plan.
            "converge": one start (by default) run by TrajOpt's loop to convergence.
            "auto": "race"; when the call builds a backward graph (``backward="adjoint"``, grad
            mode on and an input, world tensor or term parameter requiring grad) the race's valid
            point is then continued by TrajOpt's loop to convergence, polished to a KKT point and
            differentiated there (the continued point replaces the race's only where the exact
            validator passes it; else the race's point is kept with gradient status
            NOT_CONVERGED), so a differentiated call solves what a plain call solves. Unrolled
            gradients (``backward="unroll"``) use "converge". `check_gradients` differentiates
            the user's call at its own search and re-solves the perturbed problems converging,
            warm-started at that call's point.
        n_starts: initial trajectories per problem solved at once (the straight line, or
            `init`, first; the others are via-point seeds ranked on the problem's own scene,
            `torchtraj.optim.seeds`). Default (None): 2 when racing, 1 when converging
            (`PLANNING_STARTS`).
        max_starts: initial trajectories per problem in all: a start that stops without passing the
            validator while its problem is unsolved is replaced by the next seed, until the problem
            has run max_starts of them: seed `ROADMAP_SEED` (2, the first replacement with the
            defaults) is a lazy-PRM path on the sphere model of the problem's own scene
            (`torchtraj.optim.roadmap`, with RRT-Connect trees grown from start and goal where
            the plain roadmap finds no path; a via-point seed where it finds none), seed
            ``ROADMAP_RETRY[0]`` (4) a second roadmap with fresh samples and a larger budget, the
            others via-point seeds. A problem's first refill gives it `REFILL_WIDTH` starts at once
            (2 by default: none beyond its n_starts; with 4, seeds 2, 3, 4 beside its running one). Every seed only initializes the SCO: its result is judged by the
            exact validator. Default (None): 8 when racing, else n_starts.
        seed: seed of the via-point draws (each problem's draw also depends on its own start and
            goal only, never on its batch-mates).
        validate_resolution: the validator's largest link-point motion between checks (m).
        d_self: safety distance of self-collision pairs (default -0.02 m with "spheres", whose
            conservative cover makes neighbouring links overlap where the meshes do not; else 0).
        backward: "adjoint" (one linear solve of the KKT/costate system at the solution) or
            "unroll" (autograd through the accepted iterations), or "none" (detached output).
        adjoint: `AdjointSettings` of the backward pass (active-set tolerances, solver choice,
            the policy for unconverged problems); default `AdjointSettings()`.
        newton_polish: a differentiated call (``search="auto"`` with a backward graph, after its
            continuation) or a converging one (``search="converge"``) finishes each converged kept solution with Newton steps on the KKT conditions of its
            active set (`torchtraj._backward.polish`), so that the returned point is a KKT point
            to round-off and the adjoint's gradient is the exact derivative there, rather than at
            the SCO's stopping point (TrajOpt's loop stops where its model stops improving: at
            the default tolerances about 1e-3 from stationary), and a warm-started re-solve of a
            perturbed problem reaches the perturbed optimum. A polish that changes the active
            set, leaves the joint limits or does not lower the KKT residual is dropped for that
            problem (`PlanResult.polished`); a converged problem whose returned point is not a
            KKT point to `KKT_TOL` then gets `GradientStatus.APPROXIMATE` (the adjoint at the
            SCO's point: not the exact derivative of the solution map). Before the polish the
            rows are rebuilt with one row per sub-segment piece of each collision pair
            (`torchtraj._backward.continuation.kink_terms`; TrajOpt's loop can stop at a kink of
            a pair's min over its pieces, where no KKT point of one row exists). "refine" (default): such a problem's SCO also
            goes on from its point with the tolerances of a KKT point (`fd_settings`, a row per
            piece, a first trust box `REFINE_TRUST`, at most 200 more iterations) and is polished
            again. The continuation starts at a low ℓ1 penalty, 3·max|λ|/coeff of the problem's
            rows capped at TrajOpt's 10 (exact-penalty theory asks coeff·mu > ‖λ‖∞; a high one
            rejects the steps that slide along curved rows), and is redone from the SCO's point
            at the default penalty only where that point's polish misses `KKT_TOL`
            (`torchtraj._backward.continuation.continuation_penalties`; measured, 3 problems
            per family both halves: OK 10 -> 14 and 8 -> 13, no status or success lost). The continued point replaces the SCO's only where the exact validator passes
            it (or the SCO's point failed too). Measured on problem 0 of box, bookshelf_small,
            bookshelf_thin (APPROXIMATE with True): OK with KKT residuals 1e-15 to 4e-14 on
            bookshelf_small and bookshelf_thin; on box the polish from the continued point
            (residual 4.4e-5) converged in 2 of 3 runs (APPROXIMATE otherwise). The refinement
            costs only the problems that need it (measured side by side, 2 loaded cores: B = 1
            table_under_pick 2.0-2.3 s either way; bookshelf_thin 17-54 s against 25-41 s for
            True, whose failing polish tries 3 active sets; B = 21, 3 problems per family, forward
            520-580 s against 250-260 s, OK 14 of 42 against 7, APPROXIMATE 10 against 18,
            `benchmarks/backward.py --status-counts 3`). Chosen as the default: a differentiated
            call is for its gradient, which is exact only at a KKT point.
            Racing calls without a backward graph and ``backward="unroll"`` gradients are never
            polished. False: no Newton step; a differentiated converged point's KKT residual is
            still measured, and one above `KKT_TOL` gets `GradientStatus.APPROXIMATE`.
    """

    def __init__(self, robot: Robot, n_steps: int = 12, collision="spheres", d_safe: float = 0.01,
                 d_check: float = 0.04, continuous: bool = True, velocity_weight=1.0, acceleration_weight=0.0,
                 terms: list[Term] | None = None, settings: SCOSettings | None = None, n_starts: int | None = None,
                 max_starts: int | None = None, seed: int = 0, validate_resolution: float = 0.005, collision_coeff: float = 20.0,
                 backward: str = "adjoint", d_self: float | None = None, adjoint: AdjointSettings | None = None,
                 search: str = "auto", learn_weights: bool | None = None, newton_polish: bool | str = "refine"):
        super().__init__()
        if newton_polish not in NEWTON_POLISH or not isinstance(newton_polish, (bool, str)):
            raise ValueError(f"newton_polish: expected one of {NEWTON_POLISH}, got {newton_polish!r}")
        self.newton_polish = newton_polish
        if search not in SEARCH_MODES:
            raise ValueError(f"search: expected one of {SEARCH_MODES}, got {search!r}")
        self.search = search
        if backward not in BACKWARD_MODES:
            raise ValueError(f"backward: expected one of {BACKWARD_MODES}, got {backward!r}")
        self.backward = backward
        if adjoint is not None and not isinstance(adjoint, AdjointSettings):
            raise TypeError(f"adjoint: expected torchtraj.AdjointSettings or None, got {type(adjoint).__name__}")
        self.adjoint_settings = adjoint
        if not isinstance(robot, Robot):
            raise TypeError(f"robot: expected a torchtraj.Robot, got {type(robot).__name__}")
        if not isinstance(n_steps, int) or n_steps < 3:
            raise ValueError(f"n_steps: expected an int >= 3 (start, at least one free waypoint, end), got {n_steps!r}")
        if n_starts is not None and (isinstance(n_starts, bool) or not isinstance(n_starts, int) or n_starts < 1):
            raise ValueError(f"n_starts: expected an int >= 1 or None, got {n_starts!r}")
        if max_starts is not None and (isinstance(max_starts, bool) or not isinstance(max_starts, int)
                                       or max_starts < (n_starts or 1)):
            raise ValueError(f"max_starts: expected an int >= n_starts = {n_starts or 1} or None, got {max_starts!r}")
        self._n_starts, self._max_starts = n_starts, max_starts  # None: decided per call by the search mode
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise TypeError(f"seed: expected an int, got {seed!r}")
        if settings is not None and not isinstance(settings, SCOSettings):
            raise TypeError(f"settings: expected a torchtraj.SCOSettings or None, got {type(settings).__name__}")
        self.validate_resolution = _positive("validate_resolution", validate_resolution)
        _nonnegative("d_check", d_check)
        _finite("d_safe", d_safe)
        _positive("collision_coeff", collision_coeff)
        if d_self is not None:
            _finite("d_self", d_self)
        self.robot = robot
        self.n_steps = n_steps
        self.seed = seed
        self.settings = settings or SCOSettings()
        smooth = [JointVelocity(_weight("velocity_weight", velocity_weight, robot.n), n=robot.n,
                                learnable=_learnable(learn_weights, velocity_weight))]
        if acceleration_weight is not None:
            acc = _weight("acceleration_weight", acceleration_weight, robot.n)
            if bool((acc > 0).any()):
                smooth.append(JointAcceleration(acc, n=robot.n, learnable=_learnable(learn_weights, acceleration_weight)))
        self.smoothness = nn.ModuleList(smooth)
        if d_self is None:  # the sphere cover is conservative: neighbouring links may overlap a little
            d_self = -0.02 if collision == "spheres" else 0.0
        if isinstance(collision, str):
            collision = make_collision_model(robot, collision)
        if collision is not None and not isinstance(collision, CollisionModel):
            raise TypeError(f"collision: expected 'spheres', 'fcl', a CollisionModel or None, got {type(collision).__name__}")
        self.collision = (
            # swept volumes contain both end poses: continuous rows replace the discrete ones
            Collision(collision, d_safe=d_safe, d_check=d_check, continuous=continuous, discrete=not continuous,
                      coeff=collision_coeff, d_self=d_self)
            if collision is not None else None
        )
        # a pose goal is as hard a constraint as the joint goal it replaces (which is eliminated):
        # an l1 penalty holds a constraint exactly only where its weight exceeds its multiplier,
        # and near the target that multiplier is what the collision rows (weight coeff * mu) gain
        # by moving the end; with weight mu alone the end drifts 1-9 cm off a target beside an
        # obstacle (MBM table_pick/_under_pick). So the pose rows weigh as much as a collision row.
        self.pose_goal = PoseGoal(coeff=collision_coeff)
        for i, t in enumerate(terms or []):
            if not isinstance(t, Term):
                raise TypeError(f"terms[{i}]: expected a torchtraj Term, got {type(t).__name__}")
        self.terms = nn.ModuleList(terms or [])
        self._copies = {}
        # the collision model refers to the same Robot: its buffers are saved once, as "robot.*"
        self.register_state_dict_post_hook(_drop_shared_robot)
        self.register_load_state_dict_pre_hook(_fill_shared_robot)

    # ------------------------------------------------------------------ helpers
    def starts(self, racing: bool) -> tuple[int, int]:
        """(n_starts, max_starts) of a racing or a converging call (the given values, else the defaults)."""
        if racing:
            k = self._n_starts or PLANNING_STARTS[0]
            return k, self._max_starts or max(PLANNING_STARTS[1], k)
        k = self._n_starts or 1
        return k, self._max_starts or k

    @property
    def n_starts(self) -> int:
        """Starts per problem of a call that is not differentiated (see ``search``)."""
        return self.starts(self.search != "converge")[0]

    @property
    def max_starts(self) -> int:
        return self.starts(self.search != "converge")[1]

    def _robot_like(self, x: Tensor) -> Robot:
        """The robot (and collision model) in x's dtype/device, converted once and cached."""
        if self.robot.dtype == x.dtype and self.robot.device == x.device and _follows(self.collision, x):
            return self.robot, self.collision
        key = (x.dtype, x.device, self.robot.dtype, self.robot.device)
        if key not in self._copies:
            # one deep copy of robot and collision term together (the term's model refers to the
            # robot: the memo keeps that reference on the copy); a shallow copy of the term would
            # share its submodules with the original and a later .to() would change both
            memo = {}
            robot = copy.deepcopy(self.robot, memo).to(device=x.device, dtype=x.dtype)
            coll = None if self.collision is None else copy.deepcopy(self.collision, memo).to(device=x.device, dtype=x.dtype)
            self._copies = {key: (robot, coll)}  # the copies of the robot's current dtype/device only
        return self._copies[key]

    def _check(self, start, goal, world, init):
        n, T = self.robot.n, self.n_steps
        if not isinstance(start, Tensor):
            raise TypeError(f"start: expected a torch.Tensor (B, {n}), got {type(start).__name__}")
        if start.dim() != 2 or start.shape[1] != n or not start.is_floating_point():
            raise ValueError(f"start: expected a float tensor of shape (B, {n}), got {tuple(start.shape)} {start.dtype}")
        if not torch.isfinite(start).all():
            raise ValueError("start: contains NaN or Inf")
        B = start.shape[0]
        if isinstance(goal, Tensor):
            if goal.shape != start.shape:
                raise ValueError(f"goal: expected shape {tuple(start.shape)} like start, got {tuple(goal.shape)}")
            if goal.dtype != start.dtype or goal.device != start.device:
                raise TypeError(f"goal: expected {start.dtype} on {start.device} like start, got {goal.dtype} on {goal.device}")
        elif isinstance(goal, PoseTarget):
            if goal.position.shape != (B, 3) or not torch.isfinite(goal.position).all():
                raise ValueError(f"goal.position: expected finite (B, 3) = ({B}, 3), got {tuple(goal.position.shape)}")
            if goal.quaternion is not None and (goal.quaternion.shape != (B, 4) or not torch.isfinite(goal.quaternion).all()):
                raise ValueError(f"goal.quaternion: expected finite (B, 4) = ({B}, 4), got {tuple(goal.quaternion.shape)}")
            self.robot.link_index(goal.link)
        else:
            raise TypeError(f"goal: expected a joint goal tensor (B, {n}) or a PoseTarget, got {type(goal).__name__}")
        if world is not None:
            if not isinstance(world, World):
                raise TypeError(f"world: expected a torchtraj.World or None, got {type(world).__name__}")
            if world.batch_size not in (1, B):
                raise ValueError(f"world: expected batch_size 1 or B = {B}, got {world.batch_size}")
        if init is not None:
            if not isinstance(init, Tensor) or init.shape != (B, T, n):
                raise ValueError(f"init: expected a tensor of shape (B, T, n) = ({B}, {T}, {n}), got "
                                 f"{tuple(init.shape) if isinstance(init, Tensor) else type(init).__name__}")
            if not torch.isfinite(init).all():
                raise ValueError("init: contains NaN or Inf")

    def _seeds(self, problem: Problem, init: Tensor | None, K: int, coll) -> Tensor:
        """(B, K, T, n) the first initial trajectories: the given or straight-line trajectory, then
        via-point seeds 1..K-1 scored on the problem's own scene (`torchtraj.optim.seeds`)."""
        first = (problem.straight_line() if init is None else init.detach().to(problem.start))[:, None]
        if K == 1:
            return first
        B = problem.batch_size
        rows = [b for b in range(B) for _ in range(K - 1)]  # K = 2: all of them in order (no selection)
        rest = self._seed_paths(_rows(problem, rows), list(range(1, K)) * B, coll)
        return torch.cat([first, rest.reshape(B, K - 1, *rest.shape[1:])], 1)

    def _seed_paths(self, problem: Problem, which: list, coll, timings: dict | None = None) -> Tensor:
        """(P, T, n): seed number ``which[i]`` of problem i, a function of the problem and j only:
        seed `ROADMAP_SEED` is the lazy-PRM path on the sphere model (`torchtraj.optim.roadmap`,
        drawn with salt j) where one is found, and so is seed ``ROADMAP_RETRY[0]`` (with the larger
        budget ``ROADMAP_RETRY[1]``); every other one (and a roadmap seed without a path) is the
        via-point seed drawn with salt j."""
        model = coll.model if coll is not None and problem.world is not None else None
        d_safe = coll.d_safe if coll is not None else 0.0
        out = [None] * problem.batch_size
        attempts = [(ROADMAP_SEED, ROADMAP_BUDGET)] + ([ROADMAP_RETRY] if ROADMAP_SEED >= 0 and ROADMAP_RETRY[0] >= 0 else [])
        for j_road, budget in attempts:
            road = [i for i, w in enumerate(which) if w == j_road]
            if not road or j_road < 0 or model is None or problem.goal is None:
                continue
            t0 = time.perf_counter()
            r = roadmap_paths(_rows(problem, road), model, seed=self.seed, salt=j_road,
                              settings=RoadmapSettings(d_self=coll.d_self, **budget))
            for k, i in enumerate(road):
                if bool(r.found[k]):
                    out[i] = r.traj[k]
            if timings is not None:
                timings["roadmap"] = timings.get("roadmap", 0.0) + time.perf_counter() - t0
                timings["roadmap_found"] = timings.get("roadmap_found", 0) + int(r.found.sum())
                timings["roadmap_calls"] = timings.get("roadmap_calls", 0) + len(road)
        for j in sorted(set(which)):
            idx = [i for i, w in enumerate(which) if w == j and out[i] is None]
            if not idx:
                continue
            paths = via_point_seeds(_rows(problem, idx), 1, seed=self.seed, salt=j, model=model, d_safe=d_safe,
                                    length_weight=SEED_LENGTH_WEIGHT)[:, 0]
            for k, i in enumerate(idx):
                out[i] = paths[k]
        return torch.stack(out)

    def _ik_seed_problem(self, robot: Robot, problem: Problem, pose: PoseTarget, S: int, coll):
        """Joint-goal stand-ins of a pose-goal problem for its seeds: a function that gives seed
        number j of problem b, for lists of (b, j).

        Problem b's stand-in goals are its IK candidates (`torchtraj.optim.ik.goal_candidates`:
        up to S distinct collision-free solutions, the nearest to the start first, then the one
        whose straight line runs least through the scene; c_b of them, or the best attempt when
        none is valid). The seeds cycle over the first m_b = min(c_b, SEED_CANDIDATES) of them:
        seed j is the joint-goal seed number j // m_b (`_seed_paths`: the straight line for 0,
        the roadmap's path for `ROADMAP_SEED`, else via points) to candidate j mod m_b. So the
        racing starts and the refills of a problem try both promising goals first and then give
        each the seeds a joint goal gets, rather than spreading the starts over far IK branches
        (on the redundant Fetch those use up the starts that refining a near one needs).
        Only the seeds use these goals: the SCO's problem keeps the pose goal (its last waypoint
        free under the `PoseGoal` term), and the validator and pose tolerance decide success.
        """
        model = coll.model if coll is not None and problem.world is not None else None
        with torch.no_grad():
            # one generator per problem: a problem's candidates never depend on its batch-mates
            cand = goal_candidates(robot, pose, problem.start, problem.world, num=S, model=model,
                                   d_safe=coll.d_safe if coll is not None else 0.0, n_steps=self.n_steps,
                                   generator=[torch.Generator().manual_seed(self.seed) for _ in range(problem.batch_size)])
        m = cand.count.clamp(min=1, max=SEED_CANDIDATES).tolist()  # (B,)
        dev = problem.start.device

        def paths(bs: list, js: list) -> Tensor:  # (P, T, n): seed js[i] of problem bs[i]
            rows = problem.select(torch.tensor(bs, device=dev))
            goals = cand.q[torch.tensor(bs, device=dev), torch.tensor([j % m[b] for b, j in zip(bs, js)], device=dev)]
            rows = Problem(robot, rows.start, goals.to(rows.start), None, rows.world, self.n_steps)
            out = rows.straight_line()  # (P, T, n)
            via = [i for i, (b, j) in enumerate(zip(bs, js)) if j >= m[b]]
            if via:
                idx = torch.tensor(via, device=dev)
                out[idx] = self._seed_paths(rows.select(idx), [js[i] // m[bs[i]] for i in via], coll)
            return out

        return paths

    def _check_fn(self, robot: Robot, problem: Problem, cache: dict, attempt: list, checker: StateValidator, R: int):
        """The SCO's acceptance test: the exact validator (and the pose tolerance for pose goals).
        Verdicts are cached per (row, attempt) for `PlanResult.validation` (the last one of a row
        is that of its final trajectory: `SCOSolver` checks a kept start's final point last).
        `problem` holds the rows (R per problem of the call); `checker` is the call's validator
        (`_endpoints`), whose fcl objects every check reuses: row i is checked in world i // R."""

        # the user's constraint terms are not the validator's to judge: a candidate must also
        # hold them within the SCO's constraint tolerance (a stopped start checked before a
        # refill, or the late check, is not a point the SCO found feasible)
        constraints = [t for t in self.terms if getattr(t, "constraint", False)]
        tol = self.settings.cnt_tolerance

        def check(idx: Tensor, traj: Tensor) -> Tensor:
            v = validate(robot, checker.world, traj, resolution=self.validate_resolution,
                         world_index=torch.div(idx, R, rounding_mode="floor"), checker=checker)
            ok = v.valid.to(traj.device)
            if problem.pose_goal is not None:
                ok = ok & problem.pose_goal.select(idx).reached(robot, traj[:, -1])
            if constraints:
                sub = problem.select(idx)
                with torch.no_grad():
                    for t in constraints:
                        rows = t.linearize(traj.detach(), sub)
                        bad = rows.value.abs() if t.kind == "eq" else rows.value.clamp(min=0)
                        worst = torch.zeros(len(idx), dtype=traj.dtype, device=traj.device)
                        if len(rows):
                            worst = worst.index_reduce_(0, rows.batch, bad.to(traj.dtype), "amax")
                        ok = ok & (worst <= tol)
            for j, i in enumerate(idx.tolist()):
                # the verdict of the trajectory the SCO returns: a refused polished point sends
                # the start back to its last passing point, whose verdict is kept
                old = cache.get((i, attempt[i]))
                if bool(ok[j]) or old is None or not old[2]:
                    cache[(i, attempt[i])] = (v, j, bool(ok[j]))
            return ok

        return check

    # ------------------------------------------------------------------ forward
    def forward(self, start: Tensor, goal, world: World | None = None, init: Tensor | None = None) -> PlanResult:
        """Plan a batch of problems.

        Args:
            start: (B, n) start configurations (their dtype and device are the result's).
            goal: (B, n) joint goals, or a `PoseTarget` (link, position (B, 3), quaternion (B, 4) or None).
                A joint-goal row with NaN/Inf gets `Status.INVALID_GOAL` (its trajectory stays at
                its start); the other problems are planned.
            world: a `World` of batch 1 (shared) or B, or None (free space).
            init: optional (B, T, n) initial trajectories (warm start), the first start of each
                problem; default straight lines.

        Returns:
            a `PlanResult`.
        """
        self._check(start, goal, world, init)
        if start.shape[0] == 0:
            return self._empty(start)
        bad_goal = None
        if isinstance(goal, Tensor):
            # a goal row with NaN/Inf is that problem's INVALID_GOAL, planned as a stay at its start
            # (a finite stand-in), so the rest of the batch goes on
            bad_goal = ~torch.isfinite(goal).all(-1)  # (B,)
            if bool(bad_goal.any()):
                goal = torch.where(bad_goal[:, None], start.detach(), goal)
        with _thread_limits():
            return self._forward(start, goal, world, init, bad_goal)

    def _empty(self, start: Tensor) -> PlanResult:
        """The result of a batch of zero problems (every field empty; `sco` None)."""
        dev = start.device
        long = lambda: torch.zeros(0, dtype=torch.long, device=dev)  # noqa: E731
        flag = lambda: torch.zeros(0, dtype=torch.bool, device=dev)  # noqa: E731
        return PlanResult(traj=start.new_zeros(0, self.n_steps, self.robot.n), success=flag(), status=long(),
                          iterations=long(), qp_solves=long(), merit=start.new_zeros(0), violation=start.new_zeros(0),
                          valid_start=flag(), valid_goal=flag(), start_index=long(), qp_solves_all=long(), history=[],
                          validation=None, sco=None, timings={"total": 0.0})

    def _call_problem(self, start: Tensor, goal, world: World | None) -> tuple:
        """The call's problem: ``(robot, coll, world, problem, joint_goal, pose)``, its world in
        start's dtype and device and expanded to the batch, its start and goal detached."""
        robot, coll = self._robot_like(start)
        B = start.shape[0]
        if world is not None:
            world = world.to(dtype=start.dtype, device=start.device)
            if world.batch_size == 1 and B > 1:
                world = world.expand(B)
        joint_goal = goal if isinstance(goal, Tensor) else None
        pose = goal if isinstance(goal, PoseTarget) else None
        problem = Problem(robot, start.detach(), None if joint_goal is None else joint_goal.detach(), pose, world, self.n_steps)
        if world is not None and coll is not None:
            # what the backend shares across a world's sub-batches, built once on the call's world
            # (`CollisionModel.prepare`; the sphere model's obstacle table): the start rows, the
            # roadmap's and the SCO's running problems select from it (`World.derived`)
            with torch.no_grad():
                coll.model.prepare(world)
        return robot, coll, world, problem, joint_goal, pose

    @staticmethod
    def _endpoints(robot: Robot, free_world: World, start: Tensor, joint_goal: Tensor | None, bad_goal) -> tuple:
        """Validity of start and goal (exact), before any optimization: ``(valid_start (B,),
        valid_goal (B,), status0 (B,), check)``, status0 RUNNING or the INVALID_GOAL / INVALID_START
        verdict, `check` the call's `StateValidator` of ``free_world`` (the search's exact checks reuse
        its fcl objects: a build took about 2.3 ms of CPU, and each made its obstacles' fcl objects again)."""
        check = StateValidator(robot, free_world)  # one validator (its fcl objects) for the whole call
        valid_start = check(start.detach())
        valid_goal = check(joint_goal.detach()) if joint_goal is not None else torch.ones_like(valid_start)
        if bad_goal is not None:
            valid_goal = valid_goal & ~bad_goal.to(valid_goal.device)
        status0 = torch.full((start.shape[0],), int(Status.RUNNING))
        status0[~valid_goal.cpu()] = int(Status.INVALID_GOAL)
        status0[~valid_start.cpu()] = int(Status.INVALID_START)
        return valid_start, valid_goal, status0, check

    def _search_settings(self, racing: bool, coll) -> SCOSettings:
        """The SCO settings of a racing or a converging call (the planner's own, with the racing
        defaults filled in where they are None); sets the sphere model's swept closest points."""
        settings = self.settings
        if settings.polish_iters is None and racing:
            # a racing call: a valid start polishes a bounded number of steps
            settings = dataclasses.replace(settings, polish_iters=POLISH_ITERS,
                                           polish_tol=max(settings.polish_tol, POLISH_TOL))
            if settings.polish_shrink_ratio is None and settings.polish_rejects is None:
                # ... shrinking its trust box less on a rejected step, and stopping at its third one
                # (a polish budget the user gives is run with TrajOpt's own trust region rules)
                settings = dataclasses.replace(settings, polish_shrink_ratio=POLISH_SHRINK, polish_rejects=POLISH_REJECTS)
        if settings.check_violation is None and racing and coll is not None:
            # the exact validator is the whole acceptance test of a racing call, and the sphere
            # cover is conservative (its distances are at most the meshes'): a point whose model
            # violation is within d_safe has sphere distances >= 0 to every obstacle, so it may well
            # be exactly free although the model calls it infeasible; it is checked then (and again
            # only after its violation halved, `SCOSolver._candidate`). Measured on the first half
            # of MBM cage (25 problems): the search to the first valid point fell from 12.4 to 6.4
            # QPs per problem (the model's violation stalls at 1e-3 to 1e-2 on exactly valid
            # points, where the starts used to run on until abandoned), with the same successes
            settings = dataclasses.replace(settings, check_violation=coll.d_safe)
        if settings.refill_stall_after is None and racing and REFILL_STALL_AFTER:
            # a problem's later seeds (its refills) stop at a stall of their violation
            settings = dataclasses.replace(settings, refill_stall_after=REFILL_STALL_AFTER)
        if settings.abandon_raises is None and racing:
            # a start whose trust box keeps collapsing at infeasible points stops (0: off)
            settings = dataclasses.replace(settings, abandon_raises=ABANDON_RAISES)
        if settings.race_grace is None and racing:
            # the other starts of a solved problem stop after RACE_GRACE QPs (0: at once)
            settings = dataclasses.replace(settings, race_grace=RACE_GRACE)
        if not racing:
            # converging (TrajOpt's own loop): every start runs to a KKT point of its model, which
            # the adjoint differentiates; no first-valid stop (the exact validator judges the
            # kept point afterwards) and no abandonment
            settings = dataclasses.replace(settings, abandon_after=0)
        if coll is not None and hasattr(coll.model, "exact_sweep"):
            # the sphere model's swept closest points: exact and differentiated for a converging
            # call and its backward (read again by loss.backward()), the bisection when racing
            coll.model.exact_sweep = not racing
        return settings

    def _start_rows(self, robot: Robot, coll, problem: Problem, init, pose, racing: bool, timings: dict) -> tuple:
        """The layout of the call's starts and their first seeds: ``(layout, big, inits,
        seed_paths)``, `big` the B*R rows' problems, ``seed_paths(rows, js)`` seed js[i] of row
        rows[i] (for the first seeds and the refills alike)."""
        B, dev = problem.batch_size, problem.start.device
        K, max_starts = self.starts(racing)
        # R rows per problem: its K first starts, then R - K spare rows (Status.WAITING) that its
        # first refill fills all at once (`REFILL_WIDTH`)
        # the roadmap's seeds keep the halving rule only (REFILL_STALL_AFTER)
        patient = {ROADMAP_SEED, ROADMAP_RETRY[0]} if ROADMAP_SEED >= 0 else set()
        hold = {ROADMAP_SEED} if ROADMAP_HOLD and ROADMAP_SEED >= 0 else set()
        layout = StartRows.layout(B, K, max_starts, REFILL_WIDTH, racing, patient, hold)
        R = layout.R
        big = problem.select(layout.problem_of(dev))
        # seeds of a pose goal run to its collision-free IK solutions in turn (seed j of a problem
        # to candidate j mod count; the last waypoint stays free in the SCO)
        t0 = time.perf_counter()
        if pose is not None and init is None:
            ik_paths = self._ik_seed_problem(robot, problem, pose, max_starts, coll)
            seed_paths = lambda rows, js: ik_paths([i // R for i in rows], js)  # noqa: E731
            first = seed_paths([b * R + k for b in range(B) for k in range(K)], list(range(K)) * B)  # (B*K, T, n)
        else:
            seed_paths = lambda rows, js: self._seed_paths(big.select(torch.tensor(rows, device=dev)), js, coll, timings)  # noqa: E731
            first = self._seeds(problem, init, K, coll).reshape(B * K, self.n_steps, robot.n)  # (B*K, T, n)
        inits = layout.inits(first.reshape(B, K, self.n_steps, robot.n))
        timings["seeds"] += time.perf_counter() - t0
        return layout, big, inits, seed_paths

    def _kept_starts(self, problem: Problem, terms: list, solver: SCOSolver, found: SearchOutcome, layout: StartRows,
                     cache: dict, need_rows: bool, timings: dict) -> tuple:
        """The kept start of each problem as one batch: ``(sco, verdicts, start_index, t_sco)``,
        `sco` a `SCOResult` of B problems (its rows and final-QP multipliers there only when
        `need_rows`: what the backward, the continuation and the Newton polish read), verdicts
        per problem ``(ValidationResult, index, valid)`` or None (never checked)."""
        res, B, R = found.res, layout.B, layout.R
        pick = found.best
        take = lambda name: getattr(res, name)[pick]  # noqa: E731
        traj, mu, trust = take("traj"), take("mu"), take("trust")
        t_sco = 0.0
        if need_rows:
            # one more convexification and QP per problem at the kept points; also where the call
            # could be differentiated but is not (grad mode off, inputs or weights that require
            # grad): `differentiable_traj` may be given its `sco` later
            t0 = time.perf_counter()
            rows, multipliers, merit, violation, t_fin = solver.at_solution(problem, terms, traj, mu, trust)
            t_sco = time.perf_counter() - t0
            for key in ("terms", "qp_build", "qp"):
                timings[key] += t_fin[key]
        else:
            # a racing call where nothing requires grad reads no rows or multipliers: the kept points' merit and
            # violation are those of the SCO's own convexification there (measured: the final
            # convexification and QP were ~1 QP and 1 linearization per problem, 2-3% of a call)
            rows, multipliers, merit, violation = [], [], take("merit"), take("violation")
        verdicts = [cache.get((pick[b], layout.attempt[pick[b]])) for b in range(B)]
        sco = SCOResult(
            traj=traj, status=take("status"), iterations=take("iterations"), qp_solves=take("qp_solves"),
            qp_solves_all=res.qp_solves_all.reshape(B, R).sum(1), attempts=res.attempts.reshape(B, R).sum(1),
            merit=merit, violation=violation, mu=mu, trust=trust, valid=None, checks=take("checks"),
            history=[res.history[i] for i in pick], steps=[res.steps[i] for i in pick],
            init=take("init"), rows=rows, multipliers=multipliers,
            timings={k: timings[k] for k in ("terms", "qp_build", "qp", "check")},
            work={k: v.reshape(B, R).sum(1) for k, v in res.work.items()},
            retries=None if res.retries is None else take("retries"))
        start_index = torch.tensor([layout.seed_of[i] for i in pick], device=problem.start.device)
        return sco, verdicts, start_index, t_sco

    def _forward(self, start, goal, world, init, bad_goal=None) -> PlanResult:
        t_all = time.perf_counter()
        timings = {"terms": 0.0, "qp_build": 0.0, "qp": 0.0, "check": 0.0, "seeds": 0.0}
        robot, coll, world, problem, joint_goal, pose = self._call_problem(start, goal, world)
        B, dev = start.shape[0], start.device
        t0 = time.perf_counter()
        free_world = world if world is not None else World.empty(B, dtype=start.dtype, device=start.device)
        valid_start, valid_goal, status0, checker = self._endpoints(robot, free_world, start, joint_goal, bad_goal)
        t_val = time.perf_counter() - t0
        terms = list(self.smoothness) + ([coll] if coll is not None and world is not None else []) + list(self.terms)
        if pose is not None:
            terms.append(self.pose_goal)
        wants_grad = self.backward != "none" and torch.is_grad_enabled() and self._needs_grad(start, goal, world, terms)
        # a differentiated call plans like a plain one (the race: same successes) and then goes on
        # from its kept valid point to a KKT point (TrajOpt's converging loop, the Newton polish and
        # the refine continuation: `torchtraj._backward.continuation.to_kkt_points` below), except
        # for unrolled gradients, which replay one start's own iterations
        racing = self.search == "race" or (self.search == "auto" and not (wants_grad and self.backward == "unroll"))
        solver = SCOSolver(self._search_settings(racing, coll))

        # the search: rows of starts per problem, raced (or converged) with refills (`torchtraj.optim.search`)
        layout, big, inits, seed_paths = self._start_rows(robot, coll, problem, init, pose, racing, timings)
        cache = {}  # (row, attempt) -> (ValidationResult, index in it, verdict)
        check_rows = self._check_fn(robot, big, cache, layout.attempt, checker, layout.R)
        found = run_search(solver, big, terms, inits, layout.statuses(status0), layout, check_rows, cache, racing,
                           seed_paths, timings, plannable=(valid_start & valid_goal).tolist())
        t_sco, t_val = found.t_sco, t_val + found.t_late

        # the kept starts as one batch: rows and final-QP multipliers there (the backward reads them)
        need_rows = wants_grad or not racing or self._needs_grad(start, goal, world, terms)
        sco, verdicts, start_index, t_fin = self._kept_starts(problem, terms, solver, found, layout, cache,
                                                              need_rows, timings)
        t_sco += t_fin
        merit, violation, traj = sco.merit, sco.violation, sco.traj
        success = torch.tensor([v is not None and v[2] for v in verdicts], dtype=torch.bool, device=dev)
        success &= valid_start.to(dev) & valid_goal.to(dev)
        missing = [b for b in range(B) if verdicts[b] is None]
        if missing:  # starts never checked (invalid start or goal): validated here for the report
            t0 = time.perf_counter()
            m = torch.tensor(missing, device=dev)
            v = validate(robot, free_world, traj[m], resolution=self.validate_resolution, world_index=m, checker=checker)
            for j, b in enumerate(missing):
                verdicts[b] = (v, j, False)
            t_val += time.perf_counter() - t0
        validation = _gather_validation(verdicts)
        sco = dataclasses.replace(sco, valid=success.clone())
        gradient, report, polished, kkt_res = None, None, None, None
        # ends at a KKT point: every adjoint-differentiated call, and a converging one without a
        # graph when newton_polish asks (racing calls without a graph and unrolled ones: never):
        # the continuation, the polish and their exact checks (`torchtraj._backward.continuation`)
        if (wants_grad and self.backward == "adjoint") or (not racing and not wants_grad and self.newton_polish):
            judge = Judge(robot, free_world, self.validate_resolution, problem, pose is not None, checker)
            kkt = to_kkt_points(problem, terms, sco, solver, verdicts, success, valid_start & valid_goal, judge,
                                settings=self.settings, adjoint=self.adjoint_settings,
                                newton_polish=self.newton_polish, racing=racing, coll=coll, timings=timings)
            sco, verdicts, success, polished, kkt_res = kkt.sco, kkt.verdicts, kkt.success, kkt.polished, kkt.kkt_res
            merit, violation, t_val = sco.merit, sco.violation, t_val + kkt.t_val
            # regathered whatever changed: the race continuation's `accept` replaces verdicts
            # even where nothing is polished afterwards (`KKTPoints.changed` False)
            validation = _gather_validation(verdicts)
        out_traj = sco.traj
        if wants_grad:
            # the problem built from the inputs themselves (not detached): what gradients flow to
            theta = Problem(robot, start, joint_goal, pose, world, self.n_steps)
            out_traj, gradient, report = differentiate(theta, terms, sco, polished, kkt_res, self.settings,
                                                       self.backward, self.adjoint_settings)
        total = time.perf_counter() - t_all
        timings.update({"total": total, "sco": t_sco, "validate": t_val + timings["check"]})
        return PlanResult(
            traj=out_traj,
            gradient=gradient,
            gradient_report=report,
            polished=polished,
            kkt_residual=kkt_res,
            success=success,
            status=sco.status,
            iterations=sco.iterations,
            qp_solves=sco.qp_solves,
            qp_solves_all=sco.qp_solves_all,
            merit=merit,
            violation=violation,
            valid_start=valid_start,
            valid_goal=valid_goal,
            start_index=start_index,
            history=sco.history,
            validation=validation,
            sco=sco,
            timings=timings,
        )

    @staticmethod
    def _needs_grad(start, goal, world, terms) -> bool:
        tensors = [start]
        tensors += [goal] if isinstance(goal, Tensor) else [goal.position, goal.quaternion]
        if world is not None:
            tensors += [world.position, world.quaternion, world.size]
        tensors += [p for t in terms for p in t.parameters()]
        return any(t is not None and t.requires_grad for t in tensors)
