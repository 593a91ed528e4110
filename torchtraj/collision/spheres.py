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
a link-level bound (an enclosing ball per link), so the cost follows the pairs that are
near. Everything is batched torch on the inputs' device.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from torchtraj.collision.base import CollisionModel, CollisionRows
from torchtraj.collision.shapes import hull_planes, sd_of_kind, sd_primitive, sd_segment, segment_closest_to_origin
from torchtraj.collision.sphere_fit import SphereFit, fit_link_spheres
from torchtraj.collision.sphere_self import self_collision_rows
from torchtraj.collision.world import ObstacleKind, World

__all__ = ["SphereCollisionModel"]


def _has_joint_axes(robot) -> bool:
    """Whether the robot exposes `joint_frames`, `revolute` and `moved_by` (per-row Jacobians)."""
    return all(hasattr(robot, a) for a in ("joint_frames", "revolute", "moved_by"))


class SphereCollisionModel(CollisionModel):
    """Batched torch collision rows from a sphere cover of the robot (see module doc).

    Args:
        robot: a `torchtraj.robot.Robot`.
        fit: a precomputed `SphereFit` (default: `fit_link_spheres(robot, **fit_options)`,
            cached on disk).
        bisection_iterations: steps of the search along swept spheres (continuous rows).
        **fit_options: passed to `fit_link_spheres` (``max_protrusion``, ``max_spheres``,
            ``resolution``, ``seed``, ``cache_dir``, ``cache``).

    Attributes:
        fit: the `SphereFit` (tightness in ``fit.summary()``).
    """

    def __init__(self, robot, fit: SphereFit | None = None, bisection_iterations: int = 14, **fit_options) -> None:
        super().__init__(robot)
        if fit is None:
            fit = fit_link_spheres(robot, **fit_options)
        elif fit_options:
            raise ValueError(f"fit_options: not used with a given fit, received {sorted(fit_options)}")
        if int(bisection_iterations) < 1:
            raise ValueError(f"bisection_iterations: expected >= 1, received {bisection_iterations}")
        self.fit = fit
        self.iterations = int(bisection_iterations)
        links = sorted(set(int(x) for x in fit.links))
        Lc = len(links)
        slot_of = {l: i for i, l in enumerate(links)}
        per = [np.flatnonzero(fit.links == l) for l in links]
        M = max([len(p) for p in per] + [1])
        # padded layout (Lc, M): slot m of link l holds its m-th sphere, padding repeats the first
        pad = np.stack([np.concatenate([p, np.full(M - len(p), p[0])]) for p in per]) if Lc else np.zeros((0, M), int)
        valid = np.stack([np.arange(M) < len(p) for p in per]) if Lc else np.zeros((0, M), bool)
        dt = robot.dtype
        # one enclosing ball per link (link frame)
        bc, br = [], []
        for p in per:
            c = fit.centers[p].mean(0)
            bc.append(c)
            br.append((np.linalg.norm(fit.centers[p] - c, axis=1) + fit.radii[p]).max())
        self.register_buffer("pad_center", torch.tensor(fit.centers[pad].reshape(Lc, M, 3), dtype=dt))  # (Lc, M, 3)
        self.register_buffer("sphere_radius", torch.tensor(fit.radii[pad].reshape(-1), dtype=dt))  # (Lc*M,)
        self.register_buffer("pad_index", torch.arange(Lc * M).reshape(Lc, M), persistent=False)  # (Lc, M)
        self.register_buffer("pad_valid", torch.tensor(valid), persistent=False)  # (Lc, M)
        self.register_buffer("link_ids", torch.tensor(links, dtype=torch.long), persistent=False)  # (Lc,)
        self.register_buffer("ball_center", torch.tensor(np.array(bc).reshape(-1, 3), dtype=dt))  # (Lc, 3)
        self.register_buffer("ball_radius", torch.tensor(np.array(br, dtype=np.float64), dtype=dt))  # (Lc,)
        slot = torch.full((robot.num_links,), -1, dtype=torch.long)
        slot[torch.tensor(links, dtype=torch.long)] = torch.arange(Lc)
        self.register_buffer("slot_of_link", slot, persistent=False)  # (L,)
        pairs = [(slot_of[int(a)], slot_of[int(b)]) for a, b in robot.self_collision_pairs.tolist()
                 if int(a) in slot_of and int(b) in slot_of]
        self.register_buffer("self_pairs", torch.tensor(pairs, dtype=torch.long).reshape(-1, 2), persistent=False)

    # ------------------------------------------------------------------ helpers
    def _spheres(self, q: Tensor, jacobian: bool):
        """World sphere centres (BT, S, 3) in the padded layout (s = l*M + m), link ball centres
        (BT, Lc, 3), and (joint axes (z, o) or None, link poses)."""
        r = self.robot
        if self.pad_center.dtype != q.dtype or self.pad_center.device != q.device:
            raise TypeError(f"traj: expected {self.pad_center.dtype} on {self.pad_center.device} like the "
                            f"collision model, received {q.dtype} on {q.device} (move the model with .to())")
        axes = None
        if jacobian and _has_joint_axes(r):
            poses, z, o = r.joint_frames(q)  # (BT, L, 4, 4) link_names order; (BT, n, 3) each
            axes = (z, o)
        else:
            poses = r.link_poses(q)  # (BT, L, 4, 4)
        Tl = poses[..., self.link_ids, :, :]  # (BT, Lc, 4, 4)
        R, t = Tl[..., :3, :3], Tl[..., :3, 3]  # (BT, Lc, 3, 3), (BT, Lc, 3)
        c = torch.einsum("blij,lmj->blmi", R, self.pad_center) + t.unsqueeze(-2)  # (BT, Lc, M, 3)
        c = c.reshape(c.shape[0], -1, 3)  # (BT, S = Lc*M, 3), sphere s = l*M + m
        ball = (R @ self.ball_center.unsqueeze(-1)).squeeze(-1) + t  # (BT, Lc, 3)
        return c, ball, (axes, poses)

    def _row_jac(self, q: Tensor, kin, bt: Tensor, link: Tensor, point: Tensor, nrm: Tensor) -> Tensor:
        """``n^T J_p(q_bt)`` (R, n) for world points p (R, 3) fixed on robot links (R,)."""
        axes, poses = kin
        r = self.robot
        if axes is not None:
            z, o = axes[0].index_select(0, bt), axes[1].index_select(0, bt)  # (R, n, 3)
            lever = point.unsqueeze(1) - o  # (R, n, 3)
            col = torch.where(r.revolute[:, None], torch.linalg.cross(z, lever, dim=-1), z)  # (R, n, 3)
            col = col * r.moved_by.index_select(0, link).unsqueeze(-1).to(col.dtype)
            return (col * nrm.unsqueeze(1)).sum(-1)  # (R, n)
        out = nrm.new_zeros(point.shape[0], q.shape[-1])
        for li in torch.unique(link).tolist():  # generic path: the robot's public point Jacobians
            sel = (link == li).nonzero().squeeze(1)
            T = poses[bt[sel], li]  # (r, 4, 4)
            local = (T[:, :3, :3].transpose(-1, -2) @ (point[sel] - T[:, :3, 3]).unsqueeze(-1)).squeeze(-1)
            J = self.robot.point_jacobians(q[bt[sel]], [li], local.unsqueeze(1))[:, 0]  # (r, 3, n)
            out[sel] = torch.einsum("ri,rin->rn", nrm[sel], J)
        return out

    @staticmethod
    def _planes(world: World) -> Tensor | None:
        """(B, K, F, 4) hull planes of MESH slots (padding planes never win), or None."""
        is_mesh = (world.kind == int(ObstacleKind.MESH)) & world.mask
        if not bool(is_mesh.any()):
            return None
        idx = is_mesh.nonzero().tolist()
        planes = {(b, k): hull_planes(world.mesh_vertices[b][k]) for b, k in idx}
        F = max(p.shape[0] for p in planes.values())
        out = np.zeros((world.batch_size, world.num_slots, F, 4))
        out[..., 3] = 1e9
        for (b, k), p in planes.items():
            out[b, k, : p.shape[0]] = p
        return torch.as_tensor(out, dtype=world.dtype, device=world.device)

    @staticmethod
    def _slots(world: World) -> dict:
        """Flat (B*K, ...) slot data for index_select: rot, pos, kind, size, planes."""
        BK = world.batch_size * world.num_slots
        planes = SphereCollisionModel._planes(world)
        return {"rot": world.rotations().reshape(BK, 3, 3), "pos": world.position.reshape(BK, 3),
                "kind": world.kind.reshape(BK), "size": world.size.reshape(BK, 3),
                "planes": None if planes is None else planes.reshape((BK,) + planes.shape[2:])}

    @staticmethod
    def _local(p: Tensor, slot: Tensor, W: dict):
        """Points p (N, ..., 3) of slots (N,) in the slot frames; returns local points and (R, kind, size, planes)."""
        extra = (1,) * (p.dim() - 2)
        R = W["rot"].index_select(0, slot)  # (N, 3, 3)
        pos = W["pos"].index_select(0, slot)  # (N, 3)
        kind = W["kind"].index_select(0, slot).reshape((-1,) + extra)
        size = W["size"].index_select(0, slot).reshape((-1,) + extra + (3,))
        pl = W["planes"]
        if pl is not None:
            pl = pl.index_select(0, slot).reshape((-1,) + extra + pl.shape[1:])
        d = (p - pos.reshape((-1,) + extra + (3,))).reshape(p.shape[0], -1, 3)  # (N, P, 3)
        loc = torch.bmm(d, R).reshape(p.shape)  # rows d^T R = (R^T d)^T
        return loc, (R, kind, size, pl)

    @staticmethod
    def _to_world(n: Tensor, R: Tensor) -> Tensor:
        """Local vectors n (N, ..., 3) of slots with rotations R (N, 3, 3) to the world."""
        return torch.bmm(n.reshape(n.shape[0], -1, 3), R.transpose(1, 2)).reshape(n.shape)

    def _obstacle_sd(self, p: Tensor, slot: Tensor, W: dict, groups=None) -> tuple[Tensor, Tensor]:
        """sd (N, ...) and world normal (N, ..., 3) of world points p (N, ..., 3) to slots (N,).

        ``groups``: optional [(kind, start, end)] when the slots come sorted by kind (then each
        kind's formula runs on its slice, with no split and no select).
        """
        loc, (R, kind, size, pl) = self._local(p, slot, W)
        if groups is None:
            sd, n = sd_primitive(loc, kind, size, pl)
        else:
            parts = [sd_of_kind(kd, loc[a:e], size[a:e], None if pl is None else pl[a:e]) for kd, a, e in groups]
            sd, n = torch.cat([x[0] for x in parts]), torch.cat([x[1] for x in parts])
        return sd, self._to_world(n, R)

    @staticmethod
    def _by_kind(keep: Tensor, slot: Tensor, W: dict):
        """Reorder candidate indices so their slots are grouped by kind; returns (keep, groups)."""
        kinds = W["kind"].index_select(0, slot.index_select(0, keep))
        order = torch.sort(kinds, stable=True).indices
        counts = torch.bincount(kinds, minlength=5).tolist()
        groups, start = [], 0
        for kd, cnt in enumerate(counts):
            if cnt:
                groups.append((kd, start, start + cnt))
                start += cnt
        return keep.index_select(0, order), groups

    def _segment_sd(self, a: Tensor, e: Tensor, slot: Tensor, W: dict):
        """Swept points a -> e (N, 3) of slots (N,): sd (N,), s (N,), world normal (N, 3)."""
        la, (R, kind, size, pl) = self._local(a, slot, W)
        le, _ = self._local(e, slot, W)
        sd, s, n = sd_segment(la, le, kind, size, pl, self.iterations)
        return sd, s, self._to_world(n, R)

    def _gather(self, c: Tensor, bt: Tensor, idx: Tensor) -> Tensor:
        """Sphere centres c (BT, S, 3) at rows bt (N,) and sphere indices idx (N, M) -> (N, M, 3)."""
        S = c.shape[1]
        flat = (bt.unsqueeze(1) * S + idx).reshape(-1)
        return c.reshape(-1, 3).index_select(0, flat).reshape(idx.shape + (3,))

    # ------------------------------------------------------------------ rows
    def rows(self, traj: Tensor, world: World, d_max: float, continuous: bool = False,
             self_collision: bool = True) -> CollisionRows:
        """See `CollisionModel.rows`; values are detached."""
        world = self.check_inputs(traj, world, d_max)
        B, T, n = traj.shape
        d_max = float(d_max)
        if continuous and T < 2:
            return CollisionRows.empty(n, traj.dtype, traj.device, True)
        with torch.no_grad():
            q = traj.detach().reshape(B * T, n)  # (BT, n)
            c, ball, kin = self._spheres(q, jacobian=True)  # (BT, S, 3), (BT, Lc, 3)
            parts = []
            if world.num_slots > 0:
                parts.append(self._obstacle_rows(q, c, ball, kin, world, B, T, d_max, continuous))
            if self_collision and self.self_pairs.shape[0] > 0:
                parts.append(self._self_rows(q, c, ball, kin, B, T, d_max, continuous))
        parts = [p for p in parts if p is not None]
        if not parts:
            return CollisionRows.empty(n, traj.dtype, traj.device, continuous)
        return CollisionRows.cat(parts)

    def _obstacle_rows(self, q, c, ball, kin, world: World, B, T, d_max, continuous):
        Lc = self.link_ids.shape[0]
        K = world.num_slots
        W = self._slots(world)
        br = self.ball_radius  # (Lc,)
        ball4 = ball.reshape(B, T, Lc, 3)
        # stage 1: centre-distance bound between enclosing balls (B, T, Lc, K)
        cheap = (ball4.unsqueeze(3) - world.position[:, None, None]).norm(dim=-1) - br[:, None] \
            - world.bounding_radius()[:, None, None]  # (B, T, Lc, K)
        cheap = cheap.masked_fill(~world.mask[:, None, None], float("inf"))
        if continuous:
            step = (ball4[:, 1:] - ball4[:, :-1]).norm(dim=-1)[..., None] / 2  # (B, T-1, Lc, 1)
            cheap = torch.minimum(cheap[:, 1:], cheap[:, :-1]) - step
        cand = (cheap < d_max).nonzero()  # (N, 4): b, t, l, k
        if cand.shape[0] == 0:
            return None
        b, t, l, k = cand.unbind(1)
        bt, slot = b * T + t, b * K + k
        # stage 2: exact sd of the enclosing ball(s)
        bf = ball.reshape(-1, 3)
        sd_b, _ = self._obstacle_sd(bf.index_select(0, bt * Lc + l), slot, W)
        lb = sd_b - br[l]
        if continuous:
            sd_b1, _ = self._obstacle_sd(bf.index_select(0, (bt + 1) * Lc + l), slot, W)
            step = (bf.index_select(0, (bt + 1) * Lc + l) - bf.index_select(0, bt * Lc + l)).norm(dim=-1) / 2
            lb = torch.minimum(lb, sd_b1 - br[l]) - step
        keep = (lb < d_max).nonzero().squeeze(1)
        if keep.shape[0] == 0:
            return None
        keep, groups = self._by_kind(keep, slot, W)
        b, t, l, k, bt, slot = (x.index_select(0, keep) for x in (b, t, l, k, bt, slot))
        # stage 3: the link's spheres (N, M)
        idx = self.pad_index.index_select(0, l)  # (N, M)
        valid = self.pad_valid.index_select(0, l)
        r = self.sphere_radius[idx]  # (N, M)
        N, M = idx.shape
        ca = self._gather(c, bt, idx)  # (N, M, 3)
        slot_m = slot.unsqueeze(1).expand(N, M)
        if not continuous:
            sd_p, nrm = self._obstacle_sd(ca, slot, W, groups)  # (N, M), (N, M, 3)
            s = torch.zeros_like(sd_p)
            ce = ca
        else:
            ce = self._gather(c, bt + 1, idx)  # (N, M, 3)
            sa, na = self._obstacle_sd(ca, slot, W, groups)  # (N, M)
            se, ne = self._obstacle_sd(ce, slot, W, groups)
            # sd is convex along the sweep: the end points decide unless it dips in between
            # (slope < 0 at a and > 0 at e); the tangents at both ends bound that dip below
            dseg = ce - ca  # (N, M, 3)
            ga, ge = (na * dseg).sum(-1), (ne * dseg).sum(-1)  # slopes d sd / d s at s = 0, 1
            dip = (ga < 0) & (ge > 0)
            s_x = ((sa - se + ge) / (ge - ga).clamp_min(1e-12)).clamp(0, 1)
            near = valid & dip & (sa + ga * s_x - r < d_max)
            sd_p = torch.minimum(sa, se)
            s = (se < sa).to(sa.dtype)
            nrm = torch.where((se < sa).unsqueeze(-1), ne, na)
            i = near.reshape(-1).nonzero().squeeze(1)
            if i.shape[0] > 0:
                sd_i, s_i, n_i = self._segment_sd(ca.reshape(-1, 3).index_select(0, i), ce.reshape(-1, 3).index_select(0, i),
                                                  slot_m.reshape(-1).index_select(0, i), W)
                sd_p = sd_p.reshape(-1).index_copy(0, i, sd_i).reshape(N, M)
                s = s.reshape(-1).index_copy(0, i, s_i).reshape(N, M)
                nrm = nrm.reshape(-1, 3).index_copy(0, i, n_i).reshape(N, M, 3)
        sd = (sd_p - r).masked_fill(~valid, float("inf"))  # (N, M)
        best, m = sd.min(1)  # (N,)
        row = (best < d_max).nonzero().squeeze(1)  # (R,)
        if row.shape[0] == 0:
            return None
        b, t, l, k, bt, m, best = (x.index_select(0, row) for x in (b, t, l, k, bt, m, best))
        sph = idx[row, m]  # (R,) sphere index
        nrm, s = nrm[row, m], s[row, m]  # (R, 3), (R,)
        ctr = ca[row, m] + s[:, None] * (ce[row, m] - ca[row, m])  # (R, 3) swept centre at s
        rad = self.sphere_radius[sph]
        link = self.link_ids[l]
        jt = self._row_jac(q, kin, bt, link, ca[row, m], nrm)  # (R, n)
        if continuous:
            j1 = self._row_jac(q, kin, bt + 1, link, ce[row, m], nrm)
            jac = torch.stack([(1 - s)[:, None] * jt, s[:, None] * j1], 1)  # (R, 2, n)
        else:
            jac = torch.stack([jt, torch.zeros_like(jt)], 1)
        return CollisionRows(b, t, link, k, best, nrm, ctr - rad[:, None] * nrm,
                             ctr - (best + rad)[:, None] * nrm, 1 - s, jac, continuous)

    def _self_rows(self, q, c, ball, kin, B, T, d_max, continuous):
        return self_collision_rows(self, q, c, ball, kin, B, T, d_max, continuous)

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
        c_u, _, _ = self._spheres(traj.reshape(B * T, n)[need], jacobian=False)  # (U, S, 3)
        c = c_u.new_zeros((B * T,) + tuple(c_u.shape[1:])).index_put((need,), c_u)  # (BT, S, 3)
        out = traj.new_zeros(R)
        obst = rows.other >= 0
        if bool(obst.any()):
            i = obst.nonzero().squeeze(1)
            slot, li, bti = rows.batch[i] * world.num_slots + rows.other[i], l[i], bt[i]
            idx, valid = self.pad_index[li], self.pad_valid[li]  # (N, M)
            N, M = idx.shape
            W = self._slots(world)
            ca = self._gather(c, bti, idx)
            if continuous:
                ce = self._gather(c, bti + 1, idx)
                sd_p, _, _ = self._segment_sd(ca.reshape(-1, 3), ce.reshape(-1, 3),
                                              slot.unsqueeze(1).expand(N, M).reshape(-1), W)
                sd_p = sd_p.reshape(N, M)
            else:
                sd_p, _ = self._obstacle_sd(ca, slot, W)
            sd = (sd_p - self.sphere_radius[idx]).masked_fill(~valid, float("inf"))
            out = out.index_put((i,), sd.min(1).values)
        if bool((~obst).any()):
            i = (~obst).nonzero().squeeze(1)
            la, lb = l[i], self.slot_of_link[-1 - rows.other[i]]
            ia, ib = self.pad_index[la], self.pad_index[lb]
            bti = bt[i]
            d0 = self._gather(c, bti, ia)[:, :, None] - self._gather(c, bti, ib)[:, None]  # (N, M, M, 3)
            if continuous:
                d1 = self._gather(c, bti + 1, ia)[:, :, None] - self._gather(c, bti + 1, ib)[:, None]
                s = segment_closest_to_origin(d0.detach(), d1.detach())
                d0 = d0 + s[..., None] * (d1 - d0)
            sd = torch.sqrt((d0 * d0).sum(-1).clamp_min(1e-30)) - self.sphere_radius[ia][:, :, None] \
                - self.sphere_radius[ib][:, None]
            sd = sd.masked_fill(~(self.pad_valid[la][:, :, None] & self.pad_valid[lb][:, None]), float("inf"))
            out = out.index_put((i,), sd.flatten(1).min(1).values)
        return out

    def extra_repr(self) -> str:
        s = self.fit.summary()
        return (f"spheres={s['spheres']}, links={s['links']}, protrusion_mean={s['protrusion_mean']:.4f}, "
                f"protrusion_max={s['protrusion_max']:.4f}")
