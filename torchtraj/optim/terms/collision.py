"""TrajOpt's collision term on top of a `CollisionModel` (torchtraj.collision)."""
from __future__ import annotations

import torch
from torch import Tensor

from torchtraj.optim.problem import Problem
from torchtraj.optim.terms.base import Rows, Term

__all__ = ["Collision"]


class Collision(Term):
    """TrajOpt's collision term: the hinge `d_safe - sd <= 0` for every pair within `d_safe + d_check`.

    Args:
        model: a `CollisionModel` (`torchtraj.collision.make_collision_model(robot, "spheres" | "fcl")`).
        d_safe: safety distance (m).
        d_check: pairs farther than `d_safe + d_check` are left out of the problem.
        continuous: also rows for the swept volume between consecutive waypoints.
        constraint: a constraint (penalty escalated) or TrajOpt's hinge cost with `coeff`.
        coeff: penalty multiplier.
        self_collision: include the robot's self-collision pairs.
        d_self: the safety distance of self-collision pairs (a conservative sphere cover makes
            neighbouring links overlap where the meshes do not: give it a negative margin; the
            exact validator still checks the meshes).
        discrete: rows at the waypoints (continuous rows already hold both end poses).
        substeps: continuous rows are computed on each segment cut into this many pieces
            (see `_segment_rows`), one row per (segment, link, other) kept.
    """

    def __init__(self, model, d_safe: float = 0.01, d_check: float = 0.04, continuous: bool = True,
                 constraint: bool = True, coeff: float = 20.0, self_collision: bool = True, discrete: bool = True,
                 d_self: float = 0.0, substeps: int = 4):
        super().__init__("ineq", constraint=constraint, coeff=coeff)
        if not (d_safe >= 0 and d_check >= 0):
            raise ValueError(f"d_safe and d_check must be >= 0, got {d_safe}, {d_check}")
        if not (continuous or discrete):
            raise ValueError("Collision: at least one of continuous and discrete must be True")
        self.model = model
        self.d_safe = float(d_safe)
        self.d_check = float(d_check)
        self.continuous = bool(continuous)
        self.discrete = bool(discrete)
        self.self_collision = bool(self_collision)
        self.d_self = float(d_self)
        if not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps: expected an int >= 1, got {substeps!r}")
        self.substeps = substeps

    def _margin(self, part) -> Tensor:
        """(R,) the safety distance of each row: d_safe for obstacles, d_self for self pairs."""
        return torch.where(part.other < 0, self.d_self, self.d_safe).to(part.sd)

    def _fine(self, traj: Tensor) -> Tensor:
        """`(B, (T-1)k + 1, n)`: each segment cut into k = substeps pieces (differentiable)."""
        k = self.substeps
        if k == 1:
            return traj
        B, T, n = traj.shape
        s = torch.arange(k, dtype=traj.dtype, device=traj.device) / k  # (k,)
        fine = traj[:, :-1, None] * (1 - s)[:, None] + traj[:, 1:, None] * s[:, None]  # (B, T-1, k, n)
        return torch.cat([fine.reshape(B, (T - 1) * k, n), traj[:, -1:]], 1)

    def _segment_rows(self, traj: Tensor, world):
        """Continuous rows of the sub-segments, mapped onto the segments' waypoints (t, t+1) and
        reduced to the closest sub-segment of each (segment, link, other) pair.

        A swept volume between two waypoints is the hull of the two poses (TrajOpt); a joint-space
        segment moves link points along arcs, which leave that hull by the sagitta of the arc (cm
        for a large step). Cutting each segment into `substeps` pieces shrinks that error by
        substeps**2; a sub-segment point `(1 - s) q_t + s q_{t+1}` splits its Jacobian by (1 - s, s).
        """
        k = self.substeps
        fine = self._fine(traj)
        part = self.model.rows(fine, world, max(self.d_safe, self.d_self) + self.d_check, continuous=True,
                               self_collision=self.self_collision)
        if k == 1 or len(part) == 0:
            return part, part.time, part.jac
        j = part.time  # fine segment index (R,)
        t = torch.div(j, k, rounding_mode="floor")
        s0 = ((j - t * k).to(part.sd) / k)[:, None]  # (R, 1) position of fine point j in segment t
        s1 = ((j + 1 - t * k).to(part.sd) / k)[:, None]  # (R, 1) of fine point j + 1 (in (0, 1])
        J0, J1 = part.jac[:, 0], part.jac[:, 1]  # (R, n) each
        jac = torch.stack([J0 * (1 - s0) + J1 * (1 - s1), J0 * s0 + J1 * s1], 1)  # (R, 2, n) on q_t, q_{t+1}
        # keep the closest sub-segment of each (batch, segment, link, other)
        key = torch.stack([part.batch, t, part.link, part.other], 1)  # (R, 4)
        order = torch.argsort(part.sd, stable=True)
        _, group = torch.unique(key[order], dim=0, return_inverse=True)
        first = torch.full((int(group.max()) + 1,), len(order), dtype=torch.long, device=order.device)
        first = first.scatter_reduce(0, group, torch.arange(len(order), device=order.device), reduce="amin")
        keep = order[first]
        return part.select(keep), t[keep], jac[keep]

    def _endpoint_margins(self, traj: Tensor, problem: Problem, part, t: Tensor, margin: Tensor) -> Tensor:
        """Relax the margin of rows on the first and last segment to the clearance of the fixed
        start (and joint goal) pose of the same pair.

        A swept volume holds its end poses: when a fixed end pose is itself closer than d_safe to
        something (a conservative sphere cover puts some MotionBenchMaker goals in contact), no
        trajectory satisfies the row, and the penalty would only distort the path. Such rows ask
        for the clearance the end pose has instead. The relaxed margins are data, not
        differentiated.
        """
        B, T, _ = traj.shape
        L = problem.robot.num_links
        fixed = [(0, 0)] + ([(T - 1, T - 2)] if problem.fixed_end else [])  # (waypoint, its segment)
        on = [(t == seg) for _, seg in fixed]
        if not any(bool(o.any()) for o in on):
            return margin
        # one query for both end poses: waypoint index 0 = start, 1 = goal
        ends = self.model.rows(traj[:, [wp for wp, _ in fixed]], problem.world, float(margin.max()) + 1e-9,
                               continuous=False, self_collision=self.self_collision)
        if len(ends) == 0:
            return margin
        K = int(problem.world.num_slots)
        table = torch.full((len(fixed), B, L, L + K), float("inf"), dtype=margin.dtype, device=margin.device)
        table[ends.time, ends.batch, ends.link, ends.other + L] = ends.sd.to(margin)
        for i, o in enumerate(on):
            cap = table[i, part.batch, part.link, part.other + L]  # (R,)
            margin = torch.where(o, torch.minimum(margin, cap), margin)
        return margin

    def linearize(self, traj: Tensor, problem: Problem) -> Rows:
        n = traj.shape[-1]
        if problem.world is None:
            z = traj.new_zeros(0)
            return Rows(z.long(), z, z.long().reshape(0, 2), traj.new_zeros(0, 2, n), key=[])
        traj = traj.detach()
        d_max = max(self.d_safe, self.d_self) + self.d_check
        parts, times, jacs, values = [], [], [], []
        if self.discrete:
            p = self.model.rows(traj, problem.world, d_max, continuous=False, self_collision=self.self_collision)
            m = self._margin(p)
            parts.append(("discrete", p, m))
            times.append(torch.stack([p.time, p.time], -1))  # the second block is zero
            jacs.append(p.jac)
            values.append(m - p.sd)
        if self.continuous:
            p, t, jac = self._segment_rows(traj, problem.world)
            m = self._endpoint_margins(traj, problem, p, t, self._margin(p)) if len(p) else self._margin(p)
            parts.append(("continuous", p, m))
            times.append(torch.stack([t, t + 1], -1))
            jacs.append(jac)
            values.append(m - p.sd)
        batch = torch.cat([p.batch for _, p, _ in parts])
        return Rows(batch, torch.cat(values), torch.cat(times), -torch.cat(jacs), key=parts)

    def residuals(self, traj: Tensor, problem: Problem) -> Tensor:
        raise NotImplementedError("Collision has a varying set of rows: use linearize / row_values")

    def select_rows(self, rows: Rows, mask: Tensor) -> Rows:
        idx = torch.nonzero(mask).flatten()
        key, offset = [], 0
        for kind, p, margin in rows.key:
            m = mask[offset : offset + len(p)]
            offset += len(p)
            if bool(m.any()):
                key.append((kind, p.select(m), margin[m]))
        return Rows(rows.batch[idx], rows.value[idx], rows.time[idx], rows.jac[idx], key=key)

    def row_values(self, traj: Tensor, problem: Problem, rows: Rows) -> Tensor:
        if not rows.key:
            return traj.new_zeros(0)
        out = []
        for kind, p, margin in rows.key:
            x = self._fine(traj) if kind == "continuous" else traj
            out.append(margin.to(traj) - self.model.distance(x, problem.world, p))
        return torch.cat(out)
