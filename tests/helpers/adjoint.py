"""Problems for the gradient tests (tests/test_adjoint.py, benchmarks/backward.py, examples).

A Panda swinging its base joint past a sphere that the straight line hits: at the solution the
arm bends around the sphere and several collision rows are active with positive multipliers.

Settings for gradient checks (measured): the QP tolerance limits how stationary the SCO's point
is (eps_abs 1e-10: |∇ₓL| about 5e-6, relative gradient errors up to 1e-2; 1e-12: about 4e-8),
and a large ℓ1 weight coeff·mu makes the trust region crawl near the solution (the Maratos
effect), so the collision term uses coeff = 1 and mu starts at 1 (still an exact penalty: the
multipliers are about 0.1). Collision rows are discrete (waypoints only) and without
self-collision pairs: see the report of issue 5 for what the default Collision term did here.
The tests at the `Planner(robot)` defaults (continuous rows, self-collision, coeff 20) use
`default_planner`, `mbm_case` and `exact_sweep_sd_segment` below (tests/test_gradients_defaults.py).
"""
from __future__ import annotations

import dataclasses
import functools

import torch
from torch import nn

import torchtraj
from torchtraj.collision.base import make_collision_model
from tests.helpers.problems import panda64
from torchtraj.optim.qp import QPSettings
from torchtraj.optim.sco import SCOSettings
from torchtraj.optim.terms import Collision, UserTerm

START = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
GOAL = [1.2, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
OBSTACLE = [0.42, 0.29, 0.38]
RADIUS = 0.08


def _robot_cached():
    return panda64()


@functools.cache
def _model_cached(backend: str):
    return make_collision_model(_robot_cached(), backend)


def tight_settings(max_iter: int = 200) -> SCOSettings:
    """SCO and QP tolerances tight enough for finite differences of re-solves."""
    return SCOSettings(max_iter=max_iter, initial_merit_coeff=1.0, min_approx_improve=1e-14, cnt_tolerance=1e-9,
                       min_trust_box_size=1e-9,
                       qp=QPSettings(backend="dense", eps_abs=1e-12, num_threads=1, eps_primal_inf=1e-9,
                                     eps_dual_inf=1e-9))


class HandHeight(nn.Module):
    """A user cost's module: pulls the hand's height at the middle waypoints toward `height`."""

    def __init__(self, robot, height: float = 0.45, weight: float = 0.05):
        super().__init__()
        self.height = nn.Parameter(torch.tensor(height, dtype=torch.float64))
        self.weight = weight
        self.hand = robot.link_index("panda_hand")

    def forward(self, traj, problem):
        z = problem.robot.link_poses(traj[:, 1:-1])[..., self.hand, 2, 3]  # (B, T-2)
        return self.weight ** 0.5 * (z - self.height)


def make_planner(n_steps: int = 8, backward: str = "adjoint", user_term: bool = True, backend: str = "spheres",
                 settings: SCOSettings | None = None, d_safe: float = 0.02, extra_terms=()) -> torchtraj.Planner:
    """The test planner: smoothness, the collision term above, and optionally the user cost."""
    robot = _robot_cached()
    terms = [Collision(_model_cached(backend), d_safe=d_safe, self_collision=False, continuous=False, coeff=1.0)]
    if user_term:
        module = HandHeight(robot)
        terms.append(UserTerm(module, kind="cost", modules={"hand": module}))
    terms += list(extra_terms)
    return torchtraj.Planner(robot, n_steps=n_steps, collision=None, settings=settings or tight_settings(),
                             terms=terms, backward=backward, learn_weights=True)


def make_inputs(batch: int = 1, obstacle=OBSTACLE, radius: float = RADIUS):
    """start (B, 7), goal (B, 7), world (B = 1) in float64."""
    start = torch.tensor([START] * batch, dtype=torch.float64)
    goal = torch.tensor([GOAL] * batch, dtype=torch.float64)
    world = torchtraj.World.from_obstacles([{"kind": "sphere", "size": [radius], "position": list(obstacle)}],
                                           dtype=torch.float64)
    return start, goal, world


def with_obstacle(world, position=None, size=None):
    """The world with its obstacle tensors replaced (for gradients or perturbations)."""
    return dataclasses.replace(world, position=world.position if position is None else position,
                               size=world.size if size is None else size)


def loss_weights(n_steps: int, seed: int = 0) -> torch.Tensor:
    """(T, 7) fixed random weights of the test loss ``Σ W * traj``."""
    return torch.randn(n_steps, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))


# ---------------------------------------------------------------------------- the defaults
def exact_sweep_sd_segment(orig):
    """STAND-IN for a change proposed to torchtraj/collision/shapes.py (owned by another
    engineer): `sd_segment` with the closest point of a swept sphere found to round-off (Newton
    after the bisection) and differentiated implicitly, ``s(x) = s* - phi(x, s*) / phi_s`` with
    ``phi = d sd / d s`` (first and second derivatives of the swept distance exact).

    Measured on the bundled MotionBenchMaker problems at the Planner defaults (float64, FD
    settings): with the 14-step bisection the closest point is quantized to 2**-14 of a
    sub-segment, each continuous row's derivative is off by up to about 6e-5 relative, the SCO
    stops with |grad Lag| about 7.6e-4 (bookshelf_tall) and the adjoint misses the curvature of
    the closest point (envelope theorem: right first derivative, wrong Hessian). The tests that
    use this stand-in check everything else of the backward at the defaults; remove it once
    shapes.py has the change.
    """
    from torchtraj.collision.shapes import sd_primitive

    def phi(a, d, s, kind, size, planes):
        with torch.enable_grad():
            s = s.detach().requires_grad_(True)
            sd, _ = sd_primitive(a + s.unsqueeze(-1) * d, kind, size, planes)
            g = torch.autograd.grad(sd.sum(), s, create_graph=True)[0]
            h = torch.autograd.grad(g.sum(), s)[0]
        return g.detach(), h.detach()

    def sd_segment(a, b, kind, size, planes=None, iterations=18):
        _, s, _ = orig(a.detach(), b.detach(), kind, size, planes, iterations)
        d = b - a
        inner = (s > 0) & (s < 1)
        for _ in range(4):  # Newton on phi(s) = 0 (sd is convex along the segment)
            g, h = phi(a.detach(), d.detach(), s, kind, size, planes)
            s = (s - torch.where(inner & (h > 1e-12), g / h.clamp_min(1e-12), torch.zeros_like(g))).clamp(0, 1)
        _, h = phi(a.detach(), d.detach(), s, kind, size, planes)
        _, n0 = sd_primitive(a + s.unsqueeze(-1) * d, kind, size, planes)
        p = (n0 * d).sum(-1)  # phi with a graph to a, b
        ok = inner & (h > 1e-12)
        s_imp = torch.where(ok, s - (p - p.detach()) / h.clamp_min(1e-12), s)
        sd, n = sd_primitive(a + s_imp.unsqueeze(-1) * d, kind, size, planes)
        return sd, s_imp.detach(), n

    return sd_segment


def default_planner(robot=None, **kw) -> torchtraj.Planner:
    """`Planner(robot)` at its defaults, with the tolerances finite differences need and learnable
    smoothness weights (the solution is the same; the weights become differentiable inputs)."""
    from torchtraj._backward.gradcheck import fd_settings

    kw.setdefault("learn_weights", True)  # the smoothness weights are inputs of the checks too
    return torchtraj.Planner(robot or _robot_cached(), settings=fd_settings(), **kw)


def mbm_case(family: str, index: int = 0):
    """start (1, 7), goal (1, 7), world of the bundled MotionBenchMaker problem, float64."""
    from torchtraj.data.mbm import load_mbm_problems

    p = load_mbm_problems(family)[index]
    return p.start[None].double(), p.goal[None].double(), p.world.to(dtype=torch.float64)
