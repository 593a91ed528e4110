"""torchtraj: differentiable, batched trajectory optimization for PyTorch.

The stages, each importing only those above it in this list:
kinematics -> collision -> optim -> _backward -> planner; control and data stand beside them.
"""
# robot models
# dynamics-based optimal control (independent of the planner)
# bundled data
from torchtraj import control, data

# gradients
from torchtraj._backward.adjoint import AdjointSettings, GradientReport, GradientStatus
from torchtraj._backward.gradcheck import GradCheckResult, check_gradients
from torchtraj.collision.base import COLLISION_BACKENDS, CollisionModel, CollisionRows, make_collision_model
from torchtraj.collision.validate import StateValidator, ValidationResult, validate, validate_states

# worlds, collision, validation
from torchtraj.collision.world import ObstacleKind, World
from torchtraj.kinematics import robots
from torchtraj.kinematics.robot import Robot

# problems and terms
from torchtraj.optim.problem import PoseTarget, Problem

# solvers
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
from torchtraj.planner import Planner, PlanResult

__all__ = [
    # robot models
    "Robot",
    "robots",
    # worlds, collision, validation
    "World",
    "ObstacleKind",
    "CollisionModel",
    "CollisionRows",
    "make_collision_model",
    "COLLISION_BACKENDS",
    "validate",
    "validate_states",
    "ValidationResult",
    "StateValidator",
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
    # dynamics-based optimal control
    "control",
    # solvers
    "Planner",
    "PlanResult",
    "Status",
    "SCOSolver",
    "SCOSettings",
    "SCOResult",
    # gradients
    "AdjointSettings",
    "GradientStatus",
    "GradientReport",
    "check_gradients",
    "GradCheckResult",
    # bundled data
    "data",
]
__version__ = "0.1.0"
