"""Gradients through the planner: the KKT adjoint at the SCO solution (or unrolled iterations).

`differentiable_traj` is what `Planner.forward` calls when an input requires grad. With
``mode="adjoint"`` it attaches the solution to the autograd graph through `PlannerAdjoint`,
whose forward only saves references (cheap: it runs on every planner call with grad enabled)
and whose backward solves one KKT system at the solution; ``mode="unroll"`` replays the accepted
SCO iterations with a differentiable QP (`torchtraj._backward.unroll`).

Gradient policy, per problem (`GradientStatus`, returned as ``PlanResult.gradient``):

- OK: converged; the exact derivative of the local solution map.
- WEAKLY_ACTIVE: converged, with inequality rows at the boundary and a zero multiplier. The
  map has a kink there; the gradient returned is the one-sided derivative of the branch where
  those rows become inactive (they are dropped from the active set).
- DEGENERATE (found by the backward, in `GradientReport.status`, which the planner returns as
  ``PlanResult.gradient_report`` / ``PlanResult.backward_status``): the KKT matrix is singular (dependent active constraints,
  e.g. a discrete and a continuous collision row that coincide, or a singular reduced
  Hessian); the minimum-norm least-squares solution is used.
- NOT_CONVERGED (iteration or penalty limit), INVALID (start or goal invalid), QP_FAILED:
  zero gradient for every input of that problem (the fixed start/goal waypoints included).
  A penalty-limited point violates its constraints: it is at best a stationary point of the ℓ1
  merit at the last μ (violated rows with the fixed slope μ·coeff), not a KKT point of the
  constrained problem, and what it solves depends on when the penalty schedule stopped; its
  derivative is that of a colliding trajectory's penalty minimizer, not of a plan. Hence zero
  (``AdjointSettings(unconverged="adjoint")`` differentiates the last point anyway, flag kept).
- APPROXIMATE: converged by TrajOpt's tolerances at a point that is not a KKT point to
  round-off (the planner's Newton polish could not take it to one, `Planner(newton_polish=)`):
  the adjoint there is not the exact derivative of the solution map (measured on the bundled
  problems at the defaults: relative errors 1e-2 to 1); or a dependence is treated
  approximately: an active continuous
  collision row of a backend whose swept closest point is not differentiated (a collision model
  without ``exact_sweep = True``: its distance re-searches the closest point without gradient,
  the envelope theorem gives the row's first derivative but H misses the closest point's
  curvature, and a bisection's resolution limits the first derivative too; measured on the
  bundled problems: relative errors 1e-4 to 1, see tests/test_gradients_defaults.py).
- NONFINITE (found by the backward): the problem's terms produced a non-finite derivative; zero
  gradient. Problems are isolated: one problem's failure never reaches another's gradient.

Legend: B problems returned, P = B·K problems solved (K starts each), T waypoints, n joints,
F free waypoints, N = F·n unknowns, M active rows per problem (padded), R rows of a term.
"""
from __future__ import annotations

import contextlib
import dataclasses
import enum
from dataclasses import dataclass

import torch
from torch import Tensor

from torchtraj._backward.active_set import RowClasses, active_bounds, classify_rows
from torchtraj._backward.system import KKTSystem, build_kkt, solve_kkt
from torchtraj._backward.unroll import unrolled_traj
from torchtraj.optim.problem import PoseTarget, Problem
from torchtraj.optim.sco import SCOResult, SCOSettings, Status

__all__ = ["GradientStatus", "COMPUTED", "AdjointSettings", "GradientReport", "AdjointContext", "PlannerAdjoint", "differentiable_traj",
           "gradient_report", "theta_vjp", "route", "ADJOINT_SOLVERS"]

ADJOINT_SOLVERS = ("auto", "dense", "banded")
# boundary tolerance of the rows at a KKT point to round-off (`differentiable_traj(kkt_point=)`):
# ten times the planner's KKT_TOL (1e-9): the active rows of a polished point hold to 1e-13
KKT_POINT_TOL = 1e-8


class GradientStatus(enum.IntEnum):
    """Per-problem outcome of the backward pass (see the module doc for the policy)."""

    OK = 0
    WEAKLY_ACTIVE = 1
    DEGENERATE = 2
    NOT_CONVERGED = 3
    INVALID = 4
    QP_FAILED = 5
    NONFINITE = 6
    APPROXIMATE = 7


#: statuses whose problems get a computed (non-zero) gradient
COMPUTED = (GradientStatus.OK, GradientStatus.WEAKLY_ACTIVE, GradientStatus.DEGENERATE, GradientStatus.APPROXIMATE)


_ZERO = (GradientStatus.NOT_CONVERGED, GradientStatus.INVALID, GradientStatus.QP_FAILED, GradientStatus.NONFINITE)


@dataclass(frozen=True)
class AdjointSettings:
    """Settings of the backward pass.

    Attributes:
        active_tol: a row (or joint limit) within this of 0 is at the boundary; None:
            ``max(cnt_tolerance, 1e-6)`` of the SCO settings.
        multiplier_tol: an inequality at the boundary with a multiplier above this is active,
            below it weakly active.
        solver: "dense", "banded" (costate sweep, linear in T) or "auto" (dense up to
            ``dense_max`` unknowns per problem).
        dense_max: largest F·n solved densely by "auto".
        unconverged: "zero" (policy above) or "adjoint": also differentiate problems that hit
            the iteration or penalty limit, at their last point (flag kept NOT_CONVERGED).
    """

    active_tol: float | None = None
    multiplier_tol: float = 1e-7
    solver: str = "auto"
    dense_max: int = 256
    unconverged: str = "zero"

    def __post_init__(self):
        if self.solver not in ADJOINT_SOLVERS:
            raise ValueError(f"AdjointSettings.solver: expected one of {ADJOINT_SOLVERS}, got {self.solver!r}")
        if self.unconverged not in ("zero", "adjoint"):
            raise ValueError(f"AdjointSettings.unconverged: expected 'zero' or 'adjoint', got {self.unconverged!r}")
        if self.active_tol is not None and not self.active_tol > 0:
            raise ValueError(f"AdjointSettings.active_tol: expected > 0 or None, got {self.active_tol!r}")
        if not self.multiplier_tol >= 0:
            raise ValueError(f"AdjointSettings.multiplier_tol: expected >= 0, got {self.multiplier_tol!r}")
        if not (isinstance(self.dense_max, int) and self.dense_max >= 0):
            raise ValueError(f"AdjointSettings.dense_max: expected an int >= 0, got {self.dense_max!r}")


def _sco_to_gradient_status(status: Tensor) -> Tensor:
    """``(P,)`` long `GradientStatus` from SCO `Status` values (before the active-set check)."""
    out = torch.full_like(status, int(GradientStatus.OK))
    out[(status == int(Status.ITERATION_LIMIT)) | (status == int(Status.PENALTY_LIMIT))] = int(GradientStatus.NOT_CONVERGED)
    out[status == int(Status.QP_FAILED)] = int(GradientStatus.QP_FAILED)
    out[(status == int(Status.INVALID_START)) | (status == int(Status.INVALID_GOAL))] = int(GradientStatus.INVALID)
    out[status == int(Status.RUNNING)] = int(GradientStatus.NOT_CONVERGED)
    return out


def _theta(problem: Problem, terms) -> tuple[list, list, list]:
    """The tensors gradients can flow to: names, tensors, and the term parameters (deduplicated)."""
    names, tensors = ["start"], [problem.start]
    if problem.goal is not None:
        names.append("goal"), tensors.append(problem.goal)
    if problem.pose_goal is not None:
        names.append("pose_position"), tensors.append(problem.pose_goal.position)
        if problem.pose_goal.quaternion is not None:
            names.append("pose_quaternion"), tensors.append(problem.pose_goal.quaternion)
    if problem.world is not None:
        for f in ("position", "quaternion", "size"):
            names.append("world_" + f), tensors.append(getattr(problem.world, f))
    params, seen = [], set()
    for term in terms:
        for p in term.parameters():
            if id(p) not in seen:
                seen.add(id(p))
                params.append(p)
    return names, tensors, params


def _rebuild(problem: Problem, named: dict) -> Problem:
    """The problem with its θ tensors replaced by ``named`` (leaves of the backward graph)."""
    pose = problem.pose_goal
    if pose is not None:
        pose = PoseTarget(pose.link, named.get("pose_position", pose.position), named.get("pose_quaternion", pose.quaternion))
    world = problem.world
    if world is not None:
        world = dataclasses.replace(world, position=named["world_position"], quaternion=named["world_quaternion"],
                                    size=named["world_size"])
    return dataclasses.replace(problem, start=named["start"], goal=named.get("goal", problem.goal), pose_goal=pose,
                               world=world)


@dataclass
class GradientReport:
    """Per-problem outcome of the backward pass, readable after ``loss.backward()``.

    The planner's forward knows part of the outcome (`forward`: OK, WEAKLY_ACTIVE, NOT_CONVERGED,
    INVALID, QP_FAILED); the backward adds what only the KKT solve finds (DEGENERATE, NONFINITE).
    The backward writes here, never into a tensor the user already holds.

    Attributes:
        forward: (B,) long `GradientStatus` known after the forward.
        status: (B,) long `GradientStatus` after the last backward (None until one ran).
        backward_calls: how many backward passes went through this solution.
    """

    forward: Tensor
    status: Tensor | None = None
    backward_calls: int = 0

    def record(self, degenerate: Tensor, nonfinite: Tensor) -> None:
        """Fold one backward's findings ``(B,)`` bool into `status` (the worst outcome is kept)."""
        st = (self.forward if self.status is None else self.status).clone()
        soft = (st == int(GradientStatus.OK)) | (st == int(GradientStatus.WEAKLY_ACTIVE)) \
            | (st == int(GradientStatus.APPROXIMATE))
        st[degenerate.to(st.device) & soft] = int(GradientStatus.DEGENERATE)
        st[nonfinite.to(st.device)] = int(GradientStatus.NONFINITE)
        self.status = st
        self.backward_calls += 1

    @property
    def final(self) -> Tensor:
        """`status` after a backward, else `forward`."""
        return self.forward if self.status is None else self.status


@dataclass(frozen=True)
class AdjointContext:
    """What the backward pass needs, held by reference (no copies in the forward).

    Attributes:
        problem: the `Problem` of the P solved problems (built from the input tensors).
        terms, rows: the terms and their final `Rows` (one per term).
        classes: `classify_rows` output at the solution.
        x_star: (P, T, n) the solutions.
        pick: (B,) long, the kept problem of each returned trajectory.
        use: (P,) bool, the problems whose gradient is computed.
        names: names of the problem tensors in θ (`_theta`); params: the term parameters.
        bounds: (P, F, n) bool, joint limits held at the solution.
        settings: `AdjointSettings`.
        report: the `GradientReport` the backward writes into.
        legacy_status: (B,) tensor also updated in place (None: never; see `differentiable_traj`).
        sweep_modes: ``(model, exact_sweep)`` of every collision model of the terms, as the forward
            saw them: the backward re-evaluates the rows in that mode (`_sweep_modes`), whatever
            calls ran on the shared model between the forward and ``loss.backward()``.
    """

    problem: Problem
    terms: tuple
    rows: tuple
    classes: RowClasses
    x_star: Tensor
    pick: Tensor
    use: Tensor
    names: tuple
    params: tuple
    bounds: Tensor
    settings: AdjointSettings
    report: GradientReport
    legacy_status: Tensor | None = None
    sweep_modes: tuple = ()


def _capture_sweep_modes(terms) -> tuple:
    """``((model, bool), ...)``: the ``exact_sweep`` mode of each distinct collision model of the terms."""
    out, seen = [], set()
    for term in terms:
        model = getattr(term, "model", None)
        if model is not None and hasattr(model, "exact_sweep") and id(model) not in seen:
            seen.add(id(model))
            out.append((model, bool(model.exact_sweep)))
    return tuple(out)


@contextlib.contextmanager
def _sweep_modes(modes: tuple):
    """Within the block, each model's ``exact_sweep`` as captured at the forward; restored after.

    Why: ``exact_sweep`` is state of the (shared) collision model, set by each planner call (exact
    swept closest points for a differentiated call, bisection for a racing one). The rows the
    backward differentiates must be the rows of the forward's solution: a racing call between the
    forward and ``loss.backward()`` must not switch them to the bisection's closest points, whose
    curvature is not differentiated (H would miss it and the first derivative be quantized).
    """
    saved = [(m, m.exact_sweep) for m, _ in modes]
    try:
        for m, mode in modes:
            m.exact_sweep = mode
        yield
    finally:
        for m, mode in saved:
            m.exact_sweep = mode


class PlannerAdjoint(torch.autograd.Function):
    """``(context, traj*, *θ) -> traj*``: the SCO solution attached to the graph of θ.

    ``θ`` = start, goal (joint, or pose position/quaternion), world position/quaternion/size,
    then every parameter of the terms. The forward returns the solution unchanged.
    """

    @staticmethod
    def forward(ctx, context: AdjointContext, traj: Tensor, *theta: Tensor) -> Tensor:
        ctx.context = context
        ctx.save_for_backward(*theta)
        return traj.clone()

    # Derivation. Notation: x the free waypoints of one problem (N = F·n), θ everything the
    # problem is built from, f(x;θ) = Σ_cost r² (cost rows already scaled by √coeff), c the
    # eq/ineq rows with multipliers λ (final QP, Lagrangian f + λᵀc), A the active rows
    # (active_set.py), Lag = f + λᵀc over the active and violated rows (violated rows: λ fixed
    # at ±coeff·mu, the ℓ1 slope).
    # At the converged ℓ1-penalty optimum (exact penalty: mu > |λ|), x* is a KKT point of
    #     min f(x;θ) + Σ_violated λ c   s.t.  c_A(x;θ) = 0   (and the joint limits held there):
    #     F(x, λ_A; θ) = [∇ₓLag(x, λ; θ); c_A(x; θ)] = 0.
    # Implicit function theorem: [H J_Aᵀ; J_A 0] [dx; dλ_A] = -[∂_θ∇ₓLag; ∂_θ c_A] dθ with
    # H = ∇²ₓₓLag (exact: the λ-weighted curvature of the constraints is part of it; a
    # Gauss-Newton H would bias the gradient) and J_A = ∂c_A/∂x. For a loss L(x*) with
    # g = ∂L/∂x, solve the one symmetric system
    #     [H J_Aᵀ; J_A 0] [w; y] = [-g; 0],
    # then gᵀdx = [w; y]ᵀ[∂_θ∇ₓLag; ∂_θ c_A] dθ, i.e.
    #     dL/dθ = ∂/∂θ [ wᵀ∇ₓLag(x*, λ*; θ) + yᵀ c_A(x*; θ) ]   with x*, λ*, w, y fixed,
    # one autograd call on the terms' own torch code (`Term.row_values`). Every dependence of
    # the rows on θ is in that code: the fixed start/goal waypoints, the obstacle tensors, the
    # end-pose clearance that relaxes end-segment collision rows (`Collision._endpoint_caps`),
    # self pairs, the split of continuous rows between waypoints (the closest point of a swept
    # sphere is a function of x and θ: its curvature belongs to H, see `CollisionModel.distance`).
    # A joint limit held at x* adds a row e_k to J_A; its value does not depend on θ, so it adds
    # nothing to dL/dθ. The fixed waypoints (start, joint goal) are outputs too: their incoming
    # gradient passes straight to start and goal.
    # The four steps: build the KKT system (system.build_kkt), solve it (system.solve_kkt),
    # the vector-Jacobian product above (theta_vjp), route the results to θ's slots (route).
    @staticmethod
    def backward(ctx, grad_traj: Tensor):
        c: AdjointContext = ctx.context
        theta = ctx.saved_tensors
        needs = ctx.needs_input_grad[2:]
        n_named = len(c.names)
        named = {name: t.detach().requires_grad_(bool(need)) for name, t, need in zip(c.names, theta[:n_named], needs)}
        params = [p for p, need in zip(c.params, needs[n_named:]) if need]
        problem = _rebuild(c.problem, named)
        P, T, n = c.x_star.shape
        g = grad_traj.new_zeros(P, T, n)
        g[c.pick] = grad_traj  # (P, T, n)
        g[~c.use] = 0.0
        times = problem.free_times
        with torch.enable_grad(), _sweep_modes(c.sweep_modes):
            kkt = build_kkt(problem, c.terms, c.rows, c.classes, c.use, c.x_star, c.bounds,
                            solver=c.settings.solver, dense_max=c.settings.dense_max)  # step 1
            w, y, degenerate = solve_kkt(kkt, -g[:, times].reshape(P, -1))  # step 2: (P, F, n), (P, M)
            wanted = [named[k] for k, need in zip(c.names, needs) if need] + params
            finite, out = theta_vjp(kkt, w, y, wanted, c.use & kkt.ok)  # step 3
        bad = c.use & ~(finite.to(c.use.device) & kkt.ok)  # (P,)
        g[bad] = 0.0
        c.report.record((degenerate & c.use)[c.pick], bad[c.pick])
        if c.legacy_status is not None:
            c.legacy_status.copy_(c.report.final)
        return (None, None, *route(c, theta, needs, out, g))  # step 4


def theta_vjp(kkt: KKTSystem, w: Tensor, y: Tensor, wanted: list, use: Tensor):
    """Step 3: ``d/dθ Σ_p [w_pᵀ ∇ₓLag_p + y_pᵀ c_A,p]`` for the problems ``use (P,)``.

    Returns (finite (P,) bool, list of gradients, None where θ does not enter).
    """
    P = w.shape[0]
    if not wanted:
        return torch.ones(P, dtype=torch.bool), []
    s_vec = (w * kkt.grad_lag).sum((1, 2))  # (P,)
    if kkt.prob.numel():
        y_rows = y[kkt.prob, kkt.slot]  # (R_A,)
        s_vec = s_vec.index_add(0, kkt.prob, y_rows * kkt.c_active)
    return _theta_grads(s_vec, wanted, use)


def route(c: AdjointContext, theta: tuple, needs: tuple, out: list, g: Tensor) -> list:
    """Step 4: one gradient per θ slot (None where not needed); the incoming gradient of the fixed
    waypoints ``g (P, T, n)`` goes straight to start (waypoint 0) and the joint goal (T - 1)."""
    n_named = len(c.names)
    grads = [None] * len(theta)
    it = iter(out)
    for i, (name, need) in enumerate(zip(c.names, needs[:n_named])):
        if not need:
            continue
        gi = next(it)
        gi = torch.zeros_like(theta[i]) if gi is None else gi
        if name == "start":
            gi = gi + g[:, 0]
        elif name == "goal":
            gi = gi + g[:, -1]
        grads[i] = gi
    for j, need in enumerate(needs[n_named:]):
        if need:
            gj = next(it)
            grads[n_named + j] = torch.zeros_like(c.params[j]) if gj is None else gj
    return grads


def _theta_grads(s_vec: Tensor, wanted: list, use: Tensor):
    """Gradients of ``Σ_{p in use} s_p`` with respect to ``wanted``; problems whose share is not finite
    are found one by one and left out. Returns (finite (P,) bool, list of gradients)."""
    P = s_vec.shape[0]
    if not s_vec.requires_grad or not use.any():
        return torch.ones(P, dtype=torch.bool), [None] * len(wanted)
    total = torch.autograd.grad(s_vec[use].sum(), wanted, retain_graph=True, allow_unused=True)
    if all(t is None or bool(torch.isfinite(t).all()) for t in total):
        return torch.ones(P, dtype=torch.bool), list(total)
    finite = torch.ones(P, dtype=torch.bool)
    acc = [None] * len(wanted)
    for p in torch.nonzero(use.cpu()).flatten().tolist():
        part = torch.autograd.grad(s_vec[p], wanted, retain_graph=True, allow_unused=True)
        if not all(t is None or bool(torch.isfinite(t).all()) for t in part):
            finite[p] = False
            continue
        acc = [a if t is None else (t if a is None else a + t) for a, t in zip(acc, part)]
    return finite, acc


def differentiable_traj(theta: Problem, terms: list, res: SCOResult, pick: Tensor, settings: SCOSettings,
                        mode: str = "adjoint", adjoint: AdjointSettings | None = None,
                        report: GradientReport | None = None, approximate: Tensor | None = None,
                        kkt_point: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The kept trajectories ``(B, T, n)`` with a graph to everything ``theta`` is built from.

    Args:
        theta: the `Problem` of all P = B·K solved problems, built from the input tensors
            themselves (not detached).
        terms: the `Term`s of the solve (their parameters are θ too).
        res: the `SCOResult` of the P problems.
        pick: (B,) long, the kept problem (start) of each returned trajectory.
        settings: the `SCOSettings` of the solve.
        mode: "adjoint" (KKT system at the solution) or "unroll" (replayed iterations).
        adjoint: `AdjointSettings` (defaults when None).
        report: a `GradientReport` (from `gradient_report`) the backward fills; the returned
            status is then never modified. Without one (the previous interface), the backward
            also writes DEGENERATE / NONFINITE into the returned status tensor in place.
        approximate: optional (P,) bool, converged problems whose point is not a KKT point to
            round-off (the planner's Newton polish did not reach one): APPROXIMATE where the
            status would be OK or WEAKLY_ACTIVE.
        kkt_point: optional (P,) bool, problems whose point is a KKT point to round-off (the
            planner's Newton polish reached one): their rows and joint limits are classified with
            `KKT_POINT_TOL` instead of the SCO's tolerance. At such a point a row farther than
            that from its boundary is strictly inactive (or violated): with the SCO's 1e-4 a row
            60 µm inside its boundary with a zero multiplier was called weakly active (measured
            on box, bookshelf_small, bookshelf_thin after the refinement), though no
            infinitesimal change of the inputs makes it active. The polish's own active set is
            the same under both (its active rows hold to 1e-13, its held limits exactly).

    Returns:
        traj (B, T, n) and the gradient status (B,) long (`GradientStatus`) known at the forward.
    """
    if mode not in ("adjoint", "unroll"):
        raise ValueError(f"mode: expected 'adjoint' or 'unroll', got {mode!r}")
    adjoint = adjoint or AdjointSettings()
    tol = adjoint.active_tol if adjoint.active_tol is not None else max(settings.cnt_tolerance, 1e-6)
    P = theta.batch_size
    if kkt_point is not None and bool(kkt_point.any()):
        tol = torch.where(kkt_point.cpu(), torch.full((P,), min(tol, KKT_POINT_TOL), dtype=torch.float64),
                          torch.full((P,), tol, dtype=torch.float64))  # (P,)
    status_p = _sco_to_gradient_status(res.status.to(pick.device))  # (P,)
    classes = classify_rows(terms, res.rows, res.multipliers, tol, adjoint.multiplier_tol)
    weak = torch.zeros(P, dtype=torch.bool, device=pick.device)
    for r, wk in zip(res.rows, classes.weak):
        if wk.any():
            weak[r.batch[wk].to(pick.device)] = True
    status_p[(status_p == int(GradientStatus.OK)) & weak] = int(GradientStatus.WEAKLY_ACTIVE)
    approx = _approximate_rows(terms, res.rows, classes, P, pick.device)
    if approximate is not None:
        approx = approx | approximate.to(approx.device)
    status_p[((status_p == int(GradientStatus.OK)) | (status_p == int(GradientStatus.WEAKLY_ACTIVE))) & approx] = \
        int(GradientStatus.APPROXIMATE)
    compute = ~torch.isin(status_p, torch.tensor([int(s) for s in _ZERO], device=pick.device))
    if adjoint.unconverged == "adjoint":
        compute |= status_p == int(GradientStatus.NOT_CONVERGED)
    use = torch.zeros(P, dtype=torch.bool, device=pick.device)
    use[pick] = compute[pick]
    status = status_p[pick].clone()  # (B,)
    legacy = None
    if report is None:
        report, legacy = GradientReport(status.clone()), status
    else:
        report.forward = status.clone()
    if mode == "unroll":
        return unrolled_traj(theta, terms, res, pick, settings, use), status
    names, tensors, params = _theta(theta, terms)
    robot = theta.robot
    free = theta.free_part(res.traj)  # (P, F, n)
    bounds = active_bounds(free, robot.lower.to(free), robot.upper.to(free), tol)
    context = AdjointContext(problem=theta, terms=tuple(terms), rows=tuple(res.rows), classes=classes, x_star=res.traj,
                             pick=pick, use=use, names=tuple(names), params=tuple(params), bounds=bounds,
                             settings=adjoint, report=report, legacy_status=legacy,
                             sweep_modes=_capture_sweep_modes(terms))
    traj = PlannerAdjoint.apply(context, res.traj[pick], *tensors, *params)
    return traj, status


def _approximate_rows(terms, rows, classes: RowClasses, P: int, device) -> Tensor:
    """``(P,)`` bool: problems with an active (or violated, fixed-λ) continuous collision row of a
    model that does not declare ``exact_sweep`` (see the module doc, APPROXIMATE)."""
    out = torch.zeros(P, dtype=torch.bool, device=device)
    for term, r, lam, act in zip(terms, rows, classes.lam, classes.active):
        model = getattr(term, "model", None)
        cont = getattr(r, "continuous", None)
        if model is None or cont is None or len(r) == 0 or getattr(model, "exact_sweep", False):
            continue
        Rd = 0 if r.discrete is None else len(r.discrete)
        hit = (r.key >= Rd) & (act | (lam != 0))
        if bool(hit.any()):
            out[r.batch[hit].to(device)] = True
    return out


def gradient_report() -> GradientReport:
    """An empty `GradientReport` to pass to `differentiable_traj` (filled by the forward and backward)."""
    return GradientReport(torch.zeros(0, dtype=torch.long))
