"""Goal terms: a soft joint goal and a link pose goal."""
from __future__ import annotations

import torch
from torch import Tensor, nn

from torchtraj.collision.world import quaternion_to_matrix
from torchtraj.optim.problem import Problem
from torchtraj.optim.terms.base import AutogradTerm, Rows, _positive, autograd_rows

__all__ = ["JointGoalCost", "PoseGoal"]


class JointGoalCost(AutogradTerm):
    """A soft joint goal on the last waypoint: `coeff * w * |q[T-1] - goal|^2`.

    Args:
        weight: w, learnable (kept as `log_weight`).
        goal: optional `(n,)` or `(B, n)` goal (a buffer: `.to()` moves it); default the problem's.
        coeff: multiplier of the cost.
    """

    def __init__(self, weight: float = 1.0, goal: Tensor | None = None, coeff: float = 1.0):
        super().__init__("cost", coeff=coeff)
        self.log_weight = nn.Parameter(_positive("weight", weight, None).log())
        if goal is not None and not isinstance(goal, Tensor):
            raise TypeError(f"goal: expected a torch.Tensor (n,) or (B, n) or None, got {type(goal).__name__}")
        self.register_buffer("goal", None if goal is None else goal.detach().clone())

    def residuals(self, traj: Tensor, problem: Problem) -> Tensor:
        goal = self.goal if self.goal is not None else problem.goal
        if goal is None:
            raise ValueError("JointGoalCost: no goal given and the problem has no joint goal")
        goal = goal.to(traj)
        return (traj[:, -1] - goal) * self.log_weight.exp().to(traj).sqrt()


def _rotation_log(R: Tensor) -> Tensor:
    """`(..., 3)` axis-angle vector of rotation matrices `(..., 3, 3)` (small-angle safe)."""
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)  # 2 sin(a) u
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1) / 2).clamp(-1 + 1e-12, 1 - 1e-12)
    angle = torch.acos(cos)
    scale = torch.where(angle < 1e-6, 0.5 + angle**2 / 12, angle / (2 * torch.sin(angle)))
    return w * scale[..., None]


class PoseGoal(AutogradTerm):
    """The pose of a link at the last waypoint: position error (m) and orientation error (rad).

    Args:
        constraint: a hard constraint (default) or an exact-penalty cost (`coeff * |err|`).
        coeff: penalty multiplier.
        rot_weight: scale of the orientation rows against the position rows.
    The target comes from the problem's `pose_goal` (a `PoseTarget`).
    """

    def __init__(self, constraint: bool = True, coeff: float = 1.0, rot_weight: float = 1.0):
        super().__init__("eq", constraint=constraint, coeff=coeff)
        self.rot_weight = float(rot_weight)

    def residuals(self, traj: Tensor, problem: Problem) -> Tensor:
        target = problem.pose_goal
        if target is None:
            raise ValueError("PoseGoal: the problem has no pose_goal")
        robot = problem.robot
        li = robot.link_index(target.link)
        T_link = robot.link_poses(traj[:, -1])[:, li]  # (B, 4, 4)
        res = [T_link[:, :3, 3] - target.position]  # (B, 3)
        if target.quaternion is not None:

            R_goal = quaternion_to_matrix(target.quaternion)  # (B, 3, 3)
            res.append(self.rot_weight * _rotation_log(R_goal.transpose(-1, -2) @ T_link[:, :3, :3]))
        return torch.cat(res, -1)

    def linearize(self, traj: Tensor, problem: Problem) -> Rows:
        # only the last waypoint matters: differentiate with respect to it alone
        B, T, n = traj.shape
        head = traj[:, :-1].detach()
        rows = autograd_rows(lambda last: self.scaled_residuals(torch.cat([head, last], 1), problem), traj[:, -1:].detach())
        rows.time = torch.full_like(rows.time, T - 1)
        return rows
