"""`Planner`: TrajOpt as a `torch.nn.Module`, and its typed result `PlanResult`.

Settings in `__init__` (robot, horizon, terms, solver settings), data in `forward` (start, goal,
world, optional initial trajectories), a `PlanResult` of per-problem tensors back. Batch first:
`start (B, n)`, `traj (B, T, n)`. dtype and device follow `start`; QPs run in float64 on the CPU.
`success` comes from the exact validator (`torchtraj.validate`), never from the optimizer's model.
"""
from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from torchtraj._backward.adjoint import AdjointSettings, differentiable_traj
from torchtraj.collision.base import CollisionModel, make_collision_model
from torchtraj.collision.validate import validate, validate_states
from torchtraj.collision.world import World, quaternion_to_matrix
from torchtraj.kinematics.robot import Robot
from torchtraj.optim.problem import PoseTarget, Problem
from torchtraj.optim.sco import SCOResult, SCOSettings, SCOSolver, Status
from torchtraj.optim.terms import Collision, JointAcceleration, JointVelocity, PoseGoal, Term
from torchtraj.optim.terms.goals import _rotation_log

__all__ = ["Planner", "PlanResult", "Status", "BACKWARD_MODES"]

BACKWARD_MODES = ("adjoint", "unroll", "none")


@dataclass
class PlanResult:
    """What `Planner.forward` returns for a batch of B problems.

    Attributes:
        traj: (B, T, n) trajectories (the best start of each problem).
        success: (B,) bool: valid by the exact validator (collision-free between waypoints,
            within joint limits) and at the goal, from a valid start and goal.
        status: (B,) long `Status` of the optimizer for the kept start.
        iterations: (B,) accepted SQP steps; qp_solves: (B,) QPs solved.
        merit: (B,) final merit; violation: (B,) largest constraint violation.
        valid_start, valid_goal: (B,) bool.
        start_index: (B,) which initial trajectory was kept (multi-start).
        history: per problem, merit after each accepted step.
        gradient: (B,) long `torchtraj._backward.adjoint.GradientStatus` per problem (OK, WEAKLY_ACTIVE,
            DEGENERATE, NOT_CONVERGED, INVALID, QP_FAILED, NONFINITE; the last four get a zero
            gradient), or None when no input requires grad. DEGENERATE and NONFINITE are
            written into this tensor by `loss.backward()`: read it after the backward pass.
        validation: the `ValidationResult` of the kept trajectories.
        sco: the raw `SCOResult` of all starts (final rows and QP multipliers, for the backward pass).
        timings: seconds: "total", "sco", "terms", "qp", "validate" for the whole batch.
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
    history: list
    validation: object
    sco: SCOResult = field(repr=False)
    timings: dict = field(default_factory=dict)
    gradient: Tensor | None = None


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
        velocity_weight, acceleration_weight: per-joint (n,) or scalar smoothness weights
            (learnable `nn.Parameter`s, kept as logs).
        terms: extra `Term`s (user costs and constraints).
        settings: `SCOSettings` (TrajOpt's defaults).
        n_starts: initial trajectories per problem, solved in the same batch; the best valid one
            is kept (the straight line is always the first).
        seed: seed of the multi-start perturbations.
        validate_resolution: the validator's largest link-point motion between checks (m).
        d_self: safety distance of self-collision pairs (default -0.02 m with "spheres", whose
            conservative cover makes neighbouring links overlap where the meshes do not; else 0).
        backward: "adjoint" (one linear solve of the KKT/costate system at the solution) or
            "unroll" (autograd through the accepted iterations), or "none" (detached output).
        adjoint: `AdjointSettings` of the backward pass (active-set tolerances, solver choice,
            the policy for unconverged problems); default `AdjointSettings()`.
    """

    def __init__(self, robot: Robot, n_steps: int = 24, collision="spheres", d_safe: float = 0.01,
                 d_check: float = 0.04, continuous: bool = True, velocity_weight=1.0, acceleration_weight=0.0,
                 terms: list[Term] | None = None, settings: SCOSettings | None = None, n_starts: int = 1,
                 seed: int = 0, validate_resolution: float = 0.005, collision_coeff: float = 20.0,
                 backward: str = "adjoint", d_self: float | None = None, adjoint: AdjointSettings | None = None):
        super().__init__()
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
        if not isinstance(n_starts, int) or n_starts < 1:
            raise ValueError(f"n_starts: expected an int >= 1, got {n_starts!r}")
        self.robot = robot
        self.n_steps = n_steps
        self.n_starts = n_starts
        self.seed = int(seed)
        self.validate_resolution = float(validate_resolution)
        self.settings = settings or SCOSettings()
        smooth = [JointVelocity(velocity_weight, n=robot.n)]
        if acceleration_weight is not None and torch.as_tensor(acceleration_weight).sum() > 0:
            smooth.append(JointAcceleration(acceleration_weight, n=robot.n))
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
        self.pose_goal = PoseGoal()
        self.terms = nn.ModuleList(terms or [])
        for i, t in enumerate(self.terms):
            if not isinstance(t, Term):
                raise TypeError(f"terms[{i}]: expected a torchtraj Term, got {type(t).__name__}")
        self._copies = {}

    # ------------------------------------------------------------------ helpers
    def _robot_like(self, x: Tensor) -> Robot:
        """The robot (and collision model) in x's dtype/device, converted once and cached."""
        if self.robot.dtype == x.dtype and self.robot.device == x.device:
            return self.robot, self.collision
        key = (x.dtype, x.device)
        if key not in self._copies:
            robot = copy.deepcopy(self.robot).to(device=x.device, dtype=x.dtype)
            coll = None
            if self.collision is not None:
                coll = copy.copy(self.collision)
                coll.model = copy.deepcopy(self.collision.model).to(device=x.device, dtype=x.dtype)
                coll.model.robot = robot
            self._copies[key] = (robot, coll)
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
            if not torch.isfinite(goal).all():
                raise ValueError("goal: contains NaN or Inf")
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

    def _initial(self, problem: Problem, init: Tensor | None, robot: Robot) -> Tensor:
        """(B*K, T, n): the given or straight-line trajectory, then K-1 via-point perturbations per problem."""
        base = problem.straight_line() if init is None else init.detach().to(problem.start)
        K = self.n_starts
        if K == 1:
            return base
        B, T, n = base.shape
        g = torch.Generator().manual_seed(self.seed)
        span = torch.where(torch.isfinite(robot.upper - robot.lower), robot.upper - robot.lower,
                           torch.full_like(robot.lower, 6.28))
        out = [base]
        s = torch.linspace(0, 1, T, dtype=base.dtype, device=base.device)[None, :, None]
        for _ in range(K - 1):
            via = base[:, T // 2] + 0.25 * span * torch.randn(B, n, generator=g, dtype=torch.float64).to(base)
            via = torch.maximum(torch.minimum(via, robot.upper), robot.lower)  # (B, n)
            w = 1 - (2 * s - 1).abs()  # (1, T, 1): hat function, 0 at the ends, 1 in the middle
            out.append(base + w * (via - base[:, T // 2])[:, None, :])
        return torch.stack(out, 1).reshape(B * K, T, n)

    # ------------------------------------------------------------------ forward
    def forward(self, start: Tensor, goal, world: World | None = None, init: Tensor | None = None) -> PlanResult:
        """Plan a batch of problems.

        Args:
            start: (B, n) start configurations (their dtype and device are the result's).
            goal: (B, n) joint goals, or a `PoseTarget` (link, position (B, 3), quaternion (B, 4) or None).
            world: a `World` of batch 1 (shared) or B, or None (free space).
            init: optional (B, T, n) initial trajectories (warm start); default straight lines.

        Returns:
            a `PlanResult`.
        """
        t_all = time.perf_counter()
        self._check(start, goal, world, init)
        robot, coll = self._robot_like(start)
        B, K = start.shape[0], self.n_starts
        if world is not None:
            world = world.to(dtype=start.dtype, device=start.device)
            if world.batch_size == 1 and B > 1:
                world = world.expand(B)
        joint_goal = goal if isinstance(goal, Tensor) else None
        pose = goal if isinstance(goal, PoseTarget) else None
        problem = Problem(robot, start.detach(), None if joint_goal is None else joint_goal.detach(), pose, world, self.n_steps)

        # validity of start and goal (exact), before any optimization
        t0 = time.perf_counter()
        free_world = world if world is not None else World.empty(B, dtype=start.dtype, device=start.device)
        valid_start = validate_states(robot, free_world, start.detach())
        valid_goal = validate_states(robot, free_world, joint_goal.detach()) if joint_goal is not None else torch.ones_like(valid_start)
        t_check = time.perf_counter() - t0

        terms = list(self.smoothness) + ([coll] if coll is not None and world is not None else []) + list(self.terms)
        if pose is not None:
            terms.append(self.pose_goal)
        status0 = torch.full((B,), int(Status.RUNNING))
        status0[~valid_goal.cpu()] = int(Status.INVALID_GOAL)
        status0[~valid_start.cpu()] = int(Status.INVALID_START)
        idx = torch.arange(B).repeat_interleave(K)
        big = problem.select(idx.to(start.device)) if K > 1 else problem
        inits = self._initial(problem, init, robot)
        t0 = time.perf_counter()
        res = SCOSolver(self.settings).solve(big, terms, inits, status=status0[idx])
        t_sco = time.perf_counter() - t0

        t0 = time.perf_counter()
        check = validate(robot, big.world if big.world is not None else World.empty(B * K, dtype=start.dtype),
                         res.traj, resolution=self.validate_resolution)
        t_val = time.perf_counter() - t0 + t_check
        ok = check.valid.to(start.device) & (res.status != int(Status.INVALID_START)) & (res.status != int(Status.INVALID_GOAL))
        if pose is not None:
            ok = ok & self._at_pose(robot, res.traj[:, -1], big.pose_goal)
        # keep the best start of each problem: valid first, then converged, then lowest merit
        score = (~ok).double() * 1e12 + (res.status != int(Status.CONVERGED)).double() * 1e6 + res.merit.double().clamp(max=1e5)
        best = score.reshape(B, K).argmin(1)  # (B,)
        pick = torch.arange(B) * K + best.cpu()
        dev = start.device
        traj, gradient = res.traj[pick.to(dev)], None
        if self.backward != "none" and torch.is_grad_enabled() and self._needs_grad(start, goal, world, terms):
            # the problem built from the inputs themselves (not detached): what gradients flow to
            theta = Problem(robot, start, joint_goal, pose, world, self.n_steps)
            theta = theta.select(idx.to(dev)) if K > 1 else theta
            traj, gradient = differentiable_traj(theta, terms, res, pick.to(dev), self.settings, mode=self.backward,
                                                 adjoint=self.adjoint_settings)
        return PlanResult(
            traj=traj,
            gradient=gradient,
            success=ok[pick.to(dev)],
            status=res.status[pick],
            iterations=res.iterations[pick],
            qp_solves=res.qp_solves.reshape(B, K).sum(1),
            merit=res.merit[pick],
            violation=res.violation[pick],
            valid_start=valid_start,
            valid_goal=valid_goal,
            start_index=best,
            history=[res.history[int(i)] for i in pick],
            validation=check,
            sco=res,
            timings={"total": time.perf_counter() - t_all, "sco": t_sco, "validate": t_val,
                     "terms": res.timings["terms"], "qp": res.timings["qp"]},
        )

    @staticmethod
    def _needs_grad(start, goal, world, terms) -> bool:
        tensors = [start]
        tensors += [goal] if isinstance(goal, Tensor) else [goal.position, goal.quaternion]
        if world is not None:
            tensors += [world.position, world.quaternion, world.size]
        tensors += [p for t in terms for p in t.parameters()]
        return any(t is not None and t.requires_grad for t in tensors)

    @staticmethod
    def _at_pose(robot: Robot, q: Tensor, target: PoseTarget, pos_tol: float = 5e-3, rot_tol: float = 0.05) -> Tensor:

        T = robot.link_poses(q)[:, robot.link_index(target.link)]
        ok = (T[:, :3, 3] - target.position).norm(dim=-1) <= pos_tol
        if target.quaternion is not None:
            err = _rotation_log(quaternion_to_matrix(target.quaternion).transpose(-1, -2) @ T[:, :3, :3]).norm(dim=-1)
            ok = ok & (err <= rot_tol)
        return ok
