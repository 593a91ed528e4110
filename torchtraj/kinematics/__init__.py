"""Stage 1, kinematics: URDF/SRDF parsing (pytorch-kinematics), the batched `Robot`, bundled robots.

Imports nothing else of torchtraj.
"""
from torchtraj.kinematics import robots
from torchtraj.kinematics.robot import LIMIT_TOL, CollisionShape, Robot

__all__ = ["Robot", "CollisionShape", "LIMIT_TOL", "robots"]
