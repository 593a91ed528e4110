"""The bundled MotionBenchMaker problems of the Panda, the UR5 and the Fetch (loaders only;
parsing in `torchtraj.collision.planning_scene`).

``mbm_<robot>/problems_dev.tar.bz2`` holds 350 problems per robot (7 families x 50, see its
PROVENANCE.md): ``problems/<family>_<robot>/sceneNNNN.yaml`` (``moveit_msgs/PlanningScene``)
and ``requestNNNN.yaml`` (``moveit_msgs/MotionPlanRequest`` with a joint goal). The archive
is read in memory.
"""
from __future__ import annotations

import tarfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources

import numpy as np
import torch
import yaml
from torch import Tensor

from torchtraj.collision.planning_scene import parse_planning_scene
from torchtraj.collision.world import World

__all__ = ["MBMProblem", "mbm_families", "load_mbm_problems", "stack_problems",
           "PANDA_JOINTS", "UR5_JOINTS", "FETCH_JOINTS", "MBM_ROBOTS"]

PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
UR5_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
              "wrist_3_joint")
FETCH_JOINTS = ("torso_lift_joint", "shoulder_pan_joint", "shoulder_lift_joint", "upperarm_roll_joint",
                "elbow_flex_joint", "forearm_roll_joint", "wrist_flex_joint", "wrist_roll_joint")
MBM_ROBOTS = {"panda": PANDA_JOINTS, "ur5": UR5_JOINTS, "fetch": FETCH_JOINTS}  # robot -> planned joints
_ARCHIVE = "problems_dev.tar.bz2"
_Loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


@dataclass
class MBMProblem:
    """One MotionBenchMaker problem.

    Attributes:
        family: e.g. ``"bookshelf_small"``.
        index: problem number inside the family (1, 3, ..., 99 in the dev split).
        world: its World (B = 1).
        start: ``(n,)`` start configuration in ``joint_names`` order.
        goal: ``(n,)`` joint goal in ``joint_names`` order.
        allowed_collision: ``(entry_names, matrix)`` from the scene's allowed_collision_matrix
            (``matrix`` a ``(E, E)`` bool array; True = collision allowed).
        robot: ``"panda"``, ``"ur5"`` or ``"fetch"``.
        group: the request's SRDF planning group (``group_name``).
        start_state: every joint of the request's start state, planned or not (name -> value).
    """

    family: str
    index: int
    world: World
    start: Tensor
    goal: Tensor
    allowed_collision: tuple[list[str], np.ndarray]
    robot: str = "panda"
    group: str = ""
    start_state: dict | None = None

    @property
    def name(self) -> str:
        return f"{self.family}/{self.index:04d}"


def _check_robot(robot) -> str:
    if robot not in MBM_ROBOTS:
        raise ValueError(f"robot: expected one of {sorted(MBM_ROBOTS)}, received {robot!r}")
    return robot


def _archive(robot: str = "panda"):
    return resources.files("torchtraj.data").joinpath(f"mbm_{_check_robot(robot)}", _ARCHIVE)


def _archive_members(robot: str = "panda") -> dict[str, bytes]:
    with _archive(robot).open("rb") as raw, tarfile.open(fileobj=raw, mode="r:bz2") as tar:
        return {m.name: tar.extractfile(m).read() for m in tar.getmembers() if m.isfile()}


def _families_of(names, robot: str = "panda") -> list[str]:
    fams = {n.split("/")[1] for n in names if n.count("/") == 2}
    tail = f"_{robot}"
    return sorted(f[: -len(tail)] if f.endswith(tail) else f for f in fams)


def mbm_families(robot: str = "panda") -> list[str]:
    """The problem families in the bundled archive of ``robot``, e.g. ``["bookshelf_small", ...]``."""
    with _archive(robot).open("rb") as raw, tarfile.open(fileobj=raw, mode="r:bz2") as tar:
        return _families_of(tar.getnames(), robot)


def _joint_vector(positions: Mapping[str, float], joint_names: Sequence[str], where: str) -> np.ndarray:
    missing = [j for j in joint_names if j not in positions]
    if missing:
        raise ValueError(f"{where}: no value for joints {missing}")
    return np.array([positions[j] for j in joint_names], dtype=np.float64)


def load_mbm_problems(families: Sequence[str] | str | None = None, joint_names: Sequence[str] | None = None,
                      dtype: torch.dtype = torch.float32, device: torch.device | str | None = None,
                      robot: str = "panda") -> list[MBMProblem]:
    """The bundled MotionBenchMaker problems of one robot (dev split), in (family, index) order.

    Args:
        families: a family name or a list of them (default: all, see `mbm_families`).
        joint_names: the order of start and goal (default: the robot's planned joints, as
            `torchtraj.robots.<robot>()` orders them; pass ``robot.joint_names``).
        dtype, device: of the worlds and the start/goal tensors.
        robot: ``"panda"`` (default), ``"ur5"`` or ``"fetch"``.

    Returns:
        list of `MBMProblem`. Goals are as written by MotionBenchMaker: some lie a few 1e-6 rad
        outside the URDF limits (-pi against -3.14159); the planner and validator accept them
        through `torchtraj.kinematics.LIMIT_TOL` (1e-5).
    """
    robot = _check_robot(robot)
    names = list(MBM_ROBOTS[robot] if joint_names is None else joint_names)
    members = _archive_members(robot)
    known = _families_of(members, robot)
    if families is None:
        families = known
    elif isinstance(families, str):
        families = [families]
    unknown = [f for f in families if f not in known]
    if unknown:
        raise ValueError(f"families: expected names among {known}, received unknown {unknown}")
    out = []
    for fam in families:
        prefix = f"problems/{fam}_{robot}/"
        idx = sorted(int(n[len(prefix) + 5: -5]) for n in members if n.startswith(prefix + "scene"))
        for i in idx:
            where = f"{prefix}scene{i:04d}.yaml"
            try:
                scene = yaml.load(members[where], Loader=_Loader)
                request = yaml.load(members[f"{prefix}request{i:04d}.yaml"], Loader=_Loader)
            except (yaml.YAMLError, KeyError) as err:
                raise ValueError(f"{where}: could not read the problem: {err}") from None
            world = World.from_obstacles(parse_planning_scene(scene), dtype=dtype, device=device)
            js = request["start_state"]["joint_state"]
            state = {str(k): float(v) for k, v in zip(js["name"], js["position"])}
            start = _joint_vector(state, names, f"{prefix}request{i:04d}.yaml start_state")
            goal_c = {c["joint_name"]: c["position"] for c in request["goal_constraints"][0]["joint_constraints"]}
            goal = _joint_vector(goal_c, names, f"{prefix}request{i:04d}.yaml goal_constraints")
            acm = scene.get("allowed_collision_matrix", {}) or {}
            entries = list(acm.get("entry_names", []))
            matrix = np.array(acm.get("entry_values", []), dtype=bool).reshape(len(entries), len(entries))
            out.append(MBMProblem(fam, i, world, torch.tensor(start, dtype=dtype, device=device),
                                  torch.tensor(goal, dtype=dtype, device=device), (entries, matrix), robot,
                                  str(request.get("group_name", "")), state))
    return out


def stack_problems(problems: Sequence[MBMProblem]) -> tuple[World, Tensor, Tensor]:
    """A batch from problems: ``(World.stack(worlds), start (B, n), goal (B, n))``."""
    if len(problems) == 0:
        raise ValueError("problems: expected at least one MBMProblem, received an empty sequence")
    return (World.stack([p.world for p in problems]), torch.stack([p.start for p in problems]),
            torch.stack([p.goal for p in problems]))



