"""OMPL's RRTConnect as a benchmark baseline, with a Python state-validity checker.

Install: ``pip install ompl==2.0.1`` (the nanobind bindings; manylinux2014 x86-64 wheels for
CPython 3.10-3.13). The checker is a plain Python callable `q (n,) -> bool`, so RRTConnect
sees exactly the collision model the benchmark validates with; an optional batched checker
`(k, n) -> (k,)` checks each motion in a few calls (a Python `MotionValidator`).

Cost. At this spacing the state checks are nearly all of the time (97-99% measured): with
`torchtraj.validate.StateValidator` on the Panda, about 1.3 ms a state one at a time and
0.26 ms a state in batches (idle machine), so an extension of RRTConnect's default range
(2.7 rad, ~730 states) costs 0.2-1 s, and many MBM problems need more than 10 s.

Motion validation. OMPL checks a motion by testing states spaced at most
``longest_valid_segment = fraction * max_extent`` apart in joint space (Euclidean norm over the
joints). We choose that spacing from the validator's rule "no link point moves more than
``resolution`` (5 mm) between checked states": a straight joint-space step ``dq`` moves any
point of the robot by at most ``L * |dq|``, where ``L`` is the largest spectral norm of a
collision point's Jacobian over the configuration space (`link_point_lipschitz`, estimated
on random configurations with a 10% margin; about 1.34 m/rad for the Panda). So the joint step
is ``resolution / L`` (about 3.7e-3 rad for the Panda at 5 mm), and OMPL's fraction is that
step over the space's maximum extent. (torchtraj's `validate` uses a more conservative,
per-segment lever-arm bound: about twice as many checks on a short segment, and past its check
cap on segments of several radians, which is why the returned path is densified, `max_step`.)

Seeding. ``ompl.util.RNG.setSeed(seed + 1)`` is called before the planner and its samplers are
built (OMPL seeds must be positive); with a deterministic checker the same seed gives the same
path (OMPL logs that "random number generation already started" when the seed is set again in
one process; measured: the results still follow the seed). OMPL's log level is set to
LOG_NONE during the call and restored afterwards.
"""
from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from benchmarks.baselines import BaselineResult, path_length

__all__ = ["plan_rrtconnect", "link_point_lipschitz", "densify"]

_INSTALL = "pip install ompl==2.0.1"


def _import_ompl():
    try:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(f"plan_rrtconnect needs OMPL's Python bindings: {_INSTALL}") from exc
    return ob, og, ou


def link_point_lipschitz(robot, samples: int = 256, seed: int = 0, margin: float = 1.1) -> float:
    """Largest displacement of any collision point per unit joint-space step, in m/rad.

    ``max_q max_p ||J_p(q)||_2`` (spectral norm of the (3, n) point Jacobian) over `samples`
    random configurations and every collision vertex of the robot, times `margin`. A joint
    step ``dq`` then moves no collision point by more than about ``L * ||dq||``.

    Args:
        robot: a `torchtraj.Robot`.
        samples: number of random configurations.
        seed: seed of the torch.Generator drawing them.
        margin: factor >= 1 on the sampled maximum.

    Returns:
        L in metres per radian (float).
    """
    import torch

    if samples < 1:
        raise ValueError(f"samples: expected >= 1, received {samples}")
    if margin < 1.0:
        raise ValueError(f"margin: expected >= 1, received {margin}")
    r = robot  # its own dtype/device: a norm estimate needs no float64
    links, pts = [], []
    for li in r.collision_links:
        for shape in r.collision_shapes[li]:
            links += [li] * len(shape.vertices)
            pts.append(torch.as_tensor(shape.vertices, dtype=r.dtype))
    if not pts:
        raise ValueError("robot: has no collision geometry, so no link point to bound")
    links_t = torch.tensor(links, device=r.device)  # (P,)
    pts_t = torch.cat(pts).to(r.device)  # (P, 3)
    gen = torch.Generator().manual_seed(int(seed))
    best = 0.0
    for chunk in range(0, samples, 64):
        q = r.random_configurations(min(64, samples - chunk), generator=gen)  # (b, n)
        J = r.point_jacobians(q, links_t, pts_t)  # (b, P, 3, n)
        best = max(best, float(torch.linalg.matrix_norm(J, ord=2).max()))
    return best * margin


def densify(path: np.ndarray, max_step: float) -> np.ndarray:
    """Insert evenly spaced states so that no segment of `path (m, n)` exceeds `max_step` (rad)."""
    p = np.asarray(path, dtype=np.float64)
    if len(p) < 2:
        return p.copy()
    out = [p[:1]]
    for a, b in zip(p[:-1], p[1:]):
        k = max(1, int(math.ceil(np.linalg.norm(b - a) / max_step)))
        s = np.arange(1, k + 1)[:, None] / k  # (k, 1)
        out.append(a + s * (b - a))  # (k, n)
    return np.concatenate(out)


def _BatchMotionValidator(si, ob, n: int, joint_step: float, check_batch, chunk: int):
    """A Python `ompl.base.MotionValidator` checking a motion's states with one batched call
    per `chunk` states (the class is made here so that ompl is imported lazily)."""

    class BatchMotionValidator(ob.MotionValidator):
        def checkMotion(self, s1, s2, *last_valid):  # noqa: N802 - OMPL's name
            a = np.fromiter((s1[i] for i in range(n)), np.float64, n)
            b = np.fromiter((s2[i] for i in range(n)), np.float64, n)
            k = max(1, int(math.ceil(np.linalg.norm(b - a) / joint_step)))
            frac = np.arange(1, k + 1)[:, None] / k  # (k, 1): the end state included
            for c in range(0, k, chunk):
                if not check_batch(a + frac[c : c + chunk] * (b - a)):  # (<=chunk, n)
                    return False
            return True

    return BatchMotionValidator(si)


def _simplify(simplifier, path, deadline: float, patience: int = 3, tol: float = 0.005) -> None:
    """OMPL's shortcutting one motion check at a time, stopping at `deadline` (perf_counter).

    `SimpleSetup.simplifySolution(t)` checks its time only between whole passes, and one pass
    with a slow Python checker overran a 10 s budget by 6-14 s (measured). Here each call tries
    one shortcut (a vertex reduction, then a partial shortcut); it stops after `patience` such
    pairs in a row that shortened the path by less than `tol` (relative).
    """
    idle = 0
    while idle < patience and path.getStateCount() > 2 and time.perf_counter() < deadline:
        before = path.length()
        if path.getStateCount() > 3 or idle == 0:  # 3 states: one possible reduction, tried once
            simplifier.reduceVertices(path, 1)
        if time.perf_counter() >= deadline:
            return
        simplifier.partialShortcutPath(path, 1)
        idle = idle + 1 if path.length() > (1.0 - tol) * before else 0


def _as_config(x, n: int, name: str) -> np.ndarray:
    try:
        a = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected an array of shape ({n},), received {type(x).__name__}") from None
    if a.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), received {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values, received {a.tolist()}")
    return a


def plan_rrtconnect(
    robot,
    world,
    start,
    goal,
    is_valid: Callable[[np.ndarray], bool],
    time_budget_s: float,
    seed: int | None = None,
    simplify: bool = True,
    resolution: float = 0.005,
    lipschitz: float | None = None,
    planner_range: float | None = None,
    is_valid_batch: Callable[[np.ndarray], np.ndarray] | None = None,
    batch_chunk: int = 128,
    max_step: float | None = 0.1,
) -> BaselineResult:
    """Plan one joint-space problem with OMPL's RRTConnect (then OMPL's path simplifier).

    Args:
        robot: a `torchtraj.Robot` (joint limits are the state-space bounds).
        world: the problem's `World`; not read here (the checker closes over it), kept so all
            baselines share one call shape.
        start, goal: (n,) joint configurations (numpy or torch).
        is_valid: the state checker, `is_valid(q: np.ndarray (n,) float64) -> bool`.
        time_budget_s: wall-time budget for planning plus simplification, in seconds. It is
            kept to within one state check: past it every state reads invalid, so a running
            motion check fails at once, no late motion enters the path, and OMPL stops.
        seed: OMPL RNG seed (int >= 0) for a reproducible run; None leaves OMPL's seed.
        simplify: shorten the path with OMPL's simplifier (vertex reduction and partial
            shortcuts) in whatever budget is left (see `_simplify`).
        resolution: largest link-point displacement between two checked states of a motion,
            in metres (5 mm, like the validator).
        lipschitz: `link_point_lipschitz(robot)` if already computed (it takes 1-3 s here).
        planner_range: RRTConnect's maximum extension, rad; None keeps OMPL's default
            (0.2 of the space's maximum extent).
        is_valid_batch: optional batched checker `(k, n) float64 -> (k,) bool`. When given,
            each motion is checked by one Python motion validator that tests the same states
            OMPL would (spacing `resolution / L`, the end state included) in chunks of
            `batch_chunk`, in order from the motion's start, stopping at the first invalid
            chunk; single states still go through `is_valid`.
        batch_chunk: states per `is_valid_batch` call.
        max_step: the returned path is densified so that no segment is longer than this
            (rad, Euclidean), which keeps an exact segment validator's per-segment bound
            small; None returns OMPL's waypoints as they are. `path_length` is unchanged.

    Returns:
        `BaselineResult`; `path` (m, n) waypoints (OMPL checked the straight segments between
        them at the spacing above), status one of "exact_solution", "timeout" (RRTConnect's
        "Approximate solution" at the end of its time is a timeout), "invalid_start",
        "invalid_goal", or OMPL's status text in snake case; `info`: "validity_checks" (states
        checked), "validity_time_s", "joint_step" (rad), "plan_s" (time to the first exact
        solution), "simplify_s".
    """
    ob, og, ou = _import_ompl()
    n = int(robot.n)
    q0 = _as_config(start, n, "start")
    q1 = _as_config(goal, n, "goal")
    if not callable(is_valid):
        raise TypeError(f"is_valid: expected a callable q -> bool, received {type(is_valid).__name__}")
    if not (isinstance(time_budget_s, (int, float)) and time_budget_s > 0 and math.isfinite(time_budget_s)):
        raise ValueError(f"time_budget_s: expected a positive number of seconds, received {time_budget_s!r}")
    if not resolution > 0:
        raise ValueError(f"resolution: expected a positive distance in metres, received {resolution!r}")
    if is_valid_batch is not None and not callable(is_valid_batch):
        raise TypeError(f"is_valid_batch: expected None or a callable (k, n) -> (k,) bool, "
                        f"received {type(is_valid_batch).__name__}")
    if int(batch_chunk) < 1:
        raise ValueError(f"batch_chunk: expected >= 1, received {batch_chunk!r}")
    if max_step is not None and not max_step > 0:
        raise ValueError(f"max_step: expected None or a positive step in rad, received {max_step!r}")
    if seed is not None and (not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ValueError(f"seed: expected None or an int >= 0, received {seed!r}")
    L = float(lipschitz) if lipschitz is not None else link_point_lipschitz(robot)
    if not L > 0:
        raise ValueError(f"lipschitz: expected a positive number (m/rad), received {lipschitz!r}")
    lower = robot.lower.detach().cpu().double().numpy()
    upper = robot.upper.detach().cpu().double().numpy()
    joint_step = resolution / L

    calls = [0, 0.0]  # number of checks, seconds spent in them
    deadline = [math.inf]  # set when the clock starts

    # Past the deadline every state is reported invalid: OMPL tests its termination condition
    # only between motions, and one motion at 5 mm spacing can take ~1 s of Python checks, so
    # this ends a running motion check at once (no motion accepted late becomes part of a path).
    def check(q: np.ndarray) -> bool:
        t = time.perf_counter()
        if t > deadline[0]:
            return False
        ok = bool(is_valid(q))
        calls[0] += 1
        calls[1] += time.perf_counter() - t
        return ok

    def check_batch(Q: np.ndarray) -> bool:
        t = time.perf_counter()
        if t > deadline[0]:
            return False
        ok = np.asarray(is_valid_batch(Q), dtype=bool).reshape(-1)
        calls[0] += len(Q)
        calls[1] += time.perf_counter() - t
        if ok.shape != (len(Q),):
            raise ValueError(f"is_valid_batch: expected {len(Q)} booleans back, received shape {ok.shape}")
        return bool(ok.all())

    def result(success, status, path, t0, **extra):
        info = {"validity_checks": calls[0], "validity_time_s": calls[1], "joint_step": joint_step}
        info.update(extra)
        p = np.asarray(path, dtype=np.float64).reshape(-1, n)
        return BaselineResult(bool(success), time.perf_counter() - t0, p, path_length(p), status, info)

    t0 = time.perf_counter()
    deadline[0] = t0 + time_budget_s
    in_limits = lambda q: bool(np.all(q >= lower) and np.all(q <= upper))  # noqa: E731
    if not (in_limits(q0) and check(q0)):
        return result(False, "invalid_start", np.zeros((0, n)), t0)
    if not (in_limits(q1) and check(q1)):
        return result(False, "invalid_goal", np.zeros((0, n)), t0)

    old_level = ou.getLogLevel()
    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    try:
        if seed is not None:
            ou.RNG.setSeed(int(seed) + 1)
        space = ob.RealVectorStateSpace(n)
        bounds = ob.RealVectorBounds(n)
        for i in range(n):
            bounds.setLow(i, float(lower[i]))
            bounds.setHigh(i, float(upper[i]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        ss.setStateValidityChecker(lambda s: check(np.fromiter((s[i] for i in range(n)), np.float64, n)))
        si = ss.getSpaceInformation()
        si.setStateValidityCheckingResolution(min(1.0, joint_step / space.getMaximumExtent()))
        if is_valid_batch is not None:
            validator = _BatchMotionValidator(si, ob, n, joint_step, check_batch, int(batch_chunk))
            si.setMotionValidator(validator)  # `validator` stays referenced until solve ends
        s0 = space.allocState()
        s1 = space.allocState()
        for i in range(n):
            s0[i] = float(q0[i])
            s1[i] = float(q1[i])
        ss.setStartAndGoalStates(s0, s1)
        planner = og.RRTConnect(si)
        if planner_range is not None:
            planner.setRange(float(planner_range))
        ss.setPlanner(planner)
        ss.setup()
        remaining = time_budget_s - (time.perf_counter() - t0)
        if remaining <= 0:
            return result(False, "timeout", np.zeros((0, n)), t0)
        t_plan = time.perf_counter()
        status = ss.solve(remaining)
        plan_s = time.perf_counter() - t_plan
        if not ss.haveExactSolutionPath():
            text = str(status)  # RRTConnect reports "Approximate solution" when its time is up
            timed_out = time.perf_counter() >= deadline[0] or text in ("Timeout", "Approximate solution")
            code = "timeout" if timed_out else text.lower().replace(" ", "_")
            return result(False, code, np.zeros((0, n)), t0, plan_s=plan_s, ompl_status=text)
        sol = ss.getSolutionPath()
        t_simp = time.perf_counter()
        if simplify:
            _simplify(ss.getPathSimplifier(), sol, deadline[0])
        simplify_s = time.perf_counter() - t_simp
        path = np.array([[sol.getState(k)[i] for i in range(n)] for k in range(sol.getStateCount())])
        out = result(True, "exact_solution", path, t0, plan_s=plan_s, simplify_s=simplify_s)
        if max_step is not None:
            out.path = densify(out.path, max_step)
        return out
    finally:
        ou.setLogLevel(old_level)
