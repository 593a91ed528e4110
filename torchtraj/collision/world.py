"""World: a batch of obstacle sets held as tensors, so gradients reach poses and sizes.

A `World` holds ``B`` worlds (one per planning problem) of ``K`` obstacle slots each,
padded: worlds with fewer obstacles have slots with ``mask`` False. Every slot is one
primitive: a box, a sphere, a cylinder, a capsule or a convex mesh.

Conventions (all tensors batch first):

- ``kind (B, K)`` long, values of `ObstacleKind`.
- ``size (B, K, 3)``: BOX half extents; SPHERE ``(r, 0, 0)``; CYLINDER and CAPSULE
  ``(r, half_length, 0)`` with the axis along the local z; MESH a per-axis scale of the
  object-frame vertices (``(1, 1, 1)`` as loaded).
- ``position (B, K, 3)`` and ``quaternion (B, K, 4)`` as ``(w, x, y, z)``: the slot's pose
  in the robot base frame. Quaternions need not be unit: `poses` normalizes them.
- ``mask (B, K)`` bool: True for a real obstacle.
- ``names``: ``B`` lists of ``K`` names (``""`` for padding); ``mesh_vertices``: ``B``
  lists of ``K`` entries, an ``(V, 3)`` numpy array of object-frame convex-hull vertices
  for MESH slots, else None.

A MoveIt PlanningScene loads with `World.from_planning_scene` (the YAML of the bundled
MotionBenchMaker scenes; see ``torchtraj.collision.planning_scene``).
"""
from __future__ import annotations

import dataclasses
import enum
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor
from pytorch_kinematics import transforms as pk_transforms

from torchtraj.collision.planning_scene import parse_planning_scene

__all__ = ["ObstacleKind", "World", "quaternion_to_matrix"]


class ObstacleKind(enum.IntEnum):
    """Obstacle primitive kinds, the values of ``World.kind``."""

    BOX = 0
    SPHERE = 1
    CYLINDER = 2
    CAPSULE = 3
    MESH = 4


def quaternion_to_matrix(quaternion: Tensor) -> Tensor:
    """Rotation matrices of (not necessarily unit) quaternions ``(w, x, y, z)``.

    pytorch-kinematics' (PyTorch3D's) formula, which divides by the squared norm, so a
    non-unit quaternion gives the rotation of its normalized self (checked against the
    explicit normalization to 7e-16 on random quaternions).

    Args:
        quaternion: ``(..., 4)``, nonzero.

    Returns:
        ``(..., 3, 3)``, differentiable.
    """
    return pk_transforms.quaternion_to_matrix(quaternion)


_KIND_NAMES = {k.name.lower(): k for k in ObstacleKind}
_OBSTACLE_KEYS = {"kind", "size", "position", "quaternion", "name", "vertices"}
# how many numbers `size` holds for each kind (see the module doc)
_SIZE_COUNTS = {ObstacleKind.BOX: (3,), ObstacleKind.SPHERE: (1,), ObstacleKind.CYLINDER: (2,),
                ObstacleKind.CAPSULE: (2,), ObstacleKind.MESH: (1, 3)}


def _obstacle_kind(value: Any, where: str) -> ObstacleKind:
    """The `ObstacleKind` of a name, an int value or an ObstacleKind; a ValueError naming `where` otherwise."""
    expected = f"one of {sorted(_KIND_NAMES)} or their values {[int(k) for k in ObstacleKind]}"
    if isinstance(value, str):
        if value.lower() in _KIND_NAMES:
            return _KIND_NAMES[value.lower()]
    elif isinstance(value, (int, np.integer)) and not isinstance(value, bool) and int(value) in set(map(int, ObstacleKind)):
        return ObstacleKind(int(value))
    raise ValueError(f"{where}: expected {expected}, received {value!r}")


def _numbers(value: Any, where: str, counts: tuple[int, ...], what: str = "") -> np.ndarray:
    """A finite float64 vector of one of the allowed lengths, or a ValueError naming `where`."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.ndim > 1 or (arr.ndim == 1 and arr.size not in counts) or (arr.ndim == 0 and 1 not in counts):
        expect = " or ".join(map(str, counts))
        raise ValueError(f"{where}: expected {expect} numbers{' for a ' + what if what else ''}, received {value!r}")
    arr = arr.reshape(-1)
    if not np.isfinite(arr).all():
        raise ValueError(f"{where}: expected finite numbers, received {value!r}")
    return arr


class _Selection:
    """A derived table of a parent World, to be selected for a sub-batch on first use (`World.derived`)."""

    __slots__ = ("parent", "index")

    def __init__(self, parent, index: Tensor) -> None:
        if isinstance(parent, _Selection):  # a sub-batch of a sub-batch: one selection of the first table
            parent, index = parent.parent, parent.index.index_select(0, index)
        self.parent, self.index = parent, index

    def resolve(self):
        return self.parent.select(self.index)


@dataclass
class World:
    """A batch of ``B`` worlds with ``K`` padded obstacle slots each (see module doc).

    Build one with `World.from_obstacles`, `World.from_planning_scene` or `World.stack`;
    the constructor checks shapes, dtypes, finiteness and signs and raises ValueError or
    TypeError naming the field. For gradients with respect to obstacles, give
    ``position``/``quaternion``/``size`` with ``requires_grad`` (for example
    ``dataclasses.replace(world, position=p)``).
    """

    kind: Tensor
    size: Tensor
    position: Tensor
    quaternion: Tensor
    mask: Tensor
    names: list = field(default=None)
    mesh_vertices: list = field(default=None)
    # tables that backends derive from these fields (`derived`), by name; not a constructor
    # argument, so `dataclasses.replace` and every new World start without them
    _derived: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("kind", "size", "position", "quaternion", "mask"):
            if not isinstance(getattr(self, name), Tensor):
                raise TypeError(f"World.{name}: expected a torch.Tensor, received {type(getattr(self, name)).__name__}")
        if self.kind.dim() != 2:
            raise ValueError(f"World.kind: expected shape (B, K), received {tuple(self.kind.shape)}")
        B, K = self.kind.shape
        expect = {"size": (B, K, 3), "position": (B, K, 3), "quaternion": (B, K, 4), "mask": (B, K)}
        for name, shape in expect.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"World.{name}: expected shape {shape}, received {tuple(getattr(self, name).shape)}")
        if self.kind.dtype != torch.long:
            raise TypeError(f"World.kind: expected dtype torch.int64, received {self.kind.dtype}")
        if self.mask.dtype != torch.bool:
            raise TypeError(f"World.mask: expected dtype torch.bool, received {self.mask.dtype}")
        for name in ("position", "size", "quaternion"):  # position first: the others must match it
            t = getattr(self, name)
            if not t.is_floating_point():
                raise TypeError(f"World.{name}: expected a floating dtype, received {t.dtype}")
            if t.dtype != self.position.dtype or t.device != self.position.device:
                raise TypeError(f"World.{name}: expected {self.position.dtype} on {self.position.device} like "
                                f"World.position, received {t.dtype} on {t.device}")
        if self.names is None:
            self.names = [[""] * K for _ in range(B)]
        if self.mesh_vertices is None:
            self.mesh_vertices = [[None] * K for _ in range(B)]
        if len(self.names) != B or any(len(n) != K for n in self.names):
            raise ValueError(f"World.names: expected {B} lists of {K} names")
        if len(self.mesh_vertices) != B or any(len(v) != K for v in self.mesh_vertices):
            raise ValueError(f"World.mesh_vertices: expected {B} lists of {K} entries")
        self._check_values()

    def _check_values(self) -> None:
        B, K = self.kind.shape
        if B * K == 0:
            return
        with torch.no_grad():
            m = self.mask
            bad_kind = m & ((self.kind < 0) | (self.kind > int(ObstacleKind.MESH)))
            checks = [
                ("kind", bad_kind, f"one of {[k.name for k in ObstacleKind]} ({[int(k) for k in ObstacleKind]})"),
                ("position", m & ~torch.isfinite(self.position).all(-1), "finite values"),
                ("quaternion", m & ~torch.isfinite(self.quaternion).all(-1), "finite values"),
                ("quaternion", m & (self.quaternion.norm(dim=-1) < 1e-9), "a nonzero quaternion"),
                ("size", m & ~torch.isfinite(self.size).all(-1), "finite values"),
                ("size", m & (self.size < 0).any(-1), "sizes >= 0"),
            ]
            for name, bad, what in checks:
                if bool(bad.any()):
                    b, k = (int(i) for i in bad.nonzero()[0])
                    value = getattr(self, name)[b, k].tolist()
                    raise ValueError(f"World.{name}[{b}, {k}] (obstacle {self.names[b][k]!r}): expected "
                                     f"{what}, received {value}")
            is_mesh = (m & (self.kind == int(ObstacleKind.MESH))).cpu()
            for b, k in is_mesh.nonzero().tolist():
                v = self.mesh_vertices[b][k]
                if v is None or np.asarray(v).ndim != 2 or np.asarray(v).shape[1] != 3 or len(v) < 4:
                    raise ValueError(f"World.mesh_vertices[{b}][{k}] (obstacle {self.names[b][k]!r}): expected "
                                     f"a (V >= 4, 3) array for a MESH slot, received {None if v is None else np.shape(v)}")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_obstacles(cls, obstacles: Sequence[Mapping[str, Any]], dtype: torch.dtype = torch.float32,
                       device: torch.device | str | None = None) -> "World":
        """One world (B = 1) from a list of obstacle dicts.

        Each dict: ``kind`` (an `ObstacleKind`, its int value or its lower-case name),
        ``size`` in the World convention with exactly the numbers the kind has (BOX 3 half
        extents; SPHERE 1 radius; CYLINDER and CAPSULE 2: radius, half length; MESH 1 or 3
        scale factors, default 1), ``position`` (3,), optional ``quaternion`` (4,) as
        (w, x, y, z) (identity by default), optional ``name`` and, for meshes, ``vertices``
        (V >= 4, 3) in the object frame. Other keys are refused (a misspelt key would
        otherwise be ignored).
        """
        if isinstance(obstacles, (Mapping, str, bytes)) or not isinstance(obstacles, Sequence):
            raise TypeError(f"obstacles: expected a list of obstacle dicts, received {type(obstacles).__name__}")
        K = len(obstacles)
        kind = torch.zeros(1, K, dtype=torch.long)
        size = torch.zeros(1, K, 3, dtype=torch.float64)
        pos = torch.zeros(1, K, 3, dtype=torch.float64)
        quat = torch.zeros(1, K, 4, dtype=torch.float64)
        quat[..., 0] = 1.0
        names, verts = [], []
        for k, ob in enumerate(obstacles):
            where = f"obstacles[{k}]"
            if not isinstance(ob, Mapping):
                raise TypeError(f"{where}: expected a dict with kind, size, position, received {type(ob).__name__} {ob!r}")
            unknown = sorted(set(map(str, ob)) - _OBSTACLE_KEYS)
            if unknown:
                raise ValueError(f"{where}: unknown keys {unknown}; expected some of {sorted(_OBSTACLE_KEYS)}")
            kd = _obstacle_kind(ob.get("kind"), f"{where}.kind")
            kind[0, k] = int(kd)
            counts = _SIZE_COUNTS[kd]
            default = (1.0,) if kd == ObstacleKind.MESH else None
            if "size" not in ob and default is None:
                raise ValueError(f"{where}.size: expected {' or '.join(map(str, counts))} numbers for a "
                                 f"{kd.name.lower()}, received nothing")
            s = _numbers(ob.get("size", default), f"{where}.size", counts, kd.name.lower())
            if kd == ObstacleKind.MESH and s.size == 1:
                s = np.repeat(s, 3)
            size[0, k, : s.size] = torch.from_numpy(s)
            pos[0, k] = torch.from_numpy(_numbers(ob.get("position", (0.0, 0.0, 0.0)), f"{where}.position", (3,)))
            if "quaternion" in ob:
                quat[0, k] = torch.from_numpy(_numbers(ob["quaternion"], f"{where}.quaternion", (4,), "(w, x, y, z)"))
            names.append(str(ob.get("name", f"obstacle{k}")))
            v = ob.get("vertices")
            if v is not None:
                try:
                    v = np.asarray(v, dtype=np.float64)
                except (TypeError, ValueError):
                    raise ValueError(f"{where}.vertices: expected a (V, 3) array of numbers, received {v!r}") from None
                if v.ndim != 2 or v.shape[1] != 3:
                    raise ValueError(f"{where}.vertices: expected a (V, 3) array, received shape {v.shape}")
                if kd != ObstacleKind.MESH:
                    raise ValueError(f"{where}.vertices: only a mesh has vertices, this obstacle is a {kd.name.lower()}")
            verts.append(v)
        return cls(kind.to(device), size.to(dtype=dtype, device=device), pos.to(dtype=dtype, device=device),
                   quat.to(dtype=dtype, device=device), torch.ones(1, K, dtype=torch.bool, device=device),
                   [names], [verts])

    @classmethod
    def empty(cls, batch_size: int = 1, dtype: torch.dtype = torch.float32,
              device: torch.device | str | None = None) -> "World":
        """``batch_size`` worlds without obstacles (K = 0)."""
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 0:
            raise ValueError(f"batch_size: expected an int >= 0, received {batch_size!r}")
        B = int(batch_size)
        z = torch.zeros(B, 0, 3, dtype=dtype, device=device)
        return cls(torch.zeros(B, 0, dtype=torch.long, device=device), z, z.clone(),
                   torch.zeros(B, 0, 4, dtype=dtype, device=device),
                   torch.zeros(B, 0, dtype=torch.bool, device=device))

    @classmethod
    def from_planning_scene(cls, scene: str | os.PathLike | Mapping[str, Any], dtype: torch.dtype = torch.float32,
                            device: torch.device | str | None = None) -> "World":
        """One world (B = 1) from a MoveIt ``moveit_msgs/PlanningScene`` (YAML file or parsed mapping).

        Box dimensions are full side lengths, cylinder dimensions ``[height, radius]``,
        orientations ``x y z w``; poses are taken in the robot base frame. Each primitive of
        a collision object becomes one slot named ``"<id>"`` (``"<id>/<i>"`` when the object
        has several); meshes become MESH slots (their convex hull). See
        ``torchtraj.collision.planning_scene`` for the parser's details and error messages.
        """
        return cls.from_obstacles(parse_planning_scene(scene), dtype=dtype, device=device)

    @classmethod
    def stack(cls, worlds: Sequence["World"]) -> "World":
        """Concatenate worlds along the batch, padding every world to the largest K.

        Padded slots have ``mask`` False, kind SPHERE, size 0, identity pose. dtype and
        device follow the first world. Differentiable with respect to the inputs' tensors.
        """
        if len(worlds) == 0:
            raise ValueError("worlds: expected at least one World, received an empty sequence")
        for i, w in enumerate(worlds):
            if not isinstance(w, World):
                raise TypeError(f"worlds[{i}]: expected a World, received {type(w).__name__}")
        K = max(w.num_slots for w in worlds)
        ref = worlds[0]
        parts = {n: [] for n in ("kind", "size", "position", "quaternion", "mask")}
        names, verts = [], []
        for w in worlds:
            w = w.to(dtype=ref.dtype, device=ref.device)
            pad = K - w.num_slots
            B = w.batch_size
            parts["kind"].append(torch.cat([w.kind, w.kind.new_full((B, pad), int(ObstacleKind.SPHERE))], 1))
            parts["size"].append(torch.cat([w.size, w.size.new_zeros(B, pad, 3)], 1))
            parts["position"].append(torch.cat([w.position, w.position.new_zeros(B, pad, 3)], 1))
            qpad = w.quaternion.new_zeros(B, pad, 4)
            qpad[..., 0] = 1.0
            parts["quaternion"].append(torch.cat([w.quaternion, qpad], 1))
            parts["mask"].append(torch.cat([w.mask, w.mask.new_zeros(B, pad)], 1))
            names += [list(n) + [""] * pad for n in w.names]
            verts += [list(v) + [None] * pad for v in w.mesh_vertices]
        return cls(**{n: torch.cat(p, 0) for n, p in parts.items()}, names=names, mesh_vertices=verts)

    # ------------------------------------------------------------------ access
    @property
    def batch_size(self) -> int:
        """B, the number of worlds."""
        return self.kind.shape[0]

    @property
    def num_slots(self) -> int:
        """K, the number of (padded) obstacle slots per world."""
        return self.kind.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self.position.dtype

    @property
    def device(self) -> torch.device:
        return self.position.device

    def __len__(self) -> int:
        return self.batch_size

    def rotations(self) -> Tensor:
        """``(B, K, 3, 3)`` slot rotation matrices (differentiable in ``quaternion``)."""
        return quaternion_to_matrix(self.quaternion)

    def poses(self) -> Tensor:
        """``(B, K, 4, 4)`` slot poses in the robot base frame (differentiable)."""
        B, K = self.kind.shape
        top = torch.cat([self.rotations(), self.position.unsqueeze(-1)], -1)  # (B, K, 3, 4)
        bottom = self.position.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(B, K, 1, 4)  # (B, K, 1, 4)
        return torch.cat([top, bottom], -2)  # (B, K, 4, 4)

    def expand(self, batch_size: int) -> "World":
        """The same single world repeated ``batch_size`` times (gradients sum over the copies)."""
        if self.batch_size != 1:
            raise ValueError(f"World.expand: expected a world with batch_size 1, received {self.batch_size}")
        B = int(batch_size)
        if B < 1:
            raise ValueError(f"batch_size: expected >= 1, received {batch_size}")
        return World(self.kind.expand(B, -1), self.size.expand(B, -1, -1), self.position.expand(B, -1, -1),
                     self.quaternion.expand(B, -1, -1), self.mask.expand(B, -1),
                     [list(self.names[0]) for _ in range(B)], [list(self.mesh_vertices[0]) for _ in range(B)])

    def to(self, *args, **kwargs) -> "World":
        """A World with float tensors moved/cast like ``Tensor.to``; kind and mask follow the device only."""
        pos = self.position.to(*args, **kwargs)
        dev = pos.device
        return World(self.kind.to(dev), self.size.to(*args, **kwargs), pos, self.quaternion.to(*args, **kwargs),
                     self.mask.to(dev), self.names, self.mesh_vertices)

    def __getitem__(self, index: int | slice | Sequence[int] | Tensor) -> "World":
        """Select worlds: an int gives a batch of one; a slice, list or LongTensor/bool mask a sub-batch."""
        if isinstance(index, int):
            if not -self.batch_size <= index < self.batch_size:
                raise IndexError(f"index: expected in [-{self.batch_size}, {self.batch_size}), received {index}")
            index = [index % self.batch_size]
        if isinstance(index, slice):
            rows = list(range(self.batch_size))[index]
        else:
            idx = torch.as_tensor(index)
            if idx.dtype == torch.bool:
                idx = idx.nonzero().flatten()
            rows = [int(i) % self.batch_size for i in idx.flatten().tolist()]
        sel = torch.tensor(rows, dtype=torch.long, device=self.device)
        child = World._of_checked(self.kind[sel], self.size[sel], self.position[sel], self.quaternion[sel],
                                  self.mask[sel], [list(self.names[i]) for i in rows],
                                  [list(self.mesh_vertices[i]) for i in rows])
        return self._hand_on(child, sel) if self._derived else child

    @classmethod
    def _of_checked(cls, kind: Tensor, size: Tensor, position: Tensor, quaternion: Tensor, mask: Tensor,
                    names: list, mesh_vertices: list) -> "World":
        """A World of rows of a checked World (a sub-batch, `__getitem__`), built without the
        constructor's checks: its fields' shapes, dtypes and values were checked when that World was
        made (the planner selects sub-batches of one world again and again)."""
        world = cls.__new__(cls)
        world.kind, world.size, world.position, world.quaternion, world.mask = kind, size, position, quaternion, mask
        world.names, world.mesh_vertices, world._derived = names, mesh_vertices, {}
        return world

    def _fields_key(self) -> tuple:
        """What a derived table was built from: the fields themselves (identity) and their in-place
        version counters."""
        fields = (self.kind, self.size, self.position, self.quaternion, self.mask)
        return fields, tuple(t._version for t in fields), self.mesh_vertices

    def _key_holds(self, key: tuple) -> bool:
        fields, versions, meshes = self._fields_key()
        return all(a is b for a, b in zip(key[0], fields)) and key[1] == versions and key[2] is meshes

    def derived(self, name: str, build):
        """``build(self)``, kept on this World under ``name`` and handed on to its sub-batches.

        A backend's per-slot table (the sphere backend's `ObstacleTable`) depends only on the
        world's fields; the planner selects sub-batches of one world again and again (each SCO step
        linearizes the problems still running). The table is built once, for the whole batch, and a
        sub-batch ``world[index]`` gets it as ``table.select(index)`` (the table's rows of those
        worlds, a few index operations), selected lazily on its first use. So ``build``'s result
        must have ``select(index)`` (a LongTensor of worlds) returning the table of ``self[index]``
        that ``build`` would give.

        Only without gradient: a table holds the fields' values as they are (a field with
        ``requires_grad`` would need a graph to it). A table is rebuilt when a field was replaced
        or modified in place since (identity and version counter of each tensor, identity of
        ``mesh_vertices``). Copies and pickles start without tables.

        Args:
            name: the table's name (one per backend and kind of table).
            build: ``World -> table``, called at most once per World while its fields are unchanged.
        """
        if torch.is_grad_enabled():
            return build(self)
        hit = self._derived.get(name)
        if hit is not None and self._key_holds(hit[0]):
            value = hit[1]
            if isinstance(value, _Selection):
                value = value.resolve()
                self._derived[name] = (hit[0], value)
            return value
        value = build(self)
        self._derived[name] = (self._fields_key(), value)
        return value

    def _hand_on(self, child: "World", sel: Tensor) -> "World":
        """``child = self[sel]`` gets this World's derived tables, selected lazily (`derived`)."""
        for name, (key, value) in self._derived.items():
            if self._key_holds(key):
                child._derived[name] = (child._fields_key(), _Selection(value, sel))
        return child

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_derived"] = {}  # tables are rebuilt where needed (a copy or pickle starts cold)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self.__dict__.setdefault("_derived", {})

    def replace(self, **changes: Any) -> "World":
        """A copy with some fields replaced, e.g. ``world.replace(position=p)`` (checked again)."""
        return dataclasses.replace(self, **changes)

    def bounding_radius(self) -> Tensor:
        """``(B, K)`` radius of a sphere around each slot's origin that holds the whole slot."""
        s = self.size
        r_box = s.norm(dim=-1)
        r_sph = s[..., 0]
        r_cyl = torch.sqrt(s[..., 0] ** 2 + s[..., 1] ** 2)
        r_cap = s[..., 0] + s[..., 1]
        r_mesh = torch.zeros_like(r_sph)
        is_mesh = (self.kind == int(ObstacleKind.MESH)) & self.mask
        if bool(is_mesh.any()):
            for b, k in is_mesh.nonzero().tolist():
                v = torch.as_tensor(np.asarray(self.mesh_vertices[b][k]), dtype=s.dtype, device=s.device)
                r_mesh[b, k] = (v * s[b, k]).norm(dim=-1).max()
        kd = self.kind
        out = torch.where(kd == ObstacleKind.BOX, r_box, r_sph)
        out = torch.where(kd == ObstacleKind.CYLINDER, r_cyl, out)
        out = torch.where(kd == ObstacleKind.CAPSULE, r_cap, out)
        return torch.where(kd == ObstacleKind.MESH, r_mesh, out)  # (B, K)

    def __repr__(self) -> str:
        counts = self.mask.sum(1).tolist()
        return f"World(batch_size={self.batch_size}, slots={self.num_slots}, obstacles={counts}, dtype={self.dtype})"

