"""A gradient checker for the planner: central finite differences of re-solved problems.

`check_gradients` compares what ``loss(planner(...).traj).backward()`` delivers with central
differences ``(L(θ + εv) - L(θ - εv)) / 2ε`` of the whole planner re-solved at each perturbed
input, for the start, the goal, the obstacles and every parameter of the planner's terms
(your own `UserTerm` modules included). Finite differences are only as good as the solves:
use tight `SCOSettings` (for example ``min_approx_improve=1e-14``, ``cnt_tolerance=1e-9``,
``min_trust_box_size=1e-9`` and a QP ``eps_abs=1e-12``), and make sure the active set does not
change within ±ε. Measured on a Panda problem with active collision rows: with QP
``eps_abs=1e-10`` the solver's point is only stationary to about 5e-6 and relative gradient
errors reach 1e-2; a large ℓ1 weight ``coeff * mu`` (200 by default) makes the trust region
crawl near the solution, so use ``initial_merit_coeff=1`` and a collision ``coeff`` of about 1
(still an exact penalty while the multipliers stay below it) for a tight check.

Example::

    report = check_gradients(planner, start, goal, world, inputs=("start", "world.position", "parameters"))
    assert report.ok, report.summary()
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import Tensor

from torchtraj.optim.problem import PoseTarget

__all__ = ["GradCheckResult", "check_gradients", "GRADCHECK_INPUTS"]

GRADCHECK_INPUTS = ("start", "goal", "goal.position", "goal.quaternion", "world.position", "world.quaternion",
                    "world.size", "parameters")


@dataclass
class GradCheckResult:
    """Outcome of `check_gradients`.

    Attributes:
        analytic: per input name, the planner's directional derivatives ``(D,)``.
        numeric: per input name, the central differences ``(D,)`` along the same directions.
        rel_error: per input name, ``|a - f| / max(|a|, |f|)`` (vector norms).
        gradient: the `PlanResult.gradient` status of the unperturbed solve (after backward).
        rtol: the tolerance `ok` uses.
    """

    analytic: dict
    numeric: dict
    rel_error: dict
    gradient: Tensor | None
    rtol: float

    @property
    def ok(self) -> bool:
        """True when every relative error is at most `rtol`."""
        return all(e <= self.rtol for e in self.rel_error.values())

    def summary(self) -> str:
        """One line per input: name, relative error, and the worst entry."""
        lines = []
        for k, e in self.rel_error.items():
            lines.append(f"{k}: rel_error {e:.2e} (analytic {self.analytic[k].tolist()}, numeric {self.numeric[k].tolist()})")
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


def check_gradients(planner, start: Tensor, goal, world=None, init: Tensor | None = None,
                    inputs: Sequence[str] = ("start", "goal", "world.position", "world.size", "parameters"),
                    loss: Callable[[Tensor], Tensor] | None = None, eps: float = 1e-5,
                    directions: int | None = None, rtol: float = 1e-4,
                    generator: torch.Generator | None = None) -> GradCheckResult:
    """Compare the planner's gradients with central differences of re-solved problems.

    Args:
        planner: a `torchtraj.Planner` (its ``backward`` mode is the one checked).
        start, goal, world, init: the planner's inputs (batch first; float64 recommended).
        inputs: which gradients to check, among `GRADCHECK_INPUTS` ("parameters": every
            parameter of the planner that requires grad, each checked under its own name) or
            names of `planner.named_parameters()`.
        loss: ``traj (B, T, n) -> scalar``; default a fixed random linear function.
        eps: finite-difference step.
        directions: None checks every coordinate (2 solves each); an int checks that many
            random unit directions per input instead.
        rtol: tolerance of `GradCheckResult.ok`.
        generator: random directions' generator (default seeded 0).

    Returns:
        a `GradCheckResult`.
    """
    if not eps > 0:
        raise ValueError(f"eps: expected > 0, got {eps!r}")
    if directions is not None and (not isinstance(directions, int) or directions < 1):
        raise ValueError(f"directions: expected None or an int >= 1, got {directions!r}")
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

    # analytic: one solve, one backward
    leaves = {}
    for name in names:
        if name in params:
            continue
        base = start if name == "start" else _get(name, goal, world, params)
        leaves[name] = base.detach().clone().requires_grad_(True)
    for p in params.values():
        p.grad = None
    res = planner(*build(leaves), init=init)
    L = loss(res.traj)
    wanted = [leaves[n] if n in leaves else params[n] for n in names]
    grads = torch.autograd.grad(L, wanted, allow_unused=True)
    analytic, numeric, rel = {}, {}, {}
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
        f = torch.zeros_like(a)
        for d in range(V.shape[0]):
            vals = []
            for sign in (1.0, -1.0):
                step = (sign * eps * V[d]).reshape(t.shape)
                with torch.no_grad():
                    if name in params:
                        params[name].add_(step)
                        try:
                            out = planner(start, goal, world, init=init)
                        finally:
                            params[name].sub_(step)
                    else:
                        base = leaves[name].detach()
                        out = planner(*build({name: base + step}), init=init)
                    vals.append(float(loss(out.traj)))
            f[d] = (vals[0] - vals[1]) / (2 * eps)
        analytic[name], numeric[name] = a, f
        rel[name] = float((a - f).norm() / torch.maximum(a.norm(), f.norm()).clamp_min(1e-300))
    return GradCheckResult(analytic, numeric, rel, res.gradient, rtol)
