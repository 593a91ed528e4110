"""The ``spheres`` collision backend: the robot as fitted spheres, the world as primitives.

Notation (shape comments): B problems, T waypoints, n joints, K obstacle slots,
S spheres, Lc collision links, M spheres per link (padded), N candidate pairs, R rows.

Discrete rows: for each (waypoint, collision link, obstacle) the smallest signed distance
over the link's spheres, ``sd = min_i sd_obstacle(c_i(q)) - r_i``; its linearization is
exact for the sphere model, ``d sd / d q = n^T J_{c_i}(q)`` (the Jacobian of the sphere
center, which carries the sphere's contact point rigidly up to the rotation about it).
Continuous rows: the sphere swept from ``c_i(q_t)`` to ``c_i(q_{t+1})`` is a capsule; the
closest point along it, at ``s``, splits the row as TrajOpt does, ``alpha = 1 - s`` for
``q_t`` and ``s`` for ``q_{t+1}``. Self pairs use the same spheres (for continuous rows, the
exact closest approach of the two linearly moving centers). Far pairs are dropped early by
a link-level bound (an enclosing ball per link), then by a group-level bound (each link's
spheres cut into `_GROUPS` clusters along their principal axis, an enclosing ball each), then
spheres by a sphere-level bound that needs no distance evaluation (`tangent_bound`: the
tangent plane of the obstacle's convex sd at the group ball's centre; for self pairs a
separating axis, in `sphere_self`), so the cost
follows the spheres that are near; self pairs that no configuration within the joint
limits brings near are dropped once per robot (`sphere_self.self_pair_floor`). A caller that
keeps only the closest rows of each run of sub-segments (`rows(run=, run_tie=)`: the collision
term's substeps) gets the others left out where bounds show them above their run's smallest: fewer
dips searched, and no normals or Jacobians for them.

Cost model: eager PyTorch pays per tensor operation (a few µs of dispatch each), so one
linearization is written as a fixed, small number of large operations whatever the batch,
the number of links or the mix of obstacle kinds: all links' spheres from one gather of
the link poses, all obstacles of all kinds through one formula (`shapes.sd_params`,
masking by kind), both ends of every swept sphere in one call, the bisection along swept
spheres in wide steps (`shapes.sd_segment_params`), every Jacobian row of a call in one
product. Everything is batched torch on the inputs' device.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from torchtraj.collision.base import CollisionModel, CollisionRows
from torchtraj.collision.shapes import (
    hull_planes,
    primitive_params,
    scaled_planes,
    sd_params,
    sd_segment_params,
    segment_closest_to_origin,
    sum3,
)
from torchtraj.collision.sphere_fit import SphereFit, fit_link_spheres
from torchtraj.collision.sphere_self import self_collision_rows, self_pair_floor
from torchtraj.collision.world import ObstacleKind, World

__all__ = ["SphereCollisionModel", "SphereKinematics", "ObstacleTable", "PairConstants", "tangent_bound"]

_TABLE = "spheres.ObstacleTable"  # the name of the sphere backend's table of a World (`World.derived`)
_PLANE_CACHE: dict = {}  # hull planes by vertex bytes: a world is linearized many times
_PLANE_CACHE_SIZE = 4096


def _cached_hull_planes(vertices) -> np.ndarray:
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64).reshape(-1, 3))
    key = v.tobytes()
    out = _PLANE_CACHE.get(key)
    if out is None:
        if len(_PLANE_CACHE) >= _PLANE_CACHE_SIZE:
            _PLANE_CACHE.clear()
        out = _PLANE_CACHE[key] = hull_planes(v)
    return out


@dataclass
class SphereKinematics:
    """Sphere centres and what the Jacobian rows need, at BT configurations.

    Attributes:
        centers: ``(BT, S, 3)`` world sphere centres in the padded layout (s = l*M + m).
        balls: ``(BT, Lc, 3)`` world centres of the links' enclosing balls.
        z, o: ``(BT, n, 3)`` world axis and origin of every planned joint (None without Jacobian).
        groups: ``(BT, Lc*G, 3)`` world centres of the links' sphere groups (group g of link l at l*G + g).
    """

    centers: Tensor
    balls: Tensor
    z: Tensor | None = None
    o: Tensor | None = None
    groups: Tensor | None = None


@dataclass(frozen=True)
class PairConstants:
    """What every self-collision call needs of its ``P`` link-slot pairs (`SphereCollisionModel.pair_constants`).

    Attributes:
        a, b: ``(P,)`` the link slots of each pair.
        ball_a, ball_b: ``(P,)`` their enclosing balls' radii.
        groups: ``(P, 2, G)`` the group ids (``l * G + g``) of each side.
        group_radius: ``(P, 2, G)`` those groups' radii.
    """

    a: Tensor
    b: Tensor
    ball_a: Tensor
    ball_b: Tensor
    groups: Tensor
    group_radius: Tensor


@dataclass
class ObstacleTable:
    """Per-slot data of a World, flat over ``BK = B * K`` slots, for `shapes.sd_params`.

    Attributes:
        rot, pos: ``(BK, 3, 3)``, ``(BK, 3)`` slot poses.
        half, rad, cyl: `shapes.primitive_params` of each slot.
        mesh: ``(BK,)`` bool, MESH slots.
        planes: ``(BK, F, 4)`` scaled hull planes (padding elsewhere), or None without meshes.
        bound: ``(B, K)`` enclosing radius of each slot (``inf``-masked where empty).
        cylinders: whether any slot is a cylinder (else `shapes.sd_params` skips that part).
    """

    rot: Tensor
    pos: Tensor
    half: Tensor
    rad: Tensor
    cyl: Tensor
    mesh: Tensor
    planes: Tensor | None
    bound: Tensor
    cylinders: bool = True

    @classmethod
    def from_world(cls, world: World) -> "ObstacleTable":
        BK = world.batch_size * world.num_slots
        kind, size = world.kind.reshape(BK), world.size.reshape(BK, 3)
        half, rad, cyl = primitive_params(kind, size)
        mesh = (world.kind == int(ObstacleKind.MESH)) & world.mask  # (B, K)
        planes = None
        if bool(mesh.any()):
            idx = mesh.nonzero().tolist()
            raw = {(b, k): _cached_hull_planes(world.mesh_vertices[b][k]) for b, k in idx}
            F = max(p.shape[0] for p in raw.values())
            out = np.zeros((world.batch_size, world.num_slots, F, 4))
            out[..., 3] = 1e9  # padding planes never win
            for (b, k), p in raw.items():
                out[b, k, : p.shape[0]] = p
            pl = torch.as_tensor(out, dtype=world.dtype, device=world.device).reshape(BK, F, 4)
            mf = mesh.reshape(BK)
            planes = scaled_planes(pl, torch.where(mf.unsqueeze(-1), size, torch.ones_like(size)))
        return cls(world.rotations().reshape(BK, 3, 3), world.position.reshape(BK, 3), half, rad, cyl,
                   mesh.reshape(BK), planes, world.bounding_radius(), bool(cyl.any()))

    def select(self, index: Tensor) -> "ObstacleTable":
        """The table of worlds ``index (B',)`` (a LongTensor): ``from_world(world[index])``, bitwise,
        from this table's rows (every entry is computed per slot; a sub-batch without meshes gets no
        planes, without cylinders ``cylinders=False``, as `from_world` would give it; mesh planes keep
        this table's padding, planes that never win)."""
        B, K = self.bound.shape
        slot = (index.unsqueeze(1) * K + torch.arange(K, device=index.device)).reshape(-1)  # (B'K,)
        mesh = self.mesh.index_select(0, slot)
        planes = None
        if self.planes is not None and bool(mesh.any()):
            planes = self.planes.index_select(0, slot)
        cyl = self.cyl.index_select(0, slot)
        return ObstacleTable(self.rot.index_select(0, slot), self.pos.index_select(0, slot),
                             self.half.index_select(0, slot), self.rad.index_select(0, slot), cyl, mesh, planes,
                             self.bound.index_select(0, index), bool(cyl.any()))

    def local(self, p: Tensor, slot: Tensor) -> tuple[Tensor, Tensor]:
        """World points ``p (N, P, 3)`` of slots ``(N,)`` in the slot frames, and their rotations (N, 3, 3)."""
        R = self.rot.index_select(0, slot)  # (N, 3, 3)
        d = p - self.pos.index_select(0, slot).unsqueeze(1)  # (N, P, 3)
        return torch.bmm(d, R), R  # rows d^T R = (R^T d)^T

    def params(self, slot: Tensor):
        """`shapes.sd_params` parameters of slots ``(N,)`` (a column for the points of each)."""
        col = (lambda x: x.index_select(0, slot).unsqueeze(1))
        planes = None if self.planes is None else col(self.planes)
        mesh = None if self.planes is None else col(self.mesh)
        return col(self.half), col(self.rad), col(self.cyl), planes, mesh

    def sd(self, p: Tensor, slot: Tensor, normal: bool = True) -> tuple[Tensor, Tensor | None]:
        """sd ``(N, P)`` and world normal ``(N, P, 3)`` (None without ``normal``) of world points
        ``p (N, P, 3)`` to slots ``(N,)``."""
        loc, R = self.local(p, slot)
        sd, n = sd_params(loc, *self.params(slot), normal=normal, cylinders=self.cylinders)
        return sd, (torch.bmm(n, R.transpose(1, 2)) if normal else None)

    def segment_sd(self, a: Tensor, e: Tensor, slot: Tensor, iterations: int, exact: bool = False):
        """Swept points ``a -> e (Q, 3)`` of slots ``(Q,)``: sd (Q,), s (Q,), world normal (Q, 3)."""
        la, R = self.local(a.unsqueeze(1), slot)
        le, _ = self.local(e.unsqueeze(1), slot)
        half, rad, cyl, planes, mesh = (None if x is None else x.squeeze(1) for x in self.params(slot))
        sd, s, n = sd_segment_params(la[:, 0], le[:, 0], half, rad, cyl, planes, mesh, iterations, self.cylinders,
                                     exact=exact)
        return sd, s, torch.bmm(n.unsqueeze(1), R.transpose(1, 2))[:, 0]


def tangent_bound(sd_b: Tensor, n_b: Tensor, pb: Tensor, a: Tensor, e: Tensor | None = None) -> Tensor:
    """Lower bound ``(N, M)`` of the point sd of an obstacle at points ``a (N, M, 3)`` (or, with ``e``,
    its minimum along the segments ``a -> e``), from the sd ``sd_b (N, E)`` and the normal ``n_b (N, E, 3)``
    at the reference points ``pb (N, E, 3)`` (E = 1, or 2 with ``e``: the ends of a link ball's sweep).

    Every obstacle's sd here (each primitive kind, and the max of planes of a mesh) is convex and
    its normal is its gradient (a subgradient on the medial axis), so the tangent plane at a
    reference point is a global lower bound: ``sd(x) >= h_j(x) := sd_b_j + n_j . (x - pb_j)``.
    Along ``x(s) = (1 - s) a + s e`` both ``h_j`` are affine in s, so
    ``min_s sd(x(s)) >= min_{s in [0, 1]} max(h_0(x(s)), h_1(x(s)))``, attained at s = 0, s = 1 or
    where the two lines cross. Cost: one small product, no distance evaluation.
    """
    N, M = a.shape[0], a.shape[1]
    pts = a if e is None else torch.cat([a, e], 1)  # (N, E*M, 3): the points at a, then at e
    # h[n, p, j] = n_j . x_p + (sd_j - n_j . pb_j): one batched product with contiguous operands
    h = torch.bmm(pts, n_b.transpose(1, 2)) + (sd_b - sum3(n_b * pb)).unsqueeze(1)  # (N, E*M, E)
    if e is None:
        return h[:, :, 0]
    u0, u1, v0, v1 = h[:, :M, 0], h[:, M:, 0], h[:, :M, 1], h[:, M:, 1]  # (N, M): h_0, h_1 at a and e
    w0, w1 = u0 - v0, u1 - v1
    cross = (w0 * w1) < 0  # the lines cross inside the segment
    sx = (w0 / torch.where(cross, w0 - w1, torch.ones_like(w0))).clamp(0, 1)
    lo = torch.minimum(torch.maximum(u0, v0), torch.maximum(u1, v1))
    return torch.where(cross, torch.minimum(lo, u0 + sx * (u1 - u0)), lo)


class SphereCollisionModel(CollisionModel):
    """Batched torch collision rows from a sphere cover of the robot (see module doc).

    Args:
        robot: a `torchtraj.robot.Robot`.
        fit: a precomputed `SphereFit` (default: `fit_link_spheres(robot, **fit_options)`,
            cached on disk).
        bisection_iterations: steps of the search along swept spheres (continuous rows).
        cull_self_pairs: drop the self pairs whose certified distance over the joint box
            (`sphere_self.self_pair_floor`) is at least the ``d_max`` of a call (the rows
            are the same either way; False keeps every SRDF pair).
        **fit_options: passed to `fit_link_spheres` (``max_protrusion``, ``max_spheres``,
            ``resolution``, ``seed``, ``cache_dir``, ``cache``).

    Attributes:
        fit: the `SphereFit` (tightness in ``fit.summary()``).
        self_pair_floor: ``(P,)`` lower bound of each self pair's sphere distance over the
            joint limits (``-inf`` where none was certified).
    """

    _CULL_MARGIN = 1e-4  # m: far above the round-off of the bounds it guards (float32 included)
    _GROUPS = 4  # sphere groups per link (the padded layout is (Lc, G, Mg))
    _MEMO_WAYPOINTS = 2  # discrete calls of at most this many waypoints are memoized (`_memo_rows`)
    _MEMO_SIZE = 4096  # configurations kept in the memo (cleared when full)

    def __init__(self, robot, fit: SphereFit | None = None, bisection_iterations: int = 14,
                 cull_self_pairs: bool = True, **fit_options) -> None:
        super().__init__(robot)
        for a in ("joint_frames", "revolute", "moved_by"):
            if not hasattr(robot, a):
                raise TypeError(f"robot: expected a torchtraj Robot (with joint_frames, revolute, moved_by), "
                                f"received {type(robot).__name__} without {a!r}")
        if fit is None:
            fit = fit_link_spheres(robot, **fit_options)
        elif fit_options:
            raise ValueError(f"fit_options: not used with a given fit, received {sorted(fit_options)}")
        if int(bisection_iterations) < 1:
            raise ValueError(f"bisection_iterations: expected >= 1, received {bisection_iterations}")
        self.fit = fit
        self.iterations = int(bisection_iterations)
        # the closest point of swept spheres refined to round-off and differentiated implicitly
        # (`shapes._exact_closest`): what gradients need; the planner sets it for its
        # differentiated ("converge") calls, racing calls keep the faster bisection
        self.exact_sweep = False
        self.cull_self_pairs = bool(cull_self_pairs)
        self._memo = {}  # discrete rows of few waypoints per configuration (`_memo_rows`)
        self._pairs_memo = {}  # (pairs of `active_self_pairs` by d_max, `pair_constants` by pairs identity)
        links = sorted(set(int(x) for x in fit.links))
        Lc = len(links)
        slot_of = {l: i for i, l in enumerate(links)}
        per = [np.flatnonzero(fit.links == l) for l in links]
        # each link's spheres in G groups (`_GROUPS`), cut along the principal axis of their
        # centres: a group is a cluster of neighbouring spheres with its own enclosing ball, a
        # level of the broad phase between the link's ball and its spheres
        G = self._GROUPS
        chunks = []
        for p in per:
            cen = fit.centers[p] - fit.centers[p].mean(0)
            axis = np.linalg.svd(cen, full_matrices=False)[2][0] if len(p) > 1 else np.zeros(3)
            chunks.append(np.array_split(p[np.argsort(cen @ axis, kind="stable")], G))
        Mg = max([len(ch) for cs in chunks for ch in cs] + [1])
        M = G * Mg
        # padded layout (Lc, G, Mg) = (Lc, M): slot g*Mg + j of link l holds the j-th sphere of its
        # group g; padding repeats the group's first sphere (the link's first for an empty group)
        pad = np.array([[np.concatenate([ch, np.full(Mg - len(ch), ch[0] if len(ch) else p[0])]) for ch in cs]
                        for p, cs in zip(per, chunks)], dtype=np.int64).reshape(Lc, M) if Lc else np.zeros((0, M), int)
        valid = np.array([[np.arange(Mg) < len(ch) for ch in cs] for cs in chunks]).reshape(Lc, M) if Lc \
            else np.zeros((0, M), bool)
        dt = robot.dtype
        # one enclosing ball per link and per group (link frame); an empty group: radius -inf
        bc, br, gc, gr = [], [], [], []
        for p, cs in zip(per, chunks):
            c = fit.centers[p].mean(0)
            bc.append(c)
            br.append((np.linalg.norm(fit.centers[p] - c, axis=1) + fit.radii[p]).max())
            for ch in cs:
                cg = fit.centers[ch].mean(0) if len(ch) else c
                gc.append(cg)
                gr.append((np.linalg.norm(fit.centers[ch] - cg, axis=1) + fit.radii[ch]).max() if len(ch) else -np.inf)
        self.register_buffer("pad_center", torch.tensor(fit.centers[pad].reshape(Lc, M, 3), dtype=dt))  # (Lc, M, 3)
        self.register_buffer("sphere_radius", torch.tensor(fit.radii[pad].reshape(-1), dtype=dt))  # (Lc*M,)
        self.register_buffer("pad_index", torch.arange(Lc * M).reshape(Lc, M), persistent=False)  # (Lc, M)
        self.register_buffer("pad_valid", torch.tensor(valid), persistent=False)  # (Lc, M)
        self.register_buffer("link_ids", torch.tensor(links, dtype=torch.long), persistent=False)  # (Lc,)
        self.register_buffer("ball_center", torch.tensor(np.array(bc).reshape(-1, 3), dtype=dt))  # (Lc, 3)
        self.register_buffer("ball_radius", torch.tensor(np.array(br, dtype=np.float64), dtype=dt))  # (Lc,)
        self.register_buffer("group_center", torch.tensor(np.array(gc).reshape(Lc, G, 3), dtype=dt),
                             persistent=False)  # (Lc, G, 3)
        self.register_buffer("group_radius", torch.tensor(np.array(gr, dtype=np.float64).reshape(Lc, G), dtype=dt),
                             persistent=False)  # (Lc, G)
        self.register_buffer("group_valid", torch.isfinite(self.group_radius), persistent=False)  # (Lc, G)
        slot = torch.full((robot.num_links,), -1, dtype=torch.long)
        slot[torch.tensor(links, dtype=torch.long)] = torch.arange(Lc)
        self.register_buffer("slot_of_link", slot, persistent=False)  # (L,)
        pairs = [(slot_of[int(a)], slot_of[int(b)]) for a, b in robot.self_collision_pairs.tolist()
                 if int(a) in slot_of and int(b) in slot_of]
        self.register_buffer("self_pairs", torch.tensor(pairs, dtype=torch.long).reshape(-1, 2), persistent=False)
        floor = torch.full((len(pairs),), float("-inf"), dtype=torch.float64)
        if self.cull_self_pairs and pairs:
            floor = self_pair_floor(self)
        self.register_buffer("self_pair_floor", floor.to(dt), persistent=False)  # (P,)

    def _apply(self, fn, *args, **kwargs):
        self._memo = {}  # rows of the buffers before (a move or conversion makes new ones)
        self._pairs_memo = {}
        return super()._apply(fn, *args, **kwargs)

    def __getstate__(self):
        state = dict(super().__getstate__())
        state["_memo"] = {}  # a copy or pickle starts with an empty memo (rows are cheap to measure again)
        state["_pairs_memo"] = {}
        return state

    def __setstate__(self, state):
        super().__setstate__(state)
        self.__dict__.setdefault("_pairs_memo", {})

    # ------------------------------------------------------------------ public pieces
    def sphere_kinematics(self, q: Tensor, jacobian: bool) -> SphereKinematics:
        """World sphere centres and link balls at configurations ``q (BT, n)``; with
        ``jacobian``, also the joint axes for `row_jacobian`."""
        r = self.robot
        if self.pad_center.dtype != q.dtype or self.pad_center.device != q.device:
            raise TypeError(f"traj: expected {self.pad_center.dtype} on {self.pad_center.device} like the "
                            f"collision model, received {q.dtype} on {q.device} (move the model with .to())")
        z = o = None
        if jacobian:
            poses, z, o = r.joint_frames(q)  # (BT, L, 4, 4) link_names order; (BT, n, 3) each
        else:
            poses = r.link_poses(q)  # (BT, L, 4, 4)
        Tl = poses.index_select(1, self.link_ids)  # (BT, Lc, 4, 4): one gather for all links
        R, t = Tl[..., :3, :3], Tl[..., :3, 3]  # (BT, Lc, 3, 3), (BT, Lc, 3)
        BT, Lc, M = q.shape[0], self.pad_center.shape[0], self.pad_center.shape[1]
        G = self.group_center.shape[1]
        # c[b, l, m, i] = sum_j R[b, l, i, j] p[l, m, j]: per link one (M + G + 1, 3) x (3, BT * 3)
        # product (the link's local points, its group and ball centres last, against all BT
        # rotations at once): Lc large products instead of BT * Lc tiny ones (the batched 3x3
        # products of an einsum), the same dot products (bitwise equal centres, measured)
        X = R.permute(1, 3, 0, 2).reshape(Lc, 3, BT * 3)  # (Lc, 3, BT*3): X[l, j, (b, i)] = R[b, l, i, j]
        local = torch.cat([self.pad_center, self.group_center, self.ball_center.unsqueeze(1)], 1)  # (Lc, M+G+1, 3)
        Y = torch.bmm(local, X).reshape(Lc, M + G + 1, BT, 3)  # (Lc, M + G + 1, BT, 3)
        # into the batch-first layout in the same pass as the translation (an elementwise op on a
        # permuted input would follow its strides, and every later reshape would copy)
        if torch.is_grad_enabled() and (Y.requires_grad or t.requires_grad):  # out= has no autograd
            c = (Y[:, :M].permute(2, 0, 1, 3) + t.unsqueeze(-2)).contiguous()
        else:
            c = torch.empty(BT, Lc, M, 3, dtype=q.dtype, device=q.device)
            torch.add(Y[:, :M].permute(2, 0, 1, 3), t.unsqueeze(-2), out=c)
        c = c.reshape(BT, -1, 3)  # (BT, S = Lc*M, 3), sphere s = l*M + m
        groups = (Y[:, M:M + G].permute(2, 0, 1, 3) + t.unsqueeze(-2)).reshape(BT, Lc * G, 3)  # (BT, Lc*G, 3)
        ball = Y[:, M + G].transpose(0, 1) + t  # (BT, Lc, 3)
        return SphereKinematics(c, ball, z, o, groups)

    def row_jacobian(self, kin: SphereKinematics, bt: Tensor, link: Tensor, point: Tensor, normal: Tensor) -> Tensor:
        """``n^T J_p(q_bt)`` (R, n) for world points ``p (R, 3)`` fixed on robot links ``(R,)``.

        ``J[:, k] = moved_by[l, k] (z_k x (p - o_k) if revolute[k] else z_k)``, so
        ``n^T J[:, k] = moved_by[l, k] n . (z_k x (p - o_k))`` (or ``n . z_k``).
        """
        if kin.z is None:
            raise ValueError("kin: expected sphere_kinematics(..., jacobian=True)")
        r = self.robot
        z, o = kin.z.index_select(0, bt), kin.o.index_select(0, bt)  # (R, n, 3)
        lever = point.unsqueeze(1) - o  # (R, n, 3)
        col = torch.where(r.revolute[:, None], torch.linalg.cross(z, lever, dim=-1), z)  # (R, n, 3)
        col = col * r.moved_by.index_select(0, link).unsqueeze(-1).to(col.dtype)
        return sum3(col * normal.unsqueeze(1))  # (R, n)

    @staticmethod
    def gather(c: Tensor, bt: Tensor, idx: Tensor) -> Tensor:
        """Sphere centres ``c (BT, S, 3)`` at rows ``bt (N,)`` and sphere indices ``idx (N, M)`` -> (N, M, 3)."""
        S = c.shape[1]
        flat = (bt.unsqueeze(1) * S + idx).reshape(-1)
        return c.reshape(-1, 3).index_select(0, flat).reshape(idx.shape + (3,))

    def active_self_pairs(self, d_max: float) -> Tensor:
        """``(P', 2)`` link-slot pairs that may come within ``d_max`` at some configuration within
        the joint limits (the culled SRDF pairs; discrete rows)."""
        if not self.cull_self_pairs:
            return self.self_pairs
        key = ("active", float(d_max))
        hit = self._pairs_memo.get(key)
        if hit is None:  # the same tensor for the same d_max: `pair_constants` are kept by its identity
            keep = self.self_pair_floor < d_max
            hit = self._pairs_memo[key] = self.self_pairs if bool(keep.all()) else self.self_pairs[keep]
        return hit

    def pair_constants(self, pairs: Tensor) -> PairConstants:
        """The `PairConstants` of link-slot pairs ``(P, 2)``, built once per pairs tensor (the model's
        own `self_pairs` and those of `active_self_pairs` are the same tensors from call to call)."""
        key = ("constants", id(pairs))
        hit = self._pairs_memo.get(key)
        if hit is not None and hit[0] is pairs and hit[1] == pairs._version:
            return hit[2]
        if len(self._pairs_memo) > 64:
            self._pairs_memo.clear()
        G = self.group_center.shape[1]
        a, b = pairs.unbind(1)
        groups = pairs.unsqueeze(-1) * G + torch.arange(G, device=pairs.device)  # (P, 2, G)
        out = PairConstants(a, b, self.ball_radius[a], self.ball_radius[b], groups,
                            self.group_radius.reshape(-1)[groups])
        self._pairs_memo[key] = (pairs, pairs._version, out)  # (holds pairs: its id is not reused)
        return out

    # ------------------------------------------------------------------ rows
    def rows(self, traj: Tensor, world: World, d_max: float, continuous: bool = False,
             self_collision: bool = True, d_self_max: float | None = None, run: int = 1,
             run_tie: float = 0.0) -> CollisionRows:
        """See `CollisionModel.rows`; values are detached.

        Args:
            run, run_tie: continuous rows: the caller keeps, of the segments ``t`` of one run (the
                same ``t // run``) of a (problem, link, other) pair, only the rows with ``sd <=
                min + run_tie`` (the run's smallest); the others may be left out (``run = 1``:
                every row). The rows returned are those of ``run = 1`` less some of the others,
                with the same values in the same order (`_run_min`).
        """
        world = self.check_inputs(traj, world, d_max)
        if not (isinstance(run, int) and run >= 1):
            raise ValueError(f"run: expected an int >= 1, received {run!r}")
        if not float(run_tie) >= 0:
            raise ValueError(f"run_tie: expected a number >= 0, received {run_tie!r}")
        B, T, n = traj.shape
        d_max = float(d_max)
        if d_self_max is None:
            d_self_max = d_max
        elif not float(d_self_max) == float(d_self_max):
            raise ValueError(f"d_self_max: expected a number or None, received {d_self_max}")
        d_self_max = float(d_self_max)
        if continuous and T < 2:
            return CollisionRows.empty(n, traj.dtype, traj.device, True)
        if not continuous and T <= self._MEMO_WAYPOINTS:
            return self._memo_rows(traj, world, d_max, self_collision, d_self_max)
        runs = (run, float(run_tie)) if continuous and run > 1 else None
        return self._rows(traj, world, d_max, continuous, self_collision, d_self_max, runs)

    def _rows(self, traj, world, d_max, continuous, self_collision, d_self_max, runs=None) -> CollisionRows:
        B, T, n = traj.shape
        with torch.no_grad():
            q = traj.detach().reshape(B * T, n)  # (BT, n)
            kin = self.sphere_kinematics(q, jacobian=True)
            parts = []
            if world.num_slots > 0:
                parts.append(self._obstacle_rows(kin, world, B, T, d_max, continuous, runs))
            if self_collision and self.self_pairs.shape[0] > 0:
                if continuous:  # the floors hold at configurations, not along chords: a bound per segment
                    pairs = self.self_pairs
                    floor = self.self_pair_floor if self.cull_self_pairs and bool(
                        self.self_pair_floor.isfinite().any()) else None
                else:
                    pairs, floor = self.active_self_pairs(d_self_max), None
                if pairs.shape[0] > 0:
                    parts.append(self_collision_rows(self, kin, pairs, B, T, d_self_max, continuous, floor, runs))
        parts = [p for p in parts if p is not None]
        if not parts:
            return CollisionRows.empty(n, traj.dtype, traj.device, continuous)
        return CollisionRows.cat(parts)

    def _memo_rows(self, traj: Tensor, world: World, d_max: float, self_collision: bool,
                   d_self_max: float) -> CollisionRows:
        """`_rows` of a discrete call of few waypoints, configuration by configuration from the memo of
        earlier calls (`_memo`), measured only for the configurations not seen before.

        The SCO linearizes the sub-batches of still running problems again and again, and each
        linearization asks for the discrete rows of the problems' fixed end poses (the start, a joint
        goal): the same configurations in the same scenes every time. The rows of a configuration
        depend only on it and its problem's scene (every stage of `_rows` works per candidate), so
        they are kept per configuration, keyed by its bytes, the bytes of its scene's tensors (its
        meshes by identity; the memo holds them, so an identity is never reused) and the call's
        settings, and assembled in the order `_rows` gives: obstacle rows before self rows, each by
        problem, then waypoint. Values: those of the call that first measured the configuration
        (the last bits of a batch's sin and cos depend on its size: `_rows` of another sub-batch
        may differ there).
        """
        B, T, n = traj.shape
        settings = (d_max, d_self_max, bool(self_collision), self.cull_self_pairs, str(traj.dtype), str(traj.device))
        q = traj.detach().reshape(B, T, -1).cpu().numpy()
        w = [x.detach().reshape(B, -1).cpu().numpy() for x in (world.kind, world.size, world.position,
                                                              world.quaternion, world.mask)]
        scene = [tuple(x[b].tobytes() for x in w) + tuple(id(v) for v in world.mesh_vertices[b]) for b in range(B)]
        keys = [(settings, q[b, t].tobytes()) + scene[b] for b in range(B) for t in range(T)]  # (b, t) at b * T + t
        memo = self._memo
        miss = [f for f in range(B * T) if keys[f] not in memo]
        if miss:
            if len(memo) + len(miss) > self._MEMO_SIZE:  # full: start again with this call's configurations
                memo.clear()
                miss = list(range(B * T))
            if len(miss) == B * T:  # nothing known: `_rows` of the call itself
                got = self._rows(traj, world, d_max, False, self_collision, d_self_max)
                at = (got.batch * T + got.time).cpu().numpy()  # (R,) the configuration of each row
            else:  # the configurations not known, as problems of one waypoint each
                f = torch.tensor(miss, dtype=torch.long, device=traj.device)
                got = self._rows(traj.reshape(B * T, 1, n).index_select(0, f),
                                 world[torch.div(f, T, rounding_mode="floor")], d_max, False, self_collision, d_self_max)
                at = np.asarray(miss, dtype=np.int64)[got.batch.cpu().numpy()]
            own = (got.other < 0).cpu().numpy()
            for fm in miss:
                mine = at == fm
                memo[keys[fm]] = (got, np.flatnonzero(mine & ~own), np.flatnonzero(mine & own),
                                  list(world.mesh_vertices[fm // T]))
            if len(miss) == B * T:
                return dataclasses.replace(got)
        # the rows of each source call in the order of the answer: obstacle rows, then self rows,
        # each by problem, then waypoint
        new_b, new_t, srcs = [], [], {}
        for part in (1, 2):
            for fq in range(B * T):
                entry = memo[keys[fq]]
                ix = entry[part]
                if ix.shape[0] == 0:
                    continue
                src = srcs.setdefault(id(entry[0]), (entry[0], []))
                src[1].append((len(new_b), ix))
                new_b.append(np.full(ix.shape[0], fq // T, dtype=np.int64))
                new_t.append(np.full(ix.shape[0], fq % T, dtype=np.int64))
        if not new_b:
            return CollisionRows.empty(n, traj.dtype, traj.device, False)
        pieces, pos = [], []
        for rows, segs in srcs.values():
            pieces.append(rows.select(torch.as_tensor(np.concatenate([ix for _, ix in segs]), device=traj.device)))
            pos.append(np.concatenate([np.full(ix.shape[0], k, dtype=np.int64) for k, ix in segs]))
        out = pieces[0] if len(pieces) == 1 else CollisionRows.cat(pieces)
        if len(pieces) > 1:  # the segments from several calls back into the answer's order
            out = out.select(torch.as_tensor(np.argsort(np.concatenate(pos), kind="stable"), device=traj.device))
        bt = torch.as_tensor(np.stack([np.concatenate(new_b), np.concatenate(new_t)]), device=traj.device)
        out.batch, out.time = bt[0], bt[1]
        return out

    def prepare(self, world: World) -> None:
        """The world's obstacle table (`_table`), built once: its sub-batches select from it."""
        self._table(world)

    def _table(self, world: World) -> ObstacleTable:
        """`ObstacleTable.from_world`, built once per world and handed on to its sub-batches
        (`World.derived`): the SCO linearizes sub-batches of one world again and again."""
        return world.derived(_TABLE, ObstacleTable.from_world)

    @staticmethod
    def _distinct(key: Tensor, size: int) -> tuple[Tensor, Tensor]:
        """The distinct values ``u (U,)`` (increasing) of ``key`` (long, values in ``[0, size)``) and
        ``inv`` (key's shape) with ``u[inv] == key``: a mark table and its running count instead of
        `torch.unique`'s sort (a few operations whatever the number of keys)."""
        flat = key.reshape(-1)
        mark = torch.zeros(size, dtype=torch.bool, device=key.device).index_fill_(0, flat, True)
        u = mark.nonzero().squeeze(1)
        pos = mark.cumsum(0) - 1  # (size,) index in u of each marked value
        return u, pos.index_select(0, flat).reshape(key.shape)

    @classmethod
    def _run_min(cls, value: Tensor, pair: Tensor, t: Tensor, T: int, size: int, runs) -> Tensor:
        """``(N,)`` the smallest ``value`` of each entry's run (its pair ``pair (N,)``, long in
        ``[0, size)``, and ``t // run`` of its segment ``t (N,)`` of ``T - 1``), plus ``run_tie`` and
        a margin far above round-off: an entry whose own smallest value is above it makes no row the
        caller keeps (`rows`; ``runs = (run, run_tie)``)."""
        run, tie = runs
        key = torch.div(t, run, rounding_mode="floor") * size + pair  # (N,)
        best = value.new_full(((T - 2) // run * size + size,), float("inf")).scatter_reduce(0, key, value, "amin")
        return best.index_select(0, key) + (tie + cls._CULL_MARGIN)

    @staticmethod
    def _best_first_bound(W, lg, jg, gn, N, ca, ce, r, slot_g, lim) -> Tensor:
        """``(N,)`` upper bound of each candidate's smallest sphere sd (``inf`` where no sphere's
        bound is below ``lim``): the end values of its sphere of lowest bound (``lg, jg``: each
        kept group's lowest bound and sphere; ``gn``: the candidate of each kept group)."""
        Ng = lg.shape[0]
        lc = lg.new_full((N,), float("inf")).scatter_reduce(0, gn, lg, "amin")  # (N,)
        ar = torch.arange(Ng, device=lg.device)
        fg = torch.full((N,), Ng, dtype=torch.long, device=lg.device).scatter_reduce(
            0, gn, torch.where(lg == lc.index_select(0, gn), ar, Ng), "amin")  # (N,) the group holding it
        ci = (lc < lim).nonzero().squeeze(1)  # candidates that may make a row
        ub = lg.new_full((N,), float("inf"))
        if ci.shape[0] == 0:
            return ub
        g1 = fg.index_select(0, ci)
        f1 = g1 * ca.shape[1] + jg.index_select(0, g1)  # (C,) the sphere, in Ng*Mg
        pts = ca.reshape(-1, 3).index_select(0, f1).unsqueeze(1)  # (C, 1, 3)
        if ce is not None:
            pts = torch.cat([pts, ce.reshape(-1, 3).index_select(0, f1).unsqueeze(1)], 1)  # (C, 2, 3)
        sd1, _ = W.sd(pts, slot_g.index_select(0, g1), normal=False)  # (C, E)
        return ub.index_copy(0, ci, sd1.amin(1) - r.reshape(-1).index_select(0, f1))

    def _obstacle_rows(self, kin: SphereKinematics, world: World, B, T, d_max, continuous, runs=None):
        c, ball = kin.centers, kin.balls
        Lc = self.link_ids.shape[0]
        K = world.num_slots
        W = self._table(world)
        br = self.ball_radius  # (Lc,)
        ball4 = ball.reshape(B, T, Lc, 3)
        # stage 1: centre-distance bound between enclosing balls (B, T, Lc, K)
        cheap = (ball4.unsqueeze(3) - world.position[:, None, None]).norm(dim=-1) - br[:, None] \
            - W.bound[:, None, None]  # (B, T, Lc, K)
        cheap = cheap.masked_fill(~world.mask[:, None, None], float("inf"))
        if continuous:
            step = (ball4[:, 1:] - ball4[:, :-1]).norm(dim=-1)[..., None] / 2  # (B, T-1, Lc, 1)
            cheap = torch.minimum(cheap[:, 1:], cheap[:, :-1]) - step
        cand = (cheap < d_max).nonzero()  # (N, 4): b, t, l, k
        if cand.shape[0] == 0:
            return None
        b, t, l, k = cand.unbind(1)
        bt, slot = b * T + t, b * K + k
        # stage 2: exact sd of the enclosing ball(s), both ends of a sweep in one call
        bf = ball.reshape(-1, 3)
        ends = torch.stack([bt, bt + 1], 1) if continuous else bt.unsqueeze(1)  # (N, E)
        if continuous:
            # waypoint t + 1 ends segment t and starts segment t + 1: the ball of each (waypoint,
            # link, obstacle) is measured once, u (U,) these entries, inv (N, 2) each end's one
            # (entry u = (bt * Lc + l) * K + k: u // K indexes the ball, the batch gives the slot)
            u, inv = self._distinct((ends * Lc + l.unsqueeze(1)) * K + k.unsqueeze(1), B * T * Lc * K)
            ue = torch.div(u, K, rounding_mode="floor")  # (U,) the ball, in bf
            uslot = torch.div(ue, Lc * T, rounding_mode="floor") * K + (u - ue * K)  # (U,)
            pu = bf.index_select(0, ue)  # (U, 3)
            sd_u = W.sd(pu.unsqueeze(1), uslot, normal=False)[0][:, 0]  # (U,)
            fi = inv.reshape(-1)
            pb, sd_b = pu.index_select(0, fi).reshape(-1, 2, 3), sd_u.index_select(0, fi).reshape(-1, 2)  # (N, 2, .)
        else:
            pb = bf.index_select(0, (ends * Lc + l.unsqueeze(1)).reshape(-1)).reshape(ends.shape + (3,))  # (N, 1, 3)
            sd_b, _ = W.sd(pb, slot, normal=False)  # (N, 1)
        lb = sd_b - br[l].unsqueeze(1)
        if continuous:
            lb = lb.min(1).values - (pb[:, 1] - pb[:, 0]).norm(dim=-1) / 2
        else:
            lb = lb[:, 0]
        keep = (lb < d_max).nonzero().squeeze(1)
        if keep.shape[0] == 0:
            return None
        b, t, l, k, bt, slot, ends = (x.index_select(0, keep) for x in (b, t, l, k, bt, slot, ends))
        N, E = ends.shape
        G = self.group_center.shape[1]
        Mg = self.pad_index.shape[1] // G
        M = G * Mg
        # stage 2b: exact sd of the link's group balls (N, G), both ends of a sweep in one call
        gl = l.unsqueeze(1) * G + torch.arange(G, device=l.device)  # (N, G) group ids (l*G + g)
        gid = (ends.unsqueeze(1) * (Lc * G) + gl.unsqueeze(2)).reshape(-1)  # (N*G*E,) group g at end e
        pg = kin.groups.reshape(-1, 3).index_select(0, gid).reshape(N, G * E, 3)  # (N, G*E, 3)
        if continuous:
            # the group balls of each (waypoint, link, obstacle) entry that a kept sweep ends at, once:
            # u2 (U2,) of the stage 2 entries, inv2 (N, 2); group g of entry u at (u // K) * G + g
            u2, inv2 = self._distinct(inv.index_select(0, keep), u.shape[0])
            slot2 = uslot.index_select(0, u2)  # (U2,)
            pg2 = kin.groups.reshape(-1, 3).index_select(
                0, (ue.index_select(0, u2).unsqueeze(1) * G + torch.arange(G, device=l.device)).reshape(-1))
            sd2 = W.sd(pg2.reshape(-1, G, 3), slot2, normal=False)[0]  # (U2, G)
            sd_g = sd2.index_select(0, inv2.reshape(-1)).reshape(N, E, G).transpose(1, 2).reshape(N, G * E)
        else:
            sd_g, _ = W.sd(pg, slot, normal=False)  # (N, G*E)
        lbg = sd_g.reshape(N, G, E) - self.group_radius.index_select(0, l).unsqueeze(-1)  # (N, G, E)
        pg = pg.reshape(N * G, E, 3)
        if continuous:
            lbg = lbg.min(-1).values - (pg[:, 1] - pg[:, 0]).norm(dim=-1).reshape(N, G) / 2
        else:
            lbg = lbg[..., 0]
        kg = (self.group_valid.index_select(0, l) & (lbg < d_max)).reshape(-1).nonzero().squeeze(1)  # (Ng,)
        if kg.shape[0] == 0:
            return None
        gn = torch.div(kg, G, rounding_mode="floor")  # (Ng,) the candidate of each kept group
        pgk = pg.index_select(0, kg)  # (Ng, E, 3)
        slot_g = slot.index_select(0, gn)  # (Ng,)
        sd_gk = sd_g.reshape(N * G, E).index_select(0, kg)  # (Ng, E)
        if continuous:  # the normals of the kept groups' balls, once per (entry, group) as above
            u3, inv3 = self._distinct(inv2.index_select(0, gn) * G + (kg - gn * G).unsqueeze(1), u2.shape[0] * G)
            n3 = W.sd(pg2.index_select(0, u3).unsqueeze(1),
                      slot2.index_select(0, torch.div(u3, G, rounding_mode="floor")))[1][:, 0]  # (U3, 3)
            n_gk = n3.index_select(0, inv3.reshape(-1)).reshape(-1, E, 3)  # (Ng, E, 3)
        else:
            n_gk = W.sd(pgk, slot_g)[1]  # (Ng, E, 3) the group balls' normals, for the kept groups only
        # stage 3: the group's spheres (Ng, Mg); both ends of a sweep gathered at once
        idx = self.pad_index.reshape(-1, Mg).index_select(0, gl.reshape(-1).index_select(0, kg))  # (Ng, Mg)
        valid = self.pad_valid.reshape(-1, Mg).index_select(0, gl.reshape(-1).index_select(0, kg))
        r = self.sphere_radius[idx]  # (Ng, Mg)
        btg = bt.index_select(0, gn)
        ca = self.gather(c, btg, idx)  # (Ng, Mg, 3)
        ce = self.gather(c, btg + 1, idx) if continuous else ca  # (Ng, Mg, 3)
        # spheres whose bound (`tangent_bound`, on their group ball) minus radius is >= d_max (+ a
        # margin far above round-off) can neither make a row nor beat one that does: only the
        # others are measured. Same rows, sd, normals and Jacobians as measuring every sphere.
        lo = tangent_bound(sd_gk, n_gk, pgk, ca, ce if continuous else None)  # (Ng, Mg)
        lor = (lo - r).masked_fill(~valid, float("inf"))  # (Ng, Mg) below each sphere's (swept) sd
        lim = d_max + self._CULL_MARGIN
        # best first: each candidate's sphere of lowest bound, measured at the sweep's ends (no
        # normal), bounds the candidate's minimum from above, ub_n = min_e sd_e - r (what the rows
        # take is the minimum over spheres, and a sphere's value is at most its end values); a
        # sphere whose bound is above ub_n (+ the margin) can neither be that minimum nor change
        # it: only the others are measured below (the same rows as measuring all of them)
        lg, jg = lor.min(1)  # (Ng,) each kept group's lowest bound and its sphere
        ub = self._best_first_bound(W, lg, jg, gn, N, ca, ce if continuous else None, r, slot_g, lim)  # (N,)
        pair = None
        if runs is not None:
            # a sphere whose bound is above its run's smallest upper bound (+ run_tie) can only make
            # a row the caller drops (`rows`): the run's smallest row, and every row within run_tie
            # of it, keep their spheres (their bounds are below their values)
            pair = b * (Lc * K) + l * K + k  # (N,) the (problem, link, obstacle) pair
            ub = torch.minimum(ub, self._run_min(ub, pair, t, T, B * Lc * K, runs))
        keep3 = (lor < lim) & (lor < ub.index_select(0, gn).unsqueeze(1) + self._CULL_MARGIN)
        ig = keep3.reshape(-1).nonzero().squeeze(1)  # (Nc,) in Ng*Mg
        if ig.shape[0] == 0:
            return None
        gi = torch.div(ig, Mg, rounding_mode="floor")  # (Nc,) kept group of each measured sphere
        i = kg.index_select(0, gi) * Mg + (ig - gi * Mg)  # (Nc,) increasing, in the (N, M) layout: n*M + g*Mg + j
        a_i = ca.reshape(-1, 3).index_select(0, ig)  # (Nc, 3)
        e_i = ce.reshape(-1, 3).index_select(0, ig)
        slot_c = slot_g.index_select(0, gi)  # (Nc,)
        r_i = r.reshape(-1).index_select(0, ig)
        if not continuous:  # normals below, for the winning spheres only
            sd_c, _ = W.sd(a_i.unsqueeze(1), slot_c, normal=False)
            sd_c, s_c, n_c = sd_c[:, 0], torch.zeros_like(r_i), None
        else:
            sd2, n2 = W.sd(torch.stack([a_i, e_i], 1), slot_c)  # (Nc, 2), (Nc, 2, 3)
            sa, se, na, ne = sd2[:, 0], sd2[:, 1], n2[:, 0], n2[:, 1]
            # sd is convex along the sweep: the end points decide unless it dips in between
            # (slope < 0 at a and > 0 at e); the tangents at both ends bound that dip below
            dseg = e_i - a_i  # (Nc, 3)
            ga, ge = sum3(na * dseg), sum3(ne * dseg)  # slopes d sd / d s at s = 0, 1
            dip = (ga < 0) & (ge > 0)
            s_x = ((sa - se + ge) / (ge - ga).clamp_min(1e-12)).clamp(0, 1)
            lb = sa + ga * s_x - r_i  # (Nc,) below the swept sphere's sd (the tangents' crossing)
            later = se < sa
            sd_c = torch.minimum(sa, se)
            # a sphere's end values bound its candidate's minimum from above, ub_n = min_i
            # (min(sa_i, se_i) - r_i); a dip whose lower bound is above ub_n (+ a margin far above
            # round-off) cannot be that minimum, searched or not: only the others are searched
            # (the rows' values, spheres and points are those of searching every dip)
            grp = torch.div(i, M, rounding_mode="floor")  # (Nc,) the candidate of each measured sphere
            ub = r_i.new_full((N,), float("inf")).scatter_reduce(0, grp, sd_c - r_i, "amin")  # (N,)
            if runs is not None:  # as above: a dip above its run's smallest end value is not the run's
                ub = torch.minimum(ub, self._run_min(ub, pair, t, T, B * Lc * K, runs))
            near = dip & (lb < d_max) & (lb < ub.index_select(0, grp) + self._CULL_MARGIN)
            s_c = later.to(sa.dtype)
            n_c = torch.where(later.unsqueeze(-1), ne, na)
            j = near.nonzero().squeeze(1)
            if j.shape[0] > 0:
                sd_j, s_j, n_j = W.segment_sd(a_i.index_select(0, j), e_i.index_select(0, j),
                                              slot_c.index_select(0, j), self.iterations, self.exact_sweep)
                sd_c, s_c, n_c = sd_c.index_copy(0, j, sd_j), s_c.index_copy(0, j, s_j), n_c.index_copy(0, j, n_j)
        sd = r_i.new_full((N * M,), float("inf")).index_copy(0, i, sd_c - r_i).reshape(N, M)  # (N, M)
        best, m = sd.min(1)  # (N,)
        take = best < d_max
        if runs is not None:  # the rows the caller keeps (and some more): no normals, no Jacobians for the others
            take = take & (best <= self._run_min(best, pair, t, T, B * Lc * K, runs))
        row = take.nonzero().squeeze(1)  # (R,)
        if row.shape[0] == 0:
            return None
        pos = torch.full((N * M,), -1, dtype=torch.long, device=i.device).index_copy(
            0, i, torch.arange(i.shape[0], device=i.device))  # (N*M,) measured sphere -> its index in i
        b, t, l, k, bt, m, best = (x.index_select(0, row) for x in (b, t, l, k, bt, m, best))
        jw = pos.index_select(0, row * M + m)  # (R,) the winners (always measured: see above)
        s = s_c.index_select(0, jw)  # (R,)
        a0, e0 = a_i.index_select(0, jw), e_i.index_select(0, jw)  # (R, 3) the sphere's centre at t and t + 1
        nrm = W.sd(a0.unsqueeze(1), slot.index_select(0, row), normal=True)[1][:, 0] if n_c is None \
            else n_c.index_select(0, jw)
        sph = l * M + m  # (R,) sphere index (`pad_index`)
        ctr = a0 + s[:, None] * (e0 - a0)  # (R, 3) swept centre at s
        rad = self.sphere_radius[sph]
        link = self.link_ids[l]
        if continuous:  # both ends' Jacobian rows in one product
            j2 = self.row_jacobian(kin, torch.cat([bt, bt + 1]), link.repeat(2), torch.cat([a0, e0]), nrm.repeat(2, 1))
            jt, j1 = j2.chunk(2)
            jac = torch.stack([(1 - s)[:, None] * jt, s[:, None] * j1], 1)  # (R, 2, n)
        else:
            jt = self.row_jacobian(kin, bt, link, a0, nrm)  # (R, n)
            jac = torch.stack([jt, torch.zeros_like(jt)], 1)
        return CollisionRows(b, t, link, k, best, nrm, ctr - rad[:, None] * nrm,
                             ctr - (best + rad)[:, None] * nrm, 1 - s, jac, continuous)

    # ------------------------------------------------------------------ distance
    def distance(self, traj: Tensor, world: World, rows: CollisionRows) -> Tensor:
        """See `CollisionModel.distance`: the sphere model's sd of each row, differentiable in
        ``traj`` and the world's position, quaternion and size.

        Continuous rows re-search the closest point along each swept sphere without
        gradient and evaluate the sd there with gradient (the envelope theorem).
        """
        world = self.check_inputs(traj, world)
        B, T, n = traj.shape
        R = rows.num_rows
        if R == 0:
            return traj.new_zeros(0)
        continuous = bool(rows.continuous)
        if continuous and bool((rows.time >= T - 1).any()):
            raise ValueError(f"rows.time: continuous rows need t < T - 1 = {T - 1}")
        l = self.slot_of_link[rows.link]
        if bool((l < 0).any()):
            raise ValueError("rows.link: expected links of this model's sphere fit, received other links")
        bt = rows.batch * T + rows.time
        # spheres only at the configurations the rows reference: the backward pass differentiates
        # this function twice per Hessian-vector product, and most waypoints have no active row
        need = torch.unique(torch.cat([bt, bt + 1]) if continuous else bt)  # (U,)
        c_u = self.sphere_kinematics(traj.reshape(B * T, n)[need], jacobian=False).centers  # (U, S, 3)
        c = c_u.new_zeros((B * T,) + tuple(c_u.shape[1:])).index_put((need,), c_u)  # (BT, S, 3)
        out = traj.new_zeros(R)
        obst = rows.other >= 0
        if bool(obst.any()):
            i = obst.nonzero().squeeze(1)
            slot, li, bti = rows.batch[i] * world.num_slots + rows.other[i], l[i], bt[i]
            idx, valid = self.pad_index[li], self.pad_valid[li]  # (N, M)
            N, M = idx.shape
            W = self._table(world)  # (built afresh under gradient: `World.derived`)
            ca = self.gather(c, bti, idx)
            if continuous:
                ce = self.gather(c, bti + 1, idx)
                sd_p, _, _ = W.segment_sd(ca.reshape(-1, 3), ce.reshape(-1, 3),
                                          slot.unsqueeze(1).expand(N, M).reshape(-1), self.iterations,
                                          self.exact_sweep)
                sd_p = sd_p.reshape(N, M)
            else:
                sd_p, _ = W.sd(ca, slot, normal=False)
            sd = (sd_p - self.sphere_radius[idx]).masked_fill(~valid, float("inf"))
            out = out.index_put((i,), sd.min(1).values)
        if bool((~obst).any()):
            i = (~obst).nonzero().squeeze(1)
            la, lb = l[i], self.slot_of_link[-1 - rows.other[i]]
            ia, ib = self.pad_index[la], self.pad_index[lb]
            bti = bt[i]
            d0 = self.gather(c, bti, ia)[:, :, None] - self.gather(c, bti, ib)[:, None]  # (N, M, M, 3)
            if continuous:
                d1 = self.gather(c, bti + 1, ia)[:, :, None] - self.gather(c, bti + 1, ib)[:, None]
                # closed form: differentiable as it is when the sweep is exact (its curvature reaches
                # the Hessian), else detached (the envelope theorem: the same first derivative)
                s = segment_closest_to_origin(d0, d1) if self.exact_sweep else segment_closest_to_origin(d0.detach(), d1.detach())
                d0 = d0 + s[..., None] * (d1 - d0)
            sd = torch.sqrt(sum3(d0 * d0).clamp_min(1e-30)) - self.sphere_radius[ia][:, :, None] \
                - self.sphere_radius[ib][:, None]
            sd = sd.masked_fill(~(self.pad_valid[la][:, :, None] & self.pad_valid[lb][:, None]), float("inf"))
            out = out.index_put((i,), sd.flatten(1).min(1).values)
        return out

    def extra_repr(self) -> str:
        s = self.fit.summary()
        culled = int((self.self_pair_floor.isfinite()).sum()) if self.self_pairs.shape[0] else 0
        return (f"spheres={s['spheres']}, links={s['links']}, protrusion_mean={s['protrusion_mean']:.4f}, "
                f"protrusion_max={s['protrusion_max']:.4f}, self_pairs={self.self_pairs.shape[0]} "
                f"({culled} with a certified floor)")
