"""Stage 2, collision: the `World` (obstacles as tensors), PlanningScene parsing, the geometry
backends behind one interface (torch spheres, python-fcl), and the exact validator.

Imports only `torchtraj.kinematics`. Backends are chosen by name with `make_collision_model`
(``"spheres"``, ``"fcl"``).
"""
from torchtraj.collision.base import COLLISION_BACKENDS, CollisionModel, CollisionRows, make_collision_model
from torchtraj.collision.planning_scene import parse_planning_scene
from torchtraj.collision.validate import StateValidator, ValidationResult, validate, validate_states
from torchtraj.collision.world import ObstacleKind, World

__all__ = [
    # the scene
    "World",
    "ObstacleKind",
    "parse_planning_scene",
    # geometry backends
    "CollisionRows",
    "CollisionModel",
    "make_collision_model",
    "COLLISION_BACKENDS",
    # exact validation
    "validate",
    "validate_states",
    "ValidationResult",
    "StateValidator",
]
