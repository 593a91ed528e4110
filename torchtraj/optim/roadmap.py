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
5. resample to T waypoints at equal arc length.

The check is the sphere model `CollisionModel.rows` at configurations (discrete rows): obstacle
pairs below ``d_obs`` and self pairs below ``d_self`` collide. It is only a seed: the planner runs
the SCO from it and judges the result by the exact validator, never the roadmap.

Determinism: a problem's samples come from its own generator (`seeds.problem_generators`, seeded by
(seed, salt, its start and goal)); its graph, checks and shortcuts use its own scene and samples
only, so its path never depends on its batch-mates or its position in the batch. The tensor work
runs on the problem's device; the graph search runs on the CPU (scipy).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from torch import Tensor

from torchtraj.collision.base import CollisionModel
from torchtraj.collision.world import World
from torchtraj.optim.problem import Problem
from torchtraj.optim.seeds import problem_generators

__all__ = ["RoadmapSettings", "RoadmapResult", "roadmap_paths", "free_states"]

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

    def __post_init__(self) -> None:
        for name in ("samples", "k", "rounds", "paths_per_round"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {v!r}")
        for name in ("shortcut_rounds", "shortcut_tries"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name}: expected an int >= 0, got {v!r}")
        if not (np.isfinite(self.step) and self.step > 0):
            raise ValueError(f"step: expected a finite number > 0, got {self.step!r}")
        if not (np.isfinite(self.local_std) and self.local_std > 0):
            raise ValueError(f"local_std: expected a finite number > 0, got {self.local_std!r}")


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
    """Free configurations of a batch's problems: `free_states` on the worlds of their owners.

    (A dense variant without rows, sphere centres against every obstacle and self pair, agreed
    with the rows on 6,000 MBM configurations but took 5 to 10 times longer: the model's broad
    phase on link balls skips most pairs; measured on cage, bookshelf_small, table_under_pick.)
    """

    def __init__(self, model: CollisionModel, world: World, d_obs: float, d_self: float):
        self.model, self.world, self.d_obs, self.d_self = model, world, float(d_obs), float(d_self)

    def __call__(self, q: Tensor, owner: Tensor) -> Tensor:
        """``(Q,)`` bool: configurations ``q (Q, n)`` of problems ``owner (Q,)`` free."""
        if q.shape[0] == 0:
            return torch.ones(0, dtype=torch.bool, device=q.device)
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


_STRIDES = (4, 1)  # the passes of an edge check (`_edges_free`)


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


def _edges_free(check: _StateChecker, a: Tensor, b: Tensor, owner: Tensor, cfg: RoadmapSettings) -> tuple[Tensor, Tensor]:
    """``(E,)`` bool free edges a -> b of problems ``owner (E,)``, and ``(E,)`` points checked
    (only the real interior points are checked)."""
    if a.shape[0] == 0:
        return torch.ones(0, dtype=torch.bool, device=a.device), torch.zeros(0, dtype=torch.long, device=a.device)
    pts, real = _edge_points(a, b, cfg.step)  # (E, m, n), (E, m)
    # passes with the same verdicts as one: every 4th point, then the rest, each pass on the edges
    # still free (most roadmap edges collide, and most collisions show coarsely): on 10
    # table_under_pick problems the same paths with 37% fewer configurations checked
    ok = torch.ones_like(real)
    done = torch.zeros_like(real)
    idx = torch.arange(real.shape[1], device=real.device) + 1  # (m,) point i of the edge
    for stride in _STRIDES:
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
    B, n, T = problem.batch_size, problem.robot.n, problem.n_steps
    dev, dt = problem.start.device, problem.start.dtype
    start, goal = problem.start.detach(), problem.goal.detach()
    world = problem.world if problem.world is not None else World.empty(B, dtype=dt, device=dev)
    if world.batch_size == 1 and B > 1:
        world = world.expand(B)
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
    nodes = torch.cat([start[:, None], goal[:, None], torch.as_tensor(np.stack(draws)).to(start)], 1)  # (B, 2+N, n)
    checks = torch.full((B,), N, dtype=torch.long)
    check = _StateChecker(model, world, cfg.d_obs, cfg.d_self)
    with torch.no_grad():
        own = torch.arange(B, device=dev).repeat_interleave(N)
        node_ok = check(nodes[:, 2:].reshape(B * N, n), own).reshape(B, N)  # (B, N)
        node_ok = torch.cat([torch.ones(B, 2, dtype=torch.bool, device=dev), node_ok], 1)  # (B, 2+N)
        V = nodes.shape[1]
        dist = torch.cdist(nodes, nodes)  # (B, V, V)
        masked = dist.masked_fill(~(node_ok[:, :, None] & node_ok[:, None, :]), float("inf"))
        masked.diagonal(dim1=1, dim2=2).fill_(float("inf"))
        kk = min(cfg.k, V - 1)
        nn_d, nn_i = masked.topk(kk, dim=2, largest=False)  # (B, V, k)
    nn_d, nn_i = nn_d.cpu().numpy(), nn_i.cpu().numpy()
    dist_np = dist.cpu().numpy()
    # candidate edges: symmetric k-NN graph plus start-goal, as per-problem dicts (i < j) -> state
    # (0 unchecked, 1 free); colliding edges are deleted
    edges = []
    for b in range(B):
        e = {}
        fin = np.isfinite(nn_d[b])
        for i, j in zip(*np.nonzero(fin)):
            a, c = int(i), int(nn_i[b, i, j])
            e[(min(a, c), max(a, c))] = 0
        e[(0, 1)] = 0
        edges.append(e)
    found = np.zeros(B, dtype=bool)
    paths: list = [None] * B
    active = list(range(B))
    for rnd in range(cfg.rounds + 1):  # the last pass only collects the paths checked in the last round
        if not active:
            break
        # one Dijkstra over the block-diagonal graph of the active problems
        r, c, w = [], [], []
        for pos, b in enumerate(active):
            ij = np.array(list(edges[b].keys()), dtype=np.int64).reshape(-1, 2)
            r.append(ij[:, 0] + pos * V)
            c.append(ij[:, 1] + pos * V)
            w.append(np.maximum(dist_np[b][ij[:, 0], ij[:, 1]], 1e-12))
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
            unchecked = {(min(p, q), max(p, q)) for p, q in zip(path[:-1], path[1:]) if edges[b][(min(p, q), max(p, q))] == 0}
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
                              if edges[b][(min(p, q), max(p, q))] == 0}
            todo += [(b, e) for e in sorted(unchecked)]
            still.append(b)
        if todo and rnd < cfg.rounds:
            owner = torch.tensor([b for b, _ in todo], device=dev)
            ia = torch.tensor([e[0] for _, e in todo], device=dev)
            ib = torch.tensor([e[1] for _, e in todo], device=dev)
            with torch.no_grad():
                ok, cnt = _edges_free(check, nodes[owner, ia], nodes[owner, ib], owner, cfg)
            checks.index_add_(0, owner.cpu(), cnt.cpu())
            for (b, e), f in zip(todo, ok.tolist()):
                if f:
                    edges[b][e] = 1
                else:
                    del edges[b][e]
        active = still
    nodes_np = nodes.double().cpu().numpy()
    polys = [nodes_np[b][paths[b]] if found[b] else None for b in range(B)]
    polys = _shortcut(check, polys, problem, seed, salt, cfg, checks, dt, dev)
    out = []
    for b in range(B):
        out.append(_resample(polys[b], T) if found[b] else np.linspace(s0[b], g0[b], T))
    traj = torch.as_tensor(np.stack(out)).to(start)
    traj[:, 0], traj[:, -1] = start, goal  # exactly the problem's ends
    return RoadmapResult(traj=traj, found=torch.as_tensor(found, device=dev), checks=checks.to(dev))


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
