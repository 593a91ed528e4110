"""Bundled robot models: one-line loaders (collision meshes only; see each folder's PROVENANCE.md).

- `panda()`: the Franka Emika Panda with which the bundled MotionBenchMaker problems were made
  (fingers fixed open at 0.065 m each), 7 joints.
- `ur5()`: the Universal Robots UR5 with a Robotiq FT300 sensor and 2F-85 gripper (gripper joints
  fixed), SRDF group ``manipulator``: 6 revolute joints.
- `fetch()`: the Fetch mobile manipulator, base fixed, SRDF group ``arm_with_torso``: the
  prismatic ``torso_lift_joint`` and 7 arm joints (head, bellows and fingers fixed).

Concave meshes load as their convex pieces (`torchtraj.kinematics.convex`); the pieces of the
bundled robots ship in ``robots/convex/``. Any other URDF loads the same way through
`torchtraj.Robot.from_urdf(path, srdf=..., group=...)`.
"""
from __future__ import annotations

import os

from torchtraj.kinematics.robot import Robot

__all__ = ["panda", "ur5", "fetch", "PANDA_URDF", "PANDA_SRDF", "UR5_URDF", "UR5_SRDF", "FETCH_URDF", "FETCH_SRDF"]

_HERE = os.path.dirname(os.path.abspath(__file__))
PANDA_URDF = os.path.join(_HERE, "panda", "panda.urdf")
PANDA_SRDF = os.path.join(_HERE, "panda", "panda.srdf")
PANDA_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
UR5_URDF = os.path.join(_HERE, "ur5", "ur5.urdf")
UR5_SRDF = os.path.join(_HERE, "ur5", "ur5.srdf")
FETCH_URDF = os.path.join(_HERE, "fetch", "fetch.urdf")
FETCH_SRDF = os.path.join(_HERE, "fetch", "fetch.srdf")


def panda(load_geometry: bool = True) -> Robot:
    """The bundled 7-DOF Franka Panda (float32, CPU; move it with `.to(...)`)."""
    return Robot.from_urdf(PANDA_URDF, srdf=PANDA_SRDF, joint_names=PANDA_JOINTS, load_geometry=load_geometry)


def ur5(load_geometry: bool = True) -> Robot:
    """The bundled UR5 of MotionBenchMaker, group ``manipulator`` (6 joints; float32, CPU)."""
    return Robot.from_urdf(UR5_URDF, srdf=UR5_SRDF, group="manipulator", load_geometry=load_geometry)


def fetch(load_geometry: bool = True) -> Robot:
    """The bundled Fetch of MotionBenchMaker, group ``arm_with_torso`` (8 joints; float32, CPU).

    Its SRDF names 7 links (bellows, wheels...) absent from this collision URDF; those entries
    are skipped (the warning is silenced here, since it is expected).
    """
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"srdf .*: skipped \d+ entries")
        return Robot.from_urdf(FETCH_URDF, srdf=FETCH_SRDF, group="arm_with_torso", load_geometry=load_geometry)
