"""python-fcl objects of a robot and a world, and a batched broadphase (AABBs, OBB tests).

Shared by the ``"fcl"`` collision backend and the exact validator. Robot shapes are
``fcl.Convex`` hulls (a ``BVHModel`` gives wrong penetration depths); world slots are fcl
primitives or ``fcl.Convex`` meshes. Distances use ``enable_signed_distance=True``.

Object reuse. python-fcl 0.7 frees a ``CollisionObject`` with C ``free()`` instead of C++
``delete`` (``CollisionObject.__dealloc__`` in its fcl.pyx), so the destructor never runs and the
``shared_ptr`` control block made for the geometry stays allocated: about 32 bytes per object
ever created (measured: RSS over 10^5 creations; geometries, transforms, requests, results and
broadphase managers do not leak). Every object is therefore made once and reused: a robot's
shape objects live in `RobotHulls` sets and a world's slot objects in `ObstacleObjects`, both
taken from module-level pools (`_POOL`) while their owner lives and handed back when it is
garbage-collected; primitives are resized in place (``Box.side``, ``Sphere.radius``, ...,
then ``computeLocalAABB``) and moved with ``setTransform``. An object belongs to one owner at a
time, so a long-lived `StateValidator` keeps its objects while other checks run.

Notation: S robot shapes, B worlds, K slots, N candidate pairs, V vertices.
"""
from __future__ import annotations

import hashlib
import threading
import weakref

import fcl
import numpy as np
import torch

from torchtraj.collision.world import ObstacleKind, World

__all__ = ["convex", "RobotHulls", "SweptHulls", "ObstacleObjects", "obstacle_aabbs", "obstacle_obbs", "obb_overlap", "numpy_fk_batch",
           "signed_distance"]

_DIST_REQ = dict(enable_nearest_points=True, enable_signed_distance=True)


def convex(vertices: np.ndarray, faces: np.ndarray | None = None) -> fcl.Convex:
    """An ``fcl.Convex`` of ``vertices (V, 3)``; ``faces (F, 3)`` of their hull, or None.

    fcl's GJK/EPA use only the support function (a scan over the vertices), so without faces
    a placeholder triangle is passed (checked against true hull faces in the tests).
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    if faces is None or len(faces) == 0:
        return fcl.Convex(v, 1, np.array([3, 0, 1, 2]))
    f = np.asarray(faces, dtype=np.int64)
    return fcl.Convex(v, len(f), np.hstack([np.full((len(f), 1), 3), f]).ravel())


class _Pool:
    """Free fcl objects by key; `lend` hands one to an owner and takes it back when the owner is
    garbage-collected (``weakref.finalize``), so a CollisionObject is never made twice for one job.

    Args:
        max_free: most free items kept per key kind (the first element of the key); an item
            returned beyond it is dropped (its object's 32 bytes are then lost, see the module doc).
    """

    def __init__(self, max_free: dict) -> None:
        self._free = {}  # key -> list of free items
        self._count = {}  # key kind -> number of free items
        self._max_free = dict(max_free)
        self._lock = threading.Lock()
        self.made = 0  # items made so far (a test reads it to check the reuse)

    def take(self, key, make):
        with self._lock:
            items = self._free.get(key)
            if items:
                self._count[key[0]] -= 1
                item = items.pop()
                if not items:
                    del self._free[key]
                return item
            self.made += 1
        return make()

    def give(self, key, item) -> None:
        with self._lock:
            kind = key[0]
            if self._count.get(kind, 0) >= self._max_free.get(kind, 1 << 30):
                return
            self._free.setdefault(key, []).append(item)
            self._count[kind] = self._count.get(kind, 0) + 1

    def lend(self, owner, key, make):
        """An item of ``key`` (a free one, or ``make()``), returned to the pool when ``owner`` dies."""
        item = self.take(key, make)
        weakref.finalize(owner, self.give, key, item)
        return item

    def lend_many(self, owner, taken: list) -> None:
        """Return all ``(key, item)`` of the list ``taken`` (filled later too) when ``owner`` dies."""
        weakref.finalize(owner, _give_all, self, taken)


def _give_all(pool: _Pool, taken: list) -> None:
    for key, item in taken:
        pool.give(key, item)


# Free primitives are cheap (one object per slot ever needed at once): kept without bound. A mesh
# hull holds its vertices, so at most 256 free ones are kept (a stream of new meshes then costs
# 32 bytes per mesh object, not the whole hull).
_POOL = _Pool({"mesh": 256})


class SweptHulls:
    """The swept hulls (``fcl.CollisionObject`` of a shape's vertices at two poses) of an owner's
    current and previous call, by ``(shape, pose0 bytes, pose1 bytes)``.

    A swept hull's vertices change with every motion, so its object cannot come from a pool
    (``fcl.Convex`` has no vertex setter) and each new one costs python-fcl's 32 bytes (module
    doc). But the SCO asks for the same segments in consecutive calls (its final rows at the
    accepted iterate, the check of a candidate it then accepts): measured in PandaReach with
    ``collision="fcl"`` (20 vector steps of 8), 4,024 of 9,247 swept hulls were already made in
    the same or the previous call, and 5,296 in any earlier one. Keeping those two calls' hulls
    makes each of the 4,024 once; the key holds the exact pose bytes, so a hit is the same hull.
    """

    def __init__(self) -> None:
        self._current, self._previous = {}, {}

    def next_call(self) -> None:
        """Start a call: the previous call's hulls not asked for again in the call that just ended
        are dropped."""
        self._previous, self._current = self._current, {}

    def get(self, key, make):
        """The hull of ``key``, made by ``make()`` (-> (object, w0, w1)) unless this call or the
        previous one made it."""
        item = self._current.get(key)
        if item is None:
            item = self._previous.pop(key, None)
            if item is None:
                item = make()
            self._current[key] = item
        return item

    # fcl objects cannot be pickled or deep-copied: a copy starts empty
    def __getstate__(self):
        return {}

    def __setstate__(self, state) -> None:
        self.__init__()


class RobotHulls:
    """The robot's collision shapes as fcl convex hulls, one reusable fcl object per shape.

    Attributes:
        link: ``(S,)`` link index of each shape.
        vertices: S arrays ``(V, 3)`` of hull vertices in the link frame.
        center, half: ``(S, 3)`` local AABB of each shape's vertices.
        objects: S ``fcl.CollisionObject`` (poses set before each query).
    """

    def __init__(self, robot) -> None:
        link, vertices, faces = [], [], []
        for li in robot.collision_links:
            for shape in robot.collision_shapes[li]:
                link.append(li)
                vertices.append(np.asarray(shape.vertices, dtype=np.float64))  # (V, 3)
                faces.append(np.asarray(shape.faces, dtype=np.int64))
        self._build(link, vertices, faces)

    def _build(self, link, vertices, faces, digest=None) -> None:
        self.link = np.asarray(link, dtype=np.int64)
        self.vertices, self.faces = list(vertices), list(faces)
        if digest is None:
            h = hashlib.blake2b(self.link.tobytes(), digest_size=16)
            for v, f in zip(self.vertices, self.faces):
                h.update(np.ascontiguousarray(v, dtype=np.float64).tobytes())
                h.update(np.asarray(v.shape, dtype=np.int64).tobytes())
                h.update(np.ascontiguousarray(f, dtype=np.int64).tobytes())
                h.update(np.asarray(np.shape(f), dtype=np.int64).tobytes())
            digest = h.digest()
        self._digest = digest

        def make():
            geometries = [convex(v, f) for v, f in zip(self.vertices, self.faces)]
            return geometries, [fcl.CollisionObject(g, fcl.Transform()) for g in geometries]

        self.geometries, self.objects = _POOL.lend(self, ("hulls", digest), make)
        lo = np.asarray([v.min(0) for v in self.vertices]).reshape(-1, 3)
        hi = np.asarray([v.max(0) for v in self.vertices]).reshape(-1, 3)
        self.center, self.half = (lo + hi) / 2, (hi - lo) / 2  # (S, 3)
        self.shapes_of = {}
        for s, li in enumerate(self.link.tolist()):
            self.shapes_of.setdefault(li, []).append(s)

    def twin(self) -> "RobotHulls":
        """A second set of fcl objects of the same shapes (self pairs place two shapes at once),
        without hashing the hulls again."""
        out = RobotHulls.__new__(RobotHulls)
        out._build(self.link, self.vertices, self.faces, self._digest)
        return out

    # fcl objects cannot be pickled or deep-copied (``no default __reduce__ due to non-trivial
    # __cinit__``): a copy keeps the float64 arrays and builds fresh fcl objects from them. fcl works
    # in float64 whatever the robot's dtype, so one set of arrays serves every dtype.
    def __getstate__(self):
        return {"link": self.link, "vertices": self.vertices, "faces": self.faces}

    def __setstate__(self, state) -> None:
        self._build(state["link"], state["vertices"], state["faces"])

    def aabbs(self, shape_poses: np.ndarray, shapes=None):
        """World AABBs ``lo, hi (..., S, 3)`` (a cover) of the shapes (all, or the indices
        ``shapes (S,)``) at their link poses ``(..., S, 4, 4)``."""
        c, R, h = self.obbs(shape_poses, shapes)
        e = (np.abs(R) @ h[..., None])[..., 0]  # (..., S, 3)
        return c - e, c + e

    def obbs(self, shape_poses: np.ndarray, shapes=None):
        """Oriented boxes ``center (..., S, 3)``, ``rot (..., S, 3, 3)``, ``half (..., S, 3)``."""
        shapes = slice(None) if shapes is None else shapes
        R, p = shape_poses[..., :3, :3], shape_poses[..., :3, 3]
        c = (R @ self.center[shapes][..., None])[..., 0] + p  # (..., S, 3)
        return c, R, np.broadcast_to(self.half[shapes], p.shape)

    def place(self, s: int, pose: np.ndarray) -> fcl.CollisionObject:
        """Shape s's fcl object moved to the link pose ``(4, 4)`` (or its top rows ``(3, 4)``)."""
        obj = self.objects[s]
        obj.setRotation(pose[:3, :3])
        obj.setTranslation(pose[:3, 3])
        return obj


def _world_arrays(world: World):
    with torch.no_grad():
        R = world.rotations().detach().to("cpu", torch.float64).numpy()  # (B, K, 3, 3)
        p = world.position.detach().to("cpu", torch.float64).numpy()  # (B, K, 3)
        s = world.size.detach().to("cpu", torch.float64).numpy()  # (B, K, 3)
    return world.kind.cpu().numpy(), s, p, R, world.mask.cpu().numpy()


def obstacle_aabbs(world: World, arrays=None):
    """World AABBs ``lo, hi (B, K, 3)`` of all slots (padding: empty boxes, +inf/-inf); ``arrays``:
    the world's `_world_arrays` if already made."""
    kind, s, p, R, mask = arrays if arrays is not None else _world_arrays(world)
    a = np.abs(R[..., :, 2])  # (B, K, 3) |axis| components
    r = s[..., 0:1]
    ext = np.where((kind == ObstacleKind.BOX)[..., None], np.einsum("...ij,...j->...i", np.abs(R), s), r)
    cyl = s[..., 1:2] * a + r * np.sqrt(np.clip(1 - a * a, 0, 1))
    ext = np.where((kind == ObstacleKind.CYLINDER)[..., None], cyl, ext)
    ext = np.where((kind == ObstacleKind.CAPSULE)[..., None], s[..., 1:2] * a + r, ext)
    lo, hi = p - ext, p + ext
    for b, k in zip(*np.nonzero(mask & (kind == ObstacleKind.MESH))):
        v = np.asarray(world.mesh_vertices[b][k], dtype=np.float64) * s[b, k] @ R[b, k].T + p[b, k]
        lo[b, k], hi[b, k] = v.min(0), v.max(0)
    lo[~mask], hi[~mask] = np.inf, -np.inf
    return lo, hi


class ObstacleObjects:
    """fcl objects of a world's slots, made on first use and shared by identical slots.

    Objects come from `_POOL` (primitives by kind, resized in place; mesh hulls by vertices and
    scale) and go back to it when this instance is garbage-collected.
    """

    def __init__(self, world: World, arrays=None) -> None:
        self.world = world
        self.kind, self.size, self.pos, self.rot, self.mask = arrays if arrays is not None else _world_arrays(world)
        self._cache = {}
        self._by_index = {}  # (b, k) -> object (the slot arrays are fixed at construction)
        self._taken = []  # (pool key, (object, geometry)) to return
        self._mesh_keys = {}  # id(mesh vertices) -> digest of their bytes
        _POOL.lend_many(self, self._taken)

    def _key(self, b: int, k: int):
        kd, s, p, R = int(self.kind[b, k]), self.size[b, k], self.pos[b, k], self.rot[b, k]
        return (kd, s.tobytes(), p.tobytes(), R.tobytes(), id(self.world.mesh_vertices[b][k]))

    def __call__(self, b: int, k: int) -> fcl.CollisionObject:
        obj = self._by_index.get((b, k))
        if obj is not None:
            return obj
        key = self._key(b, k)
        hit = self._cache.get(key)
        if hit is None:
            hit = self._make(b, k)
            self._cache[key] = hit
        self._by_index[(b, k)] = hit[0]
        return hit[0]

    def _make(self, b: int, k: int):
        kd, s, p, R = int(self.kind[b, k]), self.size[b, k], self.pos[b, k], self.rot[b, k]
        if kd == ObstacleKind.MESH:
            mesh = self.world.mesh_vertices[b][k]
            digest = self._mesh_keys.get(id(mesh))
            if digest is None:
                digest = hashlib.blake2b(np.ascontiguousarray(mesh, dtype=np.float64).tobytes(),
                                         digest_size=16).digest()
                self._mesh_keys[id(mesh)] = digest
            pkey = ("mesh", digest, s.tobytes())

            def make():
                from scipy.spatial import ConvexHull

                v = np.asarray(mesh, dtype=np.float64) * s  # (V, 3)
                geom = convex(v, ConvexHull(v).simplices)
                return fcl.CollisionObject(geom, fcl.Transform()), geom
        else:
            pkey = ("primitive", kd)
            make = {ObstacleKind.BOX: lambda: fcl.Box(1.0, 1.0, 1.0), ObstacleKind.SPHERE: lambda: fcl.Sphere(1.0),
                    ObstacleKind.CYLINDER: lambda: fcl.Cylinder(1.0, 1.0),
                    ObstacleKind.CAPSULE: lambda: fcl.Capsule(1.0, 1.0)}[kd]
            make = (lambda m=make: (lambda g: (fcl.CollisionObject(g, fcl.Transform()), g))(m()))
        obj, geom = item = _POOL.take(pkey, make)
        self._taken.append((pkey, item))
        if kd == ObstacleKind.BOX:
            geom.side = 2 * s
        elif kd == ObstacleKind.SPHERE:
            geom.radius = float(s[0])
        elif kd in (ObstacleKind.CYLINDER, ObstacleKind.CAPSULE):
            geom.radius, geom.lz = float(s[0]), float(2 * s[1])
        geom.computeLocalAABB()  # the object's AABB (set below) is computed from the geometry's local one
        obj.setTransform(fcl.Transform(R, p))
        return item

    def geometry(self, b: int, k: int):
        """The fcl geometry of slot (b, k) (the identity fcl contacts report)."""
        self(b, k)
        return self._cache[self._key(b, k)][1]


def signed_distance(obj_a, obj_b):
    """``(sd, p_a, p_b, n)``: fcl signed distance, world witness points, and the unit normal
    along which moving body a increases sd."""
    res = fcl.DistanceResult()
    sd = fcl.distance(obj_a, obj_b, fcl.DistanceRequest(**_DIST_REQ), res)
    pa, pb = np.asarray(res.nearest_points[0]), np.asarray(res.nearest_points[1])
    d = pa - pb
    nd = float(np.linalg.norm(d))
    if nd > 1e-9:
        n = d / nd if sd >= 0 else -d / nd
    else:  # touching or degenerate witness points: use the contact normal (points from a to b)
        cres = fcl.CollisionResult()
        fcl.collide(obj_a, obj_b, fcl.CollisionRequest(enable_contact=True), cres)
        if cres.contacts:
            n = -np.asarray(cres.contacts[0].normal, dtype=np.float64)
        else:
            n = obj_a.getTranslation() - obj_b.getTranslation()
        n = n / max(float(np.linalg.norm(n)), 1e-12)
    return float(sd), pa, pb, n




def obstacle_obbs(world: World, arrays=None):
    """Oriented boxes holding each slot: ``center (B, K, 3)``, ``rot (B, K, 3, 3)``, ``half (B, K, 3)``
    (``arrays``: the world's `_world_arrays` if already made)."""
    kind, s, p, R, mask = arrays if arrays is not None else _world_arrays(world)
    r = s[..., 0]
    half = s.copy()
    half[kind == ObstacleKind.SPHERE] = np.repeat(r[..., None], 3, -1)[kind == ObstacleKind.SPHERE]
    for kd, extra in ((ObstacleKind.CYLINDER, 0.0), (ObstacleKind.CAPSULE, 1.0)):
        sel = kind == kd
        half[sel] = np.stack([r, r, s[..., 1] + extra * r], -1)[sel]
    center = p.copy()
    for b, k in zip(*np.nonzero(mask & (kind == ObstacleKind.MESH))):
        v = np.asarray(world.mesh_vertices[b][k], dtype=np.float64) * s[b, k]  # (V, 3)
        lo, hi = v.min(0), v.max(0)
        center[b, k] = p[b, k] + R[b, k] @ ((lo + hi) / 2)
        half[b, k] = (hi - lo) / 2
    return center, R, half


def obb_overlap(ca, Ra, ea, cb, Rb, eb, margin: float = 0.0) -> np.ndarray:
    """``(N,)`` bool: oriented boxes A and B (centers ``(N, 3)``, rotations ``(N, 3, 3)``, half
    extents ``(N, 3)``) come closer than ``margin`` (a conservative test: the 15 separating axes
    of Gottschalk et al. with A inflated by ``margin``)."""
    ea = ea + margin
    Rm = np.einsum("nji,njk->nik", Ra, Rb)  # (N, 3, 3) B's axes in A's frame
    A = np.abs(Rm) + 1e-9
    t = np.einsum("nji,nj->ni", Ra, cb - ca)  # (N, 3) B's center in A's frame
    sep = (np.abs(t) > ea + np.einsum("nij,nj->ni", A, eb)).any(-1)
    sep |= (np.abs(np.einsum("ni,nij->nj", t, Rm)) > np.einsum("ni,nij->nj", ea, A) + eb).any(-1)
    for i in range(3):
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        for j in range(3):
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            lhs = np.abs(t[:, i2] * Rm[:, i1, j] - t[:, i1] * Rm[:, i2, j])
            rhs = (ea[:, i1] * A[:, i2, j] + ea[:, i2] * A[:, i1, j]
                   + eb[:, j1] * A[:, i, j2] + eb[:, j2] * A[:, i, j1])
            sep |= lhs > rhs
    return ~sep


class SingleStateChecker:
    """Fast collision test of one configuration: numpy FK and fcl's broadphase managers.

    The world's objects sit in one ``DynamicAABBTreeCollisionManager``, the robot's shapes in
    another; a query moves the robot shapes, updates their tree and runs fcl's manager-vs-manager
    collide (C++ broadphase; Python sees only the pairs whose AABBs overlap; a colliding pair
    counts only if it is in ``pair_ok``). Self pairs are tested explicitly (AABB test, then fcl),
    so the SRDF's disabled pairs, often in contact, never reach the narrowphase.

    Args:
        robot: a `torchtraj.robot.Robot`.
        hulls: its `RobotHulls` (objects are moved by this checker).
        obstacles: `ObstacleObjects` of a world; ``b`` picks the world.
        self_pairs: ``(P, 2)`` shape index pairs to check for self-collision.
        pair_ok: ``(S, K)`` bool, robot shape vs slot pairs to check.
        second: a second `RobotHulls` of the robot for self pairs (made if None).
    """

    def __init__(self, robot, hulls: RobotHulls, obstacles: ObstacleObjects, b: int, self_pairs, pair_ok,
                 second: RobotHulls | None = None) -> None:
        self.robot, self.hulls = robot, hulls
        self.world_mgr = fcl.DynamicAABBTreeCollisionManager()
        slots = np.nonzero(obstacles.mask[b])[0].tolist()
        objs = [obstacles(b, k) for k in slots]
        # contacts name their bodies by fcl geometry: map geometries back to shapes and slots
        self._ids = {id(obstacles.geometry(b, k)): ("slot", k) for k in slots}
        self._ids.update({id(g): ("shape", s) for s, g in enumerate(hulls.geometries)})
        self.world_mgr.registerObjects(objs)
        self.world_mgr.setup()
        self.robot_mgr = fcl.DynamicAABBTreeCollisionManager()
        self.robot_mgr.registerObjects(hulls.objects)
        self.robot_mgr.setup()
        S, K = pair_ok.shape
        self.ok_pairs = {frozenset((("shape", s), ("slot", k))) for s in range(S) for k in range(K) if pair_ok[s, k]}
        self.ok_pairs |= {frozenset((("shape", int(a)), ("shape", int(c))))
                          for a, c in np.asarray(self_pairs).reshape(-1, 2)}
        self.check_self = len(self_pairs) > 0
        sp = np.asarray(self_pairs, dtype=np.int64).reshape(-1, 2)
        self._self_a, self._self_b = sp[:, 0], sp[:, 1]
        self._second = (second if second is not None else RobotHulls(robot)) if self.check_self else None
        self._obstacles = obstacles  # holds the slot objects (pooled) as long as the managers use them
        self._req = fcl.CollisionRequest()
        self._fk = _numpy_fk(robot)

    def _callback(self, o1, o2, data):
        if fcl.collide(o1, o2, self._req) == 0:
            return False
        res = fcl.CollisionResult()  # a collision: name the bodies through the contact
        fcl.collide(o1, o2, fcl.CollisionRequest(enable_contact=True), res)
        c = res.contacts[0] if res.contacts else None
        pair = frozenset((self._ids.get(id(c.o1)), self._ids.get(id(c.o2)))) if c is not None else None
        if pair in self.ok_pairs:
            data["hit"] = tuple(pair)
            return True
        return False

    def __call__(self, q: np.ndarray):
        """None if configuration ``q (n,)`` is collision-free, else the colliding pair of ids."""
        poses = self._fk(q)  # (L, 4, 4)
        H = self.hulls
        for s, li in enumerate(H.link.tolist()):
            H.place(s, poses[li])
        if self.check_self:  # explicit pairs: an AABB test first, disabled pairs never reach fcl
            lo, hi = H.aabbs(poses[H.link])  # (S, 3)
            a, b = self._self_a, self._self_b
            for i in np.nonzero(((lo[a] <= hi[b]) & (lo[b] <= hi[a])).all(-1))[0].tolist():
                if fcl.collide(H.objects[a[i]], self._second.place(b[i], poses[H.link[b[i]]]), self._req) > 0:
                    return (("shape", int(a[i])), ("shape", int(b[i])))
        self.robot_mgr.update()
        data = {"hit": None}
        self.robot_mgr.collide(self.world_mgr, data, self._callback)
        return data["hit"]


def _numpy_fk(robot):
    """``q (n,) -> (L, 4, 4)`` link poses in numpy float64, the same tree as `Robot.link_poses`
    (reads the robot's frame buffers; falls back to `Robot.link_poses` if they are absent)."""
    batch = numpy_fk_batch(robot)
    return lambda q: batch(np.asarray(q, dtype=np.float64)[None])[0]


def numpy_fk_batch(robot):
    """``q (M, n) -> (M, L, 4, 4)`` link poses in numpy float64 (``fk(q, links)``: only the links
    ``links (L',)``, ``(M, L', 4, 4)``; ``fk(q, links, columns=True)``: their top three rows with the
    configurations last, ``(L', 3, 4, M)``, without the transposing copy): `Robot.link_poses`'s tree and
    formulas (joint origin times Rodrigues rotation or axis translation, parents first), without
    torch's per-operation dispatch (about 10 numpy calls per frame for any M). Falls back to
    `Robot.link_poses` where the robot lacks the frame buffers."""
    need = ("_offset", "_axis", "_hold", "_kind", "_qidx", "_parent", "_perm")
    if not all(hasattr(robot, a) for a in need):
        def slow(q, links=None, columns=False):
            with torch.no_grad():
                qt = torch.as_tensor(q, dtype=robot.dtype, device=robot.device)
                out = robot.link_poses(qt).to("cpu", torch.float64).numpy()
            out = out if links is None else out[:, links]
            return out[:, :, :3].transpose(1, 2, 3, 0) if columns else out
        return slow
    off = robot._offset.detach().cpu().double().numpy()  # (F, 4, 4) frames in topological order
    axis = robot._axis.detach().cpu().double().numpy()  # (F, 3)
    hold = robot._hold.detach().cpu().double().numpy()  # (F,)
    kind, qidx = robot._kind.cpu().numpy(), robot._qidx.cpu().numpy()
    parent, perm = list(robot._parent), robot._perm.cpu().numpy()
    F = len(off)
    K = np.zeros((F, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K = K - K.transpose(0, 2, 1)  # (F, 3, 3) skew(axis)
    KK = K @ K
    rev, pri = kind == 1, kind == 2
    offR, offp = off[:, :3, :3], off[:, :3, 3]
    # local rotation offR @ (I + sin K + (1 - cos) K^2) = offR + sin offR K + (1 - cos) offR K^2, and
    # local translation offp + offR axis (theta of a prismatic joint): constants per frame
    R0, R1, R2 = offR, offR @ K, offR @ KK  # (F, 3, 3)
    pax = (offR @ axis[..., None])[..., 0]  # (F, 3)
    moving = [bool(rev[i] or pri[i]) for i in range(F)]

    # Frames as columns over the configurations ("structure of arrays": (3, 4, M) frames, rotation
    # columns then translation), so each product is a few elementwise numpy calls on M-vectors, not M
    # stacked 3x3 products. The products are written in place into one (F, 3, 4, M) buffer, summed in
    # the same order as ``a0 * b0 + a1 * b1 + a2 * b2 (+ p)`` (the same bits as that expression).
    def fk(q, links=None, columns=False):
        q = np.asarray(q, dtype=np.float64).reshape(-1, qidx.shape[0] and q.shape[-1])
        M = q.shape[0]
        th = np.where(qidx >= 0, q[:, np.maximum(qidx, 0)], hold).T  # (F, M)
        c, s = np.ones_like(th), np.zeros_like(th)  # (F, M) cos and sin of the revolute angles
        c[rev], s[rev] = np.cos(th[rev]), np.sin(th[rev])
        s[pri] = th[pri] * 0.0  # sin(0 * theta) as before (the sign of zero included)
        tp = th * pri[:, None]
        W = np.empty((F, 3, 4, M))  # world frames: W[i, :, :3] rotation, W[i, :, 3] translation
        tmp = np.empty((3, 3, M))
        for i, par in enumerate(parent):
            if moving[i]:
                Rl = R0[i][:, :, None] + R1[i][:, :, None] * s[i] + R2[i][:, :, None] * (1 - c[i])  # (3, 3, M)
                pl = offp[i][:, None] + pax[i][:, None] * tp[i]  # (3, M)
            else:
                Rl = np.broadcast_to(R0[i][:, :, None], (3, 3, M))  # a fixed joint
                pl = np.broadcast_to(offp[i][:, None], (3, M))
            Ri, pi = W[i, :, :3], W[i, :, 3]
            if par < 0:
                Ri[...], pi[...] = Rl, pl
                continue
            Rp, pp = W[par, :, :3], W[par, :, 3]
            np.multiply(Rp[:, 0:1], Rl[0:1], out=Ri)
            for k in (1, 2):
                np.multiply(Rp[:, k:k + 1], Rl[k:k + 1], out=tmp)
                Ri += tmp
            np.multiply(Rp[:, 0], pl[0], out=pi)
            for k in (1, 2):
                np.multiply(Rp[:, k], pl[k], out=tmp[0])
                pi += tmp[0]
            pi += pp
        frames = perm if links is None else perm[np.asarray(links, dtype=np.int64)]
        if columns:
            return W[frames]
        out = np.empty((M, len(frames), 4, 4))
        out[:, :, :3] = W[frames].transpose(3, 0, 1, 2)
        out[:, :, 3, :3] = 0.0
        out[:, :, 3, 3] = 1.0
        return out

    return fk
