"""Self-collision rows of the ``spheres`` backend: pairs of robot links from the SRDF.

Notation: B problems, T waypoints, Lc collision links, M spheres per link (padded),
P self pairs, N candidate link pairs, Q candidate sphere pairs, R rows.

Four bounds drop far pairs before any sphere pair is measured: link ball against link ball,
group ball against group ball (the sphere groups of `SphereCollisionModel`), then each sphere
against the other group's ball, and a separating axis (the line between the two group balls'
centres: only the spheres on the facing sides of the two groups are paired). For continuous rows both centres move
linearly, so their difference moves on a segment and `segment_closest_to_origin` gives the
exact time of closest approach ``s``; the row is split ``1 - s`` / ``s`` between t and t + 1.

Pairs that can never come near are dropped once per robot: `self_pair_floor` certifies a
lower bound of each pair's distance over the whole joint box (branch and bound, below).
"""
from __future__ import annotations

import math

import torch

from torchtraj.collision.base import CollisionRows
from torchtraj.collision.shapes import segment_closest_to_origin, sum3

__all__ = ["self_collision_rows", "self_pair_floor"]


def self_collision_rows(model, kin, pairs, B, T, d_max, continuous, floor=None, runs=None):
    """Self-collision rows of a `SphereCollisionModel` (see its module doc); values detached.

    Args:
        model: the SphereCollisionModel (its public pieces: `gather`, `row_jacobian`, the
            sphere and ball buffers).
        kin: `SphereKinematics` at the ``(BT, n)`` configurations, with the joint axes.
        pairs: ``(P, 2)`` link-slot pairs to check (`SphereCollisionModel.active_self_pairs`).
        B, T: batch and waypoints; d_max: keep rows with sd < d_max; continuous: swept rows.
        floor: optional ``(P,)`` certified distances of the pairs at any configuration
            (`self_pair_floor`), used for continuous rows (see below).
        runs: optional ``(run, run_tie)`` (`SphereCollisionModel.rows`): rows above their run's
            smallest (+ run_tie) are left out.

    Returns:
        `CollisionRows` or None when no pair is near.
    """
    c, ball = kin.centers, kin.balls
    pc = model.pair_constants(pairs)
    pa, pb = pc.a, pc.b  # (P,)
    Lc = model.link_ids.shape[0]
    gap = ((ball[:, pa] - ball[:, pb]).norm(dim=-1) - pc.ball_a - pc.ball_b).reshape(B, T, -1)  # (B, T, P)
    if continuous:
        ball4 = ball.reshape(B, T, -1, 3)
        mv = (ball4[:, 1:] - ball4[:, :-1]).norm(dim=-1)  # (B, T-1, Lc)
        gap = torch.minimum(gap[:, 1:], gap[:, :-1]) - (mv[..., pa] + mv[..., pb]) / 2
        if floor is not None:
            # the swept model moves centres on chords, which leave the reachable set: a floor
            # holds at both ends only. With d(s) = (1 - s) d_0 + s d_1 for a sphere pair whose
            # centres move by da, db: |d(s) - d_0| <= s (da + db), |d(s) - d_1| <= (1 - s)(da + db),
            # so min_s |d(s)| - r_i - r_j >= floor - (da + db) / 2.
            c5 = c.reshape(B, T, Lc, -1, 3)
            mvs = (c5[:, 1:] - c5[:, :-1]).norm(dim=-1).amax(-1)  # (B, T-1, Lc) largest sphere move
            gap = torch.maximum(gap, floor - (mvs[..., pa] + mvs[..., pb]) / 2)
    cand = (gap < d_max).nonzero()  # (N, 3): b, t, p
    if cand.shape[0] == 0:
        return None
    b, t, p = cand.unbind(1)
    la, lb = pa[p], pb[p]  # (N,) link slots
    bt = b * T + t
    N = cand.shape[0]
    G = model.group_center.shape[1]
    Mg = model.pad_index.shape[1] // G
    steps = torch.stack([bt, bt + 1], 1) if continuous else bt.unsqueeze(1)  # (N, E)
    E = steps.shape[1]
    # group ball against group ball (N, G, G), the same bound one level down: the pairs of sphere
    # groups (`SphereCollisionModel._GROUPS`) that may come within d_max (an empty group has
    # radius -inf: never)
    gab = pc.groups.index_select(0, p)  # (N, 2, G) group ids
    gf = kin.groups.reshape(-1, 3)  # (BT*Lc*G, 3)
    pg = gf.index_select(0, (steps[:, :, None, None] * (Lc * G) + gab.unsqueeze(1)).reshape(-1)).reshape(N, E, 2, G, 3)
    grr = pc.group_radius.index_select(0, p)  # (N, 2, G)
    dgg = (pg[:, :, 0, :, None] - pg[:, :, 1, None, :]).norm(dim=-1) \
        - grr[:, None, 0, :, None] - grr[:, None, 1, None, :]  # (N, E, G, G)
    if continuous:
        mvg = (pg[:, 1] - pg[:, 0]).norm(dim=-1)  # (N, 2, G) group ball moves
        dgg = torch.minimum(dgg[:, 0], dgg[:, 1]) - (mvg[:, 0, :, None] + mvg[:, 1, None, :]) / 2
    else:
        dgg = dgg[:, 0]
    cq = (dgg < d_max).nonzero()  # (Nq, 3): candidate, group of a, group of b
    if cq.shape[0] == 0:
        return None
    cn, g_a, g_b = cq.unbind(1)
    Nq = cq.shape[0]
    # both sides at once: side 0 = the spheres of a's group against b's group ball, side 1 the reverse
    own = torch.stack([gab[cn, 0, g_a], gab[cn, 1, g_b]], 1)  # (Nq, 2) group ids
    oth = own.flip(1)
    ii = model.pad_index.reshape(-1, Mg)[own]  # (Nq, 2, Mg) sphere indices
    M = Mg
    rs = model.sphere_radius[ii]  # (Nq, 2, Mg)
    stq = steps.index_select(0, cn)  # (Nq, E)
    cs = model.gather(c, stq.repeat_interleave(2, 1).reshape(-1), ii.repeat(1, E, 1).reshape(-1, M))
    cs = cs.reshape(Nq, E, 2, M, 3)  # sphere centres at each end, each side
    bo = gf.index_select(0, (stq.unsqueeze(2) * (Lc * G) + oth.unsqueeze(1)).reshape(-1)).reshape(Nq, E, 2, 1, 3)
    g = (cs - bo).norm(dim=-1) - rs.unsqueeze(1) - model.group_radius.reshape(-1)[oth][:, None, :, None]  # (Nq, E, 2, M)
    if continuous:
        mv_s = (cs[:, 1] - cs[:, 0]).norm(dim=-1)  # (Nq, 2, M) sphere moves
        mv_b = (bo[:, 1] - bo[:, 0]).norm(dim=-1)  # (Nq, 2, 1) the other group ball's move
        g = torch.minimum(g[:, 0], g[:, 1]) - (mv_s + mv_b) / 2  # (Nq, 2, M)
    else:
        g = g[:, 0]
    valid = model.pad_valid.reshape(-1, Mg)[own]  # (Nq, 2, M)
    keep = valid & (g < d_max)  # (Nq, 2, M)
    # A separating-axis bound, per sphere: for any |u| <= 1, |c_j - c_i| >= u . (c_j - c_i), so a
    # sphere pair's sd >= beta_j - alpha_i with alpha_i = u . c_i + r_i (group a's reach along u)
    # and beta_j = u . c_j - r_j (group b's near side). Along a sweep both are linear in s (centres
    # move linearly), so the pair's swept sd >= min over the two ends of beta_j - alpha_i. With u
    # from a's group ball to b's, a sphere of a can be near some sphere of b only if at some end
    # alpha_i > min_j beta_j - d_max, one of b only if beta_j < max_i alpha_i + d_max: only the
    # spheres on the facing sides are paired. Conservative (a margin above round-off): the pairs
    # dropped can neither make a row nor beat one that does, and the others keep their order.
    u = bo[:, 0, 0, 0] - bo[:, 0, 1, 0]  # (Nq, 3) from a's group ball centre to b's, at t
    u = u / u.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    proj = sum3(cs * u[:, None, None, None])  # (Nq, E, 2, M)
    alpha = (proj[:, :, 0] + rs[:, None, 0]).masked_fill(~valid[:, None, 0], float("-inf"))  # (Nq, E, M)
    beta = (proj[:, :, 1] - rs[:, None, 1]).masked_fill(~valid[:, None, 1], float("inf"))  # (Nq, E, M)
    lim = d_max + model._CULL_MARGIN
    facing_a = (alpha > beta.amin(-1, keepdim=True) - lim).any(1)  # (Nq, M)
    facing_b = (beta < alpha.amax(-1, keepdim=True) + lim).any(1)  # (Nq, M)
    keep = keep & torch.stack([facing_a, facing_b], 1)
    pq = (keep[:, 0].unsqueeze(2) & keep[:, 1].unsqueeze(1)).nonzero()  # (Q, 3): group pair, ma, mb
    if pq.shape[0] == 0:
        return None
    qi, ma, mb = pq.unbind(1)
    sa, sb = ii[qi, 0, ma], ii[qi, 1, mb]  # (Q,) sphere indices
    ni = cn.index_select(0, qi)  # (Q,) the link-pair candidate of each sphere pair
    S = c.shape[1]
    cf = c.reshape(-1, 3)
    base = bt.index_select(0, ni) * S  # (Q,) first sphere of the pair's configuration
    ia, ib = base + sa, base + sb
    if continuous:  # all four centres in one gather: a and b at t, then at t + 1
        a0, b0, a1, b1 = cf.index_select(0, torch.cat([ia, ib, ia + S, ib + S])).chunk(4)  # (Q, 3) each
    else:
        a0, b0 = cf.index_select(0, torch.cat([ia, ib])).chunk(2)  # (Q, 3) each
    d0 = a0 - b0
    if continuous:
        d1 = a1 - b1
        s = segment_closest_to_origin(d0, d1)  # (Q,)
        d = d0 + s[:, None] * (d1 - d0)
    else:
        s = torch.zeros_like(d0[:, 0])
        d = d0
    sd = d.norm(dim=-1) - model.sphere_radius[sa] - model.sphere_radius[sb]  # (Q,)
    best = sd.new_full((N,), float("inf")).scatter_reduce(0, ni, sd, "amin")  # (N,)
    pos = torch.arange(sd.shape[0], device=sd.device)
    first = torch.full((N,), sd.shape[0], dtype=torch.long, device=sd.device).scatter_reduce(
        0, ni, torch.where(sd == best[ni], pos, sd.shape[0]), "amin")  # (N,) the argmin pair
    take = best < d_max
    if runs is not None:  # only the rows the caller keeps (and some more) get normals and Jacobians
        take = take & (best <= model._run_min(best, b * pairs.shape[0] + p, t, T, B * pairs.shape[0], runs))
    row = take.nonzero().squeeze(1)
    if row.shape[0] == 0:
        return None
    j = first[row]  # (R,) indices into Q
    b, t, bt, best = b[row], t[row], bt[row], best[row]
    sa, sb, s, dv = sa[j], sb[j], s[j], d[j]
    nrm = dv / dv.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # (R, 3)
    link_a, link_b = model.link_ids[la[row]], model.link_ids[lb[row]]
    a0, b0 = a0[j], b0[j]
    # every Jacobian row in one product: n^T (J_a - J_b) = n^T J_a + (-n)^T J_b
    if continuous:
        a1, b1 = a1[j], b1[j]
        jj = model.row_jacobian(kin, torch.cat([bt, bt, bt + 1, bt + 1]), torch.cat([link_a, link_b] * 2),
                                torch.cat([a0, b0, a1, b1]), torch.cat([nrm, -nrm] * 2))
        ja, jb, ja1, jb1 = jj.chunk(4)
        jac = torch.stack([(1 - s)[:, None] * (ja + jb), s[:, None] * (ja1 + jb1)], 1)
        a0, b0 = a0 + s[:, None] * (a1 - a0), b0 + s[:, None] * (b1 - b0)
    else:
        ja, jb = model.row_jacobian(kin, torch.cat([bt, bt]), torch.cat([link_a, link_b]), torch.cat([a0, b0]),
                                    torch.cat([nrm, -nrm])).chunk(2)
        jt = ja + jb
        jac = torch.stack([jt, torch.zeros_like(jt)], 1)
    ra, rb = model.sphere_radius[sa], model.sphere_radius[sb]
    return CollisionRows(b, t, link_a, -1 - link_b, best, nrm, a0 - ra[:, None] * nrm, b0 + rb[:, None] * nrm,
                         1 - s, jac, continuous)


# ---------------------------------------------------------------------- culling
# A pair (a, b) of links moves relative to itself only through the planned joints that move
# exactly one of them, X = moved_by[a] xor moved_by[b] (a joint moving both carries them
# rigidly together; one moving neither moves neither). Over a box of those joints with
# centre q_c and widths w_k, every configuration is reached from q_c by moving each joint k
# by at most w_k / 2. Moving revolute joint k by delta moves every point of the link it
# carries (of a and b, exactly one) by at most |delta| * |p - o_k| (an arc about its axis),
# a prismatic joint by |delta|. |p - o_k| is bounded by the chain from o_k to p:
#     |p - o_k| <= sum_i |o_{j_{i+1}} - o_{j_i}| + |p - o_{j_m}| =: rho_k,
# over the planned joints k = j_0, ..., j_m from k down to the link; each term is a distance
# between two points of one rigid body (a joint origin stays on its axis), so rho_k is a
# constant of the robot. The sphere distance of the pair, min |c_a - c_b| - r_a - r_b, then
# obeys, by the triangle inequality over the joints moved one after the other,
#     D(q) >= D(q_c) - sum_k (w_k / 2) rho_k    for every q of the box.
# Branch and bound over the joint box: a box whose bound is >= `target` is certified; a box
# whose centre is below `target` is a witness that the pair comes near (it is kept); other
# boxes are split in two along their largest w_k rho_k. A pair is certified (its floor is
# the smallest certified bound) only when every box was; otherwise its floor is -inf.
def _pair_distance(model, centers: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Sphere distance ``(Nb,)`` of link slots ``a, b (Nb,)`` with sphere centres ``(Nb, S, 3)``."""
    bt = torch.arange(centers.shape[0], device=centers.device)
    index, radius, valid = model.pad_index.cpu(), model.sphere_radius.cpu().to(centers.dtype), model.pad_valid.cpu()
    ia, ib = index[a], index[b]  # (Nb, M)
    ca, cb = model.gather(centers, bt, ia), model.gather(centers, bt, ib)  # (Nb, M, 3)
    d = torch.cdist(ca, cb, compute_mode="donot_use_mm_for_euclid_dist")  # (Nb, M, M), exact differences
    d = d - radius[ia][:, :, None] - radius[ib][:, None]
    d = d.masked_fill(~(valid[a][:, :, None] & valid[b][:, None]), float("inf"))
    return d.flatten(1).min(1).values


def _centers(model, q: torch.Tensor, chunk: int = 8192) -> torch.Tensor:
    """World sphere centres ``(Nb, S, 3)`` at configurations ``q (Nb, n)`` (float64, CPU)."""
    dt, dev = model.pad_center.dtype, model.pad_center.device
    out = [model.sphere_kinematics(q[i:i + chunk].to(dt).to(dev), jacobian=False).centers.to(torch.float64).cpu()
           for i in range(0, q.shape[0], chunk)]
    return torch.cat(out) if out else q.new_zeros(0, model.pad_index.numel(), 3)


@torch.no_grad()
def self_pair_floor(model, target: float = 0.1, samples: int = 2048, max_boxes: int = 20_000,
                    max_rounds: int = 40, seed: int = 0) -> torch.Tensor:
    """Certified lower bound ``(P,)`` of each self pair's sphere distance over the joint limits.

    ``-inf`` where the pair comes within ``target`` (a sampled or branch-and-bound witness)
    or where no bound >= ``target`` was certified within the budget (``max_boxes`` boxes
    evaluated, ``max_rounds`` splits). See the derivation above. Deterministic (``seed``).
    """
    robot = model.robot
    pairs = model.self_pairs  # (P, 2) link slots
    P = pairs.shape[0]
    floor = torch.full((P,), float("-inf"), dtype=torch.float64)
    if P == 0:
        return floor
    dt, dev = model.pad_center.dtype, model.pad_center.device
    n = robot.n
    lo = robot.lower.detach().to(torch.float64).cpu().clone()
    hi = robot.upper.detach().to(torch.float64).cpu().clone()
    rev = robot.revolute.cpu()
    lo = torch.where(rev & ~torch.isfinite(lo), torch.full_like(lo, -math.pi), lo)  # a turn covers every angle
    hi = torch.where(rev & ~torch.isfinite(hi), torch.full_like(hi, math.pi), hi)
    finite = torch.isfinite(lo) & torch.isfinite(hi)
    q0 = ((lo + hi) / 2).where(finite, torch.zeros_like(lo))  # (n,)
    moved = robot.moved_by.cpu()  # (L, n) bool
    links = model.link_ids.cpu()
    # rho[l, k]: the chain bound of joint k for collision link slot l (see above)
    with torch.no_grad():
        poses, _, o = robot.joint_frames(q0.to(dt).to(dev)[None])
        o = o[0].to(torch.float64).cpu()  # (n, 3) joint origins
        kin = model.sphere_kinematics(q0.to(dt).to(dev)[None], jacobian=False)
    centers = kin.centers[0].to(torch.float64).cpu().reshape(links.shape[0], -1, 3)  # (Lc, M, 3)
    valid = model.pad_valid.cpu()
    count = moved.sum(0)  # (n,) links moved by each joint: upstream joints move more
    rho = torch.zeros(links.shape[0], n, dtype=torch.float64)
    for s, li in enumerate(links.tolist()):
        chain = [k for k in sorted(range(n), key=lambda k: -int(count[k])) if bool(moved[li, k])]
        if not chain:
            continue
        tail = (centers[s][valid[s]] - o[chain[-1]]).norm(dim=-1).max()
        acc = tail
        for i in range(len(chain) - 1, -1, -1):
            if i < len(chain) - 1:
                acc = acc + (o[chain[i + 1]] - o[chain[i]]).norm()
            k = chain[i]
            rho[s, k] = acc if bool(rev[k]) else 1.0
    la, lb = pairs[:, 0].cpu(), pairs[:, 1].cpu()
    X = moved[links[la]] ^ moved[links[lb]]  # (P, n) joints that move the pair
    lip = torch.where(moved[links[la]], rho[la], rho[lb]) * X  # (P, n) rho_k of the link joint k carries
    ok = (finite | ~X).all(1)  # an unbounded prismatic joint: nothing to certify
    # 1. samples: most pairs that come near show it at once
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(samples, n, generator=g, dtype=torch.float64)
    qs = torch.where(finite, lo + u * (hi - lo), q0)  # (samples, n)
    near = ~ok
    start = 0
    for stop in (min(256, samples), samples):  # a few samples first: most SRDF pairs show it at once
        if stop <= start or bool(near.all()):
            break
        cs = _centers(model, qs[start:stop])
        for p in (~near).nonzero().flatten().tolist():
            near[p] = bool((_pair_distance(model, cs, la[p].expand(stop - start), lb[p].expand(stop - start))
                            < target).any())
        start = stop
    near &= ok
    todo = [p for p in range(P) if bool(ok[p]) and not bool(near[p])]
    if not todo:
        return floor
    # 2. branch and bound, all boxes of all remaining pairs per round
    box_p = torch.tensor(todo, dtype=torch.long)  # (Nb,) pair of each box
    blo = torch.where(finite, lo, q0).expand(len(todo), n).clone()  # joints outside X keep width 0 * rho = 0
    bhi = torch.where(finite, hi, q0).expand(len(todo), n).clone()
    best = torch.full((P,), float("inf"), dtype=torch.float64)
    failed = torch.zeros(P, dtype=torch.bool)
    used = 0
    for _ in range(max_rounds):
        if box_p.numel() == 0:
            break
        used += box_p.numel()
        if used > max_boxes:
            failed[box_p] = True
            break
        X_b = X[box_p]  # (Nb, n)
        qc = torch.where(X_b, (blo + bhi) / 2, q0)  # (Nb, n) other joints anywhere: they do not matter
        d = _pair_distance(model, _centers(model, qc), la[box_p], lb[box_p])
        slack = ((bhi - blo) / 2 * lip[box_p]).sum(1)  # (Nb,)
        # float rounding of the model's dtype: a margin far above it
        bound = d - slack - (1e-5 if dt == torch.float32 else 1e-9)
        witness = d < target
        failed[box_p[witness]] = True
        done = bound >= target
        best.scatter_reduce_(0, box_p[done], bound[done], "amin")
        split = ~witness & ~done & ~failed[box_p]
        if not bool(split.any()):
            box_p = box_p[:0]
            break
        box_p, blo, bhi = box_p[split], blo[split], bhi[split]
        k = ((bhi - blo) * lip[box_p]).argmax(1)  # (Nb,) the joint with the largest slack
        mid = (blo.gather(1, k[:, None]) + bhi.gather(1, k[:, None])) / 2
        lo2, hi2 = blo.clone(), bhi.clone()
        hi2.scatter_(1, k[:, None], mid)  # lower half
        lo3 = blo.clone()
        lo3.scatter_(1, k[:, None], mid)  # upper half
        box_p = torch.cat([box_p, box_p])
        blo, bhi = torch.cat([lo2, lo3]), torch.cat([hi2, bhi])
    failed[box_p] = True  # boxes left when the rounds ran out
    for p in todo:
        if not bool(failed[p]) and math.isfinite(float(best[p])):
            floor[p] = best[p]
    return floor
