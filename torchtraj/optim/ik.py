"""Batched inverse kinematics: Levenberg-Marquardt on the batched geometric Jacobian.

Notation: B targets, R restarts per target, M = B * R seeds, n joints, m = 3 (position) or 6
(position and orientation) task rows.

For every seed at once (one FK and one link Jacobian per iteration for all M):

    e  = [p* - p ;  w * log(R* R^T)]                 (M, m)  world-frame task error
    J  = [J_v ; w * J_w]                             (M, m, n) rows of `Robot.link_jacobian`
    dq = J^T (J J^T + lam I)^-1 e                    damped least squares (Wampler 1986; LM's step)
    q' = clamp(q + dq, lower, upper)                 joint limits by projection

With the world-frame rotation error log(R* R^T), d/dq of it is the angular Jacobian J_w to first
order, so the same step serves both parts (Buss, "Introduction to inverse kinematics with
Jacobian transpose, pseudoinverse and damped least squares methods", 2004). Levenberg-Marquardt's
rule sets the damping per seed: a step that lowers |e| is kept and lam shrinks (x 0.5); one
that does not is dropped and lam grows (x 4), so far seeds take gradient-like steps and near ones
Gauss-Newton steps (quadratic convergence near a solution, as a plain pseudoinverse would not be
near singularities).

Seeds: the given seed configuration (e.g. the start) first, then uniform samples within the
joint limits drawn from ``generator`` (deterministic for a seeded generator). Solutions within the
target's tolerances, within the limits, and (with ``world``) collision-free by the exact
validator are kept; distinct ones (joint distance > ``distinct``) are returned per target, those
converged to machine precision first, each group nearest to the seed configuration first.
Iterations stop when every target has ``num_solutions`` converged seeds or no seed still moving.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from pytorch_kinematics.transforms import matrix_to_quaternion, quaternion_to_matrix
from torch import Tensor

from torchtraj.collision.validate import validate_states
from torchtraj.collision.world import World
from torchtraj.optim.problem import PoseTarget, Problem
from torchtraj.optim.seeds import penetration

__all__ = ["IKResult", "solve_ik", "GoalCandidates", "goal_candidates", "nearest_turn", "SEED_CANDIDATES"]

# the candidates of `goal_candidates` that a planner's seeds go to (the nearest and the least
# penetrating): each gets the seeds a joint goal would (straight line, via points, roadmap)
SEED_CANDIDATES = 2


@dataclass
class IKResult:
    """Solutions of a batch of IK targets (batch first).

    Attributes:
        q: ``(B, S, n)`` solutions per target, best first (rows past ``count`` repeat the best
            attempt, flagged False in ``valid``).
        valid: ``(B, S)`` bool: that solution reaches the target within its tolerances, lies in the
            joint limits and (with a world) is collision-free.
        position_error: ``(B, S)`` m.   orientation_error: ``(B, S)`` rad.
        success: ``(B,)`` bool: at least one valid solution.
        count: ``(B,)`` long: number of valid distinct solutions.
        iterations: LM iterations run (summed over the rounds).
    """

    q: Tensor
    valid: Tensor
    position_error: Tensor
    orientation_error: Tensor
    success: Tensor
    count: Tensor
    iterations: int

    @property
    def best(self) -> Tensor:
        """``(B, n)``: the first solution of each target."""
        return self.q[:, 0]


def _rotation_log(R: Tensor) -> Tensor:
    """``(..., 3)`` rotation vector of ``R (..., 3, 3)`` through its unit quaternion: angle
    2 atan2(|v|, w) with w >= 0, robust at 0 and pi (pk 0.10's matrix_to_axis_angle was found 2 pi
    off on 21% of random rotations above 1.6 rad; matrix_to_quaternion round-trips to 1e-15)."""
    q = matrix_to_quaternion(R)  # (..., 4) w, x, y, z
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, q[..., :1])
    scale = torch.where(s > 1e-12, angle / s.clamp(min=1e-12), torch.full_like(s, 2.0))
    return v * scale


def _errors(robot, li: int, q: Tensor, pos: Tensor, Rg: Tensor | None, w: float):
    """Task error ``(M, m)``, Jacobian ``(M, m, n)``, position and angle errors ``(M,)``."""
    T, J = robot.link_pose_and_jacobian(q, li)  # (M, 4, 4), (M, 6, n)
    e_p = pos - T[:, :3, 3]  # (M, 3)
    if Rg is None:
        return e_p, J[:, :3], e_p.norm(dim=-1), torch.zeros_like(e_p[:, 0])
    e_r = _rotation_log(Rg @ T[:, :3, :3].transpose(-1, -2))  # (M, 3) world frame
    return torch.cat([e_p, w * e_r], -1), torch.cat([J[:, :3], w * J[:, 3:]], 1), e_p.norm(dim=-1), e_r.norm(dim=-1)


def _lm(robot, li, q, pos, Rg, rot_weight, damping, max_iters, R, num_solutions):
    """LM iterations on the seeds ``q (M, n)`` (R consecutive seeds per target); returns the final
    q, position and angle errors ``(M,)`` and the iterations run."""
    M = q.shape[0]
    lam = torch.full((M,), float(damping), dtype=q.dtype, device=q.device)  # (M,)
    eye = torch.eye(6 if Rg is not None else 3, dtype=q.dtype, device=q.device)
    it = 0
    with torch.no_grad():
        e, J, ep, er = _errors(robot, li, q, pos, Rg, rot_weight)
        cost = (e * e).sum(-1)  # (M,)
        frozen = torch.zeros(M // R, dtype=torch.bool, device=q.device)  # targets done earlier
        for it in range(1, max_iters + 1):
            A = J @ J.transpose(-1, -2) + lam[:, None, None] * eye  # (M, m, m)
            dq = (J.transpose(-1, -2) @ torch.linalg.solve(A, e[..., None]))[..., 0]  # (M, n)
            q_new = robot.clamp_to_limits(q + dq)
            e2, J2, ep2, er2 = _errors(robot, li, q_new, pos, Rg, rot_weight)
            cost2 = (e2 * e2).sum(-1)
            better = (cost2 < cost) & ~frozen.repeat_interleave(R)  # (M,)
            b = better[:, None]
            q, e, ep, er, cost = torch.where(b, q_new, q), torch.where(b, e2, e), torch.where(better, ep2, ep), \
                torch.where(better, er2, er), torch.where(better, cost2, cost)
            J = torch.where(better[:, None, None], J2, J)
            lam = torch.where(better, lam * 0.5, lam * 4.0).clamp(1e-12, 1e6)
            # a target is done once S of its seeds converged to machine level, or none is still
            # moving (LM damping at its cap: stuck at a limit or a local minimum); a done target's
            # seeds are frozen, so a target's result never depends on its batch-mates (how long
            # they take); the loop stops once every target is done
            conv = ((ep < 1e-10) & (er < 1e-9)).reshape(-1, R)
            moving = (~conv & (lam < 1e6).reshape(-1, R)).any(1)
            done = (conv.sum(1) >= num_solutions) | ~moving  # (M / R,)
            if bool(done.all()):
                break
            frozen = done | frozen
    return q, ep, er, it


def solve_ik(robot, target: PoseTarget, num_solutions: int = 4, restarts: int = 16, seed_q: Tensor | None = None,
             world: World | None = None, generator: torch.Generator | None = None, max_iters: int = 200,
             damping: float = 1e-3, rot_weight: float = 0.5, distinct: float = 1e-2, rounds: int = 3,
             near: float = 0.0, spread: float = 0.5) -> IKResult:
    """Several IK solutions per target, by LM from seeded random restarts (see the module doc).

    Args:
        robot: a `torchtraj.Robot`; the computation runs in its dtype and device.
        target: a `PoseTarget` (B targets; its tolerances decide success).
        num_solutions: S, solutions returned per target.
        restarts: R, seeds per target (>= 1; the first is ``seed_q`` when given).
        seed_q: optional ``(B, n)`` configuration to start from and to rank by (e.g. the start).
        world: optional `World` (batch 1 or B): solutions must be collision-free (obstacles and
            self-collision, the exact fcl validator); colliding ones are rejected.
        generator: a `torch.Generator` for the random seeds (CPU), or a list of B of them, one
            per target (then a target's solutions depend on its own generator only, never on its
            batch-mates); results are deterministic for seeded generators.
        max_iters: LM iterations.
        damping: initial LM damping lam (m^2).
        rot_weight: metres per radian in the task error.
        distinct: joint-space distance below which two solutions count as one.
        rounds: targets left without a valid solution (e.g. every converged seed in collision) get
            up to ``rounds - 1`` more rounds of ``restarts`` fresh random seeds.
        near: share of the random restarts drawn around ``seed_q`` (normal, ``spread`` rad per
            joint, clamped to the limits) instead of uniformly within the limits (0: all uniform;
            needs ``seed_q``). LM from a nearby seed tends to the solutions of the seed's own IK
            branch and near it on the self-motion manifold of a redundant arm, which uniform seeds
            reach rarely (on the 8-joint Fetch the uniform restarts' solutions were 2.8-6.9 rad
            from the start where a valid one 1.7 rad away existed).
        spread: the standard deviation (rad, or m for prismatic joints) of the near restarts.

    Returns:
        an `IKResult`.

    Raises:
        TypeError / ValueError: bad arguments (named).
    """
    if not isinstance(target, PoseTarget):
        raise TypeError(f"target: expected a PoseTarget, received {type(target).__name__}")
    for name, v, lo in (("num_solutions", num_solutions, 1), ("restarts", restarts, 1), ("max_iters", max_iters, 0),
                        ("rounds", rounds, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"{name}: expected an int >= {lo}, received {v!r}")
    if isinstance(near, bool) or not isinstance(near, (int, float)) or not 0 <= near <= 1:
        raise ValueError(f"near: expected a number in [0, 1], received {near!r}")
    for name, v in (("damping", damping), ("rot_weight", rot_weight), ("distinct", distinct), ("spread", spread)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name}: expected a finite number > 0, received {v!r}")
    li = target.check(robot)
    B, n, R = target.batch_size, robot.n, restarts
    if isinstance(generator, (list, tuple)) and (len(generator) != B or not all(isinstance(g, torch.Generator) for g in generator)):
        raise ValueError(f"generator: expected a torch.Generator or a list of B = {B} of them, received "
                         f"{len(generator)} items")
    dt, dev = robot.dtype, robot.device
    if seed_q is not None:
        seed_q = robot.check_q(seed_q, "seed_q")
        if seed_q.shape != (B, n):
            raise ValueError(f"seed_q: expected shape ({B}, {n}), received {tuple(seed_q.shape)}")
    if world is not None:
        if not isinstance(world, World):
            raise TypeError(f"world: expected a torchtraj World or None, received {type(world).__name__}")
        if world.batch_size not in (1, B):
            raise ValueError(f"world: expected batch_size 1 or B = {B}, received {world.batch_size}")
    pos_all = target.position.to(dtype=dt, device=dev)  # (B, 3)
    Rg_all = None if target.quaternion is None else quaternion_to_matrix(target.quaternion.to(dtype=dt, device=dev))
    w_all = None
    if world is not None:
        w_all = world.to(dtype=dt, device=dev)
        w_all = w_all.expand(B) if w_all.batch_size == 1 and B > 1 else w_all
    qs, oks, eps, ers, it = [], [], [], [], 0
    todo = torch.arange(B, device=dev)  # targets still without a valid solution
    for rnd in range(rounds):
        if isinstance(generator, (list, tuple)):  # one generator per target: independent draws
            q0 = torch.stack([robot.random_configurations(R, generator=g) for g in generator]).to(dev)
        else:
            q0 = robot.random_configurations(B * R, generator=generator).to(dev).reshape(B, R, n)
        k_near = int(round(near * (R - 1))) if seed_q is not None else 0
        if k_near:  # restarts 1..k_near around the seed configuration (drawn per target likewise)
            gens = generator if isinstance(generator, (list, tuple)) else [generator]
            z = torch.stack([torch.randn(len(q0) // len(gens), k_near, n, generator=g, dtype=dt) for g in gens])
            q0[:, 1: 1 + k_near] = robot.clamp_to_limits(seed_q.detach()[:, None] + spread * z.reshape(B, k_near, n).to(dev))
        if rnd == 0 and seed_q is not None:
            q0[:, 0] = seed_q.detach()
        sel = todo.repeat_interleave(R)  # (M,) target of each seed of this round
        q, ep, er, k = _lm(robot, li, robot.clamp_to_limits(q0[todo].reshape(-1, n)), pos_all[sel],
                           None if Rg_all is None else Rg_all[sel], rot_weight, damping, max_iters, R, num_solutions)
        it += k
        ok = (ep <= target.position_tolerance) & (er <= target.orientation_tolerance) & robot.within_limits(q)
        if w_all is not None and bool(ok.any()):
            ok = ok & validate_states(robot, w_all[sel], q).to(ok.device)
        full = lambda x, fill: torch.full((B, R, *x.shape[1:]), fill, dtype=x.dtype, device=dev).index_copy_(  # noqa: E731
            0, todo, x.reshape(len(todo), R, *x.shape[1:]))
        qs.append(full(q, 0.0) if rnd else q.reshape(B, R, n))
        oks.append(full(ok, False))
        eps.append(full(ep, math.inf))
        ers.append(full(er, math.inf))
        todo = todo[~ok.reshape(len(todo), R).any(1)]
        if len(todo) == 0:
            break
    q = torch.cat(qs, 1).reshape(-1, n)  # (B * R * rounds run, n)
    ok, ep, er = torch.cat(oks, 1).reshape(-1), torch.cat(eps, 1).reshape(-1), torch.cat(ers, 1).reshape(-1)
    R = len(qs) * R
    # per target: valid solutions first (nearest to the seed configuration), then distinct ones
    q3, ok3 = q.reshape(B, R, n), ok.reshape(B, R)
    ep3, er3 = ep.reshape(B, R), er.reshape(B, R)
    ref = seed_q if seed_q is not None else q3[:, 0]
    dist = (q3 - ref[:, None]).norm(dim=-1)  # (B, R)
    conv3 = ((ep3 < 1e-10) & (er3 < 1e-9))
    # valid and converged to machine level first, then valid within tolerance, each nearest to the
    # seed configuration first; invalid ones ranked by their error
    score = torch.where(ok3, dist + 1e3 * (~conv3).to(dist.dtype), 1e6 + ep3 + er3)
    order = score.argsort(dim=1, stable=True)
    S = num_solutions
    out_q = torch.empty(B, S, n, dtype=dt, device=dev)
    out_ok = torch.zeros(B, S, dtype=torch.bool, device=dev)
    out_ep = torch.empty(B, S, dtype=dt, device=dev)
    out_er = torch.empty(B, S, dtype=dt, device=dev)
    count = torch.zeros(B, dtype=torch.long)
    for b in range(B):
        kept = []
        for r in order[b].tolist():
            if not ok3[b, r]:
                break
            if all(float((q3[b, r] - q3[b, k]).norm()) > distinct for k in kept):
                kept.append(r)
            if len(kept) == S:
                break
        count[b] = len(kept)
        fill = kept + [int(order[b, 0])] * (S - len(kept))
        out_q[b], out_ep[b], out_er[b] = q3[b, fill], ep3[b, fill], er3[b, fill]
        out_ok[b, : len(kept)] = True
    return IKResult(out_q, out_ok, out_ep, out_er, count.to(dev) > 0, count.to(dev), it)


def nearest_turn(robot, q: Tensor, ref: Tensor) -> Tensor:
    """``q`` with each revolute joint turned by the multiple of 2 pi that brings it nearest to
    ``ref`` (broadcast against q) while staying within the joint limits.

    A revolute joint at q_k + 2 pi m puts every link where q_k does, so poses, collisions and IK
    validity are unchanged; on joints with ranges wider than 2 pi (the UR5's +-2 pi) random IK
    restarts land a turn away from the start about half the time, and the seed's straight line
    then sweeps a full extra turn through the scene.
    """
    rev = robot.revolute.to(q.device)  # (n,)
    lo, hi = robot.lower.to(q), robot.upper.to(q)  # (n,)
    two_pi = 2 * math.pi
    shifted = q - two_pi * torch.round((q - ref) / two_pi)  # nearest turn, limits ignored
    # step back toward q by whole turns until inside the limits (at most the turns moved)
    for _ in range(4):
        shifted = torch.where(shifted > hi + 1e-9, shifted - two_pi, shifted)
        shifted = torch.where(shifted < lo - 1e-9, shifted + two_pi, shifted)
    inside = (shifted >= lo - 1e-9) & (shifted <= hi + 1e-9)
    return torch.where(rev & inside, shifted, q)


@dataclass
class GoalCandidates:
    """Goal configurations of a batch of pose targets for a planner's seeds (batch first).

    Attributes:
        q: ``(B, S, n)`` candidates, the most promising first (rows past ``count`` repeat the first).
        count: ``(B,)`` long: distinct valid candidates (0: none valid, ``q[:, 0]`` is the best attempt).
        score: ``(B, S)`` straight-line penetration of the sphere model from the start (m; 0 without a model).
    """

    q: Tensor
    count: Tensor
    score: Tensor


def goal_candidates(robot, target: PoseTarget, start: Tensor, world: World | None = None, num: int = 4,
                    model=None, d_safe: float = 0.01, n_steps: int = 12, restarts: int = 32, distinct: float = 0.5,
                    generator: torch.Generator | None = None, near: float = 0.5) -> GoalCandidates:
    """Several distinct collision-free IK solutions per target, ranked as goals of seed trajectories.

    A redundant arm reaches a pose on a continuum of configurations (for 7 joints and a full pose,
    a one-dimensional self-motion manifold per IK branch), and in clutter the configuration nearest
    to the start is often behind an obstacle as seen from the start. So: ``num`` solutions at
    least ``distinct`` rad apart in joint space (different branches, or far along one), from
    ``restarts`` LM seeds per target (`solve_ik`, the start first, a share ``near`` of the others
    around the start: solutions a short motion away), ranked by two measures of a seed's promise:

    1. the nearest to the start in joint space: the shortest motion (what the smoothness cost
       measures), and the goal a planner given the start would look for first;
    2. the one whose straight line start -> solution runs least deep through the scene under the
       sphere ``model`` (`torchtraj.optim.seeds.penetration`, the score that ranks via-point
       seeds: a seed that collides less needs fewer QPs to become feasible), among the others;
    3. the rest by distance to the start.

    The first two are the candidates a planner should spend most starts on (`Planner` cycles
    its seeds over them); far candidates (other IK branches, 3-7 rad away on the Fetch) come after.

    Args:
        robot, target, start ``(B, n)``, world: as `solve_ik` (start is its ``seed_q``).
        num: S candidates kept per target.   model, d_safe: the `CollisionModel` (or None) and
        margin of the score.   n_steps: waypoints of the scored straight line.
        restarts, distinct, generator, near: passed to `solve_ik`.
    """
    ik = solve_ik(robot, target, num_solutions=num, restarts=restarts, seed_q=start, world=world,
                  generator=generator, distinct=distinct, near=near)
    B, S, n = ik.q.shape
    ik.q = nearest_turn(robot, ik.q, start[:, None])  # same poses (and validity), shorter lines
    dist = (ik.q - start[:, None]).norm(dim=-1)  # (B, S)
    score = torch.zeros_like(dist)
    if model is not None and world is not None:
        w = world.to(dtype=start.dtype, device=start.device)
        w = w.expand(B) if w.batch_size == 1 and B > 1 else w
        rep = torch.arange(B, device=start.device).repeat_interleave(S)  # (B*S,)
        lines = Problem(robot, start[rep], ik.q.reshape(B * S, n), None, w[rep], n_steps).straight_line()
        score = penetration(model, w[rep], lines, d_safe).reshape(B, S)  # (B, S)
    # valid candidates: the nearest, then the least penetrating of the others, then by distance;
    # the invalid fill (repeats of the best attempt) last
    inf = torch.full_like(dist, math.inf)
    key = torch.where(ik.valid, dist, inf)  # (B, S)
    first = key.argmin(dim=1)  # (B,)
    rest = torch.where(ik.valid, score + 1e-6 * dist, inf).scatter(1, first[:, None], math.inf)
    second = rest.argmin(dim=1)  # (B,)
    rank = key.clone()
    rank.scatter_(1, second[:, None], -1.0)
    rank.scatter_(1, first[:, None], -2.0)
    order = rank.argsort(dim=1, stable=True)  # (B, S)
    q = torch.gather(ik.q, 1, order[..., None].expand(B, S, n))
    sc = torch.gather(score, 1, order)
    c = ik.count.clamp(min=1)
    fill = torch.arange(S, device=q.device)[None] >= c[:, None]  # (B, S)
    q = torch.where(fill[..., None], q[:, :1], q)
    return GoalCandidates(q, ik.count, torch.where(fill, sc[:, :1], sc))
