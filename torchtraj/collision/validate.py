"""The exact validator: the one judge of "collision-free" in torchtraj.

`validate` checks a batch of trajectories against the robot's collision meshes (their convex
hulls, with python-fcl), independently of any optimizer's collision model:

- joint limits at every waypoint (straight segments between waypoints inside the limit box
  stay inside it);
- collisions at the waypoints and at interpolated configurations between them, spaced so that
  no point of any link moves more than ``resolution`` (default 5 mm) between two checks;
- self-collision of the robot's `self_collision_pairs` (the SRDF's allowed pairs are excluded),
  and an optional allowed-collision set (pairs of link or obstacle names, e.g. a scene's ACM).

The spacing bound. Along a segment ``q(s) = q_t + s dq``, a point p of a link moves at speed
``|sum_j dq_j z_j x (p - o_j)| <= sum_j |dq_j| r_j(s)`` with ``r_j`` the largest distance of a
link point to joint j's axis (1 for a prismatic joint). With ``r_j <= |J_o,j| + rho_l`` (link
origin's lever plus the link's vertex radius), evaluated at the segment's ends, and the lever
growing at most by twice the displacement ``D(s)`` as points move, Gronwall gives
``D(1) <= A (exp(2 L) - 1) / (2 L)`` with ``A = sum_j |dq_j| r_j`` and ``L = sum_j |dq_j|``, and
``N = ceil((A + 2 L D(1)) / resolution)`` sub-steps keep every step below ``resolution``.
Segments are first cut into pieces of at most 0.1 rad of total joint motion ``L``, so that the
factor ``(exp(2 L) - 1) / (2 L)`` stays below 1.11 and the levers are those of nearby poses.

How `validate` finds the first collision fast, with the verdicts of a plain pass over every check
(fcl collide at each check, in order; ``tests.helpers.fcl.plain_first_hits``):

1. Per-shape bounds: the same bound restricted to the joints that move a link bounds each shape's
   world motion (`_LinkBounds`; a link near the base hardly moves), and restricted to the joints
   between two links of one chain, the motion of one relative to the other (a self pair).
2. Broadphase per piece: a shape stays, over a whole piece, within its AABB at either end grown by
   its bound (`_swept_boxes`); (shape, slot) and self pairs whose grown boxes do not meet are free at
   every check of the piece, and a piece with no such pair needs no FK at all.
3. Conservative advancement per pair (`_first_hits`): each pair left by step 2 is tested (fcl
   distance, then collide near contact) only at checks where it may have closed its last measured
   gap, by its own bound; a problem's runs stop past its first hit.
4. FK of the checks in numpy for float64 robots (`numpy_fk_batch`, the robot's formulas), once per
   call for all checks of the pieces left by step 2, only the shapes' links, kept with the checks
   last (``(S, 3, 4, m)``: the runs read a few of the checks, so no transposing copy of all of them).

Measured on the planner's calls (MBM Panda, `Planner(robot)`): no segment is ever validated twice
(every SCO step moves every interior waypoint), so verdicts are not cached across calls.
"""
from __future__ import annotations

from dataclasses import dataclass

import fcl
import numpy as np
import torch
from torch import Tensor

from torchtraj.collision.fcl_objects import (
    ObstacleObjects,
    RobotHulls,
    SingleStateChecker,
    _world_arrays,
    numpy_fk_batch,
    obb_overlap,
    obstacle_aabbs,
    obstacle_obbs,
)
from torchtraj.collision.world import World
from torchtraj.kinematics.robot import LIMIT_TOL

__all__ = ["ValidationResult", "validate", "validate_states", "StateValidator"]

_TOUCH = 1e-4  # fcl distance (m) at or below which fcl collide gives the verdict of a pair
_SKIP_MARGIN = 1e-6  # m kept from each measured gap when skipping checks
_STEP_UNBOUNDED = 1e3  # m: the step of a check whose motion bound is not finite (no skip past it)
_WINDOW = 16  # checks of FK fetched at once for a run that moves by short steps
_DENSE = 4  # a run's step of at most this many checks is short


@dataclass
class ValidationResult:
    """Per-problem verdict of `validate` (B problems).

    Attributes:
        valid: ``(B,)`` bool: within joint limits and collision-free.
        in_limits: ``(B,)`` bool: every waypoint within the joint limits.
        collision_free: ``(B,)`` bool: no collision at any check.
        first_time: ``(B,)`` long: waypoint t of the segment holding the first colliding check
            (``T - 1`` for the last waypoint; -1 if none).
        first_s: ``(B,)`` float64: the first colliding check's time ``t + fraction`` (-1 if none).
        first_pair: per problem ``(link_name, other_name)`` of the first collision, or None.
        reason: per problem ``""`` if valid, else what failed first.
        checks: ``(B,)`` long: configurations in the check schedule (each one is certified free by
            the broadphase of its piece or by a measured gap, or tested with fcl).
    """

    valid: Tensor
    in_limits: Tensor
    collision_free: Tensor
    first_time: Tensor
    first_s: Tensor
    first_pair: list
    reason: list
    checks: Tensor


class StateValidator:
    """Collision checking of single configurations against prepared fcl objects (reuse it).

    Args:
        robot: a `torchtraj.robot.Robot` with collision geometry.
        world: a World (batch 1, or B: state i is checked in world i).
        allowed: optional iterable of name pairs ``(a, b)`` never checked (links or obstacles).
        self_collision: check the robot's `self_collision_pairs`.
        check_limits: a configuration outside the joint limits is invalid.
    """

    def __init__(self, robot, world: World, allowed=None, self_collision: bool = True,
                 check_limits: bool = True) -> None:
        if not isinstance(world, World):
            raise TypeError(f"world: expected a torchtraj.World, received {type(world).__name__}")
        self.robot, self.world = robot, world
        self.hulls = RobotHulls(robot)
        arrays = _world_arrays(world)  # kinds, sizes, positions, rotations, mask: numpy, once
        self.obstacles = ObstacleObjects(world, arrays)
        self.olo, self.ohi = obstacle_aabbs(world, arrays)  # (B, K, 3)
        self.obb = obstacle_obbs(world, arrays)  # center, rot, half (B, K, ...)
        self.check_limits = bool(check_limits)
        allowed = _allowed_set(allowed)
        names = robot.link_names
        H = self.hulls
        # (B, S, K) pairs to check: real slot, not allowed
        ok = world.mask.cpu().numpy()[:, None, :].repeat(len(H.link), 1)
        if allowed:
            for b, row in enumerate(world.names):
                for k, ob in enumerate(row):
                    for s, li in enumerate(H.link.tolist()):
                        if frozenset((names[li], ob)) in allowed:
                            ok[b, s, k] = False
        self.pair_ok = ok
        pairs = []
        if self_collision:
            for la, lb in robot.self_collision_pairs.tolist():
                if frozenset((names[la], names[lb])) in allowed:
                    continue
                pairs += [(sa, sb) for sa in H.shapes_of.get(la, []) for sb in H.shapes_of.get(lb, [])]
        self.self_pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        self._second = self.hulls.twin() if len(pairs) else None  # self pairs place two shapes at once
        self._single = {}  # world index -> SingleStateChecker, made on first use
        self._lower = robot.lower_f64.detach().cpu().numpy()  # the URDF's float64 limits, whatever the robot's dtype
        self._upper = robot.upper_f64.detach().cpu().numpy()

    def collisions(self, poses: np.ndarray, prob: np.ndarray, group: np.ndarray, pair_mask=None, self_mask=None):
        """First collision of each group of configurations.

        Args:
            poses: ``(M, L, 4, 4)`` link poses (float64).
            prob: ``(M,)`` world index of each configuration.
            group: ``(M,)`` non-decreasing group ids (checks stop in a group after its first hit).
            pair_mask: optional ``(M, S, K)`` bool, the (shape, slot) pairs that may collide (others
                are known free, e.g. by `validate`'s broadphase over a whole piece).
            self_mask: optional ``(M, P)`` bool, the same for the self pairs.

        Returns:
            dict group -> (m, link_index, other) with other = slot k >= 0 or -1 - link_b.
        """
        H = self.hulls
        sp = poses[:, H.link]  # (M, S, 4, 4)
        if pair_mask is None:
            lo, hi = H.aabbs(sp)  # (M, S, 3)
            olo, ohi = self.olo[prob], self.ohi[prob]  # (M, K, 3)
            cand = ((lo[:, :, None] <= ohi[:, None]) & (olo[:, None] <= hi[:, :, None])).all(-1)  # (M, S, K)
            m1, s1, k1 = np.nonzero(cand & self.pair_ok[prob])
        else:  # the AABB test on the given pairs only
            m1, s1, k1 = np.nonzero(pair_mask & self.pair_ok[prob])
            lo, hi = H.aabbs(sp[m1, s1], s1)  # (N, 3)
            keep = ((lo <= self.ohi[prob[m1], k1]) & (self.olo[prob[m1], k1] <= hi)).all(-1)
            m1, s1, k1 = m1[keep], s1[keep], k1[keep]
        if len(m1):
            c, R, h = H.obbs(sp[m1, s1], s1)  # (N, ...)
            oc, oR, oh = (x[prob[m1], k1] for x in self.obb)
            keep = obb_overlap(c, R, h, oc, oR, oh)
            m1, s1, k1 = m1[keep], s1[keep], k1[keep]
        m2 = s2a = s2b = np.zeros(0, dtype=np.int64)
        if len(self.self_pairs):
            pa, pb = self.self_pairs.T
            if self_mask is None:
                near = ((lo[:, pa] <= hi[:, pb]) & (lo[:, pb] <= hi[:, pa])).all(-1)  # (M, P)
                m2, i2 = np.nonzero(near)
            else:
                m2, i2 = np.nonzero(self_mask)
                la, ha = H.aabbs(sp[m2, pa[i2]], pa[i2])  # (N2, 3)
                lb, hb = H.aabbs(sp[m2, pb[i2]], pb[i2])
                keep = ((la <= hb) & (lb <= ha)).all(-1)
                m2, i2 = m2[keep], i2[keep]
            s2a, s2b = pa[i2], pb[i2]
            if len(m2):
                keep = obb_overlap(*H.obbs(sp[m2, s2a], s2a), *H.obbs(sp[m2, s2b], s2b))
                m2, s2a, s2b = m2[keep], s2a[keep], s2b[keep]
        m = np.concatenate([m1, m2])
        a = np.concatenate([s1, s2a])
        o = np.concatenate([k1, -1 - s2b])  # slot k, or -1 - shape_b
        order = np.lexsort((a, m))
        hits, last, obj_a = {}, None, None
        req = fcl.CollisionRequest()
        for i in order.tolist():
            mi = int(m[i])
            g = int(group[mi])
            if g in hits:
                continue
            sa, oi = int(a[i]), int(o[i])
            if (mi, sa) != last:
                last, obj_a = (mi, sa), H.place(sa, sp[mi, sa])
            if oi >= 0:
                obj_b = self.obstacles(int(prob[mi]), oi)
            else:
                sb = -1 - oi
                obj_b = self._second.place(sb, sp[mi, sb])
            if fcl.collide(obj_a, obj_b, req, fcl.CollisionResult()) > 0:
                other = oi if oi >= 0 else -1 - int(H.link[-1 - oi])
                hits[g] = (mi, int(H.link[sa]), other)
        return hits

    def is_valid(self, q, b: int = 0) -> bool:
        """Validity of one configuration ``q`` (a sequence of n floats, numpy or tensor) in world
        ``b``: the fast path for a sampling planner's state validity checker (numpy FK and fcl's
        broadphase managers, no torch)."""
        qa = np.asarray(q.detach().cpu() if isinstance(q, Tensor) else q, dtype=np.float64).reshape(-1)
        if qa.shape[0] != self.robot.n or not np.isfinite(qa).all():
            raise ValueError(f"q: expected {self.robot.n} finite values, received {qa.tolist()}")
        if self.check_limits and ((qa < self._lower - LIMIT_TOL).any() or (qa > self._upper + LIMIT_TOL).any()):
            return False
        checker = self._single.get(b)
        if checker is None:
            checker = SingleStateChecker(self.robot, self.hulls, self.obstacles, b, self.self_pairs, self.pair_ok[b],
                                         self._second)
            self._single[b] = checker
        return checker(qa) is None

    def __call__(self, q: Tensor) -> Tensor:
        """``(B,)`` bool validity of configurations ``q (B, n)`` (or ``(n,)``: a 0-dim result);
        a numpy array is taken in the robot's dtype."""
        if isinstance(q, np.ndarray):
            q = torch.as_tensor(q, dtype=self.robot.dtype, device=self.robot.device)
        q = _check_q(self.robot, q, "q")
        single = q.dim() == 1
        if single:
            return torch.tensor(self.is_valid(q), device=q.device)
        qb = q.reshape(-1, q.shape[-1])  # (M, n)
        M = qb.shape[0]
        Bw = self.world.batch_size
        if Bw not in (1, M):
            raise ValueError(f"world: expected batch_size 1 or {M} (q's B), received {Bw}")
        ok = torch.ones(M, dtype=torch.bool)
        if self.check_limits:
            ok &= self.robot.within_limits(qb).cpu()
        with torch.no_grad():
            poses = self.robot.link_poses(qb).to("cpu", torch.float64).numpy()  # (M, L, 4, 4)
        prob = np.zeros(M, dtype=np.int64) if Bw == 1 else np.arange(M)
        for g in self.collisions(poses, prob, np.arange(M)):
            ok[g] = False
        ok = ok.to(q.device)
        return ok[0] if single else ok


def validate_states(robot, world: World, q: Tensor, allowed=None, self_collision: bool = True,
                    check_limits: bool = True) -> Tensor:
    """``(B,)`` bool: configurations ``q (B, n)`` within limits and collision-free.

    For many calls against one world (a sampling planner's validity checker) build a
    `StateValidator` once and call it; this function prepares the fcl objects every time.
    """
    return StateValidator(robot, world, allowed, self_collision, check_limits)(q)


def validate(robot, world: World, traj: Tensor, resolution: float = 0.005, allowed=None,
             self_collision: bool = True, limit_tol: float = LIMIT_TOL,
             max_checks_per_piece: int = 20000, world_index: Tensor | None = None,
             checker: StateValidator | None = None) -> ValidationResult:
    """Exact check of trajectories: joint limits, collisions between waypoints too, self-collision.

    Args:
        robot: a `torchtraj.robot.Robot` with collision geometry.
        world: a World of batch size B (or 1, shared).
        traj: ``(B, T, n)`` waypoints, linearly interpolated in joint space.
        resolution: largest motion (m) of any link point between two checks.
        allowed: optional name pairs ``(a, b)`` never checked (links or obstacles), or a MoveIt
            allowed-collision matrix ``(entry_names, bool matrix)`` (``MBMProblem.allowed_collision``).
        self_collision: check the robot's `self_collision_pairs`.
        limit_tol: slack (rad or m) on the joint limits (default `torchtraj.kinematics.LIMIT_TOL`, the
            slack of the planner's start/goal checks too).
        max_checks_per_piece: segments are cut into pieces of at most 0.1 rad of total joint
            motion; a piece that needs more checks is capped and its problem reported invalid.
        world_index: optional ``(B,)`` long: trajectory b is checked in ``world[world_index[b]]``
            (``world`` then of any batch size; the same verdicts as ``world[world_index]``).
        checker: optional `StateValidator` of ``world`` built with the same ``allowed`` and
            ``self_collision`` (its ``check_limits`` is not read here): its fcl objects are reused
            instead of prepared again (many calls against one world, e.g. a planner's candidates).

    Returns:
        `ValidationResult`.
    """
    traj = _check_q(robot, traj, "traj")
    if traj.dim() != 3:
        raise ValueError(f"traj: expected shape (B, T, {robot.n}), received {tuple(traj.shape)}")
    if not float(resolution) > 0:
        raise ValueError(f"resolution: expected a number > 0 (m), received {resolution}")
    if not isinstance(world, World):
        raise TypeError(f"world: expected a torchtraj.World, received {type(world).__name__}")
    B, T, n = traj.shape
    if world_index is not None:
        wi = torch.as_tensor(world_index).detach().to("cpu", torch.long).numpy()
        if wi.shape != (B,) or (len(wi) and (wi.min() < 0 or wi.max() >= world.batch_size)):
            raise ValueError(f"world_index: expected shape ({B},) with values in [0, {world.batch_size}), "
                             f"received {tuple(wi.shape)} {wi.tolist()}")
    elif world.batch_size not in (1, B):
        raise ValueError(f"world: expected batch_size 1 or {B} (traj's B), received {world.batch_size}")
    else:
        wi = np.arange(B) if world.batch_size > 1 else np.zeros(B, dtype=np.int64)
    if checker is None:
        checker = StateValidator(robot, world, allowed, self_collision, check_limits=False)
    elif not isinstance(checker, StateValidator) or checker.world is not world:
        raise ValueError("checker: expected a StateValidator built on this world")
    q = traj.detach()
    lim = robot.within_limits(q, tol=limit_tol).cpu()  # (B, T)
    in_limits = lim.all(1)
    prob, seg, frac, too_long, piece, box_lo, box_hi, step_shape, step_self = _schedule(
        robot, checker.hulls, q, float(resolution), int(max_checks_per_piece), self_pairs=checker.self_pairs)
    wprob = wi[prob]  # (M,) world of each check
    pw = np.zeros(len(box_lo), dtype=np.int64)  # (Np,) world of each piece
    pw[piece] = wprob
    pair_mask, self_mask = _piece_candidates(checker, box_lo, box_hi, pw)  # (Np, S, K), (Np, P)
    qd = q.to("cpu", torch.float64)
    # numpy FK (no torch dispatch per operation) where it computes what the robot's own FK does:
    # float64 (a float32 robot's poses are float32 numbers, kept so that verdicts stay the same)
    fk = numpy_fk_batch(robot) if robot.dtype == torch.float64 else None
    shape_link = checker.hulls.link

    def shape_poses(idx: np.ndarray) -> np.ndarray:  # (m,) checks -> (S, 3, 4, m) shapes' poses, top rows
        nxt = np.minimum(seg[idx] + 1, T - 1)
        f = torch.as_tensor(frac[idx])[:, None]
        pi, si, ni = (torch.as_tensor(a) for a in (prob[idx], seg[idx], nxt))
        qs = qd[pi, si] * (1 - f) + qd[pi, ni] * f  # (m, n)
        if fk is not None:
            return fk(qs.numpy(), shape_link, columns=True)
        with torch.no_grad():
            P = robot.link_poses(qs.to(q.dtype).to(q.device)).to("cpu", torch.float64).numpy()[:, shape_link]
        return P[:, :, :3].transpose(1, 2, 3, 0)

    travel_shape = np.ascontiguousarray((np.cumsum(step_shape, 0) - step_shape).T)  # (S, M)
    travel_self = np.ascontiguousarray((np.cumsum(step_self, 0) - step_self).T)  # (P, M)
    hits = _first_hits(checker, shape_poses, prob, wprob, piece, pair_mask, self_mask, travel_shape, travel_self)
    names = robot.link_names
    free = torch.ones(B, dtype=torch.bool)
    first_time = torch.full((B,), -1, dtype=torch.long)
    first_s = torch.full((B,), -1.0, dtype=torch.float64)
    pairs, reasons = [None] * B, [""] * B
    for b, (m, li, other) in hits.items():
        free[b] = False
        first_time[b] = int(seg[m])
        first_s[b] = float(seg[m] + frac[m])
        wb = int(wi[b])
        pairs[b] = (names[li], world.names[wb][other] if other >= 0 else names[-1 - other])
        reasons[b] = f"collision {pairs[b][0]} / {pairs[b][1]} at t = {first_s[b].item():.3f}"
    for b in range(B):
        if too_long[b].any():
            free[b] = False
            t = int(np.nonzero(too_long[b])[0][0])
            reasons[b] = reasons[b] or (f"segment {t} needs more than {max_checks_per_piece} checks per piece "
                                        "(not fully checked)")
        if not in_limits[b]:
            t = int((~lim[b]).nonzero()[0])
            qt = q[b, t].double()  # the test of `Robot.within_limits`: float64 against the float64 limits
            lo, hi = robot.lower_f64.to(qt.device), robot.upper_f64.to(qt.device)
            j = int(((qt < lo - limit_tol) | (qt > hi + limit_tol)).nonzero()[0, 0])
            reasons[b] = (f"joint limits: {robot.joint_names[j]} = {q[b, t, j].item():.4f} at waypoint {t} "
                          f"outside [{robot.lower[j].item():.4f}, {robot.upper[j].item():.4f}]"
                          + (f"; {reasons[b]}" if reasons[b] else ""))
    checks = torch.as_tensor(np.bincount(prob, minlength=B), dtype=torch.long)
    dev = traj.device
    return ValidationResult((in_limits & free).to(dev), in_limits.to(dev), free.to(dev), first_time.to(dev),
                            first_s.to(dev), pairs, reasons, checks.to(dev))


# Temporal coherence along a trajectory (conservative advancement). ``travel[x, m]`` bounds the
# path length, from the problem's first check to check m, of every point of shape x (world motion)
# or of one shape of self pair x relative to the other (`_schedule`'s steps, summed), so between
# checks i < j a pair's gap closes by at most ``travel[x, j] - travel[x, i]``: a pair at fcl
# distance d at check i cannot touch before ``travel[x, j] - travel[x, i] >= d``. A run is one pair
# of one problem over the checks of the pieces where the broadphase keeps it; it is tested (fcl
# distance, and fcl collide where the distance is below _TOUCH, so the verdict is collide's as in
# the plain pass) only at checks where it may have closed its last measured gap. All runs advance
# together in rounds, each round one FK batch of the checks the runs ask for. A problem's first
# hit is the smallest (check, shape, candidate) over its runs (the order of the plain loop:
# obstacle slots by index, then self pairs by index); a run stops once it is past that.
def _first_hits(checker: StateValidator, shape_poses, prob, wprob, piece, pair_mask, self_mask, travel_shape,
                travel_self) -> dict:
    """First collision of each problem: dict problem -> (check m, link_index, other) with other =
    slot k >= 0 or -1 - link_b; `shape_poses (m,) checks -> (S, 3, 4, m)` gives the poses (the top
    three rows of each shape's link pose, checks last)."""
    H = checker.hulls
    M, NP = len(prob), len(pair_mask)
    pstart = np.zeros(NP, dtype=np.int64)
    pstart[piece[::-1]] = np.arange(M)[::-1]  # first check of each piece (its checks are contiguous)
    pend = pstart + np.bincount(piece, minlength=NP)
    gp = prob[pstart]  # (NP,) problem of each piece
    runs = []  # (problem, shape a, other, kind, index, travel row, piece starts, piece ends)
    pn, ps, pk = np.nonzero(pair_mask)
    qn, qi = np.nonzero(self_mask) if self_mask.shape[1] else (np.zeros(0, np.int64),) * 2
    for kind, (n_, key_a, key_b) in ((0, (pn, ps, pk)), (1, (qn, qi, qi))):
        if not len(n_):
            continue
        order = np.lexsort((pstart[n_], key_b, key_a, gp[n_]))
        n_, ka, kb, g_ = n_[order], key_a[order], key_b[order], gp[n_[order]]
        cut = np.nonzero((np.diff(g_) != 0) | (np.diff(ka) != 0) | (np.diff(kb) != 0))[0] + 1
        for lo, hi in zip(np.concatenate([[0], cut]).tolist(), np.concatenate([cut, [len(n_)]]).tolist()):
            pieces = n_[lo:hi]
            if kind == 0:
                sa, other, idx, row = int(ka[lo]), int(kb[lo]), int(kb[lo]), travel_shape[int(ka[lo])]
            else:
                idx = int(ka[lo])
                sa, other, row = int(checker.self_pairs[idx, 0]), -1 - int(checker.self_pairs[idx, 1]), travel_self[idx]
            runs.append((int(g_[lo]), sa, other, kind, idx, row, pstart[pieces], pend[pieces]))
    if not runs:
        return {}
    # FK of every check of the pieces that hold a run, in one batch
    need = np.zeros(NP, dtype=bool)
    need[np.concatenate([pn, qn])] = True
    todo = np.nonzero(need[piece])[0]
    poses = shape_poses(todo)  # (S, 3, 4, m): the poses as columns, no (m, S, 4, 4) copy
    col = np.zeros(M, dtype=np.int64)
    col[todo] = np.arange(len(todo))
    col = col.tolist()
    req, dreq = fcl.CollisionRequest(), fcl.DistanceRequest()
    # one result for every distance: fcl.distance returns the distance and copies the nearest points
    # and geometries into the result only below its min_distance, never below -inf (no numpy arrays made)
    dres = fcl.DistanceResult(-np.inf)
    best = {}  # problem -> (check, shape, kind, index, link, other)
    for g, sa, oi, kind, idx, row, starts, ends in runs:
        ci, kp = int(starts[0]), 0
        link_a = int(H.link[sa])
        while True:
            b = best.get(g)
            if b is not None and (ci, sa) > b[:2]:
                break  # this run cannot give an earlier first hit
            c = col[ci]
            obj_a = H.place(sa, poses[sa, :, :, c])
            if oi >= 0:
                obj_b = checker.obstacles(int(wprob[ci]), oi)
            else:
                obj_b = checker._second.place(-1 - oi, poses[-1 - oi, :, :, c])
            d = fcl.distance(obj_a, obj_b, dreq, dres)
            if d <= _TOUCH and fcl.collide(obj_a, obj_b, req, fcl.CollisionResult()) > 0:
                key = (ci, sa, kind, idx)
                if b is None or key < b[:4]:
                    best[g] = key + (link_a, oi if oi >= 0 else -1 - int(H.link[-1 - oi]))
                break
            j = int(row.searchsorted(row[ci] + max(d, 0.0) - _SKIP_MARGIN))
            j = max(ci + 1, j)
            if j >= ends[kp]:  # past this piece: the run's next piece holding j or after it
                kp = int(ends.searchsorted(j, side="right"))
                if kp == len(ends):
                    break
                j = max(j, int(starts[kp]))
            ci = j
    return {g: (v[0], v[4], v[5]) for g, v in best.items()}


def _schedule(robot, hulls: RobotHulls, q: Tensor, resolution: float, max_checks: int, piece: float = 0.1,
              self_pairs=None):
    """The checks of all problems: ``prob, seg, frac (M,)`` (segment t and fraction s of each
    check, problems in order, the last waypoint closing each trajectory) and ``too_long
    (B, T-1)`` (segments whose checks were capped at ``max_checks`` per piece); then ``piece (M,)``
    (the piece of each check; the final waypoints are pseudo-pieces ``Np + b`` of no motion), the
    pieces' boxes ``box_lo, box_hi (Np + B, S, 3)`` (`_swept_boxes`), and the motion bounds from one
    check to the next: ``step_shape (M, S)`` (any point of a shape, in the world) and ``step_self
    (M, P)`` (a shape of self pair ``self_pairs[i] = (a, b)`` relative to the other one).

    Each segment is cut into pieces of at most ``piece`` rad of total joint motion (so the
    Gronwall factor of the bound stays near 1), each piece into `_substeps` checks.
    """
    B, T, n = q.shape
    self_pairs = np.zeros((0, 2), dtype=np.int64) if self_pairs is None else np.asarray(self_pairs).reshape(-1, 2)
    dq = (q[:, 1:] - q[:, :-1]).to("cpu", torch.float64)  # (B, T-1, n)
    P = np.maximum(np.ceil(dq.abs().sum(-1).numpy() / piece), 1).astype(np.int64)  # (B, T-1) pieces
    pb, pt = np.nonzero(np.ones((B, max(T - 1, 0)), dtype=bool))
    reps = P[pb, pt] if len(pb) else np.zeros(0, dtype=np.int64)
    pb, pt = np.repeat(pb, reps), np.repeat(pt, reps)  # (Np,) piece -> problem, segment
    first = np.repeat(np.cumsum(reps) - reps, reps)
    pi = np.arange(len(pb)) - first  # piece index inside its segment
    Pp = P[pb, pt] if len(pb) else np.zeros(0, dtype=np.int64)
    qd = q.to("cpu", torch.float64)
    # the pieces' ends: rows i / P (i = 0..P) of each segment, a piece k from row r_k to r_k + 1 (one
    # FK per end; the same numbers as each piece's own ends u0 = pi / P, u1 = (pi + 1) / P)
    sb, st = np.nonzero(np.ones((B, max(T - 1, 0)), dtype=bool))  # segments
    nrow = (P[sb, st] + 1) if len(sb) else np.zeros(0, dtype=np.int64)
    rs, rt = np.repeat(sb, nrow), np.repeat(st, nrow)
    ri = np.arange(len(rs)) - np.repeat(np.cumsum(nrow) - nrow, nrow)
    u = torch.as_tensor(ri / np.maximum(P[rs, rt], 1) if len(rs) else np.zeros(0))[:, None]
    rows = qd[torch.as_tensor(rs), torch.as_tensor(rt)] + u * dq[torch.as_tensor(rs), torch.as_tensor(rt)]  # (R, n)
    r_k = np.arange(len(pb)) + np.repeat(np.arange(len(sb)), reps)  # (Np,) row of each piece's start
    bound, poses, links = _motion_bound(robot, hulls, rows.to(q.dtype).to(q.device)[None], per_link=True)
    bound, poses = bound[0, r_k][:, None], np.stack([poses[0, r_k], poses[0, r_k + 1]], 1)  # (Np, 1), (Np, 2, L, 4, 4)
    links = links.select(r_k) if links is not None else None
    counts, bad = _counts(bound, resolution)  # (Np, 1)
    counts, bad = counts[:, 0], bad[:, 0] | (counts[:, 0] > max_checks)
    counts = np.minimum(counts, max_checks)
    too_long = np.zeros((B, max(T - 1, 0)), dtype=bool)
    too_long[pb[bad], pt[bad]] = True
    # checks: piece k gives fractions (pi + j / c) / P, j < c; then each problem's last waypoint
    cb, ct = np.repeat(pb, counts), np.repeat(pt, counts)
    start = np.repeat(np.cumsum(counts) - counts, counts)
    j = np.arange(len(cb)) - start
    cf = (np.repeat(pi, counts) + j / np.repeat(counts, counts)) / np.repeat(Pp, counts)
    # the pieces' boxes (final waypoints: pseudo-pieces of no motion)
    if robot.dtype == torch.float64:
        last = numpy_fk_batch(robot)(qd[:, -1].numpy())  # (B, L, 4, 4)
    else:
        with torch.no_grad():
            last = robot.link_poses(q[:, -1]).to("cpu", torch.float64).numpy()
    D = np.where(np.isfinite(bound[:, 0]), bound[:, 0], np.inf)  # (Np,) path length of any link point
    S = len(hulls.link)
    finite = np.isfinite(D)[:, None]
    if links is not None:  # each shape's own bound (a link near the base hardly moves)
        Ds = links.world(hulls.link)[:, 0]  # (Np, S)
        Ds = np.where(finite & np.isfinite(Ds), np.minimum(Ds, D[:, None]), np.inf)
        if len(self_pairs):
            # relative motion where one link's joints are among the other's, else both world motions
            both = Ds[:, self_pairs[:, 0]] + Ds[:, self_pairs[:, 1]]  # (Np, P)
            Dp = np.minimum(links.relative(hulls.link[self_pairs])[:, 0], both)
        else:
            Dp = np.zeros((len(D), 0))
        Dp = np.where(finite & np.isfinite(Dp), Dp, np.inf)  # (Np, P)
    else:
        Ds = np.repeat(D[:, None], S, 1)
        Dp = np.repeat(2 * D[:, None], len(self_pairs), 1)
    box_lo, box_hi = _swept_boxes(hulls, poses[:, 0], poses[:, 1], Ds)  # (Np, S, 3)
    llo, lhi = hulls.aabbs(last[:, hulls.link])  # (B, S, 3)
    box_lo, box_hi = np.concatenate([box_lo, llo]), np.concatenate([box_hi, lhi])
    prob = np.concatenate([cb, np.arange(B)])
    seg = np.concatenate([ct, np.full(B, T - 1)])
    frac = np.concatenate([cf, np.zeros(B)])
    piece = np.concatenate([np.repeat(np.arange(len(pb)), counts), len(pb) + np.arange(B)])
    # the motion bound of one check to the next: bound / count within a piece (the bound is on the
    # speed over the whole piece), none after a problem's last waypoint
    c = np.maximum(counts, 1)[:, None]
    step_shape = np.concatenate([np.where(np.isfinite(Ds), Ds / c, _STEP_UNBOUNDED), np.zeros((B, S))])
    step_self = np.concatenate([np.where(np.isfinite(Dp), Dp / c, _STEP_UNBOUNDED), np.zeros((B, len(self_pairs)))])
    order = np.lexsort((frac, seg, prob))
    pc = piece[order]
    return (prob[order], seg[order], frac[order], too_long, pc, box_lo, box_hi,
            np.minimum(step_shape, _STEP_UNBOUNDED)[pc], np.minimum(step_self, _STEP_UNBOUNDED)[pc])


def _swept_boxes(hulls: RobotHulls, pose0: np.ndarray, pose1: np.ndarray, D: np.ndarray):
    """World boxes ``lo, hi (N, S, 3)`` holding each shape at every configuration of a piece.

    Every point of shape s stays within ``D (N, S)`` (the piece's bound on the path length of the
    shape's points, `_motion_bound`) of where it is at either end of the piece, so the shape lies
    in its AABB at pose0 ``(N, L, 4, 4)`` grown by D, and in the one at pose1 grown by D: in their
    intersection.
    """
    lo0, hi0 = hulls.aabbs(pose0[:, hulls.link])  # (N, S, 3)
    lo1, hi1 = hulls.aabbs(pose1[:, hulls.link])
    d = D[:, :, None]
    return np.maximum(lo0, lo1) - d, np.minimum(hi0, hi1) + d


def _piece_candidates(checker: StateValidator, lo: np.ndarray, hi: np.ndarray, world_of: np.ndarray):
    """Broadphase over whole pieces: ``(Np, S, K)`` (shape, slot) and ``(Np, P)`` self pairs whose
    boxes (`_swept_boxes`) overlap; every other pair is free at every check of the piece."""
    olo, ohi = checker.olo[world_of], checker.ohi[world_of]  # (Np, K, 3)
    cand = ((lo[:, :, None] <= ohi[:, None]) & (olo[:, None] <= hi[:, :, None])).all(-1)  # (Np, S, K)
    cand &= checker.pair_ok[world_of]
    n_, s_, k_ = np.nonzero(cand)
    if len(n_):  # the grown box (axis-aligned) against the slot's oriented box
        c, h = (lo[n_, s_] + hi[n_, s_]) / 2, (hi[n_, s_] - lo[n_, s_]) / 2
        oc, oR, oh = (x[world_of[n_], k_] for x in checker.obb)
        eye = np.broadcast_to(np.eye(3), (len(n_), 3, 3))
        cand[n_, s_, k_] = obb_overlap(c, eye, h, oc, oR, oh)
    if len(checker.self_pairs):
        pa, pb = checker.self_pairs.T
        near = ((lo[:, pa] <= hi[:, pb]) & (lo[:, pb] <= hi[:, pa])).all(-1)  # (Np, P)
    else:
        near = np.zeros((len(lo), 0), dtype=bool)
    return cand, near


def _substeps(robot, hulls: RobotHulls, q: Tensor, resolution: float):
    """``(B, T-1)`` number of checks per segment from the lever-arm bound (module doc), and
    a bool array marking segments whose count is not finite."""
    return _counts(_motion_bound(robot, hulls, q)[0], resolution)


def _counts(bound: np.ndarray, resolution: float):
    """Checks per segment ``ceil(bound / resolution)`` (at least 1), and where that is not finite."""
    with np.errstate(over="ignore", invalid="ignore"):
        N = np.ceil(bound / resolution)
    bad = ~np.isfinite(N) | (N > 1e9)
    N = np.where(bad, 1e9, N)
    return np.maximum(N, 1).astype(np.int64), bad


def _motion_bound(robot, hulls: RobotHulls, q: Tensor, per_link: bool = False):
    """``(B, T-1)`` bound ``A + 2 L D(1)`` on the path length of any link point along each segment
    (module doc; inf or NaN where it overflows) and the link poses ``(B, T, L, 4, 4)`` of the FK.

    With ``per_link`` also `_LinkBounds` of the segments (the same bound for the points of one link,
    or for one link relative to another), or None where the robot lacks the ancestor masks.
    """
    B, T, n = q.shape
    L = robot.num_links
    if T < 2:
        out = np.zeros((B, 0)), np.zeros((B, T, L, 4, 4))
        return out + (None,) if per_link else out
    rho = np.zeros(L)
    for s, li in enumerate(hulls.link.tolist()):
        rho[li] = max(rho[li], float(np.linalg.norm(hulls.vertices[s], axis=1).max()))
    known = getattr(robot, "_anc_links", None) is not None and getattr(robot, "_revolute_q", None) is not None
    anc = getattr(robot, "_anc_links", None)  # (L, n) link moved by joint; all True if unknown
    anc = np.ones((L, n), dtype=bool) if anc is None else anc.cpu().numpy()
    rev = getattr(robot, "_revolute_q", None)  # (n,); all revolute if unknown (conservative)
    rev = np.ones(n, dtype=bool) if rev is None else rev.cpu().numpy()
    fk = numpy_fk_batch(robot) if robot.dtype == torch.float64 and known and hasattr(robot, "_fq") else None
    if fk is not None:  # numpy: the formulas of `Robot.kinematics` without torch's dispatch per operation
        P = fk(q.reshape(B * T, n).detach().cpu().numpy())  # (BT, L, 4, 4) link order
        fq = robot._fq.cpu().numpy()
        Tj = P[:, np.argsort(robot._perm.cpu().numpy())[fq]]  # (BT, n, 4, 4) frame of each joint
        z = (Tj[..., :3, :3] @ robot._axis.detach().cpu().double().numpy()[fq][..., None])[..., 0]  # (BT, n, 3)
        arm = P[:, :, None, :3, 3] - Tj[:, None, :, :3, 3]  # (BT, L, n, 3) o_l - o_j
        col = np.where(rev[None, None, :, None], np.cross(np.broadcast_to(z[:, None], arm.shape), arm), z[:, None])
        lever_o = np.sqrt((col * col).sum(-1)) * anc[None]  # (BT, L, n) |z_j x (o_l - o_j)|
        poses = P.reshape(B, T, L, 4, 4)
    else:
        with torch.no_grad():
            P, _, J = robot.kinematics(q.reshape(B * T, n), list(range(L)), q.new_zeros(L, 3))  # (BT, L, 3, n)
        poses = P.reshape(B, T, L, 4, 4).to("cpu", torch.float64).numpy()
        lever_o = J.norm(dim=-2).to("cpu", torch.float64).numpy()  # (BT, L, n) |z_j x (o_l - o_j)|
    lever = (lever_o + rho[None, :, None] * (anc & rev[None])[None]).max(1)  # (BT, n)
    lever = np.where(rev[None], lever, 1.0).reshape(B, T, n)
    lev = np.maximum(lever[:, :-1], lever[:, 1:])  # (B, T-1, n)
    dq = (q[:, 1:] - q[:, :-1]).abs().to("cpu", torch.float64).numpy()  # (B, T-1, n)
    A = (dq * lev).sum(-1)  # (B, T-1)
    L1 = dq.sum(-1)
    with np.errstate(over="ignore", invalid="ignore"):
        growth = np.where(L1 > 1e-12, np.expm1(2 * L1) / np.maximum(2 * L1, 1e-300), 1.0)
        D = A * growth
        bound = A + 2 * L1 * D
    if not per_link:
        return bound, poses
    links = None
    if known:
        # the levers of each link's own points: joint j moves link l only if it is an ancestor
        lev_l = np.where(rev[None, None], lever_o + rho[None, :, None], 1.0) * anc[None]  # (BT, L, n)
        lev_l = lev_l.reshape(B, T, L, n)
        links = _LinkBounds(np.maximum(lev_l[:, :-1], lev_l[:, 1:]), dq, D, anc)
    return bound, poses, links


class _LinkBounds:
    """The motion bound of the module doc restricted to one link's points and to the joints that
    move them: for link l and a joint set ``Jm``, ``sum_(j in Jm) |dq_j| r_lj + 2 L_m D(1)`` with
    ``r_lj`` link l's lever about joint j at the segment's ends, ``L_m = sum_(j in Jm) |dq_j|`` and
    ``D(1)`` the whole robot's displacement bound (a lever changes by at most twice the largest
    displacement, whichever joints cause it). Every point of link l moves at most that far along the
    segment by the joints of Jm (the other joints held), which bounds

    - its world motion, with Jm the joints that move link l (`Robot.moved_by`);
    - its motion relative to a link a whose moving joints are all among link l's (an ancestor, or a
      link fixed to one): Jm is then l's joints that do not move a, since the common ones move both
      links as one rigid body.

    Args:
        lev: ``(B, T-1, L, n)`` levers (max over both ends; 1 for a prismatic joint, 0 where j does
            not move l).
        dq: ``(B, T-1, n)`` |joint steps|; D: ``(B, T-1)`` the global displacement bound D(1).
        anc: ``(L, n)`` bool, link moved by joint.
    """

    def __init__(self, lev, dq, D, anc) -> None:
        self.lev, self.dq, self.D, self.anc = lev, dq, D, anc

    def select(self, idx: np.ndarray) -> "_LinkBounds":
        """The bounds of segments ``idx`` of the first trajectory, as ``(len(idx), 1)`` segments."""
        return _LinkBounds(self.lev[0, idx][:, None], self.dq[0, idx][:, None], self.D[0, idx][:, None], self.anc)

    def bounds(self, links, joints: np.ndarray) -> np.ndarray:
        """``(B, T-1, Q)`` path-length bounds of the points of ``links (Q,)``, each moved by its row
        of the ``(Q, n)`` bool ``joints``."""
        dqm = self.dq[:, :, None, :] * joints  # (B, T-1, Q, n)
        with np.errstate(over="ignore", invalid="ignore"):
            lev = self.lev[:, :, np.asarray(links, dtype=np.int64)]  # (B, T-1, Q, n)
            return (dqm * lev).sum(-1) + 2 * dqm.sum(-1) * self.D[..., None]

    def world(self, links) -> np.ndarray:
        """``(B, T-1, Q)``: the world motion bounds of ``links (Q,)``."""
        return self.bounds(links, self.anc[np.asarray(links, dtype=np.int64)])

    def relative(self, pairs) -> np.ndarray:
        """``(B, T-1, Q)`` bounds on the motion of one link's points relative to the other link of
        each of ``pairs (Q, 2)``; inf where neither link's moving joints are among the other's."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        a, b = self.anc[pairs[:, 0]], self.anc[pairs[:, 1]]  # (Q, n)
        a_in_b = ~(a & ~b).any(-1)  # a's joints are among b's: b's points move by b's other joints
        b_in_a = ~(b & ~a).any(-1)
        link = np.where(a_in_b, pairs[:, 1], pairs[:, 0])
        joints = np.where(a_in_b[:, None], b & ~a, a & ~b)
        out = self.bounds(link, joints)
        return np.where(a_in_b | b_in_a, out, np.inf)


def _allowed_set(allowed):
    """A set of frozenset name pairs from pairs ``(a, b)`` or a MoveIt ACM ``(entry_names, matrix)``."""
    out = set()
    if allowed is None:
        return out
    if isinstance(allowed, tuple) and len(allowed) == 2 and isinstance(allowed[1], np.ndarray):
        names, matrix = list(allowed[0]), np.asarray(allowed[1], dtype=bool)
        if matrix.shape != (len(names), len(names)):
            raise ValueError(f"allowed: expected an ({len(names)}, {len(names)}) matrix for {len(names)} "
                             f"entry names, received shape {matrix.shape}")
        return {frozenset((names[i], names[j])) for i, j in zip(*np.nonzero(matrix)) if i != j}
    for i, pair in enumerate(allowed):
        pair = tuple(pair) if isinstance(pair, (tuple, list, frozenset, set)) else (pair,)
        if len(pair) != 2 or not all(isinstance(x, str) for x in pair):
            raise ValueError(f"allowed[{i}]: expected a pair of names (str, str), received {pair!r}")
        out.add(frozenset(pair))
    return out


def _check_q(robot, q, name: str) -> Tensor:
    if not isinstance(q, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor (..., {robot.n}), received {type(q).__name__}")
    if not q.is_floating_point():
        raise TypeError(f"{name}: expected a floating dtype, received {q.dtype}")
    if q.dim() == 0 or q.shape[-1] != robot.n:
        raise ValueError(f"{name}: expected shape (..., {robot.n}), received {tuple(q.shape)}")
    if not bool(torch.isfinite(q).all()):
        raise ValueError(f"{name}: expected finite values, received NaN or Inf")
    if q.dtype != robot.dtype or q.device != robot.device:
        raise TypeError(f"{name}: expected {robot.dtype} on {robot.device} like the robot, received "
                        f"{q.dtype} on {q.device} (use robot.to({name}.dtype))")
    return q
