"""TrajOpt's collision term on top of a `CollisionModel` (torchtraj.collision)."""
from __future__ import annotations

import inspect
from dataclasses import dataclass

import torch
from torch import Tensor

from torchtraj.collision.base import CollisionRows
from torchtraj.optim.problem import Problem
from torchtraj.optim.terms.base import Rows, Term

__all__ = ["Collision", "CollisionTermRows"]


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
            (see `_segment_rows`), one row per (segment, link, other) kept, plus the other
            sub-segments of that pair within `tie` (m) of the closest one.
    """

    def __init__(self, model, d_safe: float = 0.01, d_check: float = 0.04, continuous: bool = True,
                 constraint: bool = True, coeff: float = 20.0, self_collision: bool = True, discrete: bool = True,
                 d_self: float = 0.0, substeps: int = 4, tie: float = 0.0):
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
        if not tie >= 0:
            raise ValueError(f"tie: expected >= 0, got {tie!r}")
        self.tie = float(tie)
        # whether the model takes self pairs' own cut-off (`CollisionModel.rows(d_self_max=...)`);
        # a model that does not gets the larger of the two cut-offs and its rows are filtered here
        try:
            params = inspect.signature(model.rows).parameters
        except (TypeError, ValueError):
            params = {}
        self._own_self_cutoff = "d_self_max" in params
        # whether the model may leave out the sub-segment rows that `_segment_rows` drops
        # (`SphereCollisionModel.rows(run=, run_tie=)`)
        self._runs = "run" in params and "run_tie" in params

    def _rows(self, traj: Tensor, world, continuous: bool, run: int = 1):
        """The model's rows within each pair's own "margin + d_check": obstacle pairs below
        ``d_safe + d_check``, self pairs below ``d_self + d_check``; with ``run`` (continuous rows,
        a model that takes it), the model may leave out the rows that `_segment_rows` drops.

        A row is a hinge ``margin - sd <= 0``; d_check is how far beyond its margin a pair is kept
        in the linearized problem. One cut-off ``max(d_safe, d_self) + d_check`` for both (the
        formulation before) kept self pairs up to ``d_safe - d_self`` (3 cm with the planner's
        defaults) beyond their d_check: inactive hinges that only add QP rows and the work of
        measuring them (about 40% of the self rows on perturbed MotionBenchMaker trajectories).
        """
        d_obst, d_selfm = self.d_safe + self.d_check, self.d_self + self.d_check
        runs = {"run": run, "run_tie": self.tie} if continuous and run > 1 and self._runs else {}
        if not self.self_collision or d_obst == d_selfm:
            return self.model.rows(traj, world, d_obst, continuous=continuous, self_collision=self.self_collision,
                                   **runs)
        if self._own_self_cutoff:
            return self.model.rows(traj, world, d_obst, continuous=continuous, self_collision=True,
                                   d_self_max=d_selfm, **runs)
        part = self.model.rows(traj, world, max(d_obst, d_selfm), continuous=continuous, self_collision=True, **runs)
        cut = torch.where(part.other < 0, d_selfm, d_obst)  # (R,)
        keep = torch.nonzero(part.sd < cut).flatten()
        return part if keep.shape[0] == len(part) else part.select(keep)

    def _margin(self, part) -> Tensor:
        """(R,) the safety distance of each row: d_safe for obstacles, d_self for self pairs."""
        return torch.full_like(part.sd, self.d_safe).masked_fill(part.other < 0, self.d_self)

    def _fine(self, traj: Tensor) -> Tensor:
        """`(B, (T-1)k + 1, n)`: each segment cut into k = substeps pieces (differentiable)."""
        k = self.substeps
        if k == 1:
            return traj
        B, T, n = traj.shape
        s = torch.arange(k, dtype=traj.dtype, device=traj.device) / k  # (k,)
        fine = traj[:, :-1, None] * (1 - s)[:, None] + traj[:, 1:, None] * s[:, None]  # (B, T-1, k, n)
        return torch.cat([fine.reshape(B, (T - 1) * k, n), traj[:, -1:]], 1)

    def _pair_key(self, part, t: Tensor, T: int, world) -> Tensor:
        """(R,) long: one number per (batch, t, link, other) of rows ``part`` at times ``t < T``, equal
        exactly where the four are (a mixed-radix number: `torch.unique` of one column instead of
        rows of four, which sorts lexicographically and costs several times more)."""
        L = int(self.model.robot.num_links)
        span = L + int(world.num_slots)  # other + L in [0, L + K)
        return ((part.batch * T + t) * L + part.link) * span + (part.other + L)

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
        # the model may leave out the rows dropped below (the closest sub-segment of each pair and
        # those within `tie` of it are kept): the same rows in the same order, fewer measured
        part = self._rows(fine, world, continuous=True, run=k)
        if k == 1 or len(part) == 0:
            return part, part.time, part.jac
        j = part.time  # fine segment index (R,)
        t = torch.div(j, k, rounding_mode="floor")
        s0 = ((j - t * k).to(part.sd) / k)[:, None]  # (R, 1) position of fine point j in segment t
        s1 = ((j + 1 - t * k).to(part.sd) / k)[:, None]  # (R, 1) of fine point j + 1 (in (0, 1])
        J0, J1 = part.jac[:, 0], part.jac[:, 1]  # (R, n) each
        jac = torch.stack([J0 * (1 - s0) + J1 * (1 - s1), J0 * s0 + J1 * s1], 1)  # (R, 2, n) on q_t, q_{t+1}
        # keep the closest sub-segment of each (batch, segment, link, other), and every other one
        # within `tie` of it: the pair's swept distance is the min over its sub-segments, a kink
        # where two of them are equally close; a single row there is a model the SCO cannot
        # converge on (its linearization misses the other piece), and the adjoint would miss a
        # constraint of the KKT system. Both rows, each smooth, describe the same feasible set.
        _, group = torch.unique(self._pair_key(part, t, traj.shape[1], world), return_inverse=True)  # (R,)
        best = torch.full((int(group.max()) + 1,), float("inf"), dtype=part.sd.dtype, device=part.sd.device)
        best = best.scatter_reduce(0, group, part.sd, reduce="amin")
        keep = part.sd <= best[group] + self.tie  # (R,)
        # a closest point at a shared fine point (s = 1 on sub-segment j, s = 0 on j + 1, the two
        # sides of a waypoint) is one constraint met twice: the same sphere at the same pose. Keep
        # one: a duplicated row counts its penalty twice and makes the KKT system singular.
        at = torch.where(part.alpha >= 1, j, torch.where(part.alpha <= 0, j + 1, torch.full_like(j, -1)))  # (R,)
        dup = keep & (at >= 0)
        if bool(dup.any()):
            ids = torch.nonzero(dup).flatten()
            _, g2 = torch.unique(self._pair_key(part.select(ids), at[ids], fine.shape[1], world), return_inverse=True)
            first = torch.full((int(g2.max()) + 1,), len(ids), dtype=torch.long, device=ids.device)
            first = first.scatter_reduce(0, g2, torch.arange(len(ids), device=ids.device), reduce="amin")
            drop = torch.ones(len(ids), dtype=torch.bool, device=ids.device)
            drop[first] = False
            keep[ids[drop]] = False
        keep = torch.nonzero(keep).flatten()
        return part.select(keep), t[keep], jac[keep]

    # how much closer than its fixed end pose a relaxed end-segment row lets the segment come (m):
    # see `_endpoint_caps`
    end_slack: float = 1e-5

    def _endpoint_caps(self, traj: Tensor, problem: Problem, part, t: Tensor, margin: Tensor):
        """Rows of the first and last segment whose margin is relaxed to the clearance that the
        same pair has at an end pose the problem itself fixes.

        A swept volume holds its end poses: when a fixed end pose is itself closer than d_safe to
        something (a conservative sphere cover puts some MotionBenchMaker goals in contact), no
        trajectory satisfies the row, and the penalty would only distort the path. Such rows ask
        for the clearance the end pose has instead: ``sd_end(q_end; θ) - sd_swept <= 0``, i.e. the
        segment comes no closer than its end pose is. The relaxed margin is a function of the
        trajectory's end waypoint and the world, recomputed (and so differentiated) by
        `row_values` from the end pose's own pair (`CollisionTermRows.end_rows`). Which end poses
        are fixed, and for which pairs:

        - the start (segment 0, every pair) and a joint goal (segment T - 2, every pair): the
          waypoint itself is fixed;
        - a pose goal with an orientation (segment T - 2, obstacle pairs of the links rigidly
          attached to the target link, i.e. moved by the same planned joints: the hand, its
          fingers and the last arm link): the goal configuration is free, but the pose of these
          links at the goal is the target's, whatever the configuration; so their clearance at
          the goal is the target's own, and a trajectory can end there only with it. The cap is
          their clearance at the trajectory's own last waypoint (where the `PoseGoal` term holds
          them at the target), never more than d_safe: the exact validator still decides
          success (at distance 0), d_safe is a margin. The arm's other links, the self pairs and
          a position-only target (the hand may still turn away from an obstacle) keep d_safe.

        The relaxed margin is the end pose's clearance less ``end_slack`` (1e-5 m). Without it the
        row of the sub-segment that ends at the fixed pose is degenerate: the swept minimum over
        that sub-segment is at most the end pose's own distance, so ``cap - sd_swept >= 0``
        everywhere, 0 exactly where the sweep's closest point is the end pose (there its
        Jacobian on the free waypoints is 0: a zero row of the KKT system) and, where the sweep
        dips before the end, a value quadratic in the approach slope with a gradient that
        vanishes at the boundary (no constraint qualification). TrajOpt's loop then halves the
        dip per step and stops on its tolerances with the row violated (measured on cage 3: a
        dip of 4.4e-6 at the tight continuation, the polish could not reach a KKT point, the
        gradient APPROXIMATE). With the slack such a row is inactive (value ``-end_slack``) or,
        where the optimum dips ``end_slack`` below the end pose, active with a regular
        Jacobian. The slack is above the backward's activity tolerance at a KKT point (1e-6)
        and far below anything the exact validator could see (it checks distance 0 on the
        meshes; the sphere cover is conservative).

        Returns:
            end_rows (discrete `CollisionRows` of the end poses, time 0 = start, 1 = the last
            waypoint, or None), end_index (R,) long (the end pair of each relaxed row, -1
            elsewhere), end_times (the waypoints of the end poses in ``traj``).
        """
        B, T, _ = traj.shape
        robot = problem.robot
        L = robot.num_links
        every = torch.ones_like(t, dtype=torch.bool)  # (R,)
        fixed = [(0, 0, every)]  # (waypoint, its segment, the rows it may relax)
        if problem.fixed_end:
            fixed.append((T - 1, T - 2, every))
        elif problem.pose_goal is not None and problem.pose_goal.quaternion is not None:
            moved = robot.moved_by.to(t.device)  # (L, n)
            rigid = (moved == moved[problem.pose_goal.check(robot)]).all(-1)  # (L,) fixed to the target link
            fixed.append((T - 1, T - 2, rigid[part.link] & (part.other >= 0)))
        end_times = tuple(wp for wp, _, _ in fixed)
        end_index = torch.full_like(t, -1)
        if not any(bool(((t == seg) & rows).any()) for _, seg, rows in fixed):
            return None, end_index, end_times
        # one query for both end poses: waypoint index 0 = start, 1 = the last waypoint
        # (a self pair's end row relaxes only below its own margin d_self: none beyond it is asked for)
        # (and a pair relaxes where its cap less end_slack is below its margin: the relaxed margin
        # min(margin, cap - end_slack) is continuous in the cap)
        own = {"d_self_max": self.d_self + self.end_slack + 1e-9} if self._own_self_cutoff and self.self_collision else {}
        ends = self.model.rows(traj[:, list(end_times)], problem.world, float(margin.max()) + self.end_slack + 1e-9,
                               continuous=False, self_collision=self.self_collision, **own)
        if len(ends) == 0:
            return None, end_index, end_times
        K = int(problem.world.num_slots)
        table = torch.full((len(fixed), B, L, L + K), -1, dtype=torch.long, device=t.device)
        table[ends.time, ends.batch, ends.link, ends.other + L] = torch.arange(len(ends), device=t.device)
        for i, (_, seg, rows) in enumerate(fixed):
            j = table[i, part.batch, part.link, part.other + L]  # (R,)
            cap = ends.sd.to(margin)[j.clamp_min(0)]
            end_index = torch.where((t == seg) & rows & (j >= 0) & (cap - self.end_slack < margin), j, end_index)
        return ends, end_index, end_times

    def linearize(self, traj: Tensor, problem: Problem) -> "CollisionTermRows":
        n = traj.shape[-1]
        if problem.world is None:
            z = traj.new_zeros(0)
            zl = z.long()
            return CollisionTermRows(zl, z, zl.reshape(0, 2), traj.new_zeros(0, 2, n), zl, margin=z, end_index=zl)
        traj = traj.detach()
        batches, times, jacs, values, margins, ends_idx = [], [], [], [], [], []
        disc = cont = end_rows = None
        end_times = ()
        if self.discrete:
            disc = self._rows(traj, problem.world, continuous=False)
            m = self._margin(disc)
            batches.append(disc.batch)
            times.append(torch.stack([disc.time, disc.time], -1))  # the second block is zero
            jacs.append(disc.jac)
            values.append(m - disc.sd)
            margins.append(m)
            ends_idx.append(torch.full_like(disc.time, -1))
        if self.continuous:
            cont, t, jac = self._segment_rows(traj, problem.world)
            m = self._margin(cont)
            e = torch.full_like(t, -1)
            if len(cont):
                end_rows, e, end_times = self._endpoint_caps(traj, problem, cont, t, m)
            if end_rows is not None and not problem.fixed_end and len(end_times) > 1:
                # A pose goal's cap is the clearance at the free last waypoint q_{T-1}: the row
                # cap(q_{T-1}) - sd(q_{T-2}, q_{T-1}) has d cap / d q_{T-1} in its second block
                # (merit, `row_values` and the adjoint have it; the QP model must too).
                r = (e >= 0) & (end_rows.time[e.clamp_min(0)] == 1)
                jac = jac.clone()
                jac[r, 1] -= end_rows.jac[e[r], 0]
            eff = m if end_rows is None else torch.where(e >= 0, end_rows.sd.to(m)[e.clamp_min(0)] - self.end_slack, m)
            batches.append(cont.batch)
            times.append(torch.stack([t, t + 1], -1))
            jacs.append(jac)
            values.append(eff - cont.sd)
            margins.append(m)
            ends_idx.append(e)
        batch = torch.cat(batches)
        return CollisionTermRows(batch, torch.cat(values), torch.cat(times), -torch.cat(jacs),
                                 torch.arange(batch.shape[0], device=batch.device), discrete=disc, continuous=cont,
                                 margin=torch.cat(margins), end_rows=end_rows, end_index=torch.cat(ends_idx),
                                 end_times=end_times)

    def row_values(self, traj: Tensor, problem: Problem, rows: "CollisionTermRows") -> Tensor:
        """``margin - sd`` of the pairs named by ``rows.key``, every part recomputed at ``traj``:
        the pair's signed distance (discrete at its waypoint, continuous on its sub-segment) and,
        for relaxed end-segment rows, the margin itself (the end pose's clearance)."""
        R = len(rows)
        if R == 0:
            return traj.new_zeros(0)
        world = problem.world
        key = rows.key
        Rd = 0 if rows.discrete is None else len(rows.discrete)
        margin = rows.margin[key].to(traj)  # (R,)
        e = rows.end_index[key]
        relaxed = torch.nonzero(e >= 0).flatten()
        if relaxed.numel():
            cap = self.model.distance(traj[:, list(rows.end_times)], world, rows.end_rows.select(e[relaxed]))
            margin = margin.index_put((relaxed,), cap - self.end_slack)
        sd = traj.new_zeros(R)
        i = torch.nonzero(key < Rd).flatten()
        if i.numel():
            sd = sd.index_put((i,), self.model.distance(traj, world, rows.discrete.select(key[i])))
        i = torch.nonzero(key >= Rd).flatten()
        if i.numel():
            sd = sd.index_put((i,), self.model.distance(self._fine(traj), world, rows.continuous.select(key[i] - Rd)))
        return margin - sd


@dataclass
class CollisionTermRows(Rows):
    """`Rows` of the `Collision` term: `key` indexes the tables below (discrete entries first).

    Attributes:
        discrete: the pairs at the waypoints (Rd entries), or None.
        continuous: the pairs of the sub-segments (Rc entries, times on the fine trajectory), or None.
        margin: (Rd + Rc,) the safety distance of each entry (d_safe, or d_self for self pairs).
        end_rows: discrete pairs at the fixed end poses (time 0 = start, 1 = goal), or None.
        end_index: (Rd + Rc,) long, the `end_rows` entry whose sd replaces the margin of a relaxed
            end-segment row (`Collision._endpoint_caps`), -1 elsewhere.
        end_times: the waypoints of the end poses (0 and, with a joint goal or a pose goal with an
            orientation, T - 1).
    """

    discrete: CollisionRows | None = None
    continuous: CollisionRows | None = None
    margin: Tensor | None = None
    end_rows: CollisionRows | None = None
    end_index: Tensor | None = None
    end_times: tuple = ()
