"""`Problem`: one batch of planning problems as the terms and the SCO solver see it.

The decision variables are the free waypoints of `traj (B, T, n)`: waypoint 0 is the start and
is held fixed; with a joint goal the last waypoint is held at the goal too (TrajOpt's joint-goal
constraint, eliminated); with a pose goal the last waypoint is free and a `PoseGoal` term
constrains it. Terms always see the whole trajectory, so a term's derivative with respect to
`start` or a joint goal flows through the fixed waypoints.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from torchtraj.collision.world import World

__all__ = ["Problem", "PoseTarget"]


@dataclass
class PoseTarget:
    """A pose goal for a link: position, and optionally orientation.

    Attributes:
        link: link name or index.
        position: (B, 3) world position of the link frame's origin.
        quaternion: (B, 4) world orientation as (w, x, y, z), or None for position only.
    """

    link: object
    position: Tensor
    quaternion: Tensor | None = None

    def select(self, index: Tensor) -> "PoseTarget":
        return PoseTarget(self.link, self.position[index], None if self.quaternion is None else self.quaternion[index])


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
