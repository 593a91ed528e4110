"""Yes/no state checks on the sphere model: which configurations are free, nothing else.

`SphereCollisionModel.rows` at configurations gives what an optimizer needs (each near pair's
sd, normal, witness points and Jacobian row); a sampling planner asks only whether a
configuration collides. `StateCheck` computes that verdict from the model's own tensors, with
the same broad phase one level at a time and no Jacobians, normals, rows or argmins:

1. sphere centres, group and link balls from forward kinematics
   (`SphereCollisionModel.sphere_kinematics`, the rows' own centres; no joint axes);
2. obstacles: link ball against each slot's enclosing ball (centre distances), then the exact sd
   of its group balls, then of the spheres of the groups still within the margin; a
   configuration collides when a sphere's ``sd(c_i) - r_i < d_obs``;
3. self pairs (the SRDF pairs the model keeps, culled by its certified floors at ``d_self``):
   link balls, group balls, then every sphere pair of the group pairs within the margin; a
   configuration collides when ``|c_i - c_j| - r_i - r_j < d_self``.

A level drops a candidate only when its bound (a ball enclosing the spheres beneath it; the sd of
a point moves by at most the distance moved, so ``sd(c_i) - r_i >= sd(ball) - R``) is at least
the margin, so the verdict is that of measuring every sphere: the same as a configuration with
an obstacle row below ``d_obs`` or a self row below ``d_self`` in `rows` (which measures each
sphere by the same formula). The obstacle table (`ObstacleTable.from_world`) is the world's own
(`World.derived`: built once per world, shared with the optimizer's linearizations), and a query names each configuration's problem, so one call checks the states of
every problem of a batch without regrouping them.

Everything is batched torch on the model's device; the only host syncs are the sizes of the
candidate sets (``nonzero``).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from torchtraj.collision.spheres import SphereCollisionModel
from torchtraj.collision.world import World

__all__ = ["StateCheck"]


class StateCheck:
    """Free configurations on a `SphereCollisionModel` in the B scenes of ``world``.

    Args:
        model: the sphere model (its robot, spheres, balls, groups and self pairs).
        world: a `World` of batch B (the scenes the queries name by index).
        d_obs: a configuration collides when a sphere's obstacle sd is below ``d_obs`` (m).
        d_self: ... or a self pair of spheres is below ``d_self`` (m).
    """

    def __init__(self, model: SphereCollisionModel, world: World, d_obs: float, d_self: float):
        if not isinstance(model, SphereCollisionModel):
            raise TypeError(f"model: expected a SphereCollisionModel, got {type(model).__name__}")
        if not isinstance(world, World):
            raise TypeError(f"world: expected a World, got {type(world).__name__}")
        d_obs, d_self = float(d_obs), float(d_self)
        for name, v in (("d_obs", d_obs), ("d_self", d_self)):
            if not math.isfinite(v):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")
        self.model, self.world, self.d_obs, self.d_self = model, world, d_obs, d_self
        self.K = world.num_slots
        with torch.no_grad():  # the model's table of this world (built once, shared with its sub-batches)
            self.table = model._table(world) if self.K > 0 else None
        # the pairs `rows` keeps at d_self (culled by the certified floors)
        self.pairs = model.active_self_pairs(d_self + 1e-9) if model.self_pairs.shape[0] else model.self_pairs
        # constants of every call, per self pair: its link slots, the sum of its link balls' radii,
        # its group ids (P, 2, G) (``l * G + g`` of each side) and their radii
        G = model.group_center.shape[1]
        self._pa, self._pb = self.pairs.unbind(1)  # (P,) each
        self._ball_sum = model.ball_radius[self._pa] + model.ball_radius[self._pb]  # (P,)
        self._gab = self.pairs.unsqueeze(-1) * G + torch.arange(G, device=self.pairs.device)  # (P, 2, G)
        self._grr = model.group_radius.reshape(-1)[self._gab]  # (P, 2, G)
        # each group's padded sphere radii, -inf at the padding (its sd is then +inf: never below a margin)
        Mg = model.pad_index.shape[1] // G
        rad = model.sphere_radius[model.pad_index]  # (Lc, G * Mg)
        self._rad = rad.masked_fill(~model.pad_valid, float("-inf")).reshape(-1, Mg)  # (Lc * G, Mg)
        self._groups = torch.arange(model.group_center.shape[0] * G, device=self.pairs.device).reshape(-1, G)  # (Lc, G)
        # each slot's enclosing radius, -inf where the slot is empty (its level-1 bound is then +inf)
        self._bound = self.table.bound.masked_fill(~world.mask, float("-inf")) if self.K > 0 else None  # (B, K)

    def __call__(self, q: Tensor, owner: Tensor) -> Tensor:
        """``(Q,)`` bool: the configurations ``q (Q, n)`` free in the scenes ``owner (Q,)`` (long)."""
        if q.ndim != 2 or q.shape[1] != self.model.robot.n:
            raise ValueError(f"q: expected shape (Q, {self.model.robot.n}), got {tuple(q.shape)}")
        if owner.shape != q.shape[:1]:
            raise ValueError(f"owner: expected shape ({q.shape[0]},), got {tuple(owner.shape)}")
        Q = q.shape[0]
        free = torch.ones(Q, dtype=torch.bool, device=q.device)
        if Q == 0:
            return free
        with torch.no_grad():
            kin = self._poses(q.detach())
            if self.K > 0:
                hit = self._obstacles(kin, owner.to(q.device))
                if hit is not None:
                    free[hit] = False
            if self.pairs.shape[0] > 0:  # the configurations still free only
                hit = self._self(kin, free.nonzero().squeeze(1))
                if hit is not None:
                    free[hit] = False
        return free

    def _poses(self, q: Tensor) -> dict:
        """Link balls ``(Q, Lc, 3)``, group balls ``(Q * Lc * G, 3)`` and the padded sphere centres
        of every group ``(Q * Lc * G, Mg, 3)`` in the world (flat: group g of link l of
        configuration i at ``(i * Lc + l) * G + g``): `SphereCollisionModel.sphere_kinematics`,
        the rows' own centres (one product per link for all the configurations' points: cheaper
        than gathering the rotations of the groups a level keeps and transforming their spheres)."""
        m = self.model
        if m.pad_center.dtype != q.dtype or m.pad_center.device != q.device:
            raise TypeError(f"q: expected {m.pad_center.dtype} on {m.pad_center.device} like the collision "
                            f"model, got {q.dtype} on {q.device}")
        kin = m.sphere_kinematics(q, jacobian=False)
        G = m.group_center.shape[1]
        Mg = m.pad_index.shape[1] // G
        return {"balls": kin.balls, "groups": kin.groups.reshape(-1, 3), "centers": kin.centers.reshape(-1, Mg, 3)}

    def _obstacles(self, kin, owner: Tensor) -> Tensor | None:
        """Indices of the configurations with a sphere below ``d_obs`` of an obstacle (or None)."""
        m, W, w, K, lim = self.model, self.table, self.world, self.K, self.d_obs
        cut = lim + m._CULL_MARGIN  # the levels above the spheres: a margin far above round-off
        Lc = m.link_ids.shape[0]
        G = m.group_center.shape[1]
        Mg = m.pad_index.shape[1] // G
        ball = kin["balls"]  # (Q, Lc, 3)
        # level 1: enclosing balls of link and slot (centre distance; +inf at empty slots)
        cheap = (ball.unsqueeze(2) - w.position.index_select(0, owner).unsqueeze(1)).norm(dim=-1) \
            - m.ball_radius[:, None] - self._bound.index_select(0, owner).unsqueeze(1)  # (Q, Lc, K)
        cand = (cheap < cut).nonzero()  # (N, 3): q, l, k
        if cand.shape[0] == 0:
            return None
        qi, l, k = cand.unbind(1)
        slot = owner.index_select(0, qi) * K + k
        # level 2: its group balls' sd (N, G), in one evaluation for every candidate (the link
        # ball's own sd, a looser bound of the same spheres, would drop no group this keeps)
        pg = kin["groups"].reshape(-1, G, 3).index_select(0, qi * Lc + l)  # (N, G, 3)
        sd_g = W.sd(pg, slot, normal=False)[0] - m.group_radius.index_select(0, l)  # (N, G)
        kg = (m.group_valid.index_select(0, l) & (sd_g < cut)).reshape(-1).nonzero().squeeze(1)  # (Ng,)
        if kg.shape[0] == 0:
            return None
        gn = torch.div(kg, G, rounding_mode="floor")
        # level 3: the spheres of the kept groups (Ng, Mg)
        gid = self._groups.index_select(0, l).reshape(-1).index_select(0, kg)  # (Ng,) group ids l * G + g
        qg = qi.index_select(0, gn)
        c = kin["centers"].index_select(0, qg * (Lc * G) + gid)  # (Ng, Mg, 3)
        sd = W.sd(c, slot.index_select(0, gn), normal=False)[0] - self._rad.index_select(0, gid)  # (Ng, Mg)
        return qg[(sd < lim).any(1)]

    def _self(self, kin, sel: Tensor) -> Tensor | None:
        """Indices of the configurations ``sel (Q',)`` with a self pair of spheres below ``d_self``
        (or None)."""
        m, lim = self.model, self.d_self
        cut = lim + m._CULL_MARGIN
        Lc = m.link_ids.shape[0]
        G = m.group_center.shape[1]
        Mg = m.pad_index.shape[1] // G
        if sel.shape[0] == 0:
            return None
        # (the bounds of the levels above the spheres may round otherwise than a sum of the same
        # terms in another order: they only drop pairs beyond the margin, far above round-off)
        balls = kin["balls"].index_select(0, sel)
        gap = (balls.index_select(1, self._pa) - balls.index_select(1, self._pb)).norm(dim=-1) - self._ball_sum  # (Q', P)
        cand = (gap < cut).nonzero()
        if cand.shape[0] == 0:
            return None
        qi, p = cand.unbind(1)
        qi = sel.index_select(0, qi)
        gab = self._gab.index_select(0, p)  # (N, 2, G)
        pg = kin["groups"].index_select(0, (qi[:, None, None] * (Lc * G) + gab).reshape(-1))
        ga, gb = pg.reshape(-1, 2, G, 3).unbind(1)  # (N, G, 3) each
        ra, rb = self._grr.index_select(0, p).unbind(1)  # (N, G) each
        dgg = (ga.unsqueeze(2) - gb.unsqueeze(1)).norm(dim=-1) - ra.unsqueeze(2) - rb.unsqueeze(1)  # (N, G, G)
        cq = (dgg < cut).nonzero()  # (Nq, 3): candidate, group of a, group of b
        if cq.shape[0] == 0:
            return None
        cn, g_ab = cq[:, 0], cq[:, 1:]
        own = (self.pairs.index_select(0, p.index_select(0, cn)) * G + g_ab).reshape(-1)  # (Nq * 2,) group ids
        qq = qi.index_select(0, cn)
        cs = kin["centers"].index_select(0, qq.repeat_interleave(2) * (Lc * G) + own).reshape(-1, 2, Mg, 3)
        rs = self._rad.index_select(0, own).reshape(-1, 2, Mg)
        # every sphere pair of the kept group pairs (Nq, Mg, Mg), by the formula of `rows`
        (ca, cb), (sa, sb) = cs.unbind(1), rs.unbind(1)
        sd = (ca.unsqueeze(2) - cb.unsqueeze(1)).norm(dim=-1) - sa.unsqueeze(2) - sb.unsqueeze(1)
        return qq[(sd < lim).reshape(sd.shape[0], -1).any(1)]
