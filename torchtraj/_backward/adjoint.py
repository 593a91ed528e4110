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
- DEGENERATE (set during backward): the KKT matrix is singular (dependent active constraints,
  e.g. a discrete and a continuous collision row that coincide, or a singular reduced
  Hessian); the minimum-norm least-squares solution is used.
- NOT_CONVERGED (iteration or penalty limit), INVALID (start or goal invalid), QP_FAILED:
  zero gradient for every input of that problem (the fixed start/goal waypoints included).
- NONFINITE (set during backward): the problem's terms produced a non-finite derivative; zero
  gradient. Problems are isolated: one problem's failure never reaches another's gradient.

Legend: B problems returned, P = B·K problems solved (K starts each), T waypoints, n joints,
F free waypoints, N = F·n unknowns, M active rows per problem (padded), R rows of a term.
"""
from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass

import torch
from torch import Tensor

from torchtraj._backward.active_set import (
    active_bounds,
    active_jacobian,
    classify_rows,
    lagrangian,
    row_slots,
    row_supports,
    rows_within,
    vjp,
    with_bounds,
)
from torchtraj._backward.kkt import (
    band_from_colored,
    band_matvec,
    colored_seeds,
    dense_from_band,
    solve_banded,
    solve_dense,
)
from torchtraj._backward.unroll import unrolled_traj
from torchtraj.optim.problem import PoseTarget, Problem
from torchtraj.optim.sco import SCOResult, SCOSettings, Status

__all__ = ["GradientStatus", "AdjointSettings", "PlannerAdjoint", "differentiable_traj", "ADJOINT_SOLVERS"]

ADJOINT_SOLVERS = ("auto", "dense", "banded")


class GradientStatus(enum.IntEnum):
    """Per-problem outcome of the backward pass (see the module doc for the policy)."""

    OK = 0
    WEAKLY_ACTIVE = 1
    DEGENERATE = 2
    NOT_CONVERGED = 3
    INVALID = 4
    QP_FAILED = 5
    NONFINITE = 6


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


class _Saved:
    """What the backward pass needs, held by reference (no copies in the forward)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


class PlannerAdjoint(torch.autograd.Function):
    """``(saved, traj*, *θ) -> traj*``: the SCO solution attached to the graph of θ.

    ``θ`` = start, goal (joint, or pose position/quaternion), world position/quaternion/size,
    then every parameter of the terms. The forward returns the solution unchanged.
    """

    @staticmethod
    def forward(ctx, saved: _Saved, traj: Tensor, *theta: Tensor) -> Tensor:
        ctx.saved = saved
        ctx.save_for_backward(*theta)
        return traj.clone()

    # Derivation. Notation: x the free waypoints of one problem (N = F·n), θ everything the
    # problem is built from, f(x;θ) = Σ_cost r², c the eq/ineq rows with multipliers λ (final
    # QP, Lagrangian f + λᵀc), A the active rows (active_set.py), Lag = f + λᵀc over the
    # active and violated rows (violated rows: λ fixed at ±coeff·mu, the ℓ1 slope).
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
    # one autograd call on the terms' own torch code (`Term.row_values`). H and J_A come from
    # the same code by reverse-over-reverse autograd: (2b+1)·n colored Hessian-vector products
    # when the rows couple waypoints at most b apart (checked with one random probe), else N
    # identity ones; each product covers all problems at once (they are independent), so the
    # count does not grow with B or T. The system is solved densely or by the costate sweep
    # (torchtraj._backward.kkt), both for every problem of the batch together. A joint limit held at x*
    # adds a row e_k to J_A; its value does not depend on θ, so it adds nothing to dL/dθ.
    # The fixed waypoints (start, joint goal) are outputs too: their incoming gradient passes
    # straight to start and goal, and they enter Lag through the terms.
    @staticmethod
    def backward(ctx, grad_traj: Tensor):
        sv = ctx.saved
        theta = ctx.saved_tensors
        needs = ctx.needs_input_grad[2:]
        n_named = len(sv.names)
        named = {name: t.detach().requires_grad_(bool(need)) for name, t, need in zip(sv.names, theta[:n_named], needs)}
        params = [p for p, need in zip(sv.params, needs[n_named:]) if need]
        problem = _rebuild(sv.problem, named)
        P, T, n = sv.x_star.shape
        use = sv.use.clone()  # (P,) bool
        g = grad_traj.new_zeros(P, T, n)
        g[sv.pick] = grad_traj  # (P, T, n)
        g[~use] = 0.0
        times = problem.free_times
        F = len(times)
        N = F * n
        grads = [None] * len(theta)
        with torch.enable_grad():
            x = problem.free_part(sv.x_star).detach().requires_grad_(True)  # (P, F, n)
            traj = problem.assemble(x)  # (P, T, n)
            L, cA, prob = lagrangian(traj, problem, sv.terms, sv.rows, sv.classes, use)
            gL = torch.autograd.grad(L, x, create_graph=True, allow_unused=True)[0] if L.requires_grad else None
            gL = torch.zeros_like(x) if gL is None else gL  # (P, F, n): ∇ₓLag
            slot, M_c = row_slots(prob, P)
            # Hessian-vector products: colored seeds (band storage, (2b+1)·n products, checked
            # against one random probe) unless solver="dense" (N identity seeds, no assumption)
            b = row_supports(sv.terms, sv.rows, sv.classes, use, times)
            J = active_jacobian(cA, prob, slot, M_c, x)  # (P, M_c, F, n)
            bounds = sv.bounds & use[:, None, None]  # (P, F, n)
            J, row_mask, row_time = with_bounds(J, prob, slot, M_c, bounds, P)
            colored = F > 2 * b + 1 and sv.settings.solver != "dense" and rows_within(J, row_mask, row_time, b)
            band = H = None
            if colored:
                C = 2 * b + 1
                seeds = colored_seeds(C, F, n, P, x)  # (C*n, P, F, n)
                probe = torch.randn(P, F, n, dtype=x.dtype, device=x.device, generator=torch.Generator(x.device).manual_seed(0))
                Hv = vjp(gL, x, torch.cat([seeds, probe[None]]))  # (C*n + 1, P, F, n)
                band = band_from_colored(Hv[:-1], C, F, n)  # (P, F, C, n, n)
                err = (band_matvec(band, probe) - Hv[-1]).abs().amax()
                if not bool(err <= 1e-9 * (1.0 + Hv[-1].abs().amax())):
                    band = None  # the coupling is wider than the rows said: dense
            if band is None:
                eye = torch.eye(N, dtype=x.dtype, device=x.device).reshape(N, 1, F, n).expand(N, P, F, n)
                H = vjp(gL, x, eye).reshape(N, P, N).transpose(0, 1)  # (P, N, N)
                H = 0.5 * (H + H.transpose(1, 2))
            sweep = band is not None and (sv.settings.solver == "banded" or N > sv.settings.dense_max)
            if band is not None and not sweep:
                H = dense_from_band(band)  # (P, N, N)
            rhs = -g[:, times].reshape(P, N)  # (P, N)
            with torch.no_grad():
                Jf = J.reshape(P, -1, N)
                # a problem whose terms gave a non-finite ∇ₓLag, H or J_A is left out (NONFINITE)
                mat = band.reshape(P, -1) if sweep else H.reshape(P, -1)
                ok = torch.isfinite(gL).reshape(P, -1).all(1) & torch.isfinite(mat).all(1) & torch.isfinite(Jf).reshape(P, -1).all(1)
                if sweep:
                    w, y, degenerate = solve_banded(torch.where(ok[:, None, None, None, None], band, 0.0), Jf.nan_to_num(),
                                                    row_mask, row_time, rhs)
                else:
                    w, y, degenerate = solve_dense(torch.where(ok[:, None, None], H, 0.0), Jf.nan_to_num(), row_mask, rhs)
                w[~ok], y[~ok] = 0.0, 0.0
            y_rows = y[prob, slot] if prob.numel() else cA.new_zeros(0)  # (R_A,)
            w = w.reshape(P, F, n)
            s_vec = (w * gL).sum((1, 2))  # (P,)
            if prob.numel():
                s_vec = s_vec.index_add(0, prob, y_rows * cA)
            wanted = [named[k] for k, need in zip(sv.names, needs) if need] + params
            good = use & ok
            finite, out = _theta_grads(s_vec, wanted, good) if wanted else (torch.ones(P, dtype=torch.bool), [])
        bad = use & ~(finite.to(use.device) & ok)
        # status updates (in place: the PlanResult's gradient tensor)
        st = sv.status  # (B,) long
        picked_bad = bad[sv.pick]
        picked_deg = (degenerate & use)[sv.pick]
        soft = (st == int(GradientStatus.OK)) | (st == int(GradientStatus.WEAKLY_ACTIVE))
        st[picked_deg & soft] = int(GradientStatus.DEGENERATE)
        st[picked_bad] = int(GradientStatus.NONFINITE)
        g[bad] = 0.0
        it = iter(out)
        for i, (name, need) in enumerate(zip(sv.names, needs[:n_named])):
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
                grads[n_named + j] = torch.zeros_like(sv.params[j]) if gj is None else gj
        return (None, None, *grads)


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
                        mode: str = "adjoint", adjoint: AdjointSettings | None = None) -> tuple[Tensor, Tensor]:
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

    Returns:
        traj (B, T, n) and the gradient status (B,) long (`GradientStatus`; DEGENERATE and
        NONFINITE are written into this tensor during backward).
    """
    if mode not in ("adjoint", "unroll"):
        raise ValueError(f"mode: expected 'adjoint' or 'unroll', got {mode!r}")
    adjoint = adjoint or AdjointSettings()
    tol = adjoint.active_tol if adjoint.active_tol is not None else max(settings.cnt_tolerance, 1e-6)
    P = theta.batch_size
    status_p = _sco_to_gradient_status(res.status.to(pick.device))  # (P,)
    classes = classify_rows(terms, res.rows, res.multipliers, tol, adjoint.multiplier_tol)
    weak = torch.zeros(P, dtype=torch.bool, device=pick.device)
    for r, wk in zip(res.rows, classes.weak):
        if wk.any():
            weak[r.batch[wk].to(pick.device)] = True
    status_p[(status_p == int(GradientStatus.OK)) & weak] = int(GradientStatus.WEAKLY_ACTIVE)
    compute = ~torch.isin(status_p, torch.tensor([int(s) for s in _ZERO], device=pick.device))
    if adjoint.unconverged == "adjoint":
        compute |= status_p == int(GradientStatus.NOT_CONVERGED)
    use = torch.zeros(P, dtype=torch.bool, device=pick.device)
    use[pick] = compute[pick]
    status = status_p[pick].clone()  # (B,)
    if mode == "unroll":

        return unrolled_traj(theta, terms, res, pick, settings, use), status
    names, tensors, params = _theta(theta, terms)
    robot = theta.robot
    free = theta.free_part(res.traj)  # (P, F, n)
    bounds = active_bounds(free, robot.lower.to(free), robot.upper.to(free), tol)
    saved = _Saved(problem=theta, terms=terms, rows=res.rows, classes=classes, x_star=res.traj, pick=pick, use=use,
                   status=status, names=names, params=params, bounds=bounds, settings=adjoint)
    traj = PlannerAdjoint.apply(saved, res.traj[pick], *tensors, *params)
    return traj, status
