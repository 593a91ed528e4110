"""`Problem`: one batch of planning problems as the terms and the SCO solver see it.

The decision variables are the free waypoints of `traj (B, T, n)`: waypoint 0 is the start and
is held fixed; with a joint goal the last waypoint is held at the goal too (TrajOpt's joint-goal
constraint, eliminated); with a pose goal the last waypoint is free and a `PoseGoal` term
constrains it. Terms always see the whole trajectory, so a term's derivative with respect to
`start` or a joint goal flows through the fixed waypoints.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from pytorch_kinematics.transforms import quaternion_to_matrix
from torch import Tensor

from torchtraj.collision.world import World

__all__ = ["Problem", "PoseTarget"]


@dataclass
class PoseTarget:
    """A pose goal for a link: position, and optionally orientation, with tolerances.

    Attributes:
        link: link name or index.
        position: (B, 3) world position of the link frame's origin.
        quaternion: (B, 4) world orientation as (w, x, y, z) (any nonzero norm; it is
            normalized where used), or None for position only.
        position_tolerance: distance (m) within which the target counts as reached (`reached`).
        orientation_tolerance: rotation angle (rad) within which the orientation counts as reached.

    Raises (at construction):
        TypeError: position or quaternion not a floating-point tensor, or of different dtypes.
        ValueError: wrong shapes, NaN/Inf, a zero quaternion, a negative or non-finite tolerance.
    `check(robot)` (called by `Problem`) also refuses a link that no planned joint moves.
    """

    link: object
    position: Tensor
    quaternion: Tensor | None = None
    position_tolerance: float = 5e-3
    orientation_tolerance: float = 0.05

    def __post_init__(self) -> None:
        p = self.position
        if not isinstance(p, Tensor) or not p.is_floating_point():
            raise TypeError(f"PoseTarget.position: expected a floating-point torch.Tensor (B, 3), received "
                            f"{type(p).__name__ if not isinstance(p, Tensor) else p.dtype}")
        if p.dim() != 2 or p.shape[-1] != 3:
            raise ValueError(f"PoseTarget.position: expected shape (B, 3), received {tuple(p.shape)}")
        if not bool(torch.isfinite(p).all()):
            raise ValueError("PoseTarget.position: contains NaN or Inf")
        q = self.quaternion
        if q is not None:
            if not isinstance(q, Tensor) or not q.is_floating_point():
                raise TypeError(f"PoseTarget.quaternion: expected a floating-point torch.Tensor (B, 4) or None, "
                                f"received {type(q).__name__ if not isinstance(q, Tensor) else q.dtype}")
            if q.shape != (p.shape[0], 4):
                raise ValueError(f"PoseTarget.quaternion: expected shape (B, 4) = ({p.shape[0]}, 4) like position, "
                                 f"received {tuple(q.shape)}")
            if q.dtype != p.dtype or q.device != p.device:
                raise TypeError(f"PoseTarget.quaternion: expected {p.dtype} on {p.device} like position, received "
                                f"{q.dtype} on {q.device}")
            if not bool(torch.isfinite(q).all()):
                raise ValueError("PoseTarget.quaternion: contains NaN or Inf")
            small = (q.norm(dim=-1) < 1e-6).nonzero().flatten().tolist()
            if small:
                raise ValueError(f"PoseTarget.quaternion: rows {small[:8]} are zero (norm < 1e-6); expected (w, x, y, z) "
                                 "of a rotation, e.g. (1, 0, 0, 0) for the identity")
        for name in ("position_tolerance", "orientation_tolerance"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"PoseTarget.{name}: expected a finite number >= 0, received {v!r}")

    @property
    def batch_size(self) -> int:
        return self.position.shape[0]

    def check(self, robot, batch_size: int | None = None) -> int:
        """Check the target against ``robot`` (and a batch size); returns the link index.

        Raises:
            ValueError: unknown link, a link that no planned joint moves (its pose cannot change:
                the plan could only "converge" with the link where it already is), a batch size
                other than ``batch_size``.
        """
        li = robot.link_index(self.link)
        if not bool(robot.moved_by[li].any()):
            raise ValueError(f"PoseTarget.link: {robot.link_names[li]!r} is not moved by any planned joint "
                             f"({robot.joint_names}); choose a link downstream of them, e.g. "
                             f"{robot.link_names[int(robot.moved_by.any(-1).nonzero()[-1])]!r}")
        if batch_size is not None and self.batch_size != batch_size:
            raise ValueError(f"PoseTarget.position: expected B = {batch_size} rows, received {self.batch_size}")
        return li

    def errors(self, robot, q: Tensor) -> tuple[Tensor, Tensor]:
        """Position error (m) and rotation angle error (rad, zeros without a quaternion) of the
        link at ``q (B, n)``, each ``(B,)``."""
        T = robot.link_poses(q)[..., self.check(robot), :, :]  # (B, 4, 4)
        pos = (T[..., :3, 3] - self.position.to(q)).norm(dim=-1)
        if self.quaternion is None:
            return pos, torch.zeros_like(pos)
        R = quaternion_to_matrix(self.quaternion.to(q))  # (B, 3, 3)
        cos = (((R.transpose(-1, -2) @ T[..., :3, :3]).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
        return pos, torch.arccos(cos)

    def reached(self, robot, q: Tensor) -> Tensor:
        """``(B,)`` bool: the link at ``q (B, n)`` is within both tolerances of the target."""
        pos, rot = self.errors(robot, q)
        return (pos <= self.position_tolerance) & (rot <= self.orientation_tolerance)

    def select(self, index: Tensor) -> "PoseTarget":
        return replace(self, position=self.position[index],
                       quaternion=None if self.quaternion is None else self.quaternion[index])


@dataclass
class Problem:
    """A batch of planning problems (batch first).

    Attributes:
        robot: the `Robot`.
        start: (B, n) start configurations.
        goal: (B, n) joint goals, or None with a pose goal.
        pose_goal: a `PoseTarget`, or None with a joint goal.
        world: a `World` of batch B (or None: free space).
        n_steps: T, waypoints per trajectory, start and end included.
    """

    robot: object
    start: Tensor
    goal: Tensor | None
    pose_goal: PoseTarget | None
    world: World | None
    n_steps: int

    def __post_init__(self) -> None:
        if self.pose_goal is not None:
            if not isinstance(self.pose_goal, PoseTarget):
                raise TypeError(f"pose_goal: expected a PoseTarget or None, received {type(self.pose_goal).__name__}")
            self.pose_goal.check(self.robot, self.batch_size)

    @property
    def batch_size(self) -> int:
        return self.start.shape[0]

    @property
    def fixed_end(self) -> bool:
        """True with a joint goal: the last waypoint is held at the goal."""
        return self.goal is not None

    @property
    def free_times(self) -> list[int]:
        """Waypoint indices that are decision variables."""
        T = self.n_steps
        return list(range(1, T - 1)) if self.fixed_end else list(range(1, T))

    def assemble(self, free: Tensor) -> Tensor:
        """Whole trajectories `(B, T, n)` from free waypoints `(B, F, n)`."""
        parts = [self.start[:, None, :], free]
        if self.fixed_end:
            parts.append(self.goal[:, None, :])
        return torch.cat(parts, dim=1)

    def free_part(self, traj: Tensor) -> Tensor:
        """The free waypoints `(B, F, n)` of whole trajectories `(B, T, n)`."""
        return traj[:, 1 : self.n_steps - 1] if self.fixed_end else traj[:, 1:]

    def select(self, index: Tensor) -> "Problem":
        """The sub-batch of problems `index` (a LongTensor)."""
        return replace(
            self,
            start=self.start[index],
            goal=None if self.goal is None else self.goal[index],
            pose_goal=None if self.pose_goal is None else self.pose_goal.select(index),
            world=None if self.world is None else self.world[index],
        )

    def straight_line(self) -> Tensor:
        """`(B, T, n)` joint-space straight lines from start to goal (start held for a pose goal)."""
        T = self.n_steps
        s = torch.linspace(0, 1, T, dtype=self.start.dtype, device=self.start.device)[None, :, None]  # (1, T, 1)
        end = self.goal if self.goal is not None else self.start
        return self.start[:, None, :] + s * (end - self.start)[:, None, :]
