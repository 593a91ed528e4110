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
import warnings
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from torchtraj.kinematics.convex import convex_pieces

__all__ = ["CollisionShape", "JointSpec", "RobotDescription", "parse_urdf", "parse_srdf", "resolve_mesh_path", "pk_chain_float64", "quiet_parse", "check_urdf_structure", "SRDF"]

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


@contextlib.contextmanager
def quiet_parse():
    """Silence pytorch-kinematics' URDF reader around a parse call, at the source.

    Its ``xml_reflection`` layer reports every tag it does not model (``Unknown tag "material"``,
    a dozen per load of the Panda) through the module-level ``on_error`` hook, which writes to
    stderr; the hook is swapped for a no-op only while the block runs (nothing else is hidden).
    """
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core

    saved = core.on_error
    core.on_error = lambda message: None
    try:
        yield
    finally:
        core.on_error = saved


def _rpy_matrix(rpy) -> np.ndarray:
    """URDF's roll-pitch-yaw: fixed axes, R = Rz(yaw) Ry(pitch) Rx(roll) (scipy's extrinsic "xyz")."""
    return Rotation.from_euler("xyz", np.asarray(rpy, dtype=np.float64)).as_matrix()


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


def _mesh(geom, origin: np.ndarray, urdf_dir: str, package_dirs, link: str, decompose: bool) -> list[CollisionShape]:
    """A mesh element as convex shapes: its hull, or its convex pieces when it is concave."""
    import trimesh

    try:
        path = resolve_mesh_path(geom.filename, urdf_dir, package_dirs)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"link {link!r}: {e}") from None
    try:
        mesh = trimesh.load(path, force="mesh")  # processed: vertices merged, so closedness is testable
    except Exception as e:  # trimesh raises many types for unreadable files
        raise ValueError(f"link {link!r}: collision mesh {path!r} could not be read: {e}") from e
    scale = np.asarray(geom.scale if geom.scale is not None else (1.0, 1.0, 1.0), dtype=float)
    if scale.size == 1:
        scale = np.repeat(scale, 3)
    if not np.all(np.isfinite(scale)) or np.any(scale == 0):
        raise ValueError(f"link {link!r}: mesh scale must be finite and nonzero, got {scale.tolist()}")
    if len(mesh.faces) == 0 or len(mesh.vertices) < 4:
        raise ValueError(f"link {link!r}: collision mesh {path!r} has no triangles")
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices) * scale, np.asarray(mesh.faces))
    pieces = None
    if decompose and mesh.is_watertight:  # an open mesh has no inside to decompose
        pieces = convex_pieces(mesh.vertices, mesh.faces, name=f"{link}: {os.path.basename(path)}")
    out = []
    for k, v in enumerate(pieces if pieces is not None else [mesh.vertices]):
        hull = trimesh.Trimesh(np.asarray(v), process=False).convex_hull
        verts = np.asarray(hull.vertices) @ origin[:3, :3].T + origin[:3, 3]
        source = path if pieces is None else f"{path}#{k}"
        out.append(CollisionShape("mesh", origin, scale, verts, np.asarray(hull.faces), source))
    return out


_SUPPORTED = ("revolute", "continuous", "prismatic", "fixed")


def _floats(text, count: int, what: str, where: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in (text or "").split()], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{where}: {what}={text!r} is not {count} numbers") from None
    if v.shape != (count,):
        raise ValueError(f"{where}: {what}={text!r} must hold {count} numbers, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: {what}={text!r} must be finite (NaN or Inf found)")
    return v


def _check_origin(el, where: str) -> None:
    o = el.find("origin")
    if o is not None:
        for attr in ("xyz", "rpy"):
            if o.get(attr) is not None:
                _floats(o.get(attr), 3, f"<origin {attr}>", where)


def check_urdf_structure(data: bytes, path: str = "<string>") -> None:
    """Refuse, with a message naming the element, URDFs that parsers load silently wrong.

    Checked: XML well-formed with a ``<robot>`` root; links named and unique; joints named,
    unique, of a supported type, naming known parent and child links; every link with at most
    one parent joint (a tree, no loops) and exactly one root link; finite origins and axes;
    revolute and prismatic joints with a ``<limit>`` whose lower <= upper, both finite; at least
    one joint.

    Raises:
        ValueError: the first problem found.
    """
    try:
        root = ET.fromstring(data)
    except ET.ParseError as e:
        raise ValueError(f"urdf {path!r} is not valid XML: {e}") from None
    if root.tag != "robot":
        raise ValueError(f"urdf {path!r}: the root element is <{root.tag}>, expected <robot>")
    links = {}
    for el in root.findall("link"):
        name = el.get("name")
        if not name:
            raise ValueError(f"urdf {path!r}: a <link> has no name attribute")
        if name in links:
            raise ValueError(f"urdf {path!r}: duplicate link name {name!r}; link names must be unique")
        links[name] = el
        for c in el.findall("collision"):
            _check_origin(c, f"urdf {path!r}: link {name!r} <collision>")
    if not links:
        raise ValueError(f"urdf {path!r}: the robot has no <link>")
    joints, parent_of = set(), {}
    for el in root.findall("joint"):
        name, kind = el.get("name"), el.get("type")
        if not name:
            raise ValueError(f"urdf {path!r}: a <joint> has no name attribute")
        if name in joints:
            raise ValueError(f"urdf {path!r}: duplicate joint name {name!r}; joint names must be unique")
        joints.add(name)
        where = f"urdf {path!r}: joint {name!r}"
        if kind not in _SUPPORTED:
            raise ValueError(f"{where} has unsupported joint type {kind!r}; supported: {', '.join(_SUPPORTED)}")
        ends = {}
        for tag in ("parent", "child"):
            e = el.find(tag)
            ends[tag] = e.get("link") if e is not None else None
            if ends[tag] is None:
                raise ValueError(f"{where} has no <{tag} link=...>")
            if ends[tag] not in links:
                raise ValueError(f"{where} names unknown {tag} link {ends[tag]!r}; links: {sorted(links)}")
        child = ends["child"]
        if child in parent_of:
            raise ValueError(f"urdf {path!r}: link {child!r} has two parent joints, {parent_of[child]!r} and {name!r} "
                             "(a kinematic loop); a URDF must be a tree")
        parent_of[child] = name
        _check_origin(el, where)
        if kind != "fixed":
            ax = el.find("axis")
            if ax is not None and ax.get("xyz") is not None:
                v = _floats(ax.get("xyz"), 3, "<axis xyz>", where)
                if np.linalg.norm(v) == 0:
                    raise ValueError(f"{where}: <axis xyz> is zero; expected a nonzero direction")
        if kind in ("revolute", "prismatic"):
            lim = el.find("limit")
            if lim is None:
                raise ValueError(f"{where} ({kind}) has no <limit>; the URDF format requires one (lower, upper)"
                                 + (', or use type="continuous" for an unlimited revolute joint' if kind == "revolute" else ""))
            missing = [a for a in ("effort", "velocity") if lim.get(a) is None]
            if missing:
                raise ValueError(f"{where}: <limit> lacks the attribute(s) {missing} the URDF format requires "
                                 f'(e.g. effort="100" velocity="1")')
            lo = _floats(lim.get("lower", "0"), 1, "<limit lower>", where)[0]
            hi = _floats(lim.get("upper", "0"), 1, "<limit upper>", where)[0]
            if lo > hi:
                raise ValueError(f"{where}: <limit> lower={lo} > upper={hi}; expected lower <= upper")
    roots = [n for n in links if n not in parent_of]
    if not joints:
        raise ValueError(f"urdf {path!r}: the robot has {len(links)} link(s) and no joints; a Robot needs at least "
                         "one movable joint")
    if len(roots) != 1:
        if not roots:
            raise ValueError(f"urdf {path!r}: every link has a parent joint (a kinematic loop); expected one root link")
        geom = [n for n in roots if links[n].find("collision") is not None]
        raise ValueError(f"urdf {path!r}: {len(roots)} root links {roots} (links without a parent joint); expected one "
                         "tree" + (f" (the roots {geom} carry collision geometry that would be dropped)" if geom else ""))
    # one root and at most one parent per link: every link reaches the root unless it sits on a loop
    children = {}
    for el in root.findall("joint"):
        children.setdefault(el.find("parent").get("link"), []).append(el.find("child").get("link"))
    seen, stack = set(), [roots[0]]
    while stack:
        n = stack.pop()
        seen.add(n)
        stack += [c for c in children.get(n, []) if c not in seen]
    if len(seen) != len(links):
        raise ValueError(f"urdf {path!r}: links {sorted(set(links) - seen)} are not reachable from the root "
                         f"{roots[0]!r} (a kinematic loop); a URDF must be a tree")


def parse_urdf(path: str, package_dirs: dict | None = None, load_geometry: bool = True,
               decompose: bool = True) -> RobotDescription:
    """Parse a URDF file with pytorch-kinematics into a `RobotDescription`.

    Args:
        path: the URDF file.
        package_dirs: optional mapping package name -> folder for `package://` mesh URIs.
        load_geometry: load collision meshes (set False for kinematics only).
        decompose: replace concave closed meshes by their convex pieces (`torchtraj.kinematics.convex`);
            False: one convex hull per mesh.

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
    check_urdf_structure(data, path)
    try:
        with quiet_parse():
            chain = pk.build_chain_from_urdf(data)
            model = urdf_parser.URDF.from_xml_string(data)
    except Exception as e:  # the parsers raise a zoo of types
        raise ValueError(f"urdf {path!r} could not be parsed: {e}") from e

    for j in model.joints:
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
                    shapes += _mesh(g, origin, urdf_dir, package_dirs, link.name, decompose)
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


@dataclass
class SRDF:
    """What torchtraj reads from an SRDF.

    Attributes:
        disabled_pairs: set of frozenset link-name pairs never checked for self-collision.
        groups: planning group name -> its entries in file order, each ``("joint", name)``,
            ``("link", name)``, ``("chain", (base, tip))`` or ``("group", name)``.
        group_states: ``(group, state)`` -> {joint: value} (e.g. ``("manipulator", "home")``).
        skipped: entries dropped because they name links or joints the URDF lacks.
    """

    disabled_pairs: set = field(default_factory=set)
    groups: dict = field(default_factory=dict)
    group_states: dict = field(default_factory=dict)
    skipped: list = field(default_factory=list)


def parse_srdf(path: str, link_names, joint_names=()) -> SRDF:
    """Read an SRDF: disabled self-collision pairs, planning groups, group states.

    Entries that name a link or joint the URDF does not have are skipped with one
    `warnings.warn` listing them (as MoveIt does: SRDFs are often shared between variants of a
    robot, e.g. Fetch's names the bellows links its collision URDF omits).

    Args:
        path: the SRDF file.
        link_names: the URDF's links.
        joint_names: the URDF's joints (all types); empty: joints are not checked.

    Raises:
        FileNotFoundError: the file is missing.
        ValueError: the XML is malformed, its root is not ``<robot>``, or an entry lacks a name.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"srdf path {path!r} does not exist")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ValueError(f"srdf {path!r} is not valid XML: {e}") from e
    if root.tag != "robot":
        raise ValueError(f"srdf {path!r}: the root element is <{root.tag}>, expected <robot>")
    known, known_j = set(link_names), set(joint_names)
    out = SRDF()
    for el in root.iter("disable_collisions"):
        a, b = el.get("link1"), el.get("link2")
        if a is None or b is None:
            raise ValueError(f"srdf {path!r}: a <disable_collisions> lacks link1 or link2")
        missing = [x for x in (a, b) if x not in known]
        if missing:
            out.skipped.append(f"disable_collisions {a}/{b} (unknown link {missing[0]!r})")
            continue
        out.disabled_pairs.add(frozenset((a, b)))
    for g in root.findall("group"):
        name = g.get("name")
        if not name:
            raise ValueError(f"srdf {path!r}: a <group> has no name")
        entries = []
        for el in g:
            if el.tag == "joint":
                if known_j and el.get("name") not in known_j:
                    out.skipped.append(f"group {name}: joint {el.get('name')!r}")
                    continue
                entries.append(("joint", el.get("name")))
            elif el.tag == "link":
                if el.get("name") not in known:
                    out.skipped.append(f"group {name}: link {el.get('name')!r}")
                    continue
                entries.append(("link", el.get("name")))
            elif el.tag == "chain":
                base, tip = el.get("base_link"), el.get("tip_link")
                if base not in known or tip not in known:
                    out.skipped.append(f"group {name}: chain {base}->{tip}")
                    continue
                entries.append(("chain", (base, tip)))
            elif el.tag == "group":
                entries.append(("group", el.get("name")))
        out.groups[name] = entries
    for st in root.findall("group_state"):
        values = {}
        for j in st.findall("joint"):
            try:
                values[j.get("name")] = float(j.get("value", "nan").split()[0])
            except (ValueError, IndexError):
                raise ValueError(f"srdf {path!r}: group_state {st.get('name')!r} joint {j.get('name')!r} has "
                                 f"value {j.get('value')!r}, expected a number") from None
        out.group_states[(st.get("group"), st.get("name"))] = values
    if out.skipped:
        warnings.warn(f"srdf {path!r}: skipped {len(out.skipped)} entries naming links or joints the urdf does not have: "
                      + "; ".join(out.skipped[:8]) + (" ..." if len(out.skipped) > 8 else ""), stacklevel=2)
    return out


def group_joints(srdf: SRDF, desc: RobotDescription, group: str) -> list[str]:
    """The movable joints of SRDF planning group ``group``, in the group's order (MoveIt's rules:
    a ``<joint>`` entry; a ``<link>`` entry adds the joint whose child it is; a ``<chain>`` the
    joints from base_link to tip_link; a ``<group>`` its subgroup's joints).

    Raises:
        ValueError: unknown group (listing the known ones), a chain whose tip does not descend
            from its base, or a group without movable joints.
    """
    if group not in srdf.groups:
        raise ValueError(f"group: {group!r} is not a planning group of the srdf; groups: {sorted(srdf.groups)}")
    by_child = {f.child: f for f in desc.frames}
    movable = set(desc.movable)
    out: list[str] = []

    def add(name):
        if name in movable and name not in out:
            out.append(name)

    def visit(g, seen):
        if g in seen:
            raise ValueError(f"group: srdf group {g!r} includes itself")
        for kind, value in srdf.groups.get(g, []):
            if kind == "joint":
                add(value)
            elif kind == "link":
                add(by_child[value].name if value in by_child else "")
            elif kind == "chain":
                base, tip = value
                path, f = [], by_child.get(tip)
                while f is not None and f.child != base:
                    path.append(f.name)
                    f = desc.frames[f.parent] if f.parent >= 0 else None
                if f is None:
                    raise ValueError(f"group {g!r}: chain tip {tip!r} does not descend from base {base!r}")
                for j in reversed(path):
                    add(j)
            elif kind == "group":
                if value not in srdf.groups:
                    raise ValueError(f"group {g!r} includes unknown group {value!r}; groups: {sorted(srdf.groups)}")
                visit(value, seen | {g})

    visit(group, set())
    if not out:
        raise ValueError(f"group: srdf group {group!r} has no movable joints")
    return out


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
        with quiet_parse():
            return pk.build_chain_from_urdf(data).to(dtype=torch.float64)
