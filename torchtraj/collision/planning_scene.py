"""Parsing of MoveIt ``moveit_msgs/PlanningScene`` messages into `World` obstacle dicts.

PlanningScene facts used here: box dimensions are full side lengths; cylinder dimensions
are ``[height, radius]``; sphere ``[radius]``; orientations are ``x y z w``; poses are in
the robot base frame (an object ``pose``, when present, is composed with its
``primitive_poses``); a collision object may hold several primitives and meshes, each
becoming one World slot.
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

__all__ = ["parse_planning_scene", "load_yaml"]

_PRIMITIVES = {"box": "box", "sphere": "sphere", "cylinder": "cylinder", 1: "box", 2: "sphere", 3: "cylinder"}
_NDIMS = {"box": 3, "sphere": 1, "cylinder": 2}
_Loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _rotation(q: np.ndarray) -> Rotation:
    """scipy Rotation of a (w, x, y, z) quaternion."""
    return Rotation.from_quat(np.roll(q, -1))


def _numbers(value: Any, where: str, count: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected a list of numbers, received {value!r}") from None
    if count is not None and arr.size != count:
        raise ValueError(f"{where}: expected {count} numbers, received {arr.size} ({value!r})")
    if not np.isfinite(arr).all():
        raise ValueError(f"{where}: expected finite numbers, received {value!r}")
    return arr


def _pose(pose: Any, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), quaternion (w, x, y, z)) of a geometry_msgs/Pose mapping."""
    if pose is None:
        return np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    if not isinstance(pose, Mapping):
        raise ValueError(f"{where}: expected a mapping with position and orientation, received {pose!r}")
    pos = pose.get("position", [0.0, 0.0, 0.0])
    if isinstance(pos, Mapping):
        pos = [pos.get(c, 0.0) for c in "xyz"]
    ori = pose.get("orientation", [0.0, 0.0, 0.0, 1.0])
    if isinstance(ori, Mapping):
        ori = [ori.get(c, 0.0 if c != "w" else 1.0) for c in "xyzw"]
    p = _numbers(pos, f"{where}.position", 3)
    x, y, z, w = _numbers(ori, f"{where}.orientation", 4)
    q = np.array([w, x, y, z])
    if np.linalg.norm(q) < 1e-9:
        raise ValueError(f"{where}.orientation: expected a nonzero quaternion (x y z w), received {ori!r}")
    return p, q / np.linalg.norm(q)


def load_yaml(scene: str | os.PathLike | Mapping[str, Any], what: str) -> Mapping[str, Any]:
    if isinstance(scene, Mapping):
        return scene
    if not isinstance(scene, (str, os.PathLike)):
        raise TypeError(f"{what}: expected a path or a mapping, received {type(scene).__name__}")
    try:
        with open(scene, encoding="utf-8") as f:
            data = yaml.load(f, Loader=_Loader)
    except yaml.YAMLError as err:
        raise ValueError(f"{what}: malformed YAML in {os.fspath(scene)!r}: {err}") from None
    if not isinstance(data, Mapping):
        raise ValueError(f"{what}: expected a YAML mapping (a PlanningScene), received {type(data).__name__}")
    return data


def parse_planning_scene(scene: str | os.PathLike | Mapping[str, Any]) -> list[dict]:
    """Obstacle dicts (for `World.from_obstacles`) of a ``moveit_msgs/PlanningScene``.

    Args:
        scene: a YAML file path or the parsed mapping.

    Raises:
        ValueError: malformed YAML or a bad field; the message names the field, e.g.
            ``world.collision_objects[2] (id 'base').primitives[0].dimensions``.
    """
    data = load_yaml(scene, "scene")
    world = data.get("world", {}) or {}
    if not isinstance(world, Mapping):
        raise ValueError(f"world: expected a mapping with collision_objects, received {world!r}")
    objects = world.get("collision_objects", []) or []
    if not isinstance(objects, Sequence) or isinstance(objects, str):
        raise ValueError(f"world.collision_objects: expected a list, received {objects!r}")
    out = []
    for i, obj in enumerate(objects):
        if not isinstance(obj, Mapping):
            raise ValueError(f"world.collision_objects[{i}]: expected a mapping, received {obj!r}")
        oid = str(obj.get("id", f"object{i}"))
        where = f"world.collision_objects[{i}] (id {oid!r})"
        op = obj.get("operation", 0)
        if op not in (0, "add", "ADD", b"\x00"):
            raise ValueError(f"{where}.operation: expected ADD (0), received {op!r}")
        obj_p, obj_q = _pose(obj.get("pose"), f"{where}.pose")
        items = []
        prims = obj.get("primitives", []) or []
        poses = obj.get("primitive_poses", []) or []
        if len(prims) != len(poses):
            raise ValueError(f"{where}.primitive_poses: expected {len(prims)} poses (one per primitive), "
                             f"received {len(poses)}")
        for j, (prim, pose) in enumerate(zip(prims, poses)):
            pw = f"{where}.primitives[{j}]"
            if not isinstance(prim, Mapping):
                raise ValueError(f"{pw}: expected a mapping with type and dimensions, received {prim!r}")
            typ = prim.get("type")
            typ = typ.lower() if isinstance(typ, str) else typ
            if typ not in _PRIMITIVES:
                raise ValueError(f"{pw}.type: expected one of ['box', 'sphere', 'cylinder'] (or 1, 2, 3), "
                                 f"received {prim.get('type')!r}")
            typ = _PRIMITIVES[typ]
            dims = _numbers(prim.get("dimensions"), f"{pw}.dimensions", _NDIMS[typ])
            if (dims < 0).any():
                raise ValueError(f"{pw}.dimensions: expected sizes >= 0, received {dims.tolist()}")
            if typ == "box":
                size = dims / 2  # full side lengths -> half extents
            elif typ == "cylinder":
                size = np.array([dims[1], dims[0] / 2])  # [height, radius] -> (r, half length)
            else:
                size = dims
            items.append((typ, size, _pose(pose, f"{where}.primitive_poses[{j}]"), None))
        meshes = obj.get("meshes", []) or []
        mposes = obj.get("mesh_poses", []) or []
        if len(meshes) != len(mposes):
            raise ValueError(f"{where}.mesh_poses: expected {len(meshes)} poses (one per mesh), received {len(mposes)}")
        for j, (mesh, pose) in enumerate(zip(meshes, mposes)):
            mw = f"{where}.meshes[{j}].vertices"
            verts = mesh.get("vertices") if isinstance(mesh, Mapping) else None
            if not verts:
                raise ValueError(f"{mw}: expected a list of points, received {verts!r}")
            v = np.stack([_numbers([p.get(c, 0.0) for c in "xyz"] if isinstance(p, Mapping) else p, f"{mw}[{m}]", 3)
                          for m, p in enumerate(verts)])
            if v.shape[0] < 4:
                raise ValueError(f"{mw}: expected at least 4 vertices, received {v.shape[0]}")
            items.append(("mesh", np.ones(3), _pose(pose, f"{where}.mesh_poses[{j}]"), v))
        if obj.get("planes"):
            raise ValueError(f"{where}.planes: infinite planes are not supported (use a large thin box)")
        for j, (typ, size, (p, q), verts) in enumerate(items):
            r = _rotation(obj_q) * _rotation(q)
            position = obj_p + _rotation(obj_q).apply(p)
            quat = np.roll(r.as_quat(), 1)  # scipy's (x, y, z, w) -> (w, x, y, z)
            out.append({"kind": typ, "size": size, "position": position, "quaternion": quat,
                        "name": oid if len(items) == 1 else f"{oid}/{j}", "vertices": verts})
    return out
