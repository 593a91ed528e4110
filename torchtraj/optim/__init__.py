"""Stage 3, optimization: the `Problem`, its terms, the batched QP layer and TrajOpt's SCO loop.

Imports `torchtraj.kinematics` and `torchtraj.collision` only.
"""
from torchtraj.optim.problem import PoseTarget, Problem
from torchtraj.optim.roadmap import RoadmapResult, RoadmapSettings, roadmap_paths
from torchtraj.optim.sco import SCOResult, SCOSettings, SCOSolver, Status
from torchtraj.optim.terms import (
    Collision,
    JointAcceleration,
    JointGoalCost,
    JointVelocity,
    PoseGoal,
    Rows,
    Term,
    UserTerm,
)

__all__ = [
    # problems and terms
    "Problem",
    "PoseTarget",
    "Term",
    "Rows",
    "JointVelocity",
    "JointAcceleration",
    "JointGoalCost",
    "PoseGoal",
    "Collision",
    "UserTerm",
    # the solver
    "SCOSolver",
    "SCOSettings",
    "SCOResult",
    "Status",
    # seeds from a geometric planner on the problem's own scene
    "roadmap_paths",
    "RoadmapSettings",
    "RoadmapResult",
]
