"""Initial trajectories (seeds) of the SCO: the straight line and via-point seeds scored on the
problem's own scene.

A via-point seed is the piecewise-linear path start -> via -> goal (the via point at the middle
waypoint). Candidates are drawn around the middle of the straight line, per joint with a standard
deviation of a fraction of the joint range (three scales, so that both small detours and large
re-configurations are tried), and, when a collision model and a world are given, ranked by the
penetration of the sphere model along the path (one batched `CollisionModel.rows` call for all
candidates of all problems): a seed that collides less needs fewer QPs to become feasible (on
MBM, 44 of 45 straight lines collided, and random via points validated 12% of the time).

The candidates of a problem are drawn from its own generator, seeded by `seed` and the bytes of
its start and goal, so a problem's seeds never depend on the other problems of its batch or on
its position in the batch. The ranking uses only the problem's own scene.
"""
from __future__ import annotations

import zlib

import numpy as np
import torch
from torch import Tensor

from torchtraj.collision.base import CollisionModel
from torchtraj.collision.world import World
from torchtraj.optim.problem import Problem

__all__ = ["problem_generators", "via_point_paths", "via_point_seeds", "penetration"]

_SCALES = (0.15, 0.3, 0.5)  # std of the via-point draw, as fractions of each joint's range
_UNBOUNDED_RANGE = 2 * np.pi  # the range used for a joint without finite limits


def problem_generators(problem: Problem, seed: int, salt: int = 0) -> list:
    """One numpy `Generator` per problem, seeded by (seed, salt, crc32 of its start and goal bytes)."""
    start = problem.start.detach().to("cpu", torch.float64).numpy()
    end = (problem.goal if problem.goal is not None else problem.pose_goal.position).detach().to("cpu", torch.float64).numpy()
    return [np.random.default_rng([int(seed) & 0xFFFFFFFF, int(salt) & 0xFFFFFFFF,
                                   zlib.crc32(start[b].tobytes() + end[b].tobytes())])
            for b in range(problem.batch_size)]


def via_point_paths(problem: Problem, via: Tensor) -> Tensor:
    """``(B, M, T, n)`` paths start -> via -> end for via points ``via (B, M, n)``.

    The end is the joint goal, or the start for a pose goal (as `Problem.straight_line`).
    """
    base = problem.straight_line()  # (B, T, n)
    B, T, n = base.shape
    s = torch.linspace(0, 1, T, dtype=base.dtype, device=base.device)[None, None, :, None]
    w = 1 - (2 * s - 1).abs()  # (1, 1, T, 1): hat function, 0 at the ends, 1 in the middle
    mid = 0.5 * (base[:, 0] + base[:, -1])  # (B, n)
    return base[:, None] + w * (via - mid[:, None])[:, :, None, :]


def penetration(model: CollisionModel, world: World, traj: Tensor, d_safe: float) -> Tensor:
    """``(B,)`` sum over waypoints and pairs of ``max(0, d_safe - sd)`` on the model (no Jacobian use)."""
    B = traj.shape[0]
    rows = model.rows(traj, world, d_max=d_safe, continuous=False, self_collision=True)
    out = torch.zeros(B, dtype=traj.dtype, device=traj.device)
    if len(rows):
        out.index_add_(0, rows.batch, (d_safe - rows.sd).clamp(min=0))
    return out


def via_point_seeds(problem: Problem, k: int, seed: int = 0, salt: int = 0, candidates: int = 16,
                    model: CollisionModel | None = None, d_safe: float = 0.01, length_weight: float = 0.0) -> Tensor:
    """``(B, k, T, n)`` via-point seeds per problem (module docstring).

    Args:
        problem: the batch of problems (its world is the scene the seeds are scored in).
        k: seeds per problem.
        seed, salt: the draw of a problem depends on (seed, salt, its start and goal) only; use a
            different salt for each round of seeds of the same problems.
        candidates: via points drawn per problem (>= k); the k least penetrating are kept
            (without a model or world: the first k drawn).
        model: the `CollisionModel` that ranks the candidates, or None.
        d_safe: the margin of the penetration score (m).
        length_weight: added to the penetration score per radian of the path's joint-space length
            beyond the straight line's (m/rad; 0: penetration only). The least penetrating via points
            are mostly the largest detours.
    """
    if k < 1:
        raise ValueError(f"k: expected an int >= 1, got {k!r}")
    if not (np.isfinite(length_weight) and length_weight >= 0):
        raise ValueError(f"length_weight: expected a finite number >= 0, got {length_weight!r}")
    M = max(int(candidates), k) if model is not None and problem.world is not None else k
    robot = problem.robot
    lo, hi = robot.lower.detach().double().cpu().numpy(), robot.upper.detach().double().cpu().numpy()
    span = np.where(np.isfinite(hi - lo), hi - lo, _UNBOUNDED_RANGE)
    base = problem.straight_line()
    mid = (0.5 * (base[:, 0] + base[:, -1])).detach().double().cpu().numpy()  # (B, n)
    B, n = mid.shape
    scales = np.array([_SCALES[m % len(_SCALES)] for m in range(M)])[:, None]  # (M, 1)
    via = np.stack([np.clip(mid[b] + scales * span * g.standard_normal((M, n)), lo, hi)
                    for b, g in enumerate(problem_generators(problem, seed, salt))])  # (B, M, n)
    via = torch.as_tensor(via).to(base)
    paths = via_point_paths(problem, via)  # (B, M, T, n)
    if M == k:
        return paths
    T = paths.shape[2]
    world = problem.world[torch.arange(B, device=base.device).repeat_interleave(M)]
    with torch.no_grad():
        score = penetration(model, world, paths.reshape(B * M, T, n), d_safe).reshape(B, M)
        if length_weight:
            excess = paths.diff(dim=2).norm(dim=-1).sum(-1) - base.diff(dim=1).norm(dim=-1).sum(-1)[:, None]  # (B, M)
            score = score + length_weight * excess
    order = torch.argsort(score, dim=1, stable=True)[:, :k]  # (B, k)
    return torch.gather(paths, 1, order[:, :, None, None].expand(B, k, T, n))
