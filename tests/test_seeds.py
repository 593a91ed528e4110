"""Seeds: via-point paths, batch independence of the draws, scene ranking; seeds from elsewhere
are never trusted without the exact validator."""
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
