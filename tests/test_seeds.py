"""Seeds: via-point paths, batch independence of the draws, scene ranking; seeds from elsewhere
are never trusted without the exact validator."""
import pytest
import torch
from tests.helpers.problems import free_space_problem, make_robot, sphere_obstacle_problem

from torchtraj import Planner, World, make_collision_model, validate
from torchtraj.optim.problem import Problem
from torchtraj.optim.seeds import penetration, via_point_paths, via_point_seeds


def _problem(robot, batch=3, world=None):
    start, goal = free_space_problem(robot, batch=batch)
    return Problem(robot, start, goal, None, world, 9)


def test_via_point_paths_hold_the_ends_and_pass_the_via_point():
    robot = make_robot("panda")
    problem = _problem(robot)
    via = robot.lower + 0.5 * (robot.upper - robot.lower)
    paths = via_point_paths(problem, via.expand(3, 2, robot.n))  # (B, M, T, n)
    assert paths.shape == (3, 2, 9, robot.n)
    assert paths[:, :, 0].equal(problem.start[:, None].expand(3, 2, -1))
    torch.testing.assert_close(paths[:, :, -1], problem.goal[:, None].expand(3, 2, -1), atol=1e-12, rtol=0)
    torch.testing.assert_close(paths[:, :, 4], via.expand(3, 2, robot.n), atol=1e-12, rtol=0)


def test_draws_depend_on_the_problem_only():
    robot = make_robot("panda")
    problem = _problem(robot, batch=3)
    seeds = via_point_seeds(problem, 2, seed=5)
    alone = via_point_seeds(problem.select(torch.tensor([2])), 2, seed=5)
    moved = via_point_seeds(problem.select(torch.tensor([2, 0])), 2, seed=5)
    assert alone[0].equal(seeds[2]) and moved[0].equal(seeds[2]) and moved[1].equal(seeds[0])
    assert not via_point_seeds(problem, 2, seed=5, salt=1).equal(seeds)  # another round: other draws
    assert (seeds >= robot.lower - 1e-12).all() and (seeds <= robot.upper + 1e-12).all()


def test_ranking_prefers_less_penetrating_seeds():
    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot, radius=0.15)
    problem = Problem(robot, start, goal, None, world, 9)
    model = make_collision_model(robot, "spheres")
    ranked = via_point_seeds(problem, 3, seed=0, candidates=24, model=model, d_safe=0.02)[0]  # (3, T, n)
    drawn = via_point_seeds(problem, 24, seed=0)[0]  # the same 24 candidates, unranked
    score = lambda p: penetration(model, world.expand(p.shape[0]), p, 0.02)  # noqa: E731
    assert torch.allclose(score(ranked), score(drawn).sort().values[:3], atol=1e-12)


def test_length_weight_trades_penetration_for_a_shorter_detour():
    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot, radius=0.15)
    problem = Problem(robot, start, goal, None, world, 9)
    model = make_collision_model(robot, "spheres")
    drawn = via_point_seeds(problem, 24, seed=0)[0]  # (24, T, n) the candidates, unranked
    pen = penetration(model, world.expand(24), drawn, 0.02)  # (24,)
    excess = drawn.diff(dim=1).norm(dim=-1).sum(-1) - problem.straight_line()[0].diff(dim=0).norm(dim=-1).sum()
    for w in (0.0, 0.05, 1e3):
        got = via_point_seeds(problem, 1, seed=0, candidates=24, model=model, d_safe=0.02, length_weight=w)[0, 0]
        assert got.equal(drawn[torch.argmin(pen + w * excess)])
    # the penetration-only pick is a longer detour than the length-dominated one
    assert excess[torch.argmin(pen)] > excess[torch.argmin(pen + 1e3 * excess)]
    with pytest.raises(ValueError, match="length_weight"):
        via_point_seeds(problem, 1, model=model, length_weight=-1.0)


def test_a_seed_from_another_scene_is_validated_here():
    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    # a solution of the same start and goal in free space (the straight line) goes through the sphere
    line = Problem(robot, start, goal, None, None, 10).straight_line()
    assert not validate(robot, world, line).valid[0]
    planner = Planner(robot, n_steps=10, backward="none", collision="spheres", d_safe=0.02)
    res = planner(start, goal, world, init=line)
    # the returned verdict is the exact validator's on this scene, for the returned trajectory
    again = validate(robot, world, res.traj)
    assert res.success.equal(again.valid) and res.validation.valid.equal(again.valid)
    assert res.success[0] and not res.traj.equal(line)
    # a foreign seed that is valid here is still checked before it is returned as a success
    empty = planner(start, goal, World.empty(1, dtype=torch.float64), init=res.traj)
    assert empty.success[0] and empty.sco.checks[0] >= 1


# ---------------------------------------------------------------------------- roadmap (lazy PRM)
def _wall_problem(robot):
    """A joint-1 sweep whose straight line drives the hand through a small vertical wall
    (half extents 0.15 x 0.01 x 0.12 m) standing radially at the middle of the sweep."""
    import math

    start = torch.tensor([[0.0, 0.3, 0.0, -1.5, 0.0, 1.8, 0.785]], dtype=robot.dtype)
    goal = start.clone()
    goal[:, 0] = 1.2
    mid = start.clone()
    mid[:, 0] = 0.6
    hand = robot.link_poses(mid)[0, robot.link_index("panda_hand"), :3, 3].tolist()
    world = World.from_obstacles([{"kind": "box", "size": [0.15, 0.01, 0.12], "position": hand,
                                   "quaternion": [math.cos(0.3), 0.0, 0.0, math.sin(0.3)]}], dtype=robot.dtype)
    return start, goal, world


def test_roadmap_finds_a_path_around_a_wall():
    from torchtraj.optim.roadmap import RoadmapSettings, free_states, roadmap_paths

    robot = make_robot("panda")
    start, goal, world = _wall_problem(robot)
    model = make_collision_model(robot, "spheres")
    problem = Problem(robot, start, goal, None, world, 12)
    line = problem.straight_line()
    assert not free_states(model, world, line).all() and not validate(robot, world, line).valid[0]
    r = roadmap_paths(problem, model, seed=0)
    assert r.found.tolist() == [True] and r.traj.shape == (1, 12, robot.n)
    assert r.traj[:, 0].equal(start) and r.traj[:, -1].equal(goal)
    assert (r.traj >= robot.lower - 1e-12).all() and (r.traj <= robot.upper + 1e-12).all()
    # every waypoint is free on the sphere model at the roadmap's margins
    cfg = RoadmapSettings()
    assert free_states(model, world, r.traj, cfg.d_obs, cfg.d_self).all()
    # a roadmap with one round cannot get around: the straight line is its first path, and it collides
    one = roadmap_paths(problem, model, seed=0, settings=RoadmapSettings(rounds=1))
    assert one.found.tolist() == [False] and torch.allclose(one.traj, line, atol=1e-12)


def test_roadmap_paths_depend_on_the_problem_only():
    from torchtraj.optim.roadmap import RoadmapSettings, roadmap_paths

    robot = make_robot("panda")
    start, goal, world = _wall_problem(robot)
    s2, g2 = free_space_problem(robot, batch=1, seed=3)
    model = make_collision_model(robot, "spheres")
    cfg = RoadmapSettings(samples=64, rounds=24)
    alone = roadmap_paths(Problem(robot, start, goal, None, world, 12), model, seed=1, settings=cfg)
    # the same problem second in a batch, beside a problem of another scene
    both = World.stack([World.empty(1, dtype=robot.dtype), world])
    pair = roadmap_paths(Problem(robot, torch.cat([s2, start]), torch.cat([g2, goal]), None, both, 12), model, seed=1,
                         settings=cfg)
    assert pair.traj[1].equal(alone.traj[0]) and pair.found[1] == alone.found[0]
    assert pair.checks[1] == alone.checks[0]
    # a free-space problem: the straight line start -> goal is the first path, and it is free
    assert pair.found[0] and torch.allclose(pair.traj[0], Problem(robot, s2, g2, None, None, 12).straight_line()[0],
                                            atol=1e-12)
    other = roadmap_paths(Problem(robot, start, goal, None, world, 12), model, seed=2, settings=cfg)
    assert not other.traj.equal(alone.traj) or not alone.found[0]  # another seed: other samples


def test_the_planners_roadmap_seed_is_validated_on_the_scene():
    from torchtraj.optim.roadmap import RoadmapSettings, roadmap_paths
    from torchtraj.planner import ROADMAP_SEED

    robot = make_robot("panda")
    start, goal, world = _wall_problem(robot)
    planner = Planner(robot, n_steps=12, backward="none", n_starts=ROADMAP_SEED + 1, max_starts=ROADMAP_SEED + 1)
    problem = Problem(robot, start, goal, None, world, 12)
    seed = planner._seed_paths(problem, [ROADMAP_SEED], planner.collision)
    r = roadmap_paths(problem, planner.collision.model, seed=planner.seed, salt=ROADMAP_SEED,
                      settings=RoadmapSettings(d_self=planner.collision.d_self))
    assert r.found[0] and seed.equal(r.traj)
    res = planner(start, goal, world)
    again = validate(robot, world, res.traj)
    assert res.success.equal(again.valid) and res.validation.valid.equal(again.valid) and res.success[0]
    # a roadmap path of another scene (here: free space, the straight line) given as the first start
    # is run and judged on this scene, never taken as it is
    free = roadmap_paths(Problem(robot, start, goal, None, World.empty(1, dtype=robot.dtype), 12),
                         planner.collision.model)
    assert free.found[0] and not validate(robot, world, free.traj).valid[0]
    res2 = Planner(robot, n_steps=12, backward="none", n_starts=1, max_starts=1)(start, goal, world, init=free.traj)
    assert res2.success.equal(validate(robot, world, res2.traj).valid) and not res2.traj.equal(free.traj)


# ---------------------------------------------------------------------------- roadmap trees and exit chains
def test_exit_nodes_translate_the_tip_and_hold_its_orientation():
    from torchtraj.optim.roadmap import exit_nodes, tip_link

    robot = make_robot("panda")
    q = torch.tensor([[0.0, 0.3, 0.0, -1.5, 0.0, 1.8, 0.785], [0.5, -0.2, 0.3, -2.0, 0.1, 2.2, 0.3]], dtype=robot.dtype)
    li = tip_link(robot)
    assert bool(robot.moved_by[li].all())  # a link every planned joint moves
    steps, h = 3, 0.02
    x = exit_nodes(robot, q, steps, h)
    assert x.shape == (2, 12 * steps, robot.n)
    assert (x >= robot.lower - 1e-12).all() and (x <= robot.upper + 1e-12).all()
    T0 = robot.link_poses(q)[:, li]  # (B, 4, 4)
    T = robot.link_poses(x)[:, :, li].reshape(2, 12, steps, 4, 4)
    axes = torch.cat([torch.eye(3), -torch.eye(3)]).to(q)
    dirs = torch.cat([torch.einsum("bij,dj->bdi", T0[:, :3, :3], axes), axes[None].expand(2, 6, 3)], 1)  # (B, 12, 3)
    k = torch.arange(1, steps + 1, dtype=q.dtype)
    want = T0[:, None, None, :3, 3] + h * k[None, None, :, None] * dirs[:, :, None]
    err = (T[..., :3, 3] - want).norm(dim=-1)  # (B, 12, steps)
    # the first pose is near the arm's stretched singularity, where the damped steps fall short
    # along the stretched direction; every step still moves the tip toward its direction
    moved = ((T[..., :3, 3] - T0[:, None, None, :3, 3]) * dirs[:, :, None]).sum(-1)  # (B, 12, steps)
    assert (moved > 0.5 * h * k).all()
    # a well-conditioned pose: within 30% of the commanded motion (the damping shortens the steps)
    assert (err[1] < 0.3 * h * k).all(), err[1]
    # orientation held: the rotation between the tip's frames stays near the identity
    rel = T0[:, None, None, :3, :3].transpose(-1, -2) @ T[..., :3, :3]
    assert (rel - torch.eye(3, dtype=q.dtype)).abs().max() < 2e-2
    assert exit_nodes(robot, q, 0, h).shape == (2, 0, robot.n)


@pytest.mark.parametrize("task", [{}, {"task_kids": 4}, {"task_kids": 4, "task_hold": True}])
def test_roadmap_trees_hold_only_free_nodes_and_edges_and_depend_on_the_problem_only(task):
    from torchtraj.optim import roadmap as rm
    from torchtraj.optim.seeds import problem_generators

    robot = make_robot("panda")
    start, goal, world = _wall_problem(robot)
    model = make_collision_model(robot, "spheres")
    cfg = rm.RoadmapSettings(exit_steps=2, tree_rounds=4, tree_kids=8, **task)
    check = rm._StateChecker(model, world, cfg.d_obs, cfg.d_self)
    problem = Problem(robot, start, goal, None, world, 12)
    lo, span = robot.lower, robot.upper - robot.lower
    nodes, ok, parent, join, checks = rm._grow_trees(check, robot, start, goal, cfg, problem_generators(problem, 0, 3), lo, span)
    C = 2 * 12 * cfg.exit_steps + 2 * cfg.approach_steps + 2 * cfg.tree_rounds * (cfg.tree_kids + cfg.task_kids)
    assert nodes.shape == (1, C, robot.n) and ok.shape == parent.shape == join.shape == (1, C)
    assert ok.sum() > 0 and int(checks[0]) >= C
    assert (nodes >= lo - 1e-12).all() and (nodes <= robot.upper + 1e-12).all()
    kept = ok[0].nonzero().flatten()
    assert rm.free_states(model, world, nodes[:, kept], cfg.d_obs, cfg.d_self).all()
    full = torch.cat([start, goal, nodes[0]])  # roadmap node i = full[i]
    par = parent[0, kept]
    # a kept, older parent; or itself: an approach chain's free node past its chain's first collision
    linked = par != kept + 2
    assert ((par < 2) | ok[0, (par - 2).clamp(min=0)]).all() and (par[linked] < kept[linked] + 2).all()
    A = slice(2 * 12 * cfg.exit_steps, 2 * 12 * cfg.exit_steps + 2 * cfg.approach_steps)
    assert ((kept[~linked] >= A.start) & (kept[~linked] < A.stop)).all()
    free, _ = rm._edges_free(check, full[par[linked]], full[kept[linked] + 2], torch.zeros(int(linked.sum()), dtype=torch.long), cfg)
    assert free.all()
    joined = join[0, kept] >= 0
    assert torch.allclose(full[join[0, kept][joined]], full[kept + 2][joined])  # a join lands on the node
    # the same problem second in a batch, beside a problem of another scene: the same trees
    s2, g2 = free_space_problem(robot, batch=1, seed=3)
    both = World.stack([World.empty(1, dtype=robot.dtype), world])
    pair = Problem(robot, torch.cat([s2, start]), torch.cat([g2, goal]), None, both, 12)
    check2 = rm._StateChecker(model, both, cfg.d_obs, cfg.d_self)
    out = rm._grow_trees(check2, robot, pair.start, pair.goal, cfg, problem_generators(pair, 0, 3), lo, span)
    assert out[0][1].equal(nodes[0]) and out[1][1].equal(ok[0]) and out[2][1].equal(parent[0]) and out[4][1] == checks[0]


@pytest.mark.parametrize("hold", [False, True])
def test_task_space_children_step_the_tip_toward_workspace_targets(hold):
    """The trees' task-space children (RoadmapSettings.task_kids): each kept one moves the tip of
    its parent (the tree node whose tip is nearest to a workspace target) by at most about
    task_step m, with the tip's orientation held when task_hold; they reach farther from the
    roots in the workspace than task_step (the tree grows), and every one is free with its edge."""
    from torchtraj.optim import roadmap as rm
    from torchtraj.optim.seeds import problem_generators

    robot = make_robot("panda")
    start, goal = free_space_problem(robot, batch=2, seed=4)
    world = World.empty(2, dtype=robot.dtype)
    model = make_collision_model(robot, "spheres")
    cfg = rm.RoadmapSettings(tree_rounds=6, tree_kids=0, task_kids=6, task_step=0.04, task_hold=hold, approach_steps=0)
    check = rm._StateChecker(model, world, cfg.d_obs, cfg.d_self)
    problem = Problem(robot, start, goal, None, world, 12)
    lo, span = robot.lower, robot.upper - robot.lower
    nodes, ok, parent, join, _ = rm._grow_trees(check, robot, start, goal, cfg, problem_generators(problem, 0, 3), lo, span)
    assert nodes.shape == (2, 2 * 6 * 6, robot.n) and (join < 0).all()
    li = rm.tip_link(robot)
    for b in range(2):
        full = torch.cat([start[b:b + 1], goal[b:b + 1], nodes[b]])
        kept = ok[b].nonzero().flatten()
        assert len(kept) > 0.5 * nodes.shape[1]  # free space: most steps are kept (joint limits clip a few)
        T = robot.link_poses(full)[:, li]  # (V, 4, 4)
        par = parent[b, kept]
        assert ((par < 2) | ok[b, (par - 2).clamp(min=0)]).all() and (par < kept + 2).all()
        step = (T[kept + 2, :3, 3] - T[par, :3, 3]).norm(dim=-1)
        assert (step <= 1.25 * cfg.task_step).all(), step.max()  # a linearized step: within 25%
        assert (step > 0.2 * cfg.task_step).float().mean() > 0.8
        if hold:
            rel = T[par, :3, :3].transpose(-1, -2) @ T[kept + 2, :3, :3]
            assert (rel - torch.eye(3, dtype=robot.dtype)).abs().amax() < 0.05
        root = T[:2, :3, 3]
        side = torch.arange(nodes.shape[1]) // 6 % 2  # per round: 6 children of the start, then 6 of the goal
        reach = (T[kept + 2, :3, 3] - root[side[kept]]).norm(dim=-1)
        assert reach.max() > 2.5 * cfg.task_step


def test_roadmap_trees_reach_goals_in_a_pocket(mbm_panda):
    """Goals grasping an object inside a cage (MBM cage, the first six problems, numbers 1..11):
    the plain lazy PRM (no trees) finds at most one path, its samples rarely land in the pocket's
    exit; with the trees (task-space children included, the default) the roadmap finds half of
    them or more (the slow test below: the task-space children's gain on 25), and a path's T
    waypoints keep its vertices (`_fit`) where it has at most T after `_prune`: the segments
    between waypoints are free on the sphere model, as the path's edges were."""
    from torchtraj.optim.roadmap import RoadmapSettings, _edges_free, _StateChecker, free_states, roadmap_paths

    robot = make_robot("panda")
    cage = [q for q in mbm_panda if q.family == "cage"][:6]
    coll = Planner(robot, backward="none").collision  # the planner's sphere model and self margin
    model = coll.model
    world = World.stack([q.world for q in cage])
    problem = Problem(robot, torch.stack([q.start for q in cage]), torch.stack([q.goal for q in cage]), None, world, 12)
    plain = roadmap_paths(problem, model, seed=0, salt=2, settings=RoadmapSettings(tree_rounds=0, approach_steps=0,
                                                                                 d_self=coll.d_self))
    joint = roadmap_paths(problem, model, seed=0, salt=2, settings=RoadmapSettings(task_kids=0, approach_steps=0,
                                                                                 d_self=coll.d_self))
    r = roadmap_paths(problem, model, seed=0, salt=2, settings=RoadmapSettings(d_self=coll.d_self))
    assert int(plain.found.sum()) <= 1
    assert int(r.found.sum()) >= 3 and int(r.found.sum()) >= int(joint.found.sum())
    # the plain pass, then the trees where it found none
    assert (r.checks[~plain.found] > plain.checks[~plain.found]).all() and r.found[plain.found].all()
    cfg = RoadmapSettings(d_self=coll.d_self)
    ok = r.found.nonzero().flatten()
    assert free_states(model, world[ok], r.traj[ok], cfg.d_obs, cfg.d_self).all()
    check = _StateChecker(model, world, cfg.d_obs, cfg.d_self)
    a, b = r.traj[ok, :-1].reshape(-1, robot.n), r.traj[ok, 1:].reshape(-1, robot.n)
    free, _ = _edges_free(check, a, b, ok.repeat_interleave(11), cfg)
    # a path that keeps more than T vertices after `_prune` is resampled at equal arc length,
    # whose segments may cut a corner: nearly all segments free, not all
    assert free.float().mean() > 0.9, free


@pytest.mark.slow
def test_task_space_children_find_more_paths_into_cages(mbm_panda):
    """MBM cage, numbers 1..49 (25 problems, the half the roadmap was tuned on): the default trees
    (with task-space children) find at least 1.5 times as many paths as joint-space children
    alone (measured here 17 against 11; 21 against 7 on the benchmark's float32-parsed problems,
    whose draws differ)."""
    from torchtraj.optim.roadmap import RoadmapSettings, roadmap_paths

    robot = make_robot("panda")
    cage = [q for q in mbm_panda if q.family == "cage" and q.index < 50]
    coll = Planner(robot, backward="none").collision
    world = World.stack([q.world for q in cage])
    problem = Problem(robot, torch.stack([q.start for q in cage]), torch.stack([q.goal for q in cage]), None, world, 12)
    joint = roadmap_paths(problem, coll.model, seed=0, salt=2, settings=RoadmapSettings(task_kids=0, d_self=coll.d_self))
    r = roadmap_paths(problem, coll.model, seed=0, salt=2, settings=RoadmapSettings(d_self=coll.d_self))
    print("found: joint-space trees", int(joint.found.sum()), "default", int(r.found.sum()), "of", len(cage))
    assert int(r.found.sum()) >= 1.5 * int(joint.found.sum()) and int(r.found.sum()) >= 0.6 * len(cage)


def test_fit_keeps_the_vertices_of_a_short_polyline():
    import numpy as np

    from torchtraj.optim.roadmap import _fit, _resample

    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 3.0], [0.5, 3.0]])
    out = _fit(path, 10)
    assert out.shape == (10, 2)
    for v in path:  # every vertex is a waypoint
        assert np.abs(out - v).sum(1).min() < 1e-12
    assert np.allclose(out[0], path[0]) and np.allclose(out[-1], path[-1])
    # the waypoints run along the polyline in order: the same length as the polyline
    length = lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).sum()  # noqa: E731
    assert abs(length(out) - length(path)) < 1e-12
    # the 6 extra points go to the long segment mostly (lengths 1, 3, 0.5)
    assert ((out[:, 0] == 1.0) & (out[:, 1] > 0) & (out[:, 1] < 3)).sum() >= 3
    many = np.stack([np.linspace(0, 1, 20), np.linspace(0, 1, 20) ** 2], 1)
    assert np.allclose(_fit(many, 10), _resample(many, 10))  # more vertices than waypoints


def test_roadmap_grows_trees_only_where_the_plain_roadmap_finds_no_path():
    from torchtraj.optim.roadmap import RoadmapSettings, roadmap_paths

    robot = make_robot("panda")
    start, goal, world = _wall_problem(robot)
    model = make_collision_model(robot, "spheres")
    problem = Problem(robot, start, goal, None, world, 12)
    plain = roadmap_paths(problem, model, seed=0, settings=RoadmapSettings(tree_rounds=0))
    r = roadmap_paths(problem, model, seed=0)
    assert plain.found[0] and r.traj.equal(plain.traj) and r.checks.equal(plain.checks)


def test_the_roadmap_retry_seed_is_a_second_roadmap_with_a_larger_budget():
    """Seed ROADMAP_RETRY[0] of a problem is a roadmap path drawn with its own salt and the larger
    budget ROADMAP_RETRY[1] (not a via-point seed); with ROADMAP_SEED < 0 there is no roadmap at all."""
    import torchtraj.planner as plan_mod
    from torchtraj.optim.roadmap import RoadmapSettings, roadmap_paths
    from torchtraj.planner import ROADMAP_RETRY

    robot = make_robot("panda")
    start, goal, world = _wall_problem(robot)
    j, budget = ROADMAP_RETRY
    assert j > plan_mod.ROADMAP_SEED >= 0 and budget["samples"] > RoadmapSettings().samples
    planner = Planner(robot, n_steps=12, backward="none")
    problem = Problem(robot, start, goal, None, world, 12)
    seed = planner._seed_paths(problem, [j], planner.collision)
    r = roadmap_paths(problem, planner.collision.model, seed=planner.seed, salt=j,
                      settings=RoadmapSettings(d_self=planner.collision.d_self, **budget))
    assert r.found[0] and seed.equal(r.traj)
    via = planner._seed_paths(problem, [j - 1], planner.collision)  # a via-point seed
    assert not via.equal(seed)
    keep, plan_mod.ROADMAP_SEED = plan_mod.ROADMAP_SEED, -1
    try:
        off = planner._seed_paths(problem, [j], planner.collision)
    finally:
        plan_mod.ROADMAP_SEED = keep
    assert not off.equal(seed)


def test_the_planners_via_point_seeds_weigh_their_detour():
    import torchtraj.planner as plan

    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot, radius=0.15)
    planner = Planner(robot, n_steps=9, backward="none", collision="spheres", d_safe=0.02)
    problem = Problem(robot, start, goal, None, world, 9)
    coll = planner.collision
    seed1 = planner._seeds(problem, None, 2, coll)[:, 1]  # (B, T, n) the first via-point seed
    kw = dict(seed=planner.seed, salt=1, model=coll.model, d_safe=coll.d_safe)
    weighted = via_point_seeds(problem, 1, length_weight=plan.SEED_LENGTH_WEIGHT, **kw)[:, 0]
    assert plan.SEED_LENGTH_WEIGHT > 0 and seed1.equal(weighted)
    # ... here not the least penetrating candidate: a shorter one
    plain = via_point_seeds(problem, 1, **kw)[:, 0]
    length = lambda p: p.diff(dim=1).norm(dim=-1).sum(-1)  # noqa: E731
    assert (length(seed1) < length(plain)).all()
