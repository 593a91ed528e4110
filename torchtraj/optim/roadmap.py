"""A batched lazy PRM on the sphere model: a geometric seed of the SCO from the problem's own scene.

The SCO is local: on MBM the straight line and the via-point seeds of the hardest families (cage,
table_under_pick) start deep in collision, where the swept-sphere distance gives no direction out,
and all their starts are abandoned. A geometric planner does not need that direction; its path,
resampled to the T waypoints, puts the SCO in the right homotopy class. cuRobo does the same (its
graph planner is the fallback seed when the trajopt seeds fail); VAMP and OMPL's lazy PRM / lazy
RRT check collisions only where a candidate path needs them, which is what makes this cheap:

1. samples (one batched state check for all problems): per problem `samples` configurations, half
   uniform in the joint box (the whole free space is reachable), a quarter Gaussian around the
   straight line start -> goal (most solutions are detours of it) and a quarter Gaussian around
   start and goal (they often sit in narrow free pockets: a hand under a table top or at a
   shelf), standard deviations a fraction of each joint's range. Start and goal are nodes 0, 1.
   Trees (`_grow_trees`, batched over problems and both ends): `tree_rounds` rounds of
   RRT-Connect-style extension from start and goal, whose nodes and (checked) edges join the
   roadmap. On MBM cage the goal grasps an object inside the cage: on a 256-sample roadmap the
   goal's free component held only the goal (its nearest uniform samples 1.3-2.1 rad away, no free
   edge to them), and the roadmap found 0 of 37 paths in the planner; a tree grows out of such a
   pocket because each new node extends a free one. Besides the joint-space children, each
   round grows `task_kids` task-space children per end (a workspace Voronoi bias, Shkolnik &
   Tedrake 2009): the node whose tip is nearest to a uniform workspace target moves its tip 5 cm
   toward it, orientation held (a damped least-squares step of the tip's Jacobian). Joint-space
   steps of 0.3 rad move the hand by decimetres: on MBM cage (Panda, numbers 1..49) the goal
   tree's kept nodes all had their tip inside the cage, and the roadmap found paths for 7 of 25
   problems; with 16 task-space children per end and round, 21 of 25 (the retry's budget: 16 ->
   24 of 25). The trees also hold the approach chains (`approach_nodes`): from the goal, the
   hand backs out along its approach axis while the arm's null space clears the elbow; from the
   start, a walk to that chain's far end, in front of the opening. Optionally, exit chains of the tip link
   (`exit_nodes`: Cartesian retreats in 12 directions) seed the trees; measured on 20 cage
   problems they added nothing to the trees (8 of 20 paths with and without), so they are off by
   default (``exit_steps=0``).
2. graph: the k nearest free nodes of each node (``torch.cdist``, joint-space Euclidean length as
   edge weight), the edge start -> goal always included; edges are *not* checked yet.
3. lazy search, `rounds` times: the shortest path of each problem (one `scipy.sparse.csgraph`
   Dijkstra from all starts and goals on the block-diagonal graph of all problems: blocks never
   connect, so each problem's paths are its own) and the shortest paths through the
   ``paths_per_round - 1`` nodes off it with the least length start -> node -> goal; their
   unchecked edges, all problems at once, in one batched state check of points at most `step`
   rad apart; a colliding edge is removed, and a shortest path whose edges are all free is the
   answer. (With one path per round, as the textbook lazy PRM, 6 of 10 table_under_pick problems
   found a path within 64 rounds; with 8 per round, 10 of 10 within 24.)
4. shortcut: a few rounds in which each problem tries chords between random pairs of points of
   its path (one batched check), keeping the free chord that saves the most length.
5. waypoints: a path of more than T vertices is cut to its fewest vertices joined by free chords
   (`_prune`); the T waypoints then keep every vertex, the others spread over the segments by
   length (`_fit`), so each segment between two waypoints lies on a checked edge (equal arc-length
   resampling, `_resample`, only for a path still above T).

The check is the verdict of the sphere model's discrete rows at configurations: obstacle pairs
below ``d_obs`` and self pairs below ``d_self`` collide (`free_states`), computed by
`collision.sphere_check.StateCheck` on a `SphereCollisionModel` (the same verdicts without the
rows' Jacobians and normals; on the captured roadmap calls of MBM box, cage, table_under_pick and
bookshelf_small, both halves, the very same paths at about half the CPU time). It is only a seed:
the planner runs the SCO from it and judges the result by the exact validator, never the roadmap.

Determinism: a problem's samples come from its own generator (`seeds.problem_generators`, seeded by
(seed, salt, its start and goal)); its graph, checks and shortcuts use its own scene and samples
only, so its path never depends on its batch-mates or its position in the batch. The tensor work
runs on the problem's device; the graph search runs on the CPU (scipy).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from torch import Tensor

from torchtraj.collision.base import CollisionModel
from torchtraj.collision.sphere_check import StateCheck
from torchtraj.collision.spheres import SphereCollisionModel
from torchtraj.collision.world import World
from torchtraj.optim.problem import Problem
from torchtraj.optim.seeds import problem_generators

__all__ = ["RoadmapSettings", "RoadmapResult", "roadmap_paths", "free_states", "exit_nodes", "tip_link", "tool_point",
           "approach_nodes"]

_UNBOUNDED_RANGE = 2 * np.pi  # the range used for a joint without finite limits


@dataclass(frozen=True)
class RoadmapSettings:
    """Settings of `roadmap_paths`.

    Attributes:
        samples: roadmap nodes drawn per problem (besides start and goal).
        k: nearest neighbours per node.
        rounds: lazy search rounds (shortest path, check its edges, drop the colliding ones).
        step: largest joint motion (rad, or m for a prismatic joint) between two checked
            configurations of an edge. 0.05 rad moves a point 0.5 m from the axis by 2.5 cm.
        local_std: standard deviation of the samples around the straight line, as a fraction
            of each joint's range.
        end_std: standard deviation of the samples around start and goal, as a fraction of each
            joint's range.
        paths_per_round: candidate paths checked per problem in each round (the shortest, and
            the shortest through each of the nearest nodes off it).
        shortcut_rounds, shortcut_tries: chords tried per problem in each of the rounds.
        d_obs, d_self: a configuration collides when an obstacle pair is below d_obs or a self
            pair below d_self (m) on the sphere model. d_obs = -1 cm: the path only seeds the
            SCO, which pushes shallow penetrations of the (conservative) sphere cover out; the
            planner passes its own d_self.
        exit_steps, exit_step: the exit chains of start and goal (`exit_nodes`): `exit_steps`
            Cartesian steps of `exit_step` m of the tip link in each of 12 directions (0: none).
        tree_rounds, tree_kids, tree_step: the RRTs grown from start and goal (`_grow_trees`):
            rounds, children per end and round, and the largest joint-space (Euclidean) length
            of an extension (0 rounds: exit chains only).
        task_kids, task_step, task_margin, task_hold: the trees' task-space children per end
            and round (`_grow_trees`): a tree node moves its tip (`tip_link`) by at most
            `task_step` m toward a uniform target in the box of the two ends' tips widened by
            `task_margin` m, with the tip's orientation held when `task_hold` (0 kids: none).
            The tip is the tool point (`tool_point`).
        approach_steps, approach_step, approach_margin, approach_repairs: the approach chains of
            the trees (`approach_nodes`): the goal chain backs the tool point out along the goal's
            approach axis, `approach_steps` steps of `approach_step` m, and the start chain walks
            to its far end in as many steps; after each step, `approach_repairs` steps push the
            sphere pairs below `approach_margin` m apart (0 steps: no chains).
        approach_gate: the chains' pass runs only for the problems whose goal chain has a free
            configuration among its first `approach_gate` steps (the hand can start to back out
            of its pocket; `_backs_out`); 0: for every problem the trees miss.
    """

    samples: int = 256
    k: int = 10
    rounds: int = 32
    step: float = 0.05
    local_std: float = 0.25
    end_std: float = 0.05
    paths_per_round: int = 8
    shortcut_rounds: int = 4
    shortcut_tries: int = 6
    d_obs: float = -0.01
    d_self: float = -0.02
    exit_steps: int = 0
    exit_step: float = 0.03
    tree_rounds: int = 24
    tree_kids: int = 32
    tree_step: float = 0.3
    task_kids: int = 16
    task_step: float = 0.05
    task_margin: float = 0.3
    task_hold: bool = True
    approach_steps: int = 12
    approach_step: float = 0.03
    approach_margin: float = 0.03
    approach_repairs: int = 2
    approach_gate: int = 3

    def __post_init__(self) -> None:
        least = {"samples": 1, "k": 1, "rounds": 1, "paths_per_round": 1, "exit_steps": 0, "tree_rounds": 0,
                 "tree_kids": 0, "task_kids": 0, "shortcut_rounds": 0, "shortcut_tries": 0,
                 "approach_steps": 0, "approach_repairs": 0, "approach_gate": 0}
        for name, low in least.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name}: expected an int >= {low}, got {v!r}")
        for name in ("step", "local_std", "exit_step", "tree_step", "task_step", "task_margin", "approach_step", "approach_margin"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {v!r}")


@dataclass
class RoadmapResult:
    """What `roadmap_paths` returns for B problems.

    Attributes:
        traj: (B, T, n) paths resampled to T waypoints (the straight line where none was found).
        found: (B,) bool, a path whose edges are free on the sphere model was found.
        checks: (B,) configurations checked per problem (samples, edges, chords).
    """

    traj: Tensor
    found: Tensor
    checks: Tensor


def free_states(model: CollisionModel, world: World, q: Tensor, d_obs: float = 0.0, d_self: float = -0.02) -> Tensor:
    """``(B, M)`` bool: configurations ``q (B, M, n)`` free on ``model`` in ``world`` (batch B).

    Obstacle pairs below ``d_obs`` and self pairs below ``d_self`` collide (one discrete
    `CollisionModel.rows` call)."""
    B, M, _ = q.shape
    out = torch.ones(B * M, dtype=torch.bool, device=q.device)
    if B * M == 0:
        return out.reshape(B, M)
    rows = model.rows(q, world, d_max=max(d_obs, d_self) + 1e-9, continuous=False, self_collision=True)
    if len(rows):
        bad = torch.where(rows.other < 0, rows.sd < d_self, rows.sd < d_obs)
        out[(rows.batch * M + rows.time)[bad]] = False
    return out.reshape(B, M)


class _StateChecker:
    """Free configurations of a batch's problems: the verdicts of `free_states` on the worlds of
    their owners.

    On a `SphereCollisionModel` they come from `sphere_check.StateCheck` (the same verdicts from
    the model's broad phase, one level at a time, without the rows' Jacobians, normals and
    witness points, and one obstacle table for the whole batch); on any other model from
    `free_states`. (A dense variant, sphere centres against every obstacle and self pair, agreed
    with the rows on 6,000 MBM configurations but took 5 to 10 times longer: the broad phase on
    link balls skips most pairs; measured on cage, bookshelf_small, table_under_pick.)
    """

    def __init__(self, model: CollisionModel, world: World, d_obs: float, d_self: float):
        self.model, self.world, self.d_obs, self.d_self = model, world, float(d_obs), float(d_self)
        self.fast = StateCheck(model, world, d_obs, d_self) if isinstance(model, SphereCollisionModel) else None

    def __call__(self, q: Tensor, owner: Tensor) -> Tensor:
        """``(Q,)`` bool: configurations ``q (Q, n)`` of problems ``owner (Q,)`` free."""
        if q.shape[0] == 0:
            return torch.ones(0, dtype=torch.bool, device=q.device)
        if self.fast is not None:
            return self.fast(q, owner)
        # the configurations of each problem as one "trajectory" of its world (one rows call)
        uniq, inv = torch.unique(owner, return_inverse=True)
        order = torch.argsort(inv, stable=True)
        counts = torch.bincount(inv, minlength=uniq.shape[0])
        L = int(counts.max())
        pos = torch.arange(q.shape[0], device=q.device) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
        grid = q[order[:1]].expand(uniq.shape[0], L, q.shape[1]).clone()  # padding: a real configuration
        rows_i = inv[order]
        grid[rows_i, pos] = q[order]
        ok = free_states(self.model, self.world[uniq], grid, self.d_obs, self.d_self)  # (U, L)
        out = torch.empty(q.shape[0], dtype=torch.bool, device=q.device)
        out[order] = ok[rows_i, pos]
        return out


# Exit chains. A start or goal in a narrow pocket (a hand inside a cage or a shelf, grasping an
# object) is left by few directions, and uniform or Gaussian joint samples rarely land in the
# pocket's exit (on MBM cage: random joint steps of 0.1 of the range from the goal gave 1.5-3.5%
# free edges). The structure of such poses is the grasp's approach: the hand came in by a
# translation and leaves by one. The sampler does not need to know which: it translates the tip
# link from each end in 12 directions (its own +-x, +-y, +-z and the world's), `exit_steps` steps
# of `exit_step` m each, with its orientation held; the configurations become roadmap nodes, and
# the node check and the lazy edge checks keep the free ones, so a chain into an obstacle costs
# only its checks. Each step is a damped least-squares step of the tip's geometric Jacobian J
# (6 x n, rows [linear; angular]):
#   dq = argmin |J dq - v|^2 + lam |dq|^2 = J^T (J J^T + lam I)^-1 v,  v = [h d; 0]
# (translation h along the unit direction d, no rotation), then clamped to the joint limits. The
# damping keeps the step bounded near singular poses. The chains are a function of the problem's
# start and goal only (no random draw, no batch-mate).
_EXIT_DAMPING = 1e-2  # lam (m^2): small against J J^T's translational entries (~0.1-1 m^2 on an arm)


def _dls_step(J: Tensor, v: Tensor, damping: float | None = None) -> Tensor:
    """The damped least-squares step ``J^T (J J^T + lam I)^-1 v`` ((M, m, n), (M, m, 1) -> (M, n)),
    lam = ``damping`` (default `_EXIT_DAMPING`): the exit chains' and the trees' task-space
    children's tip steps, and the approach chains' task steps and null-space projections."""
    lam = (_EXIT_DAMPING if damping is None else damping) * torch.eye(J.shape[1], dtype=J.dtype, device=J.device)
    return (J.transpose(-1, -2) @ torch.linalg.solve(J @ J.transpose(-1, -2) + lam, v))[..., 0]


def tip_link(robot) -> int:
    """The index of the link an exit chain moves: the last link (in `robot.link_names` order) moved
    by the most planned joints (for a serial arm: its end-effector or a link rigidly fixed to it)."""
    count = robot.moved_by.sum(1)
    return int(torch.nonzero(count == count.max()).max())


# The tool point: the point of the hand that the task-space steps (the trees' task-space children,
# the approach chains) move, and whose direction from the wrist is the hand's approach axis. The
# last link in URDF order (`tip_link`) is a finger on some robots: on the UR5 of MotionBenchMaker
# `robotiq_85_right_finger_tip_link`, 4.7 cm off the gripper's centre line, on the Fetch
# `l_gripper_finger_link`, 6.5 cm off. A rule that needs no robot-specific name: the end group is
# the links rigidly fixed to the last planned joint (moved by the most planned joints); its
# farthest leaf links from the group's root (the wrist) are the hand's far end: one such link (the
# Panda's `panda_grasptarget`, a TCP frame) is the tool point itself; several within `_TOOL_TIE`
# of the farthest (a gripper's symmetric fingers: the UR5's two finger tips, the Fetch's two
# fingers) give the centroid of their origins, the centre between the fingers.
_TOOL_TIE = 0.01  # m: leaves this close to the farthest one are its equals (mirror-image fingers)


def _end_group(robot) -> tuple[int, list]:
    """The end group's root link (its link nearest the base: the wrist) and its leaf links (no
    child link), as link indices; the end group: the links moved by the most planned joints."""
    count = robot.moved_by.sum(1)  # (L,)
    group = torch.nonzero(count == count.max()).flatten().tolist()
    frame_link = {int(f): i for i, f in enumerate(robot._perm.tolist())}  # frame -> link index
    parent = [frame_link.get(robot._parent[int(robot._perm[i])], -1) for i in range(robot.num_links)]
    inner = set(group) & {parent[i] for i in group}
    root = next(i for i in group if parent[i] not in group)
    return root, [i for i in group if i not in inner]


def tool_point(robot) -> tuple[int, Tensor | None]:
    """The tool point (see the comment above): ``(link, point)``, a link index and the point
    ``(3,)`` in that link's frame (in the robot's dtype), or ``point=None`` for the link's origin.

    Returns ``(tip, None)`` when one leaf of the end group is farthest from its root, else
    ``(root, centroid)``, root the end group's link nearest the base (the wrist)."""
    root, leaves = _end_group(robot)
    with torch.no_grad():
        q = robot.clamp_to_limits(torch.zeros(robot.n, dtype=robot.dtype, device=robot.device))
        poses = robot.link_poses(q).double()  # (L, 4, 4)
    rel = torch.linalg.solve(poses[root], poses[leaves])[:, :3, 3]  # (Λ, 3) leaf origins in the root's frame
    far = rel.norm(dim=-1)
    tied = (far >= far.max() - _TOOL_TIE).nonzero().flatten().tolist()
    if len(tied) == 1:
        return leaves[tied[0]], None
    return root, rel[tied].mean(0).to(robot.dtype)


def _tool_frame(robot, q: Tensor, tool: tuple[int, Tensor | None]) -> tuple[Tensor, Tensor, Tensor]:
    """The tool point's world position ``(..., 3)``, its link's rotation ``(..., 3, 3)`` and the
    point's geometric Jacobian ``(..., 6, n)`` (rows [linear; angular]) at ``q (..., n)``: a point
    r = R p away from the link's origin moves by v + w x r, so its linear rows are
    ``J_v - [r]_x J_w``."""
    li, p = tool
    T, J = robot.link_pose_and_jacobian(q, li)
    if p is None:
        return T[..., :3, 3], T[..., :3, :3], J
    r = (T[..., :3, :3] @ p.to(q))  # (..., 3)
    lin = J[..., :3, :] + torch.linalg.cross(J[..., 3:, :], r[..., :, None].expand_as(J[..., 3:, :]), dim=-2)
    return T[..., :3, 3] + r, T[..., :3, :3], torch.cat([lin, J[..., 3:, :]], -2)


def _tool_positions(robot, q: Tensor, tool: tuple[int, Tensor | None]) -> Tensor:
    """The tool point's world positions ``(..., 3)`` at ``q (..., n)`` (FK only)."""
    li, p = tool
    T = robot.link_poses(q)[..., li, :, :]
    if p is None:
        return T[..., :3, 3]
    return T[..., :3, 3] + T[..., :3, :3] @ p.to(q)


# Approach chains. A goal deep in a narrow pocket (the hand inside a shelf or a cage, grasping an
# object) is a pocket in joint space too: on the MBM Fetch bookshelf and cage problems neither the
# lazy PRM (2,048 samples, 150 rounds) nor OMPL's RRTConnect with the exact checker found the way
# in, and every failure ended with the arm through a wall. The way out is known from the goal pose
# itself: the hand came in along its approach axis a (the direction from the wrist, the end
# group's root, to the tool point) and leaves backwards along it. So the goal chain moves the tool
# point to p_goal - (t + 1) h a at step t (`approach_steps` steps of `approach_step` m, closed
# loop: each step also corrects the drift of the earlier ones), the hand's orientation held about
# the two axes normal to a (its roll about a left free), and after each step `approach_repairs`
# steps in the task's null space push the arm's pairs below `approach_margin` out (each pair's
# Gauss-Newton step on its signed distance, `_clearance_pull`): the elbow and forearm move clear of
# the shelf's walls while the hand backs out. (Backing out with the arm's posture unchanged, on
# Fetch bookshelf_small 1..49, the forearm hit the shelf after 2 to 3 cm; with the repairs all
# three goal chains were free over their 36 cm.) The start chain joins the start to the goal
# chain's far end q_f, in front of the opening: step t moves 1/(S - t) of the way left toward
# q_f in joint space, then the same repairs, without a task (a tucked arm leaves its pocket by
# whatever motion clears it). Each task step is
#   dq = J+ v + (I - J+ J) pull,   J+ = J^T (J J^T + lam I)^-1
# (`_dls_step`'s damped pseudo-inverse; the projector with a tiny damping so that the pull leaves
# the task alone; a joint that the step pushes through its limit is locked and the step solved
# again), at most `tree_step` long. The chains' configurations are nodes of the start's and the
# goal's trees; each is linked to its predecessor up to its chain's first configuration or edge in
# collision, and a free one beyond it stays a node without that edge (the lazy search and the
# RRT's extensions connect it), so the trees also grow from the chains' far ends. Like the exit
# chains, a function of the problem's start and goal (and its scene, through the repairs) only.
def _approach_axis(robot, q: Tensor, tool: tuple[int, Tensor | None]) -> Tensor:
    """``(..., 3)`` unit approach axes at ``q (..., n)``: from the end group's root (the wrist) to
    the tool point."""
    root, _ = _end_group(robot)
    a = _tool_positions(robot, q, tool) - robot.link_poses(q)[..., root, :3, 3]
    return a / a.norm(dim=-1, keepdim=True).clamp(min=1e-9)


def _rotation_log(R: Tensor) -> Tensor:
    """``(..., 3)`` rotation vectors (axis times angle) of rotation matrices ``R (..., 3, 3)``."""
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    c = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1) / 2).clamp(-1.0, 1.0)
    ang = torch.arccos(c)
    s = torch.sin(ang)
    # near angle 0, w / (2 sin) -> the axis times 1; near pi this is ill-conditioned but bounded
    scale = torch.where(s > 1e-6, ang / (2 * s).clamp(min=1e-12), torch.full_like(ang, 0.5))
    return w * scale[..., None]


_NULL_DAMPING = 1e-8  # the null-space projector's damping: small, so that the pull leaves the task alone


def _null_step(robot, x: Tensor, J: Tensor, v: Tensor, pull: Tensor, limit: float) -> Tensor:
    """``(M, n)`` configurations ``x + dq``, ``dq = J+ v + (I - J+ J) pull`` (the comment above) at
    most ``limit`` long, clamped to the joint limits; ``x (M, n)``, ``J (M, m, n)``, ``v (M, m)``,
    ``pull (M, n)``. A joint at a limit that the step pushes it through is locked (its column of
    J and its pull zeroed) and the step solved again, so the other joints carry the task."""
    free = torch.ones_like(x)
    for _ in range(2):
        Jf, pf = J * free[:, None, :], pull * free
        dq = _dls_step(Jf, v[..., None]) + pf - _dls_step(Jf, Jf @ pf[..., None], _NULL_DAMPING)
        dq = dq * (limit / dq.norm(dim=-1, keepdim=True).clamp(min=limit))
        out = x + dq
        stuck = (out < robot.lower.to(x) - 1e-9) | (out > robot.upper.to(x) + 1e-9)
        if not bool(stuck.any()):
            break
        free = free * (~stuck).to(x)
    return robot.clamp_to_limits(out)


def _task_rows(J: Tensor, a: Tensor) -> Tensor:
    """``(M, 5, k)``: of rows ``J (M, 6, k)`` [linear; angular] (a Jacobian, or a twist with k =
    1), the linear rows and the angular rows about the two axes normal to the approach axis
    ``a (M, 3)`` (the roll about the approach axis left free: one more null-space dimension for
    the arm; a gripper backing out along its axis may turn about it)."""
    e = torch.eye(3, dtype=a.dtype, device=a.device)[a.abs().argmin(-1)]  # (M, 3) the axis least like a
    b1 = torch.linalg.cross(a, e, dim=-1)
    b1 = b1 / b1.norm(dim=-1, keepdim=True)
    b2 = torch.linalg.cross(a, b1, dim=-1)
    ang = torch.stack([b1, b2], 1) @ J[..., 3:, :]  # (M, 2, n)
    return torch.cat([J[..., :3, :], ang], -2)


def _clearance_pull(check, x: Tensor, margin: float) -> Tensor:
    """``(B, n)`` joint motion that raises the sphere model's obstacle pairs below ``margin`` m
    (and its self pairs below the check's d_self) at ``x (B, n)`` toward those distances: the sum
    of each pair's Gauss-Newton step ``grad sd (target - sd) / |grad sd|^2`` (the rows'
    Jacobians), in the scenes of the check's problems."""
    rows = check.model.rows(x[:, None], check.world, d_max=margin, continuous=False, self_collision=True)
    out = torch.zeros_like(x)
    if len(rows):
        target = torch.where(rows.other < 0, torch.full_like(rows.sd, check.d_self), torch.full_like(rows.sd, margin))
        g = rows.jac[:, 0]  # (R, n)
        w = ((target - rows.sd).clamp(min=0) / (g * g).sum(-1).clamp(min=1e-9))[:, None]
        out.index_add_(0, rows.batch, g * w)
    return out


def approach_nodes(robot, start: Tensor, goal: Tensor, steps: int, step: float, limit: float,
                   tool: tuple[int, Tensor | None] | None = None, check=None, margin: float = 0.03,
                   repairs: int = 2) -> Tensor:
    """``(B, 2 * steps, n)`` approach chains (the comment above) of ``start, goal (B, n)``: the
    start chain's `steps` configurations from the start outward, then the goal chain's from the
    goal outward. ``limit``: the largest joint step (Euclidean) of a repair and of a goal-chain
    step. With a `_StateChecker` ``check``, each step is followed by ``repairs`` steps of
    `_clearance_pull` (pairs below ``margin`` m): in the task's null space on the goal chain, free on
    the start chain."""
    B, n = start.shape
    if steps == 0:
        return start.new_zeros(B, 0, n)
    tool = tool_point(robot) if tool is None else tool
    with torch.no_grad():
        a = _approach_axis(robot, goal, tool)  # (B, 3)
        p_goal, R_goal, _ = _tool_frame(robot, goal, tool)
        x, chain_g = goal.clone(), []
        for t in range(steps):
            # closed loop: the tool point's way to its place on the line, the orientation's error
            # about the two axes normal to a (the error of the previous steps is corrected too)
            for r in range(1 + (repairs if check is not None else 0)):
                p, R, J = _tool_frame(robot, x, tool)
                err = _rotation_log(R_goal @ R.transpose(-1, -2))
                v = torch.cat([p_goal - (t + 1) * step * a - p, err], -1)[..., None]  # (B, 6, 1)
                Jt, vt = _task_rows(J, a), _task_rows(v, a)[..., 0]
                pull = torch.zeros_like(x) if r == 0 else _clearance_pull(check, x, margin)
                x = _null_step(robot, x, Jt, vt, pull, limit)
            chain_g.append(x)
        far = chain_g[-1]
        x, chain_s = start.clone(), []
        for t in range(steps):
            x = robot.clamp_to_limits(x + (far - x) / (steps - t))
            for _r in range(repairs if check is not None else 0):
                d = _clearance_pull(check, x, margin)
                x = robot.clamp_to_limits(x + d * (limit / d.norm(dim=-1, keepdim=True).clamp(min=limit)))
            chain_s.append(x)
    return torch.stack(chain_s + chain_g, 1)


def exit_nodes(robot, q: Tensor, steps: int, step: float, link: int | None = None) -> Tensor:
    """``(B, 12 * steps, n)`` exit chains (see the comment above) of the configurations ``q (B, n)``:
    for each of the 12 directions (the tip link's +-x, +-y, +-z, then the world's), its `steps`
    configurations, from the nearest to `q` outward."""
    if steps == 0:
        return q.new_zeros(q.shape[0], 0, q.shape[1])
    li = tip_link(robot) if link is None else int(link)
    B, n = q.shape
    axes = torch.cat([torch.eye(3), -torch.eye(3)]).to(q)  # (6, 3)
    with torch.no_grad():
        T0, _ = robot.link_pose_and_jacobian(q, li)
        own = torch.einsum("bij,dj->bdi", T0[:, :3, :3], axes)  # (B, 6, 3) the tip's axes in the world
        d = torch.cat([own, axes[None].expand(B, 6, 3)], 1).reshape(B * 12, 3)
        v = torch.cat([step * d, torch.zeros_like(d)], -1)[..., None]  # (B*12, 6, 1)
        x = q[:, None].expand(B, 12, n).reshape(B * 12, n).clone()
        out = []
        for _ in range(steps):
            _, J = robot.link_pose_and_jacobian(x, li)  # (B*12, 6, n)
            dq = _dls_step(J, v)
            x = robot.clamp_to_limits(x + dq)
            out.append(x)
    return torch.stack(out, 1).reshape(B, 12 * steps, n)


def _chains(robot, start: Tensor, goal: Tensor, cfg: RoadmapSettings, check: _StateChecker,
            tool: tuple[int, Tensor | None] | None = None) -> Tensor:
    """``(B, 2 * approach_steps, n)``: the approach chains of ``cfg`` (`approach_nodes`)."""
    return approach_nodes(robot, start, goal, cfg.approach_steps, cfg.approach_step, cfg.tree_step, tool,
                          check, cfg.approach_margin, cfg.approach_repairs)


def _backs_out(robot, start: Tensor, goal: Tensor, cfg: RoadmapSettings, check: _StateChecker) -> tuple[Tensor, Tensor]:
    """The approach chains ``(B, 2A, n)`` of ``start, goal (B, n)`` and ``(B,)`` bool: the goal
    chain has a free configuration among its first ``cfg.approach_gate`` steps (one state check).

    Why: the chains' pass grows the trees again (with the chains in them), as long as the trees'
    pass; it pays where the hand backs out of its pocket along its approach axis. On the MBM
    Panda cage (numbers 1..19, roadmap alone) the 4 problems the trees missed all had their goal
    chain in collision for its first 7 to 10 steps (the chains found none of them), while the
    Fetch shelf problems the chains found (bookshelf_small, bookshelf_thin 1..5) had a free one
    among their first 3 (the hand starts to back out; the chain is linked from its first free
    configuration by the trees' extensions)."""
    chain = _chains(robot, start, goal, cfg, check)
    B, n, A, G = start.shape[0], start.shape[1], cfg.approach_steps, min(cfg.approach_gate, cfg.approach_steps)
    first = chain[:, A:A + G]  # (B, G, n) the goal chain's first steps
    own = torch.arange(B, device=start.device).repeat_interleave(G)
    return chain, check(first.reshape(-1, n), own).reshape(B, G).any(1)


def _grow_trees(check: _StateChecker, robot, start: Tensor, goal: Tensor, cfg: RoadmapSettings, gens: list,
                lo: Tensor, span: Tensor, chains: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Trees rooted at start (node 0) and goal (node 1) of each problem: their exit chains, then
    `tree_rounds` rounds of RRT extension (LaValle 1998), all problems and both ends batched: per
    round and end, `tree_kids` uniform targets, each extending the tree's nearest node by at most
    `tree_step` toward it, then `task_kids` task-space children (the loop's comment); a child is
    kept when it and the edge from its parent are free. Slots of round r: 2 * E + r * W + i,
    W = 2 * (tree_kids + task_kids): the joint-space children of the start, of the goal, then the
    task-space children of the start, of the goal.

    Why: on MBM cage the goal's free component on a 256-sample roadmap held only the goal and its
    exit chains; the nearest uniform samples were 1.3-2.1 rad away and no edge to them was free. A
    tree grows out of a narrow pocket because every new node starts from a free one (its steps stay
    local), where a uniform sample must land in the pocket's exit to connect. The trees' nodes and
    edges join the roadmap (edges marked free), so the lazy search links them through the samples.

    ``chains``: the problems' approach chains ``(B, 2 * approach_steps, n)`` when computed before
    (`_backs_out`), else None (computed here).

    Returns ``(B, C, n)`` nodes (node index 2 + c in the roadmap), ``(B, C)`` bool kept, ``(B, C)``
    parent (roadmap node index), ``(B, C)`` the node of the other tree a child landed on (-1:
    none), ``(B,)`` configurations checked. Draws come from ``gens`` (one per
    problem), checks from the problem's own scene: a problem's trees never depend on its batch."""
    B, n = start.shape
    dev = start.device
    S, R, K = cfg.exit_steps, cfg.tree_rounds, cfg.tree_kids
    ends = torch.stack([start, goal], 1)  # (B, 2, n)
    E, A = 12 * S, cfg.approach_steps
    Kt = cfg.task_kids if R else 0
    W = 2 * K + 2 * Kt  # slots per round: K joint-space children per end, then Kt task-space ones per end
    C = 2 * E + 2 * A + R * W
    tool = tool_point(robot)
    nodes = start[:, None].expand(B, C, n).clone()
    ok = torch.zeros(B, C, dtype=torch.bool, device=dev)
    parent = torch.zeros(B, C, dtype=torch.long, device=dev)
    join = torch.full((B, C), -1, dtype=torch.long, device=dev)
    checks = torch.zeros(B, dtype=torch.long)
    own = torch.arange(B, device=dev)
    if S:
        chain = torch.cat([exit_nodes(robot, start, S, cfg.exit_step), exit_nodes(robot, goal, S, cfg.exit_step)], 1)  # (B, 2E, n)
        # slot e*E + S*j + t: step t of direction j from end e (`exit_nodes` order)
        slot = torch.arange(2 * E, device=dev)
        step = slot % S
        par = torch.where(step == 0, slot // E - 2, slot - 1) + 2  # the previous step, or the root (0 or 1)
        prev = torch.where((step == 0)[None, :, None], ends[:, (slot // E)], chain[:, (slot - 1).clamp(min=0)])
        o = own.repeat_interleave(2 * E)
        free = check(chain.reshape(-1, n), o).reshape(B, 2 * E)
        efree, cnt = _edges_free(check, prev.reshape(-1, n), chain.reshape(-1, n), o, cfg, free.reshape(-1),
                                  _SHORT_STRIDES)
        checks += 2 * E + cnt.reshape(B, -1).sum(1).cpu()
        keep = (free & efree.reshape(B, 2 * E)).reshape(B, 2 * 12, S).int().cumprod(-1).bool().reshape(B, 2 * E)
        nodes[:, :2 * E], ok[:, :2 * E], parent[:, :2 * E] = chain, keep, par[None].expand(B, -1)
    if A:
        # the approach chains (`approach_nodes`): slot 2E + e*A + t, step t of end e's chain
        chain = chains if chains is not None else _chains(robot, start, goal, cfg, check, tool)
        slot = torch.arange(2 * A, device=dev)
        step = slot % A
        par = torch.where(step == 0, slot // A - 2, 2 * E + slot - 1) + 2  # the previous step, or the root
        prev = torch.where((step == 0)[None, :, None], ends[:, slot // A], chain[:, (slot - 1).clamp(min=0)])
        o = own.repeat_interleave(2 * A)
        free = check(chain.reshape(-1, n), o).reshape(B, 2 * A)
        efree, cnt = _edges_free(check, prev.reshape(-1, n), chain.reshape(-1, n), o, cfg, free.reshape(-1),
                                  _SHORT_STRIDES)
        checks += 2 * A + cnt.reshape(B, -1).sum(1).cpu()
        linked = (free & efree.reshape(B, 2 * A)).reshape(B, 2, A).int().cumprod(-1).bool().reshape(B, 2 * A)
        # a free configuration beyond the chain's first collision stays a node of the roadmap (and
        # of its end's tree: the RRT extends it), without the edge to its predecessor (its parent
        # is itself: `_roadmap` adds no edge)
        sl = slice(2 * E, 2 * E + 2 * A)
        self_id = torch.arange(2 * E + 2, 2 * E + 2 + 2 * A, device=dev)[None].expand(B, -1)
        nodes[:, sl], ok[:, sl] = chain, free
        parent[:, sl] = torch.where(linked, par[None].expand(B, -1), self_id)
    side = torch.arange(C, device=dev) // E if S else torch.zeros(C, dtype=torch.long, device=dev)
    side[2 * E:2 * E + 2 * A] = torch.arange(2 * A, device=dev) // max(A, 1)
    per_round = torch.cat([torch.arange(2 * K, device=dev) // max(K, 1), torch.arange(2 * Kt, device=dev) // max(Kt, 1)])
    side[2 * E + 2 * A:] = per_round.repeat(R)  # the end of each grown slot
    side_np = side.cpu().numpy()
    ends_rep = ends[:, :, None].expand(B, 2, K, n).reshape(B, 2 * K, n)  # the root of each child's end
    if Kt:
        with torch.no_grad():
            # the tool point of every slot (kept or not): of the chains' slots now, of each round's
            # children when they are grown (the slots beyond a round are read only after it)
            pre = 2 * E + 2 * A
            tips = nodes.new_zeros(B, C, 3)
            if pre:
                tips[:, :pre] = _tool_positions(robot, nodes[:, :pre], tool)  # (B, C, 3)
            tip_ends = _tool_positions(robot, ends, tool)  # (B, 2, 3)
        # the workspace the task-space targets are drawn from: the box of the two ends' tips,
        # `task_margin` m wider on every side
        box_lo = tip_ends.amin(1) - cfg.task_margin  # (B, 3)
        box_span = tip_ends.amax(1) + cfg.task_margin - box_lo
    for r in range(R):
        base = 2 * E + 2 * A + r * W
        # RRT extension: each child extends its end's tree node nearest (joint-space Euclidean) to
        # a uniform target by at most tree_step toward it (Voronoi bias: the tree's frontier grows)
        target = torch.as_tensor(np.stack([g.random((2 * K, n)) for g in gens])).to(start) * span + lo  # (B, 2K, n)
        if base:
            # RRT-Connect's bias (Kuffner, LaValle 2000): every second target of an end is a kept
            # node of the other end's tree (or its root), so that the trees grow toward each other
            ok_np, pick_o = ok[:, :base].cpu().numpy(), np.zeros((B, 2 * K), dtype=np.int64)
            for b, g in enumerate(gens):
                for e in (0, 1):
                    pool = np.concatenate([[-1], np.nonzero(ok_np[b] & (side_np[:base] == 1 - e))[0]])  # -1: its root
                    pick_o[b, e * K:(e + 1) * K] = pool[g.integers(0, len(pool), K)]
            pick_o = torch.as_tensor(pick_o, device=dev)
            other = torch.where((pick_o < 0)[..., None], ends[:, 1 - torch.arange(2 * K, device=dev) // K],
                                torch.gather(nodes, 1, pick_o.clamp(min=0)[..., None].expand(B, 2 * K, n)))
            half = (torch.arange(2 * K, device=dev) % 2 == 1)[None, :]
            target = torch.where(half[..., None], other, target)
            # the node a child reaches when it lands on its target in the other tree (RRT-Connect's
            # join: the trees are connected by a free edge of length 0)
            other_id = torch.where(pick_o < 0, (1 - torch.arange(2 * K, device=dev) // K)[None].expand(B, -1), pick_o + 2)
            other_id = torch.where(half, other_id, -1)
        else:
            other_id = torch.full((B, 2 * K), -1, dtype=torch.long, device=dev)
        d = torch.cdist(target, nodes[:, :base]) if base else target.new_zeros(B, 2 * K, 0)  # (B, 2K, base)
        mine = ok[:, None, :base] & (side[:base][None, None, :] == (torch.arange(2 * K, device=dev) // K)[None, :, None])
        d = d.masked_fill(~mine, float("inf"))
        d_root = (target - ends_rep).norm(dim=-1)  # (B, 2K)
        if base:
            dmin, arg = d.min(-1)
        else:
            dmin, arg = torch.full_like(d_root, float("inf")), torch.zeros(B, 2 * K, dtype=torch.long, device=dev)
        use_root = d_root <= dmin
        src = torch.where(use_root[..., None], ends_rep, torch.gather(nodes, 1, arg[..., None].expand(B, 2 * K, n)))
        pick_t = torch.where(use_root, (torch.arange(2 * K, device=dev) // K - 2)[None].expand(B, -1), arg)
        v = target - src
        L = v.norm(dim=-1, keepdim=True)
        kid = src + v * (cfg.tree_step / L.clamp(min=cfg.tree_step))
        nodes[:, base:base + 2 * K] = kid
        parent[:, base:base + 2 * K] = pick_t + 2  # slot c is node 2 + c; the roots -2, -1 are nodes 0, 1
        join[:, base:base + 2 * K] = torch.where(L[..., 0] <= cfg.tree_step, other_id, -1)
        srcs = [src]
        if Kt:
            # task-space children (a task-space Voronoi bias, Shkolnik & Tedrake 2009): a uniform
            # target point in the workspace box; the end's tree node (of the earlier rounds) whose
            # tip is nearest to it moves its tip by at most `task_step` m toward it (a damped
            # least-squares step of the tip's Jacobian, its orientation held with `task_hold`). A
            # hand in a pocket (inside a cage, under a shelf) leaves it only where its tip moves
            # out through the opening: joint-space steps of `tree_step` rad move the tip by
            # decimetres and mostly collide there, and on MBM cage the goal tree's kept nodes all
            # had their tip inside the cage. Checked with the round's joint-space children (one
            # call: a check's cost is mostly its fixed number of tensor operations)
            tb = base + 2 * K
            pt = torch.as_tensor(np.stack([g.random((2 * Kt, 3)) for g in gens])).to(start) * box_span[:, None] + box_lo[:, None]
            end_t = torch.arange(2 * Kt, device=dev) // Kt  # (2Kt,)
            droot = (pt - tip_ends[:, end_t]).norm(dim=-1)  # (B, 2Kt)
            if base:
                dt_ = torch.cdist(pt, tips[:, :base])  # (B, 2Kt, base)
                mine_t = ok[:, None, :base] & (side[:base][None, None, :] == end_t[None, :, None])
                dmin_t, arg_t = dt_.masked_fill(~mine_t, float("inf")).min(-1)
            else:
                dmin_t, arg_t = torch.full_like(droot, float("inf")), torch.zeros(B, 2 * Kt, dtype=torch.long, device=dev)
            root_t = droot <= dmin_t
            src_t = torch.where(root_t[..., None], ends[:, end_t], torch.gather(nodes, 1, arg_t[..., None].expand(B, 2 * Kt, n)))
            ptip = torch.where(root_t[..., None], tip_ends[:, end_t], torch.gather(tips, 1, arg_t[..., None].expand(B, 2 * Kt, 3)))
            v = pt - ptip
            v = v * (cfg.task_step / v.norm(dim=-1, keepdim=True).clamp(min=cfg.task_step))
            _, _, J = _tool_frame(robot, src_t.reshape(-1, n), tool)
            if cfg.task_hold:  # the orientation held: J's angular rows asked for no rotation
                vv, Jp = torch.cat([v, torch.zeros_like(v)], -1).reshape(-1, 6, 1), J
            else:
                vv, Jp = v.reshape(-1, 3, 1), J[:, :3]  # (B*2Kt, 3, n)
            dq = _dls_step(Jp, vv)
            dq = dq * (cfg.tree_step / dq.norm(dim=-1, keepdim=True).clamp(min=cfg.tree_step))  # at most a joint-space step
            nodes[:, tb:tb + 2 * Kt] = robot.clamp_to_limits(src_t.reshape(-1, n) + dq).reshape(B, 2 * Kt, n)
            parent[:, tb:tb + 2 * Kt] = torch.where(root_t, end_t[None].expand(B, -1) - 2, arg_t) + 2
            srcs.append(src_t)
        kids, src = nodes[:, base:base + W], torch.cat(srcs, 1)  # (B, W, n) the round's children and parents
        o = own.repeat_interleave(W)
        free = check(kids.reshape(-1, n), o).reshape(B, W)
        # the edges of the free children only (a child in collision is dropped whatever its edge)
        efree, cnt = _edges_free(check, src.reshape(-1, n), kids.reshape(-1, n), o, cfg, free.reshape(-1), _SHORT_STRIDES)
        checks += W + cnt.reshape(B, -1).sum(1).cpu()
        ok[:, base:base + W] = free & efree.reshape(B, W)
        if Kt:
            tips[:, base:base + W] = _tool_positions(robot, kids, tool)
    return nodes, ok, parent, join, checks


_STRIDES = (4, 1)  # the passes of an edge check (`_edges_free`)
# The passes of the trees' and chains' edges: one. Their edges are at most `tree_step` (0.3 rad)
# long, so at most 5 interior points at `step` 0.05, and few have a 4th: the coarse pass was a
# StateCheck call (a fixed ~320 tensor operations) of a few points. With one pass, on the roadmap
# calls of 30 MBM Panda problems (box, cage, table_under_pick, 1..49): the same paths (bitwise)
# with 137 of 857 StateCheck calls fewer.
_SHORT_STRIDES = (1,)


def _edge_points(a: Tensor, b: Tensor, step: float) -> tuple[Tensor, Tensor]:
    """Points ``(E, m, n)`` from a to b (``(E, n)`` each) at most ``step`` apart per joint (the
    interior ones; both ends are nodes checked before), and ``(E, m)`` bool: which are real (each
    edge is padded by repeating its last point)."""
    E = a.shape[0]
    cnt = ((b - a).abs().amax(-1) / step).ceil().clamp(min=1).long()  # (E,) segments per edge
    m = max(int(cnt.max()) - 1, 1) if E else 1
    i = torch.arange(1, m + 1, device=a.device, dtype=a.dtype)  # (m,)
    s = (i[None, :] / cnt[:, None].to(a.dtype)).clamp(max=1.0)  # (E, m)
    real = i[None, :] < cnt[:, None].to(a.dtype)  # interior points only
    return a[:, None] + s[..., None] * (b - a)[:, None], real


def _edges_free(check: _StateChecker, a: Tensor, b: Tensor, owner: Tensor, cfg: RoadmapSettings,
                alive: Tensor | None = None, strides: tuple = _STRIDES) -> tuple[Tensor, Tensor]:
    """``(E,)`` bool free edges a -> b of problems ``owner (E,)``, and ``(E,)`` points checked
    (only the real interior points are checked). ``alive (E,)`` bool: False marks edges known
    to collide (an end in collision): they are not checked and come back False. ``strides``: the
    passes (the last one 1); each checks every stride-th point of the edges still free, so the
    verdicts are the same whatever the passes, only the points checked and the calls differ."""
    if a.shape[0] == 0:
        return torch.ones(0, dtype=torch.bool, device=a.device), torch.zeros(0, dtype=torch.long, device=a.device)
    pts, real = _edge_points(a, b, cfg.step)  # (E, m, n), (E, m)
    # passes with the same verdicts as one: every 4th point, then the rest, each pass on the edges
    # still free (most roadmap edges collide, and most collisions show coarsely): on 10
    # table_under_pick problems the same paths with 37% fewer configurations checked
    ok = torch.ones_like(real)
    if alive is not None:
        ok &= alive[:, None]
    done = torch.zeros_like(real)
    idx = torch.arange(real.shape[1], device=real.device) + 1  # (m,) point i of the edge
    for stride in strides:
        alive = ok.all(1)  # (E,)
        todo = real & ~done & (idx % stride == 0)[None, :] & alive[:, None]  # (E, m)
        e, j = todo.nonzero(as_tuple=True)
        ok[e, j] = check(pts[e, j], owner[e])
        done |= todo
    return ok.all(1), done.sum(1)


def _resample(path: np.ndarray, T: int) -> np.ndarray:
    """(T, n) points at equal arc length along the polyline ``path (L, n)``."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(path[:1], T, 0)
    u = np.linspace(0, s[-1], T)
    return np.stack([np.interp(u, s, path[:, j]) for j in range(path.shape[1])], 1)


def _fit(path: np.ndarray, T: int) -> np.ndarray:
    """(T, n) waypoints on the polyline ``path (L, n)`` that keep its vertices where it has at most
    T of them: every vertex, and the T - L others spread over its segments in proportion to their
    lengths (largest remainders), equally spaced on each. The segments between the waypoints then
    lie on the polyline's checked edges, so the seed is as free as the path. (Resampled at equal
    arc length instead, the 12 waypoints of a roadmap path that winds through a cage's opening cut
    its corners: on MBM cage/0001, 5 of the 11 segments collided and the SCO abandoned the seed.)
    With more than T vertices: `_resample` (equal arc length)."""
    L = len(path)
    if L > T or L < 2:
        return _resample(path, T)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)  # (L-1,)
    extra = T - L
    share = seg / seg.sum() * extra if seg.sum() > 0 else np.full(L - 1, extra / (L - 1))
    k = np.floor(share).astype(np.int64)
    rest = extra - int(k.sum())
    k[np.argsort(-(share - k), kind="stable")[:rest]] += 1
    pts = []
    for i in range(L - 1):
        u = np.arange(k[i] + 1) / (k[i] + 1)  # the vertex, then k[i] interior points
        pts.append(path[i] + u[:, None] * (path[i + 1] - path[i]))
    pts.append(path[-1:])
    return np.concatenate(pts)


def _prune(check: _StateChecker, polys: list, T: int, cfg: RoadmapSettings, checks: Tensor, dt, dev) -> list:
    """Polylines of more than T vertices reduced to their fewest vertices joined by free chords:
    every chord between two of a polyline's vertices (its edges are free already) in one batched
    check for all such problems, then the path over the vertices, in order, with the fewest
    chords (a shortest path in hops; dynamic programming over the vertex order). `_fit` then
    keeps the vertices of a polyline of at most T. (Chords of one skipped vertex only, the
    vertex-by-vertex pruning, left MBM cage/0001's retry path above T, and resampled at equal arc
    length it collided.)"""
    polys = list(polys)
    cand = []  # (b, i, j): the chord from vertex i to vertex j > i + 1 of problem b
    for b, p in enumerate(polys):
        if p is not None and len(p) > T:
            L = len(p)
            cand += [(b, i, j) for i in range(L - 2) for j in range(i + 2, L)]
    if not cand:
        return polys
    owner = torch.tensor([c[0] for c in cand], device=dev)
    a = torch.as_tensor(np.stack([polys[b][i] for b, i, _ in cand])).to(dtype=dt, device=dev)
    c_ = torch.as_tensor(np.stack([polys[b][j] for b, _, j in cand])).to(dtype=dt, device=dev)
    with torch.no_grad():
        ok, cnt = _edges_free(check, a, c_, owner, cfg)
    checks.index_add_(0, owner.cpu(), cnt.cpu())
    free: dict = {}
    for (b, i, j), f in zip(cand, ok.tolist()):
        if f:
            free.setdefault(b, set()).add((i, j))
    for b in {c[0] for c in cand}:
        p, fb = polys[b], free.get(b, set())
        L = len(p)
        hops, prev = [0] + [L] * (L - 1), [-1] * L
        for j in range(1, L):
            for i in range(j):
                if (i == j - 1 or (i, j) in fb) and hops[i] + 1 < hops[j]:
                    hops[j], prev[j] = hops[i] + 1, i
        keep, x = [L - 1], L - 1
        while x > 0:
            x = prev[x]
            keep.append(x)
        polys[b] = p[keep[::-1]]
    return polys


def _at(path: np.ndarray, s: np.ndarray, u: float) -> np.ndarray:
    """The point at arc length u of the polyline with cumulative lengths s."""
    return np.stack([np.interp(u, s, path[:, j]) for j in range(path.shape[1])])


def roadmap_paths(problem: Problem, model: CollisionModel, seed: int = 0, salt: int = 1_000_003,
                  settings: RoadmapSettings | None = None) -> RoadmapResult:
    """Lazy-PRM paths start -> goal of a batch of joint-goal problems (module docstring).

    Args:
        problem: B problems with joint goals (``problem.goal``) and a world.
        model: the `CollisionModel` of the checks (the planner's sphere model).
        seed, salt: a problem's samples depend on (seed, salt, its start and goal) only.
        settings: `RoadmapSettings` (default `RoadmapSettings()`).

    Returns:
        a `RoadmapResult` (paths resampled to the problem's T waypoints).
    """
    cfg = settings or RoadmapSettings()
    if not isinstance(cfg, RoadmapSettings):
        raise TypeError(f"settings: expected RoadmapSettings or None, got {type(cfg).__name__}")
    if not isinstance(model, CollisionModel):
        raise TypeError(f"model: expected a CollisionModel, got {type(model).__name__}")
    if problem.goal is None:
        raise ValueError("problem: expected joint goals (problem.goal), got a pose goal")
    if cfg.tree_rounds == 0 and cfg.exit_steps == 0 and cfg.approach_steps == 0:
        return _roadmap(problem, model, seed, salt, cfg)
    # escalation: the plain lazy PRM first, the trees only for the problems it finds no path for.
    # On the 350 MBM dev problems, trees for every problem found more paths (66 of 108 against 55
    # of 112) but fewer of them became valid (50 against 54: tree paths are jagged), and the
    # roadmap took 3x longer; a problem's result still depends on the problem only (each pass
    # does)
    if problem.world is not None and problem.world.batch_size == 1 and problem.batch_size > 1:
        problem = dataclasses.replace(problem, world=problem.world.expand(problem.batch_size))  # for select
    # The approach chains come last, for the problems the trees without them found no path for:
    # with the chains in the trees' pass, on the Panda (box, cage, table_under_pick 1..49, 10
    # each) the roadmap took 1.8x longer per problem and cage/0015 was lost (29 -> 28 valid), while
    # Fetch gained paths only where the trees found none (bookshelf and cage: 2 -> 5 of 12); and
    # only for the problems whose hand can start to back out (`approach_gate`, `_backs_out`): on the
    # Panda the chains' pass was 7.2 of 16.2 s (wall, load 4) of the cage call that ran it, for no path
    # (replayed planner calls, 1..49; through the planner on box, cage, table_under_pick x10, both
    # halves, UR5 all 21 and Fetch shelf + cage 12: every problem's result the same)
    passes = [dataclasses.replace(cfg, tree_rounds=0, exit_steps=0, approach_steps=0)]
    if cfg.tree_rounds or cfg.exit_steps:
        passes.append(dataclasses.replace(cfg, approach_steps=0))
    if cfg.approach_steps:
        passes.append(cfg)
    known = [_Known() for _ in range(problem.batch_size)]  # each problem's verdicts, shared by its passes
    r = _roadmap(problem, model, seed, salt, passes[0], None, known)
    for step_cfg in passes[1:]:
        miss = (~r.found).nonzero().flatten()
        chains = None
        if len(miss) and step_cfg.approach_steps and step_cfg.approach_gate:
            sub = problem.select(miss)
            check = _state_checker(sub, model, step_cfg)
            with torch.no_grad():
                chains, gate = _backs_out(sub.robot, sub.start.detach(), sub.goal.detach(), step_cfg, check)
            r.checks[miss] += min(step_cfg.approach_gate, step_cfg.approach_steps)
            miss, chains = miss[gate], chains[gate]
        if not len(miss):
            break
        r2 = _roadmap(problem.select(miss), model, seed, salt, step_cfg, chains, [known[int(i)] for i in miss])
        r.traj[miss], r.found[miss] = r2.traj, r2.found
        r.checks[miss] += r2.checks
    return r


def _state_checker(problem: Problem, model: CollisionModel, cfg: RoadmapSettings) -> _StateChecker:
    """The yes/no state checks of ``cfg`` on the problems' own scenes (free space where the problem
    has no world; a batch-1 world serves every problem)."""
    B = problem.batch_size
    world = problem.world
    if world is None:
        world = World.empty(B, dtype=problem.start.dtype, device=problem.start.device)
    elif world.batch_size == 1 and B > 1:
        world = world.expand(B)
    return _StateChecker(model, world, cfg.d_obs, cfg.d_self)


def _roadmap(problem: Problem, model: CollisionModel, seed: int, salt: int, cfg: RoadmapSettings,
             chains: Tensor | None = None, known: list | None = None) -> RoadmapResult:
    """`roadmap_paths` with the settings `cfg` in one pass (``chains``: the approach chains when
    computed before, `_grow_trees`).

    ``known``: one `_Known` per problem, the verdicts of its earlier passes, read and filled in
    here (None: none kept). A pass of the same ``seed``, ``salt`` and `samples` draws the same
    samples: their node verdicts and those of the edges among them and the two ends are reused
    instead of checked again, so every path is the one of checking them anew."""
    B, n, T = problem.batch_size, problem.robot.n, problem.n_steps
    dev, dt = problem.start.device, problem.start.dtype
    start, goal = problem.start.detach(), problem.goal.detach()
    robot = problem.robot
    lo, hi = robot.lower.detach().double().cpu().numpy(), robot.upper.detach().double().cpu().numpy()
    span = np.where(np.isfinite(hi - lo), hi - lo, _UNBOUNDED_RANGE)
    lo_b = np.where(np.isfinite(lo), lo, -np.pi)
    N = cfg.samples
    n_uni, n_end = N // 2, N // 4
    n_loc = N - n_uni - n_end
    s0, g0 = start.double().cpu().numpy(), goal.double().cpu().numpy()
    draws = []
    for b, g in enumerate(problem_generators(problem, seed, salt)):
        uni = lo_b + span * g.random((n_uni, n))
        u = g.random((n_loc, 1))
        loc = s0[b] + u * (g0[b] - s0[b]) + cfg.local_std * span * g.standard_normal((n_loc, n))
        side = (np.arange(n_end) % 2)[:, None]
        end = np.where(side, g0[b], s0[b]) + cfg.end_std * span * g.standard_normal((n_end, n))
        draws.append(np.clip(np.concatenate([uni, loc, end]), lo_b, lo_b + span))
    samples = torch.as_tensor(np.stack(draws)).to(start)  # (B, N, n)
    check = _state_checker(problem, model, cfg)
    with torch.no_grad():
        tree, tree_ok, parent, join, tree_checks = _grow_trees(check, robot, start, goal, cfg, problem_generators(problem, seed, salt + 2),
                                                         torch.as_tensor(lo_b).to(start), torch.as_tensor(span).to(start), chains)
        nodes = torch.cat([start[:, None], goal[:, None], tree, samples], 1)  # (B, 2 + C + N, n)
        known = known if known is not None else [_Known() for _ in range(B)]
        if all(k.samples is not None and k.samples.shape[0] == N for k in known):
            node_ok = torch.as_tensor(np.stack([k.samples for k in known]), device=dev)  # (B, N) an earlier pass's
            checks = tree_checks.clone()
        else:
            own = torch.arange(B, device=dev).repeat_interleave(N)
            node_ok = check(samples.reshape(B * N, n), own).reshape(B, N)  # (B, N)
            checks = torch.full((B,), N, dtype=torch.long) + tree_checks
            for k, row in zip(known, node_ok.cpu().numpy()):
                k.samples, k.edges = row, {}
        C = tree.shape[1]
        node_ok = torch.cat([torch.ones(B, 2, dtype=torch.bool, device=dev), tree_ok, node_ok], 1)  # (B, V)
        V = nodes.shape[1]
        # the distances among each problem's free nodes only (every edge joins two of them; the
        # nodes in collision are most of the trees' slots: a dense (V, V) matrix was half the
        # roadmap's time on cage), and each free node's k nearest free nodes
        ok_np = node_ok.cpu().numpy()
        free_i = [np.flatnonzero(ok_np[b]) for b in range(B)]
        dist_np, nn_np = [], []
        for b in range(B):
            x = nodes[b, torch.as_tensor(free_i[b], device=dev)]  # (F, n)
            d = torch.cdist(x, x)  # (F, F)
            dist_np.append(d.cpu().numpy())  # (on the CPU the same memory: its diagonal, never an edge, is set below)
            kk = min(cfg.k, x.shape[0] - 1)
            if kk > 0:
                d.fill_diagonal_(float("inf"))
                nn_np.append(d.topk(kk, dim=1, largest=False)[1].cpu().numpy())  # (F, kk) local indices
            else:
                nn_np.append(np.zeros((x.shape[0], 0), dtype=np.int64))
    tree_ok_np, par_np, join_np = tree_ok.cpu().numpy(), parent.cpu().numpy(), join.cpu().numpy()
    # node -> its index among its problem's free nodes (-1: in collision), for the edge lengths
    local = np.full((B, V), -1, dtype=np.int64)
    for b in range(B):
        local[b, free_i[b]] = np.arange(len(free_i[b]))
    # the candidate edges of each problem as arrays (`_candidate_edges`): ends (E, 2), length,
    # state (0 unchecked, 1 free) and alive (False: found colliding, out of the graph), and the
    # index of each edge (i < j) for the lookups along paths
    ends_e, len_e, state_e, alive_e, eid = [], [], [], [], []
    for b in range(B):
        ij, st = _candidate_edges(free_i[b], nn_np[b], tree_ok_np[b], par_np[b], join_np[b], V)
        ends_e.append(ij)
        len_e.append(np.maximum(dist_np[b][local[b, ij[:, 0]], local[b, ij[:, 1]]], 1e-12))
        state_e.append(st)
        alive_e.append(np.ones(len(ij), dtype=bool))
        eid.append(dict(zip(zip(ij[:, 0].tolist(), ij[:, 1].tolist()), range(len(ij)))))
    found = np.zeros(B, dtype=bool)
    paths: list = [None] * B
    active = list(range(B))
    for rnd in range(cfg.rounds + 1):  # the last pass only collects the paths checked in the last round
        if not active:
            break
        # one Dijkstra over the block-diagonal graph of the active problems
        r, c, w = [], [], []
        for pos, b in enumerate(active):
            ij = ends_e[b][alive_e[b]]
            r.append(ij[:, 0] + pos * V)
            c.append(ij[:, 1] + pos * V)
            w.append(len_e[b][alive_e[b]])
        A = len(active)
        graph = csr_matrix((np.concatenate(w), (np.concatenate(r), np.concatenate(c))), shape=(A * V, A * V))
        # from every start and every goal at once: d[pos] from problem pos's start, d[A + pos] from its goal
        src = np.concatenate([np.arange(A) * V, np.arange(A) * V + 1])
        d, pred = dijkstra(graph, directed=False, indices=src, return_predecessors=True)
        todo, still = [], []
        for pos, b in enumerate(active):
            o = pos * V
            if not np.isfinite(d[pos, o + 1]):
                continue  # no path left in this roadmap: not found
            path = _walk(pred[pos], o, o + 1, o)
            st, ix = state_e[b], eid[b]
            unchecked = {(min(p, q), max(p, q)) for p, q in zip(path[:-1], path[1:]) if st[ix[(min(p, q), max(p, q))]] == 0}
            if not unchecked:
                found[b], paths[b] = True, path
                continue
            # besides the shortest path, the shortest paths through the `paths_per_round` - 1 nodes
            # off it of least length start -> node -> goal, checked in the same batched call: the
            # lazy search drops several candidate paths per round instead of one
            via = d[pos, o:o + V] + d[A + pos, o:o + V]
            via[path] = np.inf
            for v in np.argsort(via, kind="stable")[: cfg.paths_per_round - 1]:
                if not np.isfinite(via[v]):
                    break
                alt = _walk(pred[pos], o, o + v, o) + _walk(pred[A + pos], o + 1, o + v, o)[::-1][1:]
                unchecked |= {(min(p, q), max(p, q)) for p, q in zip(alt[:-1], alt[1:])
                              if st[ix[(min(p, q), max(p, q))]] == 0}
            todo += [(b, e) for e in sorted(unchecked)]
            still.append(b)
        if todo and rnd < cfg.rounds:
            verdicts = _check_edges(check, nodes, todo, known, C, cfg, checks)
            for (b, e), f in zip(todo, verdicts):
                if f:
                    state_e[b][eid[b][e]] = 1
                else:
                    alive_e[b][eid[b][e]] = False
        active = still
    nodes_np = nodes.double().cpu().numpy()
    polys = [nodes_np[b][paths[b]] if found[b] else None for b in range(B)]
    polys = _shortcut(check, polys, problem, seed, salt, cfg, checks, dt, dev)
    polys = _prune(check, polys, T, cfg, checks, dt, dev)
    out = []
    for b in range(B):
        out.append(_fit(polys[b], T) if found[b] else np.linspace(s0[b], g0[b], T))
    traj = torch.as_tensor(np.stack(out)).to(start)
    traj[:, 0], traj[:, -1] = start, goal  # exactly the problem's ends
    return RoadmapResult(traj=traj, found=torch.as_tensor(found, device=dev), checks=checks.to(dev))


@dataclass
class _Known:
    """A problem's verdicts from its earlier roadmap passes (`_roadmap`): ``samples`` ``(N,)`` bool
    (its samples free; None: no pass yet), ``edges`` {(i, j): bool} the edges checked among the
    ends (0, 1) and the samples (sample s as 2 + s), i < j.

    Why: the trees' pass and the chains' pass run on the problems the passes before them missed,
    with the same samples, and checked the samples again. On the planner's roadmap calls of MBM
    Panda box, cage, table_under_pick, bookshelf_small (1..49, 10 each) the same paths (bitwise)
    with 128,789 configurations checked instead of 133,358: the samples' node checks 10,496 ->
    6,144, the lazy searches' edges 35,479 -> 35,262 (the trees' nodes change the graph, so few of
    the plain pass's sample edges are asked again)."""

    samples: np.ndarray | None = None
    edges: dict = dataclasses.field(default_factory=dict)


def _check_edges(check: _StateChecker, nodes: Tensor, todo: list, known: list, C: int, cfg: RoadmapSettings,
                 checks: Tensor) -> list:
    """The verdicts (bools) of the edges ``todo`` [(problem b, (i, j))] between ``nodes (B, V, n)``:
    those among the ends and samples (node 2 + C + s is sample s, C tree slots) from ``known`` where
    an earlier pass checked them, the others in one batched check (counted into ``checks (B,)``
    and kept in ``known``)."""
    def key(i: int, j: int):  # the edge's key among the ends and samples, or None (a tree node)
        if (1 < i < 2 + C) or (1 < j < 2 + C):
            return None
        return (i if i < 2 else i - C, j if j < 2 else j - C)

    keys = [key(*e) for _, e in todo]
    out = [None if k is None else known[b].edges.get(k) for (b, _), k in zip(todo, keys)]
    new = [x for x, v in enumerate(out) if v is None]
    if new:
        dev = nodes.device
        owner = torch.tensor([todo[x][0] for x in new], device=dev)
        ia = torch.tensor([todo[x][1][0] for x in new], device=dev)
        ib = torch.tensor([todo[x][1][1] for x in new], device=dev)
        with torch.no_grad():
            ok, cnt = _edges_free(check, nodes[owner, ia], nodes[owner, ib], owner, cfg)
        checks.index_add_(0, owner.cpu(), cnt.cpu())
        for x, f in zip(new, ok.tolist()):
            out[x] = f
            if keys[x] is not None:
                known[todo[x][0]].edges[keys[x]] = f
    return out


def _candidate_edges(free: np.ndarray, nn: np.ndarray, tree_ok: np.ndarray, parent: np.ndarray, join: np.ndarray,
                     V: int) -> tuple[np.ndarray, np.ndarray]:
    """A problem's candidate edges: the symmetric k-NN graph of its free nodes ``free (F,)`` (``nn
    (F, k)``: local indices of each one's nearest), start -> goal, and its trees' edges (`_grow_trees`:
    the kept slots ``tree_ok (C,)`` to their ``parent (C,)`` and their ``join (C,)`` node), as ``(E, 2)``
    node pairs i < j, each once, in the order of their first appearance in that list, and ``(E,)``
    int8 state: 1 (free) for the trees' edges (checked while growing them), else 0 (unchecked)."""
    a, c = np.repeat(free, nn.shape[1]), free[nn].reshape(-1)  # the k-NN edges
    kept = np.flatnonzero(tree_ok)
    node, par, j = kept + 2, parent[kept], join[kept]
    # an approach chain's free node past its chain's first collision is its own parent: no tree edge
    has_par = par != node
    has_join = (j >= 0) & ((j < 2) | tree_ok[np.maximum(j - 2, 0)])
    tree = np.stack([np.where(has_par, np.minimum(node, par) * V + np.maximum(node, par), -1),
                     np.where(has_join, np.minimum(node, j) * V + np.maximum(node, j), -1)], 1).reshape(-1)
    tree = tree[tree >= 0]  # each slot's edge to its parent, then its join
    keys = np.concatenate([np.minimum(a, c) * V + np.maximum(a, c), [1], tree]).astype(np.int64)  # (0, 1): key 1
    uniq, first = np.unique(keys, return_index=True)
    keys = uniq[np.argsort(first, kind="stable")]  # each edge once, in the order it first appears
    return np.stack([keys // V, keys % V], 1), np.isin(keys, tree).astype(np.int8)


def _walk(pred: np.ndarray, source: int, target: int, off: int) -> list:
    """Block-local node indices (global index - ``off``) of the Dijkstra path source -> target,
    from the predecessor row ``pred`` of that source."""
    path, x = [target], target
    while x != source:
        x = int(pred[x])
        path.append(x)
    return [p - off for p in path[::-1]]


def _shortcut(check: _StateChecker, polys: list, problem: Problem, seed: int, salt: int, cfg: RoadmapSettings,
              checks: Tensor, dt, dev) -> list:
    """Shortened polylines: per round, `shortcut_tries` random chords per problem (arc-length pairs
    drawn from the problem's own generator) checked in one batched call; the free chord that saves
    the most length replaces the part of the path it spans."""
    gens = problem_generators(problem, seed, salt + 1)
    polys = [None if p is None else np.asarray(p, dtype=np.float64) for p in polys]
    for _ in range(cfg.shortcut_rounds):
        cand = []  # (b, u0, u1, a, c)
        for b, p in enumerate(polys):
            if p is None or len(p) <= 2:
                continue
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
            for _t in range(cfg.shortcut_tries):
                u0, u1 = np.sort(gens[b].random(2) * s[-1])
                cand.append((b, u0, u1, _at(p, s, u0), _at(p, s, u1)))
        if not cand:
            break
        owner = torch.tensor([c[0] for c in cand], device=dev)
        a = torch.as_tensor(np.stack([c[3] for c in cand])).to(dtype=dt, device=dev)
        c_ = torch.as_tensor(np.stack([c[4] for c in cand])).to(dtype=dt, device=dev)
        with torch.no_grad():
            ok, cnt = _edges_free(check, a, c_, owner, cfg)
            # the chord's end points themselves lie on checked edges; only the chord is new
        checks.index_add_(0, owner.cpu(), cnt.cpu())
        best = {}
        for (b, u0, u1, pa, pc), f in zip(cand, ok.tolist()):
            if not f:
                continue
            save = (u1 - u0) - float(np.linalg.norm(pc - pa))
            if save > 1e-9 and save > best.get(b, (0.0,))[0]:
                best[b] = (save, u0, u1, pa, pc)
        for b, (_, u0, u1, pa, pc) in best.items():
            p = polys[b]
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
            keep0 = p[s < u0]
            keep1 = p[s > u1]
            polys[b] = np.concatenate([keep0, pa[None], pc[None], keep1])
    return polys
