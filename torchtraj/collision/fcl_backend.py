"""The ``"fcl"`` collision backend: python-fcl signed distance of convex hulls (TrajOpt §IV-V).

Each robot collision shape is an ``fcl.Convex`` of its convex-hull vertices (a ``BVHModel``
gives wrong penetration depths), each world slot an fcl primitive (box, sphere, cylinder,
capsule) or an ``fcl.Convex`` (mesh). Distances use ``enable_signed_distance=True``: negative
in penetration, with the witness points of GJK/EPA.

Notation (shape comments): B problems, T waypoints, n joints, L links, S robot shapes,
K world slots, R rows, V vertices.

Pipeline of `FCLCollisionModel.rows`:

1. FK of all waypoints in one batched call; world AABBs of every robot shape (its local box
   carried through the pose) and of every world slot.
2. Broadphase, batched in numpy: a (shape, slot) pair is a candidate where the two AABBs,
   inflated by ``d_max``, overlap (so far pairs never reach fcl).
3. Narrowphase: ``fcl.distance`` per candidate; pairs with ``sd < d_max`` become rows.
   Normal: ``sign(sd) (p_robot - p_other) / |.|`` (fcl's witness points; in penetration the
   robot witness lies inside the obstacle, hence the sign), ``collide()``'s contact normal
   when the points coincide.
4. Rows ``n^T J_p(q)`` from `Robot.kinematics` with the contact point held in the link frame.

Continuous rows (TrajOpt's cast): the swept volume of a shape over segment (t, t + 1) is the
convex hull of its vertices at both poses. The row is split between t and t + 1 by the
supporting points of the two poses along the normal: the pose that reaches further towards
the obstacle (by more than ``support_tolerance``) takes the whole row, else the shares are
``alpha = l1 / (l0 + l1)`` and ``1 - alpha`` with ``l0, l1`` the distances from the swept
hull's closest point to the two supporting points.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import fcl
import numpy as np
import torch
from torch import Tensor

from torchtraj.collision.base import CollisionModel, CollisionRows
from torchtraj.collision.fcl_objects import (
    ObstacleObjects,
    RobotHulls,
    SweptHulls,
    convex,
    obb_overlap,
    obstacle_aabbs,
    obstacle_obbs,
    signed_distance,
)
from torchtraj.collision.world import ObstacleKind, World

__all__ = ["FCLCollisionModel", "FCLRows"]


@dataclass
class FCLRows(CollisionRows):
    """`CollisionRows` plus what `FCLCollisionModel.distance` needs to rebuild the surrogate.

    Attributes (besides `CollisionRows`'):
        local_robot: ``(R, 2, 3)`` robot contact points in the link frame at t and t + 1.
        world_robot: ``(R, 2, 3)`` the same points in the world at the linearization point.
        local_other: ``(R, 3)`` the other contact point in the obstacle frame (unscaled) or
            in link_b's frame for self pairs.
        size0: ``(R, 3)`` obstacle size at the linearization point (zeros for self pairs).
    """

    local_robot: Tensor = None
    world_robot: Tensor = None
    local_other: Tensor = None
    size0: Tensor = None

    def select(self, index: Tensor) -> "FCLRows":
        """The rows picked by a bool mask ``(R,)`` or a LongTensor of row indices."""
        return type(self)(**{f.name: getattr(self, f.name)[index] for f in fields(self) if f.name != "continuous"},
                          continuous=self.continuous)

    @classmethod
    def cat(cls, parts: list["FCLRows"]) -> "FCLRows":
        """Concatenate FCLRows (all discrete or all continuous)."""
        if len(parts) == 0:
            raise ValueError("parts: expected at least one FCLRows, received an empty list")
        if len({bool(p.continuous) for p in parts}) > 1:
            raise ValueError("parts: expected rows that are all discrete or all continuous, received a mix")
        return cls(**{f.name: torch.cat([getattr(p, f.name) for p in parts], 0) for f in fields(cls)
                      if f.name != "continuous"}, continuous=parts[0].continuous)


def _average_support(verts: np.ndarray, direction: np.ndarray, tol: float = 1e-4):
    """Largest support value of ``verts (V, 3)`` along ``direction`` and the mean supporting point."""
    h = verts @ direction  # (V,)
    m = h.max()
    return m, verts[h >= m - tol].mean(0)


class FCLCollisionModel(CollisionModel):
    """Exact signed distance of the robot's convex hulls with python-fcl (TrajOpt's method).

    Args:
        robot: a `torchtraj.robot.Robot` with collision geometry.
        support_tolerance: continuous rows: the pose whose supporting point reaches further
            than the other's by this much (m) takes the whole row (TrajOpt: 0.01).
    """

    def __init__(self, robot, support_tolerance: float = 0.01) -> None:
        super().__init__(robot)
        if not float(support_tolerance) >= 0:
            raise ValueError(f"support_tolerance: expected a number >= 0, received {support_tolerance}")
        self.support_tolerance = float(support_tolerance)
        self.hulls = RobotHulls(robot)
        self.swept = SweptHulls()  # the swept hulls of the last two calls (python-fcl leaks per object)
        if len(self.hulls.link) == 0:
            raise ValueError("robot: expected a robot with collision geometry, received one with none")

    # ------------------------------------------------------------------ rows
    def rows(self, traj: Tensor, world: World, d_max: float, continuous: bool = False,
             self_collision: bool = True, d_self_max: float | None = None) -> FCLRows:
        world = self.check_inputs(traj, world, d_max)
        if not float(d_max) >= 0:
            raise ValueError(f"d_max: expected a number >= 0, received {d_max}")
        d_self_max = float(d_max) if d_self_max is None else d_self_max
        if not float(d_self_max) >= 0:
            raise ValueError(f"d_self_max: expected a number >= 0 or None, received {d_self_max}")
        if not bool(torch.isfinite(traj).all()):
            raise ValueError("traj: expected finite values, received NaN or Inf")
        d_max = float(d_max)
        if continuous:
            self.swept.next_call()
        B, T, n = traj.shape
        H = self.hulls
        links = torch.as_tensor(np.unique(H.link))  # (nL,) links with shapes
        pts = traj.new_zeros(len(links), 4, 3)  # (nL, 4, 3): origin, e_x, e_y, e_z of each link
        pts[:, 1:] = torch.eye(3, dtype=traj.dtype, device=traj.device)
        with torch.no_grad():  # one FK: poses, and the Jacobians of the basis points for the rows
            P, _, J = self.robot.kinematics(traj.detach().reshape(B * T, n), links.repeat_interleave(4).to(traj.device),
                                            pts.reshape(-1, 3))
        poses = P.reshape(B, T, -1, 4, 4).to("cpu", torch.float64).numpy()  # (B, T, L, 4, 4)
        basis = (links, J.reshape(B * T, len(links), 4, 3, n))  # (BT, nL, 4, 3, n)
        sp = poses[:, :, H.link]  # (B, T, S, 4, 4)
        lo, hi = H.aabbs(sp)  # (B, T, S, 3)
        found = {}  # (b, t, link, other) -> row record; keeps the minimum over shapes
        olo, ohi = obstacle_aabbs(world)  # (B, K, 3)
        if continuous and T >= 2:
            lo, hi = np.minimum(lo[:, :-1], lo[:, 1:]), np.maximum(hi[:, :-1], hi[:, 1:])  # (B, T-1, S, 3)
        if continuous and T < 2:
            lo = hi = np.zeros((B, 0) + lo.shape[2:])
        cand = ((lo[:, :, :, None] - d_max <= ohi[:, None, None]) &
                (olo[:, None, None] - d_max <= hi[:, :, :, None])).all(-1)  # (B, T', S, K)
        idx = np.nonzero(cand)
        if len(idx[0]):  # oriented-box test of the AABB survivors
            b_, t_, s_, k_ = idx
            oc, oR, oh = (x[b_, k_] for x in obstacle_obbs(world))
            box = _swept_obbs(H, sp[b_, t_, s_], sp[b_, t_ + 1, s_], s_) if continuous else H.obbs(sp[b_, t_, s_], s_)
            keep = obb_overlap(*box, oc, oR, oh, d_max)
            idx = tuple(x[keep] for x in idx)
        obstacles = ObstacleObjects(world)
        last, obj = None, None
        for b, t, s, k in zip(*idx):
            b, t, s, k = int(b), int(t), int(s), int(k)
            if (b, t, s) != last:
                last = (b, t, s)
                obj, w0, w1 = self._robot_object(sp, b, t, s, continuous)
            sd, pr, po, nrm = signed_distance(obj, obstacles(b, k))
            if sd >= d_max:
                continue
            key = (b, t, int(H.link[s]), k, 0)
            if key in found and found[key][0] <= sd:
                continue
            if continuous:
                rec = self._split(sd, pr, po, nrm, w0, w1, sp[b, t, s], sp[b, t + 1, s])
            else:
                rec = (sd, pr, po, nrm, 1.0, pr, pr)
            found[key] = rec
        if self_collision and self.robot.self_collision_pairs.numel():
            self._self_rows(poses, float(d_self_max), found, continuous)
        return self._assemble(traj, world, poses, found, bool(continuous), basis)

    def _robot_object(self, sp, b, t, s, continuous):
        H = self.hulls
        if not continuous:
            return H.place(s, sp[b, t, s]), None, None
        def make():
            v = H.vertices[s]
            w0 = v @ sp[b, t, s, :3, :3].T + sp[b, t, s, :3, 3]  # (V, 3)
            w1 = v @ sp[b, t + 1, s, :3, :3].T + sp[b, t + 1, s, :3, 3]  # (V, 3)
            return fcl.CollisionObject(convex(np.concatenate([w0, w1])), fcl.Transform()), w0, w1

        return self.swept.get((s, sp[b, t, s].tobytes(), sp[b, t + 1, s].tobytes()), make)

    def _split(self, sd, pr, po, nrm, w0, w1, pose0, pose1):
        """TrajOpt's split of a swept-hull row between the two poses of the segment."""
        sup0, pt0 = _average_support(w0, -nrm)
        sup1, pt1 = _average_support(w1, -nrm)
        if sup0 - sup1 > self.support_tolerance:
            return (sd, pr, po, nrm, 1.0, pr, pt1)
        if sup1 - sup0 > self.support_tolerance:
            return (sd, pr, po, nrm, 0.0, pt0, pr)
        l0, l1 = float(np.linalg.norm(pr - pt0)), float(np.linalg.norm(pr - pt1))
        alpha = 0.5 if l0 + l1 < 1e-3 else l1 / (l0 + l1)
        return (sd, pr, po, nrm, alpha, pt0, pt1)

    def _self_rows(self, poses, d_max, found, continuous):
        """Self pairs at the waypoints. Continuous rows refer to segments: the last waypoint's
        rows then sit on segment T - 2 with alpha = 0 (the key's 5th entry marks them)."""
        H = self.hulls
        pairs = [(sa, sb) for la, lb in self.robot.self_collision_pairs.tolist()
                 for sa in H.shapes_of.get(la, []) for sb in H.shapes_of.get(lb, [])]
        if not pairs:
            return
        pa, pb = np.asarray(pairs).T
        lo_a, hi_a = H.aabbs(poses[:, :, H.link[pa]], pa)  # (B, T, P, 3)
        lo_b, hi_b = H.aabbs(poses[:, :, H.link[pb]], pb)
        cand = ((lo_a - d_max <= hi_b) & (lo_b - d_max <= hi_a)).all(-1)  # (B, T, P)
        b_, t_, i_ = np.nonzero(cand)
        keep = obb_overlap(*H.obbs(poses[b_, t_, H.link[pa[i_]]], pa[i_]),
                           *H.obbs(poses[b_, t_, H.link[pb[i_]]], pb[i_]), d_max)
        for b, t, i in zip(b_[keep], t_[keep], i_[keep]):
            b, t, i = int(b), int(t), int(i)
            sa, sb = int(pa[i]), int(pb[i])
            oa = H.place(sa, poses[b, t, H.link[sa]])
            ob = H.place(sb, poses[b, t, H.link[sb]])
            sd, pr, po, nrm = signed_distance(oa, ob)
            last = continuous and t == poses.shape[1] - 1
            key = (b, t - 1 if last else t, int(H.link[sa]), -1 - int(H.link[sb]), int(last))
            if sd < d_max and (key not in found or found[key][0] > sd):
                found[key] = (sd, pr, po, nrm, 0.0 if last else 1.0, pr, pr)

    def _assemble(self, traj, world, poses, found, continuous, basis) -> FCLRows:
        B, T, n = traj.shape
        dt, dev = traj.dtype, traj.device
        if not found:
            base = CollisionRows.empty(n, dt, dev)
            z = torch.zeros(0, 2, 3, dtype=dt, device=dev)
            return FCLRows(**{f.name: getattr(base, f.name) for f in fields(base) if f.name != "continuous"},
                           continuous=continuous, local_robot=z, world_robot=z.clone(),
                           local_other=base.normal.clone(), size0=base.normal.clone())
        keys = sorted(found)
        idx = np.asarray(keys, dtype=np.int64)[:, :4]  # (R, 4) b, t, link, other
        rec = [found[k] for k in keys]
        sd = np.array([r[0] for r in rec])  # (R,)
        pr, po, nrm = (np.stack([r[i] for r in rec]) for i in (1, 2, 3))  # (R, 3)
        alpha = np.array([r[4] for r in rec])  # (R,)
        w = np.stack([np.stack([r[5], r[6]]) for r in rec])  # (R, 2, 3) world robot points at t, t+1
        b, t, li, oth = idx.T
        t1 = np.minimum(t + 1, T - 1)
        Tr = np.stack([poses[b, t, li], poses[b, t1, li]], 1)  # (R, 2, 4, 4)
        loc = np.einsum("rsji,rsj->rsi", Tr[..., :3, :3], w - Tr[..., :3, 3])  # (R, 2, 3) R^T (w - p)
        is_self = oth < 0
        ko = np.where(is_self, 0, oth)
        lb = np.where(is_self, -1 - oth, 0)
        To = poses[b, np.where(alpha > 0, t, t1), lb]  # (R, 4, 4) link_b for self pairs, else the slot's pose
        size0 = np.zeros((len(b), 3))
        if world.num_slots:
            obs = ~is_self
            To[obs] = world.poses().detach().to("cpu", torch.float64).numpy()[b[obs], ko[obs]]
            size0[obs] = world.size.detach().to("cpu", torch.float64).numpy()[b[obs], ko[obs]]
        loc_o = np.einsum("rji,rj->ri", To[:, :3, :3], po - To[:, :3, 3])  # (R, 3)
        f = lambda a, d=dt: torch.as_tensor(a, dtype=d, device=dev)  # noqa: E731
        rows = dict(batch=f(b, torch.long), time=f(t, torch.long), link=f(li, torch.long),
                    other=f(oth, torch.long), sd=f(sd), normal=f(nrm), point_robot=f(pr), point_other=f(po),
                    alpha=f(alpha), local_robot=f(loc), world_robot=f(w), local_other=f(loc_o), size0=f(size0))
        rows["jac"] = self._jacobians(traj, rows, is_self, basis)
        return FCLRows(**rows, continuous=continuous)

    def _jacobians(self, traj, r, is_self, basis) -> Tensor:
        """``(R, 2, n)``: alpha n^T J(q_t) and (1 - alpha) n^T J(q_{t+1}); self pairs subtract link_b's.

        A world point ``o + R x`` of a link is affine in its local coordinates x, so is its
        Jacobian: ``J_x = J_0 + sum_i x_i (J_{e_i} - J_0)`` from the Jacobians of the link origin
        and of its three unit points (computed with the poses in the FK of `rows`).
        """
        B, T, n = traj.shape
        R = r["sd"].shape[0]
        self_t = torch.as_tensor(is_self, device=traj.device)
        t1 = (r["time"] + 1).clamp(max=T - 1)
        lb = torch.where(self_t, -1 - r["other"], r["link"])
        w = torch.stack([r["alpha"], 1 - r["alpha"]], 1)  # (R, 2)
        links, J = basis  # (nL,), (BT, nL, 4, 3, n) from the FK of `rows`
        col = torch.full((self.robot.num_links,), -1, dtype=torch.long, device=traj.device)
        col[links] = torch.arange(links.numel(), device=traj.device)
        inv = torch.cat([r["batch"] * T + r["time"], r["batch"] * T + t1])  # (2R,) waypoint ids

        def point_jac(u, c, x):  # (R,), (R,), (R, 3) -> (R, 3, n)
            Jr = J[u, c]  # (R, 4, 3, n)
            return Jr[:, 0] + torch.einsum("ri,rijk->rjk", x, Jr[:, 1:] - Jr[:, :1])

        nJ = lambda u, c, x: torch.einsum("ri,rij->rj", r["normal"], point_jac(u, c, x))  # noqa: E731
        jac0 = nJ(inv[:R], col[r["link"]], r["local_robot"][:, 0])  # (R, n)
        jac0 = jac0 - self_t[:, None] * nJ(inv[:R], col[lb], r["local_other"])
        jac1 = nJ(inv[R:], col[r["link"]], r["local_robot"][:, 1])  # (R, n)
        jac1 = jac1 - self_t[:, None] * nJ(inv[R:], col[lb], r["local_other"])  # self rows: alpha is 0 or 1
        return torch.stack([w[:, :1] * jac0, w[:, 1:] * jac1], 1)  # (R, 2, n)

    # ------------------------------------------------------------------ surrogate
    def distance(self, traj: Tensor, world: World, rows: CollisionRows) -> Tensor:
        """First-order surrogate ``sd0 + n^T[(p_r(q) - p_r(q0)) - (p_o(world) - p_o(world0))]``.

        The contact points stay fixed on the bodies (the obstacle point scales with the slot's
        size), so the value and its first derivatives in ``traj`` and in
        ``world.position/quaternion/size`` match fcl's at the linearization point.

        Returns:
            ``(R,)`` in traj's dtype, differentiable.
        """
        if not isinstance(rows, FCLRows) or rows.local_robot is None:
            raise TypeError(f"rows: expected FCLRows from FCLCollisionModel.rows, received {type(rows).__name__}")
        world = self.check_inputs(traj, world)
        if rows.num_rows == 0:
            return traj.new_zeros(0)
        T = traj.shape[1]
        poses = self.robot.link_poses(traj)  # (B, T, L, 4, 4)
        t1 = (rows.time + 1).clamp(max=T - 1)
        motion = 0
        for blk, times, wgt in ((0, rows.time, rows.alpha), (1, t1, 1 - rows.alpha)):
            P = poses[rows.batch, times, rows.link]  # (R, 4, 4)
            p = (P[:, :3, :3] @ rows.local_robot[:, blk, :, None])[..., 0] + P[:, :3, 3]  # (R, 3)
            motion = motion + wgt[:, None] * (p - rows.world_robot[:, blk])  # (R, 3)
        is_self = rows.other < 0
        lb = torch.where(is_self, -1 - rows.other, torch.zeros_like(rows.other))
        To = poses[rows.batch, torch.where(rows.alpha > 0, rows.time, t1), lb]  # (R, 4, 4) link_b for self pairs
        scale = torch.ones_like(rows.local_other)  # (R, 3)
        if world.num_slots:
            k = rows.other.clamp(min=0)
            kind = world.kind[rows.batch, k]  # (R,)
            To = torch.where(is_self[:, None, None], To, world.poses()[rows.batch, k])  # (R, 4, 4)
            s0 = _axis_scale(kind, rows.size0)  # (R, 3)
            ratio = _axis_scale(kind, world.size[rows.batch, k]) / torch.where(s0 > 0, s0, 1.0)
            scale = torch.where(is_self[:, None] | (s0 <= 0), scale, ratio)  # (R, 3)
        po = (To[:, :3, :3] @ (rows.local_other * scale)[..., None])[..., 0] + To[:, :3, 3]  # (R, 3)
        return rows.sd + (rows.normal * (motion - (po - rows.point_other))).sum(-1)  # (R,)


def _swept_obbs(H: RobotHulls, pose0: np.ndarray, pose1: np.ndarray, shapes: np.ndarray):
    """Oriented boxes (in the frame of pose0) holding each shape's local box at both poses
    ``(N, 4, 4)``: a cover of the swept hull. Returns ``center, rot, half`` ``(N, ...)``."""
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, 8).T  # (8, 3)
    c, h = H.center[shapes], H.half[shapes]  # (N, 3)
    local = c[:, None] + corners[None] * h[:, None]  # (N, 8, 3)
    R0, p0, R1, p1 = pose0[:, :3, :3], pose0[:, :3, 3], pose1[:, :3, :3], pose1[:, :3, 3]
    w1 = np.einsum("nij,nkj->nki", R1, local) + p1[:, None]  # (N, 8, 3) world corners at pose1
    in0 = np.einsum("nji,nkj->nki", R0, w1 - p0[:, None])  # (N, 8, 3) in pose0's frame
    lo, hi = np.minimum(c - h, in0.min(1)), np.maximum(c + h, in0.max(1))  # (N, 3)
    return np.einsum("nij,nj->ni", R0, (lo + hi) / 2) + p0, R0, (hi - lo) / 2


def _axis_scale(kind: Tensor, size: Tensor) -> Tensor:
    """``(R, 3)`` per-axis scale of a slot's body from its size (box: half extents; sphere: r;
    cylinder/capsule: (r, r, half_length); mesh: its scale)."""
    r = size[:, 0:1].expand(-1, 3)
    cyl = torch.stack([size[:, 0], size[:, 0], size[:, 1]], -1)
    out = torch.where((kind == ObstacleKind.SPHERE)[:, None], r, size)
    return torch.where(((kind == ObstacleKind.CYLINDER) | (kind == ObstacleKind.CAPSULE))[:, None], cyl, out)
