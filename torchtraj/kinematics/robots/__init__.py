"""Bundled robot models: one-line loaders.

`panda()` is the Franka Emika Panda with which the bundled MotionBenchMaker problems were made
(fingers fixed open at 0.065 m each; collision meshes only; see `robots/panda/PROVENANCE.md`).
Any other URDF loads the same way through `torchtraj.Robot.from_urdf(path, srdf=...)`.
"""
from __future__ import annotations

import os

from torchtraj.kinematics.robot import Robot

__all__ = ["panda", "PANDA_URDF", "PANDA_SRDF"]

_HERE = os.path.dirname(os.path.abspath(__file__))
PANDA_URDF = os.path.join(_HERE, "panda", "panda.urdf")
PANDA_SRDF = os.path.join(_HERE, "panda", "panda.srdf")
PANDA_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]


def panda(load_geometry: bool = True) -> Robot:
    """The bundled 7-DOF Franka Panda (float32, CPU; move it with `.to(...)`)."""
    return Robot.from_urdf(PANDA_URDF, srdf=PANDA_SRDF, joint_names=PANDA_JOINTS, load_geometry=load_geometry)
