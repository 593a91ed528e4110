"""The shared problem factory of the test suite: robots, worlds and planning problems.

Every test builds its inputs here, so that one change of a problem reaches every test using it.
"""
from __future__ import annotations

import functools
import os
import textwrap

import torch

from tests.helpers import scratch
from torchtraj import Robot
from torchtraj.kinematics.robots import PANDA_URDF, panda

# A tree robot with a prismatic root joint and two revolute branches, primitives and a mesh.
TREE_URDF = textwrap.dedent(
    """\
    <robot name="tree">
      <link name="base"><collision><geometry><box size="0.4 0.4 0.1"/></geometry></collision></link>
      <link name="slider"><collision><origin xyz="0 0 0.05" rpy="0 0 0"/><geometry><cylinder radius="0.05" length="0.1"/></geometry></collision></link>
      <link name="left1"><collision><origin xyz="0.15 0 0" rpy="0 1.5707963 0"/><geometry><cylinder radius="0.03" length="0.3"/></geometry></collision></link>
      <link name="left2"><collision><geometry><sphere radius="0.04"/></geometry></collision></link>
      <link name="right1"><collision><geometry><mesh filename="package://meshes/link5.obj" scale="0.5 0.5 0.5"/></geometry></collision></link>
      <link name="right_tip"/>
      <joint name="lift" type="prismatic">
        <parent link="base"/><child link="slider"/><origin xyz="0 0 0.1" rpy="0 0 0"/>
        <axis xyz="0 0 1"/><limit lower="0" upper="0.5" effort="1" velocity="1"/>
      </joint>
      <joint name="left_shoulder" type="revolute">
        <parent link="slider"/><child link="left1"/><origin xyz="0 0.1 0.1" rpy="0.3 0 0"/>
        <axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/>
      </joint>
      <joint name="left_elbow" type="continuous">
        <parent link="left1"/><child link="left2"/><origin xyz="0.3 0 0" rpy="0 0 0.2"/>
        <axis xyz="0 0.6 0.8"/>
      </joint>
      <joint name="right_shoulder" type="revolute">
        <parent link="slider"/><child link="right1"/><origin xyz="0 -0.1 0.1" rpy="0 0 -0.4"/>
        <axis xyz="1 0 0"/><limit lower="-1.5" upper="1.5" effort="1" velocity="1"/>
      </joint>
      <joint name="right_fixed" type="fixed">
        <parent link="right1"/><child link="right_tip"/><origin xyz="0 0 0.2" rpy="0.1 0.2 0.3"/>
      </joint>
    </robot>
    """
)


def write_tree_robot(folder) -> str:
    """Write the tree robot's URDF (and a mesh under meshes/) into `folder`; return the URDF path."""
    os.makedirs(os.path.join(folder, "meshes"), exist_ok=True)
    src = os.path.join(os.path.dirname(PANDA_URDF), "meshes", "collision", "link5.obj")
    dst = os.path.join(folder, "meshes", "link5.obj")
    if not os.path.exists(dst):
        with open(src, "rb") as f_in, open(dst, "wb") as f_out:
            f_out.write(f_in.read())
    path = os.path.join(folder, "tree.urdf")
    with open(path, "w") as f:
        f.write(TREE_URDF)
    return path


# Robots parsed once per session (URDF parsing and sphere fits take seconds); the one cache of
# the test helpers: tests get copies (`make_robot`) or the session fixtures of tests/conftest.py.
@functools.cache
def _panda_cached() -> Robot:
    return panda()


@functools.cache
def panda64() -> Robot:
    """The bundled Panda in float64, shared by the session (do not modify it; copy with make_robot)."""
    return panda().to(torch.float64)


@functools.cache
def _tree_cached() -> Robot:
    return Robot.from_urdf(write_tree_robot(scratch.folder("tree")))


def make_robot(name: str, dtype: torch.dtype = torch.float64) -> Robot:
    """A fresh copy of a test robot ("panda" or "tree") in `dtype` (parsed once per session)."""
    import copy

    base = {"panda": _panda_cached, "tree": _tree_cached}[name]()
    return copy.deepcopy(base).to(dtype)


def random_q(robot: Robot, count: int, seed: int = 0) -> torch.Tensor:
    """(count, n) configurations within limits, reproducible."""
    return robot.random_configurations(count, torch.Generator().manual_seed(seed))



# ---------------------------------------------------------------------------- planning problems
READY = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]  # the Panda's "ready" configuration


def free_space_problem(robot: Robot, batch: int = 2, seed: int = 0):
    """(start, goal) pairs (B, n) in free space: ready pose and a reachable joint offset."""
    g = torch.Generator().manual_seed(seed)
    start = torch.tensor(READY, dtype=robot.dtype).repeat(batch, 1)
    start = start + 0.2 * (torch.rand(batch, robot.n, generator=g, dtype=torch.float64).to(robot.dtype) - 0.5)
    goal = start + 0.6 * (torch.rand(batch, robot.n, generator=g, dtype=torch.float64).to(robot.dtype) - 0.5)
    goal = torch.maximum(torch.minimum(goal, robot.upper - 0.05), robot.lower + 0.05)
    return start, goal


def sphere_obstacle_problem(robot: Robot, radius: float = 0.08, offset=(0.0, 0.0, 0.0)):
    """A joint-1 sweep whose straight line drives the hand through a sphere at its midpoint.

    Returns:
        start (1, n), goal (1, n), world (a World with one sphere).
    """
    from torchtraj import World

    start = torch.tensor([[0.0, 0.3, 0.0, -1.5, 0.0, 1.8, 0.785]], dtype=robot.dtype)
    goal = start.clone()
    goal[:, 0] = 1.2
    mid = start.clone()
    mid[:, 0] = 0.6
    center = robot.link_poses(mid)[0, robot.link_index("panda_hand"), :3, 3].double() + torch.tensor(offset, dtype=torch.float64)
    world = World.from_obstacles([{"kind": "sphere", "size": [radius], "position": center.tolist()}], dtype=robot.dtype)
    return start, goal, world


def mbm_batch(robot: Robot, per_family: int = 1, families=None):
    """The first `per_family` bundled MotionBenchMaker problems of each family, as one batch."""
    from torchtraj.data.mbm import load_mbm_problems, mbm_families, stack_problems

    problems = []
    for fam in families or mbm_families():
        problems += load_mbm_problems(fam)[:per_family]
    world, start, goal = stack_problems(problems)
    return problems, world.to(robot.dtype), start.to(robot.dtype), goal.to(robot.dtype)


def self_contact_problem(robot: Robot):
    """A Panda motion whose straight line drives the arm into itself (sphere model, 3.5 cm deeper
    than the planner's default d_self -0.02 at the middle), with a ball beside the elbow (its
    position found so that the solution of the call without it comes 7 mm from it, below d_safe):
    at the default planner's solution two self-collision rows and a ball row are active.

    Returns:
        start (1, 7), goal (1, 7), world (one sphere), float64.
    """
    from torchtraj import World

    start = torch.tensor([[1.087569881768054, 1.2153995521950727, 0.8245165986402132, -2.6408827881340704,
                           0.6687061064258437, 1.390615450153869, 0.7765203239637212]], dtype=torch.float64)
    goal = torch.tensor([[1.3288777410696477, 0.18306104233462284, -0.12289901724745644, -2.7757377929994,
                          0.47083865236042954, 2.0823834499020224, 0.8272253698611237]], dtype=torch.float64)
    world = World.from_obstacles([{"kind": "sphere", "size": [0.05],
                                   "position": [0.1044939431673634, 0.4017735713268947, 0.5461514063136024]}],
                                 dtype=torch.float64)
    return start.to(robot.dtype), goal.to(robot.dtype), world.to(dtype=robot.dtype)
