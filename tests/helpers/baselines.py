"""Test helpers of the baseline planners: MBM problems read from the bundled archive and a
small python-fcl state checker (independent of torchtraj's validator, so the OMPL baseline is
testable before and without it)."""
from __future__ import annotations

import functools
import os
import tarfile
from importlib import resources

import numpy as np
import torch
import yaml

from tests.helpers.problems import panda64  # noqa: F401  (re-exported for the baseline tests)

ARCHIVE = os.fspath(resources.files("torchtraj.data").joinpath("mbm_panda", "problems_dev.tar.bz2"))
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]


@functools.cache
def _archive_members() -> dict:
    out = {}
    with tarfile.open(ARCHIVE, "r:bz2") as tar:
        for m in tar.getmembers():
            if m.isfile() and m.name.endswith(".yaml"):
                out[m.name] = tar.extractfile(m).read()
    return out


def mbm_problem(family: str, index: int):
    """(scene mapping, start (7,), goal (7,)) of `problems/<family>_panda/{scene,request}NNNN.yaml`."""
    files = _archive_members()
    base = f"problems/{family}_panda/"
    scene = yaml.safe_load(files[f"{base}scene{index:04d}.yaml"])
    request = yaml.safe_load(files[f"{base}request{index:04d}.yaml"])
    js = request["start_state"]["joint_state"]
    start = np.array([js["position"][js["name"].index(j)] for j in JOINTS], dtype=np.float64)
    goal_map = {c["joint_name"]: c["position"] for c in request["goal_constraints"][0]["joint_constraints"]}
    goal = np.array([goal_map[j] for j in JOINTS], dtype=np.float64)
    return scene, start, goal


def _quat_xyzw_to_matrix(q) -> np.ndarray:
    x, y, z, w = (float(v) for v in q)
    n = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


class FclChecker:
    """`checker(q (7,)) -> bool`: no robot link penetrates an obstacle or a non-disabled link.

    Robot links are `fcl.Convex` hulls of the bundled collision meshes (signed distance
    enabled in python-fcl terms is not needed: this is a boolean `collide`); obstacles are
    the scene's boxes and cylinders. Poses come from `torchtraj.Robot.link_poses`.
    """

    def __init__(self, robot, scene: dict | None):
        import fcl

        self._fcl = fcl
        self.robot = robot
        self.links = []  # (link index, shape origin (4,4), CollisionObject)
        for li in robot.collision_links:
            for shape in robot.collision_shapes[li]:
                faces = np.asarray(shape.faces, dtype=np.int64)
                flat = np.hstack([np.full((len(faces), 1), 3), faces]).ravel()
                geom = fcl.Convex(np.asarray(shape.vertices, dtype=np.float64), len(faces), flat)
                self.links.append((li, fcl.CollisionObject(geom, fcl.Transform())))
        self.obstacles = []
        for obj in ((scene or {}).get("world", {}) or {}).get("collision_objects", []) or []:
            for prim, pose in zip(obj.get("primitives", []), obj.get("primitive_poses", [])):
                d = [float(v) for v in prim["dimensions"]]
                if prim["type"] == "box":
                    geom = fcl.Box(*d)
                elif prim["type"] == "cylinder":
                    geom = fcl.Cylinder(d[1], d[0])
                else:
                    raise ValueError(f"unsupported primitive {prim['type']!r}")
                tf = fcl.Transform(_quat_xyzw_to_matrix(pose["orientation"]), np.asarray(pose["position"], float))
                self.obstacles.append(fcl.CollisionObject(geom, tf))
        self.env = fcl.DynamicAABBTreeCollisionManager()
        if self.obstacles:
            self.env.registerObjects(self.obstacles)
            self.env.setup()
        pairs = {tuple(sorted(p)) for p in robot.self_collision_pairs.tolist()}
        self.self_pairs = [(a, b) for a, (la, _) in enumerate(self.links) for b, (lb, _) in enumerate(self.links)
                           if a < b and tuple(sorted((la, lb))) in pairs]
        self.calls = 0

    def __call__(self, q) -> bool:
        fcl = self._fcl
        self.calls += 1
        qt = torch.as_tensor(np.asarray(q, dtype=np.float64), dtype=self.robot.dtype)
        poses = self.robot.link_poses(qt).numpy()  # (L, 4, 4)
        for li, obj in self.links:
            obj.setTransform(fcl.Transform(poses[li, :3, :3], poses[li, :3, 3]))
        request = fcl.CollisionRequest()
        for _, obj in self.links:
            if self.obstacles:
                data = fcl.CollisionData(request=fcl.CollisionRequest())
                self.env.collide(obj, data, fcl.defaultCollisionCallback)
                if data.result.is_collision:
                    return False
        for a, b in self.self_pairs:
            if fcl.collide(self.links[a][1], self.links[b][1], request, fcl.CollisionResult()):
                return False
        return True
