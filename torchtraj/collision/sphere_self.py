"""Self-collision rows of the ``spheres`` backend: pairs of robot links from the SRDF.

Notation: B problems, T waypoints, Lc collision links, M spheres per link (padded),
N candidate link pairs, Q candidate sphere pairs, R rows.

Two bounds drop far pairs before any sphere pair is measured: link ball against link ball,
then each sphere against the other link's ball. For continuous rows both centres move
linearly, so their difference moves on a segment and `segment_closest_to_origin` gives the
exact time of closest approach ``s``; the row is split ``1 - s`` / ``s`` between t and t + 1.
"""
from __future__ import annotations

import torch

from torchtraj.collision.base import CollisionRows
from torchtraj.collision.shapes import segment_closest_to_origin

__all__ = ["self_collision_rows"]


def self_collision_rows(model, q, c, ball, kin, B, T, d_max, continuous):
    """Self-collision rows of a `SphereCollisionModel` (see its module doc); values detached.

    Args:
        model: the SphereCollisionModel (its buffers: spheres, balls, self pairs).
        q: ``(BT, n)`` configurations; c: ``(BT, S, 3)`` sphere centres; ball: ``(BT, Lc, 3)``
            link ball centres; kin: the kinematics of `SphereCollisionModel._spheres`.
        B, T: batch and waypoints; d_max: keep rows with sd < d_max; continuous: swept rows.

    Returns:
        `CollisionRows` or None when no pair is near.
    """
    pa, pb = model.self_pairs.unbind(1)  # (P,)
    br = model.ball_radius
    Lc = model.link_ids.shape[0]
    gap = ((ball[:, pa] - ball[:, pb]).norm(dim=-1) - br[pa] - br[pb]).reshape(B, T, -1)  # (B, T, P)
    if continuous:
        ball4 = ball.reshape(B, T, -1, 3)
        mv = (ball4[:, 1:] - ball4[:, :-1]).norm(dim=-1)  # (B, T-1, Lc)
        gap = torch.minimum(gap[:, 1:], gap[:, :-1]) - (mv[..., pa] + mv[..., pb]) / 2
    cand = (gap < d_max).nonzero()  # (N, 3): b, t, p
    if cand.shape[0] == 0:
        return None
    b, t, p = cand.unbind(1)
    la, lb = pa[p], pb[p]  # (N,) link slots
    bt = b * T + t
    ia, ib = model.pad_index[la], model.pad_index[lb]  # (N, M)
    ra, rb = model.sphere_radius[ia], model.sphere_radius[ib]
    bf = ball.reshape(-1, 3)

    def sphere_vs_ball(cs, rs, other, step):  # bound for each sphere of one link against the other ball
        g0 = (model._gather(c, step, cs) - bf.index_select(0, step * Lc + other)[:, None]).norm(dim=-1)
        return g0 - rs - br[other][:, None]

    ga, gb = sphere_vs_ball(ia, ra, lb, bt), sphere_vs_ball(ib, rb, la, bt)  # (N, M)
    if continuous:
        ga1, gb1 = sphere_vs_ball(ia, ra, lb, bt + 1), sphere_vs_ball(ib, rb, la, bt + 1)
        mva = (model._gather(c, bt + 1, ia) - model._gather(c, bt, ia)).norm(dim=-1)  # (N, M)
        mvb = (model._gather(c, bt + 1, ib) - model._gather(c, bt, ib)).norm(dim=-1)
        mball_a = (bf.index_select(0, (bt + 1) * Lc + la) - bf.index_select(0, bt * Lc + la)).norm(dim=-1)
        mball_b = (bf.index_select(0, (bt + 1) * Lc + lb) - bf.index_select(0, bt * Lc + lb)).norm(dim=-1)
        ga = torch.minimum(ga, ga1) - (mva + mball_b[:, None]) / 2
        gb = torch.minimum(gb, gb1) - (mvb + mball_a[:, None]) / 2
    keep_a = model.pad_valid[la] & (ga < d_max)
    keep_b = model.pad_valid[lb] & (gb < d_max)
    pq = (keep_a.unsqueeze(2) & keep_b.unsqueeze(1)).nonzero()  # (Q, 3): candidate, ma, mb
    if pq.shape[0] == 0:
        return None
    ni, ma, mb = pq.unbind(1)
    sa, sb = ia[ni, ma], ib[ni, mb]  # (Q,) sphere indices
    S = c.shape[1]
    cf = c.reshape(-1, 3)
    btq = bt.index_select(0, ni)
    a0, b0 = cf.index_select(0, btq * S + sa), cf.index_select(0, btq * S + sb)  # (Q, 3)
    d0 = a0 - b0
    if continuous:
        a1, b1 = cf.index_select(0, (btq + 1) * S + sa), cf.index_select(0, (btq + 1) * S + sb)
        s = segment_closest_to_origin(d0, a1 - b1)  # (Q,)
        d = d0 + s[:, None] * ((a1 - b1) - d0)
    else:
        s = torch.zeros_like(d0[:, 0])
        d = d0
    sd = d.norm(dim=-1) - model.sphere_radius[sa] - model.sphere_radius[sb]  # (Q,)
    N = cand.shape[0]
    best = sd.new_full((N,), float("inf")).scatter_reduce(0, ni, sd, "amin")  # (N,)
    pos = torch.arange(sd.shape[0], device=sd.device)
    first = torch.full((N,), sd.shape[0], dtype=torch.long, device=sd.device).scatter_reduce(
        0, ni, torch.where(sd == best[ni], pos, sd.shape[0]), "amin")  # (N,) the argmin pair
    row = (best < d_max).nonzero().squeeze(1)
    if row.shape[0] == 0:
        return None
    j = first[row]  # (R,) indices into Q
    b, t, bt, best = b[row], t[row], bt[row], best[row]
    sa, sb, s, dv = sa[j], sb[j], s[j], d[j]
    nrm = dv / dv.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # (R, 3)
    link_a, link_b = model.link_ids[la[row]], model.link_ids[lb[row]]
    a0, b0 = a0[j], b0[j]
    jt = model._row_jac(q, kin, bt, link_a, a0, nrm) - model._row_jac(q, kin, bt, link_b, b0, nrm)
    if continuous:
        a1, b1 = a1[j], b1[j]
        j1 = model._row_jac(q, kin, bt + 1, link_a, a1, nrm) - model._row_jac(q, kin, bt + 1, link_b, b1, nrm)
        jac = torch.stack([(1 - s)[:, None] * jt, s[:, None] * j1], 1)
        a0, b0 = a0 + s[:, None] * (a1 - a0), b0 + s[:, None] * (b1 - b0)
    else:
        jac = torch.stack([jt, torch.zeros_like(jt)], 1)
    ra, rb = model.sphere_radius[sa], model.sphere_radius[sb]
    return CollisionRows(b, t, link_a, -1 - link_b, best, nrm, a0 - ra[:, None] * nrm, b0 + rb[:, None] * nrm,
                         1 - s, jac, continuous)
