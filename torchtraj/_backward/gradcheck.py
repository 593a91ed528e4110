"""A gradient checker for the planner: central finite differences of re-solved problems.

`check_gradients` compares what ``loss(planner(...).traj).backward()`` delivers with central
differences ``(L(θ + εv) - L(θ - εv)) / 2ε`` of the whole planner re-solved at each perturbed
input (warm-started at the solution), for the start, the goal, the obstacles and every parameter
of the planner's terms (your own `UserTerm` modules included), at two step sizes ε and ε/10.

Finite differences are only as good as the solves. What they need (measured on the bundled
MotionBenchMaker problems at the `Planner` defaults):

- tight SCO and QP tolerances: ``max_iter=200, min_approx_improve=1e-14, cnt_tolerance=1e-9,
  min_trust_box_size=1e-9`` and a QP ``eps_abs=1e-12`` (`FD_SETTINGS`; ``tight=True`` sets them
  on the planner for the duration of the check);
- a solution that is stationary to round-off. TrajOpt's QP holds the constraints linearized, so
  near a solution with curved active constraints its trust region collapses before the point is
  stationary (about 1e-7 with `FD_SETTINGS`, 1e-3 at the default tolerances): ``polish=True``
  (default) finishes every re-solve with Newton steps on its active set
  (`torchtraj._backward.polish`). The checked gradient is by default the planner's own
  (``analytic="planner"``: a `Planner` with ``newton_polish=True``, the default, polishes its
  differentiated solutions itself, at its own settings), or the adjoint at the check's own
  polished solve (``analytic="polished"``);
- an active set that holds within ±ε. Where the differences at ε and ε/10 disagree by more than
  `rtol` (or the polish finds the active set changed), the solution map is not smooth at that
  scale: the input is reported in `GradCheckResult.nonsmooth` instead of being called an error.

Example::

    report = check_gradients(planner, start, goal, world, inputs=("start", "world.position", "parameters"),
                             tight=True)
    assert report.ok, report.summary()
"""
from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch
from torch import Tensor

from torchtraj._backward.adjoint import differentiable_traj, gradient_report
from torchtraj._backward.polish import polish as polish_solution
from torchtraj.optim.problem import PoseTarget, Problem
from torchtraj.optim.sco import SCOSettings, Status

__all__ = ["GradCheckResult", "check_gradients", "GRADCHECK_INPUTS", "FD_SETTINGS", "fd_settings"]

FD_SETTINGS = dict(max_iter=200, min_approx_improve=1e-14, cnt_tolerance=1e-9, min_trust_box_size=1e-9)
FD_QP = dict(eps_abs=1e-12, eps_primal_inf=1e-9, eps_dual_inf=1e-9)


def fd_settings(settings: SCOSettings | None = None) -> SCOSettings:
    """``settings`` (default `SCOSettings()`) with the tolerances finite differences need."""
    settings = settings or SCOSettings()
    return dataclasses.replace(settings, **FD_SETTINGS, qp=dataclasses.replace(settings.qp, **FD_QP))

GRADCHECK_INPUTS = ("start", "goal", "goal.position", "goal.quaternion", "world.position", "world.quaternion",
                    "world.size", "parameters")


@dataclass
class GradCheckResult:
    """Outcome of `check_gradients`.

    Attributes:
        analytic: per input name, the planner's directional derivatives ``(D,)``.
        numeric: per input name, the central differences ``(D,)`` at step ε.
        numeric_fine: per input name, the central differences at ε/10.
        rel_error: per input name, ``|a - f| / max(|a|, |f|)`` (vector norms, f at step ε).
        nonsmooth: per input name, True where the two step sizes disagree by more than `rtol`
            or the polish saw the active set change: the solution map is not smooth at that
            scale, and the input does not count against `ok`.
        gradient: the gradient status of the unperturbed solve (after backward).
        residual: the largest KKT residual of the (polished) solves, None without polish.
        rtol: the tolerance `ok` uses.
    """

    analytic: dict
    numeric: dict
    rel_error: dict
    gradient: Tensor | None
    rtol: float
    numeric_fine: dict = field(default_factory=dict)
    nonsmooth: dict = field(default_factory=dict)
    residual: float | None = None

    @property
    def ok(self) -> bool:
        """True when every input where the map is smooth has a relative error of at most `rtol`."""
        return all(e <= self.rtol for k, e in self.rel_error.items() if not self.nonsmooth.get(k, False))

    def summary(self) -> str:
        """One line per input: name, relative error, and the entries."""
        lines = []
        for k, e in self.rel_error.items():
            flag = " NOT SMOOTH at this step" if self.nonsmooth.get(k) else ""
            fine = self.numeric_fine.get(k)
            lines.append(f"{k}: rel_error {e:.2e}{flag} (analytic {self.analytic[k].tolist()}, numeric "
                         f"{self.numeric[k].tolist()}" + (f", at eps/10 {fine.tolist()})" if fine is not None else ")"))
        return "\n".join(lines)


def _default_loss(traj: Tensor) -> Tensor:
    g = torch.Generator().manual_seed(0)
    W = torch.randn(traj.shape, generator=g, dtype=torch.float64).to(traj)
    return (W * traj).sum()


def _get(name: str, goal, world, params: dict):
    if name == "goal":
        if not isinstance(goal, Tensor):
            raise ValueError("inputs: 'goal' needs a joint goal tensor; use 'goal.position' for a PoseTarget")
        return goal
    if name in ("goal.position", "goal.quaternion"):
        if not isinstance(goal, PoseTarget) or (name == "goal.quaternion" and goal.quaternion is None):
            raise ValueError(f"inputs: {name!r} needs a PoseTarget goal with that field")
        return getattr(goal, name.split(".")[1])
    if name.startswith("world."):
        if world is None:
            raise ValueError(f"inputs: {name!r} needs a world")
        return getattr(world, name.split(".")[1])
    return params[name]


def _polished(planner, start: Tensor, goal, world, init, theta_inputs=None):
    """Solve with the planner (no grad), then polish the kept solutions on their active sets.

    Returns the kept polished trajectories (B, T, n), the worst KKT residual, whether every active
    set held, and -- with ``theta_inputs`` (start, goal, world built from leaves) -- the
    trajectories attached to the graph of those inputs by the planner's adjoint at that point.
    """
    saved_search, planner.search = planner.search, "converge"  # the search of a differentiated call
    try:
        with torch.no_grad():
            res = planner(start, goal, world, init=init)
    finally:
        planner.search = saved_search
    if getattr(getattr(planner.collision, "model", None), "exact_sweep", None) is not None:
        planner._robot_like(start)[1].model.exact_sweep = True  # the backward below reads it too
    robot, coll = planner._robot_like(start)
    B, K = start.shape[0], 1  # PlanResult.sco holds the kept start of each problem

    def problem_of(s, g, w):
        if w is not None:
            w = w.to(dtype=s.dtype, device=s.device)
            w = w.expand(B) if w.batch_size == 1 and B > 1 else w
        joint, pose = (g, None) if isinstance(g, Tensor) else (None, g)
        prob = Problem(robot, s, joint, pose, w, planner.n_steps)
        return prob.select(torch.arange(B, device=s.device).repeat_interleave(K)) if K > 1 else prob

    terms = list(planner.smoothness) + ([coll] if coll is not None and world is not None else []) + list(planner.terms)
    if isinstance(goal, PoseTarget):
        terms.append(planner.pose_goal)
    pick = torch.arange(B, device=start.device)
    use = torch.zeros(B * K, dtype=torch.bool, device=start.device)
    use[pick] = res.sco.status.to(start.device)[pick] == int(Status.CONVERGED)
    problem = problem_of(start.detach(), goal, world)
    out = polish_solution(problem, terms, res.sco.traj, res.sco.rows, res.sco.multipliers, use)
    # a polish that leaves its active set or raises the residual (Newton far from its point) is
    # not kept: the re-solve's own point is the reference then, flagged not smooth
    kept = out.consistent & (out.residual <= out.residual0)
    traj = torch.where(kept[:, None, None].to(out.traj.device), out.traj, res.sco.traj.to(out.traj))[pick]
    consistent = bool(out.consistent[use].all())
    residual = float(torch.where(kept, out.residual, out.residual0).max()) if out.residual.numel() else 0.0
    if theta_inputs is None:
        return traj, residual, consistent, None, None
    sco = dataclasses.replace(res.sco, traj=out.traj, multipliers=out.multipliers, rows=out.rows)
    report = gradient_report()
    attached, _ = differentiable_traj(problem_of(*theta_inputs), terms, sco, pick, planner.settings,
                                      mode=planner.backward, adjoint=planner.adjoint_settings, report=report)
    return attached, residual, consistent, report, res


@contextlib.contextmanager
def _tight(planner, on: bool, converge: bool = True):
    """During the check: the FD settings when asked, and ``search="converge"`` (unless
    ``converge`` is False: the user's own call, whose search is the planner's), so that the no-grad
    re-solves, warm-started at the differentiated call's KKT point, converge from there to the
    perturbed problem's one (a racing call would stop at the first valid point of whichever seed
    wins). A default differentiated call races and then converges from its valid point
    (`Planner.search`)."""
    saved, saved_search = planner.settings, planner.search
    if on:
        planner.settings = fd_settings(saved)
    if converge:
        planner.search = "converge"
    try:
        yield
    finally:
        planner.settings, planner.search = saved, saved_search


def check_gradients(planner, start: Tensor, goal, world=None, init: Tensor | None = None,
                    inputs: Sequence[str] = ("start", "goal", "world.position", "world.size", "parameters"),
                    loss: Callable[[Tensor], Tensor] | None = None, eps: float = 1e-4,
                    directions: int | None = None, rtol: float = 1e-4,
                    generator: torch.Generator | None = None, tight: bool = False,
                    polish: bool = True, analytic: str | None = None) -> GradCheckResult:
    """Compare the planner's gradients with central differences of re-solved problems.

    Args:
        planner: a `torchtraj.Planner` (its ``backward`` mode is the one checked).
        start, goal, world, init: the planner's inputs (batch first; float64 recommended).
        inputs: which gradients to check, among `GRADCHECK_INPUTS` ("parameters": every
            parameter of the planner that requires grad, each checked under its own name) or
            names of `planner.named_parameters()`.
        loss: ``traj (B, T, n) -> scalar``; default a fixed random linear function.
        eps: finite-difference step; the differences are also taken at ``eps / 10`` to tell a
            map that is not smooth at that scale from a wrong gradient (module doc).
        directions: None checks every coordinate (4 solves each); an int checks that many
            random unit directions per input instead.
        rtol: tolerance of `GradCheckResult.ok` and of the smoothness test.
        generator: random directions' generator (default seeded 0).
        tight: set `FD_SETTINGS` on the planner's SCO and QP settings during the check.
        polish: Newton-polish every re-solve on its active set (module doc); the re-solves are
            warm-started at the (polished) solution.
        analytic: where the checked gradient comes from. "planner": the planner's own
            differentiated call at its own settings (what ``loss.backward()`` gives a user; with
            ``tight=True`` the differences still use `FD_SETTINGS`); "polished": the adjoint at the
            polished solve made with the check's settings. Default: "planner" when the planner
            Newton-polishes its solutions itself (``Planner(newton_polish=True)``, the default) or
            ``polish`` is False, else "polished".

    Returns:
        a `GradCheckResult`.
    """
    if not eps > 0:
        raise ValueError(f"eps: expected > 0, got {eps!r}")
    if directions is not None and (not isinstance(directions, int) or directions < 1):
        raise ValueError(f"directions: expected None or an int >= 1, got {directions!r}")
    source = analytic
    if source is None:
        source = "planner" if (getattr(planner, "newton_polish", False) and planner.backward == "adjoint") \
            or not polish else "polished"
    if source not in ("planner", "polished"):
        raise ValueError(f"analytic: expected 'planner', 'polished' or None, got {analytic!r}")
    loss = loss or _default_loss
    gen = generator or torch.Generator().manual_seed(0)
    params = {k: p for k, p in planner.named_parameters() if p.requires_grad}
    names = []
    for name in inputs:
        if name == "parameters":
            names += list(params)
        elif name in GRADCHECK_INPUTS or name in params:
            names.append(name)
        else:
            raise ValueError(f"inputs: expected names from {GRADCHECK_INPUTS} or planner parameters "
                             f"{sorted(params)}, got {name!r}")

    def build(values: dict):
        s = values.get("start", start)
        g = goal
        if isinstance(goal, Tensor):
            g = values.get("goal", goal)
        elif isinstance(goal, PoseTarget):
            g = PoseTarget(goal.link, values.get("goal.position", goal.position),
                           values.get("goal.quaternion", goal.quaternion))
        w = world
        if world is not None:
            w = dataclasses.replace(world, **{f: values[f"world.{f}"] for f in ("position", "quaternion", "size")
                                              if f"world.{f}" in values})
        return s, g, w

    leaves = {}
    for name in names:
        if name in params:
            continue
        base = start if name == "start" else _get(name, goal, world, params)
        leaves[name] = base.detach().clone().requires_grad_(True)
    for p in params.values():
        p.grad = None
    wanted = [leaves[n] if n in leaves else params[n] for n in names]
    residual, smooth_all = None, True
    if source == "planner":
        # the user's call: the planner at its own settings (one solve, one backward)
        with _tight(planner, False, converge=False):
            res = planner(*build(leaves), init=init)
            grads = torch.autograd.grad(loss(res.traj), wanted, allow_unused=True)
        status = res.backward_status
        warm = res.traj.detach()
        if res.kkt_residual is not None and res.kkt_residual.numel():
            residual = float(res.kkt_residual.max())
    with _tight(planner, tight):
        if source == "polished":
            # the adjoint at the polished solve made with the check's settings
            traj0, residual, smooth_all, report, _ = _polished(planner, *build({}), init, theta_inputs=build(leaves))
            grads = torch.autograd.grad(loss(traj0), wanted, allow_unused=True)
            status = report.final
            warm = traj0.detach()

        def value(args_values: dict | None, param: str | None = None, step=None) -> tuple[float, float, bool]:
            with torch.no_grad():
                if param is not None:
                    params[param].add_(step)
                try:
                    args = build(args_values or {})
                    if polish:
                        traj, r, c, _, _ = _polished(planner, *args, warm)
                    else:
                        traj, r, c = planner(*args, init=warm).traj, 0.0, True
                finally:
                    if param is not None:
                        params[param].sub_(step)
                return float(loss(traj)), r, c

        analytic, numeric, fine_d, rel, nonsmooth = {}, {}, {}, {}, {}
        for name, t, gr in zip(names, wanted, grads):
            gr = torch.zeros_like(t) if gr is None else gr
            # world.size entries that are 0 are unused (a sphere's (r, 0, 0)): never perturbed
            free = (t.detach().reshape(-1) > 0) if name == "world.size" else torch.ones(t.numel(), dtype=torch.bool)
            if directions is None:
                V = torch.eye(t.numel(), dtype=t.dtype, device=t.device)[free.to(t.device)]  # (D, numel)
            else:
                V = torch.randn(directions, t.numel(), generator=gen, dtype=torch.float64).to(t) * free.to(t)
                V = V / V.norm(dim=1, keepdim=True)
            a = V @ gr.reshape(-1).detach()  # (D,)
            f = {e: torch.zeros_like(a) for e in (eps, eps / 10)}
            smooth = smooth_all
            for d in range(V.shape[0]):
                for e in f:
                    vals = []
                    for sign in (1.0, -1.0):
                        step = (sign * e * V[d]).reshape(t.shape)
                        if name in params:
                            v, r, c = value(None, name, step)
                        else:
                            v, r, c = value({name: leaves[name].detach() + step})
                        vals.append(v)
                        smooth &= c
                        residual = None if residual is None else max(residual, r)
                    f[e][d] = (vals[0] - vals[1]) / (2 * e)
            coarse, fine = f[eps], f[eps / 10]
            analytic[name], numeric[name], fine_d[name] = a, coarse, fine
            scale = torch.maximum(a.norm(), coarse.norm()).clamp_min(1e-300)
            rel[name] = float((a - coarse).norm() / scale)
            nonsmooth[name] = (not smooth) or float((coarse - fine).norm() / scale) > rtol
    return GradCheckResult(analytic, numeric, rel, status, rtol, fine_d, nonsmooth, residual)
