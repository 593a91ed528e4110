"""Test problems of the fcl backend and the validator: tiny URDF robots with box links.

- ``slider()``: one prismatic joint along x moving a cube of half side 0.1 (a box hull of
  8 vertices, so signed distances to primitives have closed forms).
- ``arm()``: a planar 2-link revolute arm of box links (smooth contacts for linearization tests).
- ``pair()``: two sliders on one base facing each other along x, adjacent links not disabled
  (for self-collision).
"""
from __future__ import annotations

import os

import textwrap

import torch

from tests.helpers import scratch
from torchtraj import Robot
from torchtraj.collision.world import World

_SLIDER = """\
<robot name="slider">
  <link name="base"/>
  <link name="cube"><collision><geometry><box size="0.2 0.2 0.2"/></geometry></collision></link>
  <joint name="x" type="prismatic">
    <parent link="base"/><child link="cube"/><origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/>
  </joint>
</robot>
"""

_ARM = """\
<robot name="arm">
  <link name="base"/>
  <link name="upper"><collision><origin xyz="0.2 0 0" rpy="0 0 0"/><geometry><box size="0.4 0.06 0.06"/></geometry></collision></link>
  <link name="fore"><collision><origin xyz="0.15 0 0" rpy="0 0 0"/><geometry><box size="0.3 0.05 0.05"/></geometry></collision></link>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="upper"/><origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="upper"/><child link="fore"/><origin xyz="0.4 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-2.5" upper="2.5" effort="1" velocity="1"/>
  </joint>
</robot>
"""

_PAIR = """\
<robot name="pair">
  <link name="base"/>
  <link name="a"><collision><geometry><box size="0.2 0.2 0.2"/></geometry></collision></link>
  <link name="b"><collision><geometry><box size="0.2 0.2 0.2"/></geometry></collision></link>
  <joint name="xa" type="prismatic">
    <parent link="base"/><child link="a"/><origin xyz="-0.5 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <joint name="xb" type="prismatic">
    <parent link="base"/><child link="b"/><origin xyz="0.5 0 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
</robot>
"""

_SRDF_PAIR = """\
<robot name="pair"></robot>
"""


def _folder() -> str:
    return scratch.folder("fcl")


def _robot(name: str, urdf: str, srdf: str | None = None) -> Robot:
    path = os.path.join(_folder(), f"{name}.urdf")
    with open(path, "w") as f:
        f.write(textwrap.dedent(urdf))
    spath = None
    if srdf is not None:
        spath = os.path.join(_folder(), f"{name}.srdf")
        with open(spath, "w") as f:
            f.write(srdf)
    return Robot.from_urdf(path, srdf=spath).to(torch.float64)


def slider() -> Robot:
    return _robot("slider", _SLIDER)


def arm() -> Robot:
    return _robot("arm", _ARM)


def pair() -> Robot:
    return _robot("pair", _PAIR, _SRDF_PAIR)


def one_obstacle(kind: str, position=(0.5, 0.0, 0.0), size=None) -> World:
    """One obstacle of ``kind`` whose +x.. face (box), or radius, lies 0.2 from its center."""
    size = size or {"box": (0.2, 0.3, 0.3), "sphere": (0.2,), "cylinder": (0.2, 0.3), "capsule": (0.2, 0.3)}[kind]
    return World.from_obstacles([dict(kind=kind, size=size, position=position, name=kind)], dtype=torch.float64)


def plain_first_hits(robot, world: World, traj: torch.Tensor, resolution: float = 0.005, allowed=None,
                     self_collision: bool = True):
    """The validator's former single pass, as a reference for `validate`'s verdicts: every check
    of the schedule gets the robot's torch FK, the per-check AABB/OBB test and fcl collide in check
    order (no piece broadphase, chunks, gap skipping or numpy FK). Returns per problem None or
    ``(first_s, (link_name, other_name))``."""
    import numpy as np

    from torchtraj.collision.validate import StateValidator, _schedule

    checker = StateValidator(robot, world, allowed, self_collision, check_limits=False)
    B, T, _ = traj.shape
    prob, seg, frac = _schedule(robot, checker.hulls, traj, resolution, 20000)[:3]
    nxt = np.minimum(seg + 1, T - 1)
    f = torch.as_tensor(frac, dtype=traj.dtype)[:, None]
    qs = traj[torch.as_tensor(prob), torch.as_tensor(seg)] * (1 - f) + traj[torch.as_tensor(prob), torch.as_tensor(nxt)] * f
    with torch.no_grad():
        poses = robot.link_poses(qs).to("cpu", torch.float64).numpy()
    wprob = prob if world.batch_size > 1 else np.zeros(len(prob), dtype=np.int64)
    out = [None] * B
    names = robot.link_names
    for b, (m, li, other) in checker.collisions(poses, wprob, prob).items():
        wb = b if world.batch_size > 1 else 0
        out[b] = (float(seg[m] + frac[m]), (names[li], world.names[wb][other] if other >= 0 else names[-1 - other]))
    return out
