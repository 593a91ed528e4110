"""Reading robot descriptions: URDF (through pytorch-kinematics), collision meshes, SRDF.

This module turns files into plain data (numpy arrays and Python lists); `torchtraj.robot.Robot`
turns that data into tensors. Nothing here touches torch autograd.

- The kinematic tree comes from `pytorch_kinematics.build_chain_from_urdf`.
- Collision elements come from the URDF parser bundled with pytorch-kinematics
  (`pytorch_kinematics.urdf_parser_py`), since its chain keeps only visual elements.
- Meshes are loaded with trimesh and kept as convex hulls (what TrajOpt and python-fcl's
  signed distance need); primitives are kept as primitives, with a surface sample.
- The SRDF's `disable_collisions` entries become the pairs never checked for self-collision.
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

__all__ = ["CollisionShape", "JointSpec", "RobotDescription", "parse_urdf", "parse_srdf", "resolve_mesh_path", "pk_chain_float64"]

SHAPE_KINDS = ("mesh", "box", "sphere", "cylinder")


@dataclass(frozen=True)
class CollisionShape:
    """One collision element of a link, in the link frame.

    Attributes:
        kind: one of "mesh", "box", "sphere", "cylinder".
        origin: (4, 4) pose of the element in the link frame.
        size: box: half extents (3,); sphere: (r,); cylinder: (r, half_length) along its z; mesh: scale (3,).
        vertices: (V, 3) in the LINK frame: convex-hull vertices for meshes (origin and scale applied),
            a surface sample for primitives.
        faces: (F, 3) triangle indices into `vertices` (convex hull).
        source: mesh file path, or "" for primitives.
    """

    kind: str
    origin: np.ndarray
    size: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    source: str = ""


@dataclass
class JointSpec:
    """A frame of the kinematic tree: the joint that moves it, relative to its parent frame."""

    name: str  # joint name ("" for the root)
    child: str  # link name
    parent: int  # index of the parent frame, -1 for the root
    kind: str  # "revolute", "prismatic" or "fixed"
    offset: np.ndarray  # (4, 4) joint origin in the parent frame
    axis: np.ndarray  # (3,) unit axis in the joint frame
    lower: float = -math.inf
    upper: float = math.inf


@dataclass
class RobotDescription:
    """Everything read from the URDF (and SRDF), in topological frame order."""

    name: str
    frames: list[JointSpec]  # parents before children
    link_order: list[str]  # link names in URDF declaration order
    movable: list[str]  # movable joint names in URDF declaration order
    collision: dict[str, list[CollisionShape]] = field(default_factory=dict)
    disabled_pairs: set = field(default_factory=set)


def _rpy_matrix(rpy) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _origin_matrix(origin) -> np.ndarray:
    out = np.eye(4)
    if origin is not None:
        out[:3, :3] = _rpy_matrix(origin.rpy if origin.rpy is not None else (0.0, 0.0, 0.0))
        out[:3, 3] = origin.xyz if origin.xyz is not None else (0.0, 0.0, 0.0)
    return out


def resolve_mesh_path(filename: str, urdf_dir: str, package_dirs: dict | None = None) -> str:
    """Resolve a URDF mesh reference (`package://pkg/rel`, `file://abs`, or relative) to a file.

    `package://` URIs are looked up, in order, in `package_dirs[pkg]`, then relative to the URDF's
    folder and its parents (with and without the package name as the first component).

    Raises:
        FileNotFoundError: naming the reference and every place searched.
    """
    package_dirs = package_dirs or {}
    candidates = []
    if filename.startswith("package://"):
        rest = filename[len("package://") :]
        pkg, _, rel = rest.partition("/")
        if pkg in package_dirs:
            candidates.append(os.path.join(package_dirs[pkg], rel))
        d = os.path.abspath(urdf_dir)
        for _ in range(4):
            candidates += [os.path.join(d, rest), os.path.join(d, rel)]
            d = os.path.dirname(d)
    elif filename.startswith("file://"):
        candidates.append(filename[len("file://") :])
    else:
        candidates.append(filename if os.path.isabs(filename) else os.path.join(urdf_dir, filename))
    for c in candidates:
        if os.path.isfile(c):
            return c
    raise FileNotFoundError(
        f"collision mesh {filename!r} not found; searched: {', '.join(dict.fromkeys(candidates))}. "
        "Pass package_dirs={'<package>': '<folder>'} to Robot.from_urdf for package:// URIs."
    )


def _sphere_sample(r: float) -> np.ndarray:
    import trimesh

    return np.asarray(trimesh.creation.icosphere(subdivisions=2, radius=r).vertices)


def _primitive(kind: str, geom, origin: np.ndarray) -> CollisionShape:
    import trimesh

    if kind == "box":
        half = np.asarray(geom.size, dtype=float) / 2.0
        if np.any(half <= 0):
            raise ValueError(f"URDF box size must be positive, got {list(geom.size)}")
        mesh = trimesh.creation.box(extents=2 * half)
        size = half
    elif kind == "sphere":
        if geom.radius <= 0:
            raise ValueError(f"URDF sphere radius must be positive, got {geom.radius}")
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=geom.radius)
        size = np.array([geom.radius])
    else:
        if geom.radius <= 0 or geom.length <= 0:
            raise ValueError(f"URDF cylinder radius and length must be positive, got {geom.radius}, {geom.length}")
        mesh = trimesh.creation.cylinder(radius=geom.radius, height=geom.length, sections=32)
        size = np.array([geom.radius, geom.length / 2.0])
    verts = np.asarray(mesh.vertices) @ origin[:3, :3].T + origin[:3, 3]
    return CollisionShape(kind, origin, size, verts, np.asarray(mesh.faces), "")


def _mesh(geom, origin: np.ndarray, urdf_dir: str, package_dirs, link: str) -> CollisionShape:
    import trimesh

    try:
        path = resolve_mesh_path(geom.filename, urdf_dir, package_dirs)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"link {link!r}: {e}") from None
    mesh = trimesh.load(path, force="mesh", process=False)
    scale = np.asarray(geom.scale if geom.scale is not None else (1.0, 1.0, 1.0), dtype=float)
    if scale.size == 1:
        scale = np.repeat(scale, 3)
    hull = trimesh.Trimesh(np.asarray(mesh.vertices) * scale, np.asarray(mesh.faces)).convex_hull
    verts = np.asarray(hull.vertices) @ origin[:3, :3].T + origin[:3, 3]
    return CollisionShape("mesh", origin, scale, verts, np.asarray(hull.faces), path)


def parse_urdf(path: str, package_dirs: dict | None = None, load_geometry: bool = True) -> RobotDescription:
    """Parse a URDF file with pytorch-kinematics into a `RobotDescription`.

    Args:
        path: the URDF file.
        package_dirs: optional mapping package name -> folder for `package://` mesh URIs.
        load_geometry: load collision meshes (set False for kinematics only).

    Raises:
        FileNotFoundError: the URDF or a collision mesh is missing.
        ValueError: the URDF cannot be parsed or has unsupported joints.
    """
    import pytorch_kinematics as pk
    from pytorch_kinematics.urdf_parser_py import urdf as urdf_parser

    if not os.path.isfile(path):
        raise FileNotFoundError(f"urdf path {path!r} does not exist")
    with open(path, "rb") as f:
        data = f.read()
    quiet = io.StringIO()
    try:
        with contextlib.redirect_stderr(quiet), contextlib.redirect_stdout(quiet):
            chain = pk.build_chain_from_urdf(data)
            model = urdf_parser.URDF.from_xml_string(data)
    except Exception as e:  # the parsers raise a zoo of types
        raise ValueError(f"urdf {path!r} could not be parsed: {e}") from e

    for j in model.joints:
        if j.type not in ("revolute", "continuous", "prismatic", "fixed"):
            raise ValueError(f"urdf {path!r}: joint {j.name!r} has type {j.type!r}; supported: revolute, continuous, prismatic, fixed")
        if j.mimic is not None and j.type != "fixed":
            raise ValueError(f"urdf {path!r}: joint {j.name!r} is a mimic joint; mimic joints are not supported")
    joint_by_name = {j.name: j for j in model.joints}

    frames: list[JointSpec] = []

    def walk(frame, parent: int) -> None:
        joint = frame.joint
        kind = joint.joint_type if parent >= 0 else "fixed"
        lower, upper = -math.inf, math.inf
        if kind != "fixed":
            lim = joint_by_name[joint.name].limit
            if joint_by_name[joint.name].type != "continuous" and lim is not None:
                lower, upper = float(lim.lower), float(lim.upper)
        axis = np.zeros(3)
        offset = np.eye(4)
        if parent >= 0:
            # origins and axes in float64 from the parsed URDF values: pytorch-kinematics keeps them
            # in float32 (rpy rounded), which makes float64 kinematics non-rigid at the 1e-8 level
            offset = _origin_matrix(joint_by_name[joint.name].origin)
        if kind != "fixed":
            raw = joint_by_name[joint.name].axis
            axis = np.asarray(raw if raw is not None else (1.0, 0.0, 0.0), dtype=float)
            if not np.all(np.isfinite(axis)) or np.linalg.norm(axis) == 0:
                raise ValueError(f"urdf: joint {joint.name!r} has a zero or invalid axis")
            axis = axis / np.linalg.norm(axis)
        frames.append(
            JointSpec(
                name=joint.name if parent >= 0 else "",
                child=frame.name,
                parent=parent,
                kind=kind,
                offset=offset,
                axis=axis,
                lower=lower,
                upper=upper,
            )
        )
        me = len(frames) - 1
        for child in frame.children:
            walk(child, me)

    walk(chain._root, -1)
    desc = RobotDescription(
        name=model.name or os.path.basename(path),
        frames=frames,
        link_order=[link.name for link in model.links],
        movable=[j.name for j in model.joints if j.type != "fixed"],
    )
    if load_geometry:
        urdf_dir = os.path.dirname(os.path.abspath(path))
        for link in model.links:
            shapes = []
            for c in link.collisions:
                origin = _origin_matrix(c.origin)
                g = c.geometry
                if isinstance(g, urdf_parser.Mesh):
                    shapes.append(_mesh(g, origin, urdf_dir, package_dirs, link.name))
                elif isinstance(g, urdf_parser.Box):
                    shapes.append(_primitive("box", g, origin))
                elif isinstance(g, urdf_parser.Sphere):
                    shapes.append(_primitive("sphere", g, origin))
                elif isinstance(g, urdf_parser.Cylinder):
                    shapes.append(_primitive("cylinder", g, origin))
                elif g is not None:
                    raise ValueError(f"urdf {path!r}: link {link.name!r} has unsupported collision geometry {type(g).__name__}")
            desc.collision[link.name] = shapes
    return desc


def parse_srdf(path: str, link_names) -> set:
    """The `disable_collisions` pairs of an SRDF as a set of frozensets of link names.

    Raises:
        FileNotFoundError: the file is missing.
        ValueError: the XML is malformed or names a link the robot does not have.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"srdf path {path!r} does not exist")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ValueError(f"srdf {path!r} is not valid XML: {e}") from e
    known = set(link_names)
    pairs = set()
    for el in root.iter("disable_collisions"):
        a, b = el.get("link1"), el.get("link2")
        for name in (a, b):
            if name not in known:
                raise ValueError(f"srdf {path!r}: disable_collisions names link {name!r}, which the urdf does not have")
        pairs.add(frozenset((a, b)))
    return pairs


def pk_chain_float64(urdf_path: str):
    """pytorch-kinematics' own chain of a URDF, with its origins and axes parsed in float64.

    The reference that tests and benchmarks compare `Robot` against.

    pytorch-kinematics 0.10 converts URDF origins and axes in float32 before any `.to(float64)`;
    the reference for float64 comparisons must be built from float64 values, so this patches its
    two conversion points while building the chain.
    """
    from unittest import mock

    import pytorch_kinematics as pk
    import pytorch_kinematics.frame as pk_frame
    import pytorch_kinematics.transforms as pk_tf
    import pytorch_kinematics.urdf as pk_urdf
    import torch

    def convert(origin):
        if origin is None:
            return pk_tf.Transform3d(dtype=torch.float64)
        rpy = torch.tensor(origin.rpy, dtype=torch.float64)
        return pk_tf.Transform3d(rot=pk_tf.quaternion_from_euler(rpy, "sxyz"), pos=origin.xyz, dtype=torch.float64)

    joint_init = pk_frame.Joint.__init__

    def joint64(self, *args, **kwargs):
        kwargs["dtype"] = torch.float64
        joint_init(self, *args, **kwargs)

    with open(urdf_path, "rb") as f:
        data = f.read()
    class Chain64(pk_urdf.chain.Chain):
        def __init__(self, root_frame, dtype=torch.float64, device="cpu"):
            super().__init__(root_frame, dtype=dtype, device=device)

    class TF64:  # pytorch_kinematics.transforms with float64 Transform3d defaults
        def __getattr__(self, name):
            return getattr(pk_tf, name)

        @staticmethod
        def Transform3d(*args, **kwargs):
            kwargs.setdefault("dtype", torch.float64)
            return pk_tf.Transform3d(*args, **kwargs)

    with mock.patch.object(pk_urdf, "_convert_transform", convert), mock.patch.object(
        pk_frame.Joint, "__init__", joint64
    ), mock.patch.object(pk_urdf, "tf", TF64()), mock.patch.object(
        pk_urdf.chain, "Chain", Chain64
    ):
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            return pk.build_chain_from_urdf(data).to(dtype=torch.float64)
