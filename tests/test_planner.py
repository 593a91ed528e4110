"""Planner: known answers, goals, batch isolation, determinism, dtypes, bad input."""
import pytest
import torch
from tests.helpers.problems import free_space_problem, make_robot, sphere_obstacle_problem

import torchtraj
from torchtraj import Planner, PoseTarget, SCOSettings, Status, UserTerm, World


def _planner(robot, **kw):
    kw.setdefault("n_steps", 10)
    kw.setdefault("backward", "none")
    return Planner(robot, **kw)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_free_space_straight_line_is_optimal(dtype):
    robot = make_robot("panda", dtype)
    start, goal = free_space_problem(robot, batch=3)
    res = _planner(robot, collision=None)(start, goal)
    line = start[:, None] + torch.linspace(0, 1, 10, dtype=dtype)[None, :, None] * (goal - start)[:, None]
    assert res.traj.dtype == dtype and res.traj.shape == (3, 10, 7)
    torch.testing.assert_close(res.traj, line, atol=1e-5, rtol=0)
    assert (res.status == Status.CONVERGED).all() and res.success.all()


@pytest.mark.parametrize("backend", ["spheres", "fcl"])
def test_sphere_obstacle_keeps_safety_distance(backend):
    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    # a polish budget above what convergence needs: the planner ends at TrajOpt's optimum
    planner = _planner(robot, collision=backend, d_safe=0.02, n_steps=12, settings=SCOSettings(polish_iters=100))
    straight = planner.collision.model.rows(
        start[:, None] + torch.linspace(0, 1, 12, dtype=torch.float64)[None, :, None] * (goal - start)[:, None],
        world, 0.0, continuous=False, self_collision=False)
    assert len(straight) > 0  # the straight line collides
    res = planner(start, goal, world)
    assert res.status[0] == Status.CONVERGED and res.success[0]
    assert res.traj[0, 0].equal(start[0]) and res.traj[0, -1].equal(goal[0])
    # the solution keeps d_safe (up to the constraint tolerance) from the obstacle, by the exact model
    from torchtraj import make_collision_model

    exact = make_collision_model(robot, "fcl").rows(res.traj, world, 0.05, continuous=False, self_collision=False)
    assert exact.sd.min() >= 0.02 - 2e-3 if backend == "fcl" else exact.sd.min() >= 0.0
    # and it is active: the optimum touches the margin rather than staying far away
    model_rows = planner.collision.model.rows(res.traj, world, 0.05, continuous=True, self_collision=False)
    assert model_rows.sd.min() <= 0.02 + 5e-3


def test_pose_goal_reached():
    robot = make_robot("panda")
    start, goal = free_space_problem(robot, batch=2, seed=3)
    T = robot.link_poses(goal)[:, robot.link_index("panda_hand")]
    from pytorch_kinematics.transforms import matrix_to_quaternion

    target = PoseTarget("panda_hand", T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3]))
    res = _planner(robot, collision=None)(start, target)
    reached = robot.link_poses(res.traj[:, -1])[:, robot.link_index("panda_hand")]
    assert (reached[:, :3, 3] - T[:, :3, 3]).norm(dim=-1).max() < 5e-3
    assert res.success.all() and (res.status == Status.CONVERGED).all()


def test_batch_isolation_and_determinism():
    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    planner = _planner(robot, collision="fcl")
    alone = planner(start, goal, world)
    # a second problem whose goal lies inside the obstacle: impossible
    bad_goal = goal.clone()
    bad_goal[0, 0] = 0.6
    both = planner(torch.cat([start, start]), torch.cat([goal, bad_goal]), world)
    assert both.status[1] == Status.INVALID_GOAL and not both.success[1] and not both.valid_goal[1]
    # up to proxsuite's run-to-run rounding (see the repeat below)
    torch.testing.assert_close(both.traj[0], alone.traj[0], atol=1e-5, rtol=0)
    assert both.status[0] == alone.status[0] and both.iterations[0] == alone.iterations[0]
    again = planner(start, goal, world)
    # repeat runs take the same decisions (statuses, steps, QP counts) and agree to the QP
    # solver's accuracy, not bitwise: proxsuite's solutions vary by ~1e-11 between runs (Eigen's
    # alignment-dependent vector paths), and a polished start stops before convergence (which
    # would contract the difference), so the returned points differed by up to 2.8e-6 rad
    # (measured, this problem, 1 run in 2)
    torch.testing.assert_close(again.traj, alone.traj, atol=1e-5, rtol=0)
    assert again.iterations.equal(alone.iterations) and again.qp_solves.equal(alone.qp_solves)


def test_start_outside_limits_gets_a_status():
    robot = make_robot("panda")
    start, goal = free_space_problem(robot, batch=2)
    start[1, 3] = robot.upper[3] + 0.3
    res = _planner(robot, collision=None)(start, goal)
    assert res.status.tolist() == [Status.CONVERGED, Status.INVALID_START]
    assert res.success.tolist() == [True, False] and not torch.isnan(res.traj).any()


def test_warm_start_from_solution_converges_at_once():
    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    planner = _planner(robot, collision="fcl", settings=SCOSettings(polish_iters=100))  # polish to convergence
    cold = planner(start, goal, world)
    assert cold.status[0] == Status.CONVERGED
    warm = planner(start, goal, world, init=cold.traj)
    assert warm.success[0] and warm.iterations[0] <= 1 < cold.iterations[0]


def test_multi_start_keeps_a_valid_start():
    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    res = _planner(robot, collision="fcl", n_starts=3)(start, goal, world)
    # res.sco holds the kept start only; the starts raced, the first valid one stopped the others
    assert res.success[0] and res.sco.traj.shape[0] == 1 and 0 <= int(res.start_index[0]) < 3
    assert res.qp_solves_all[0] >= res.qp_solves[0] and res.traj.equal(res.sco.traj)


@pytest.mark.parametrize("kwargs", [{}, {"backward": "none"}], ids=["defaults", "backward-none"])
def test_defaults_stop_valid_and_polish(kwargs):
    """Planner(robot) defaults on plain inputs: 12 waypoints, 2 racing starts of up to 8,
    first-feasible stop + polish; a differentiated call (or search="converge") keeps one start."""
    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    assert (Planner(robot, search="converge").n_starts, Planner(robot, search="converge").max_starts) == (1, 1)
    assert Planner(robot).starts(racing=False) == (1, 1)
    planner = Planner(robot, **kwargs)
    assert planner.n_steps == 12 and planner.n_starts == 2 and planner.max_starts == 8
    res = planner(start, goal, world)
    assert res.traj.grad_fn is None  # plain inputs, weights not learnable: no backward graph, a racing call
    assert res.success[0] and res.status[0] in (Status.CONVERGED, Status.FEASIBLE)
    assert res.validation.valid[0] and res.iterations[0] == len(res.sco.steps[0])
    assert res.iterations[0] <= res.qp_solves[0] <= res.qp_solves_all[0]
    # no graph: no final convexification and QP at the kept point (nothing reads its rows); its
    # merit and violation are the SCO's own there
    assert res.sco.rows == [] and res.sco.multipliers == []
    assert torch.isfinite(res.merit).all() and float(res.violation[0]) <= planner.collision.d_safe
    # ... but where the inputs require grad (grad mode off): `differentiable_traj` may read them later
    with torch.no_grad():
        later = planner(start.clone().requires_grad_(True), goal, world)
    assert len(later.sco.rows) == len(later.sco.multipliers) > 0 and later.traj.equal(res.traj)


def test_a_differentiated_call_ends_converged():
    """A differentiated default call races like a plain one, then converges from its valid point
    (status CONVERGED, a graph to differentiate); ``search="converge"`` runs TrajOpt's loop from
    one start alone."""
    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    start = start.clone().requires_grad_(True)
    res = Planner(robot)(start, goal, world)
    assert res.traj.grad_fn is not None and res.sco.status[0] == Status.CONVERGED and bool(res.success[0])
    # the backward's rows and multipliers at the solution, one list entry per term
    assert len(res.sco.rows) == len(res.sco.multipliers) > 0
    one = Planner(robot, search="converge")(start, goal, world)
    assert one.traj.grad_fn is not None and one.sco.status[0] == Status.CONVERGED
    assert one.start_index[0] == 0


def test_user_inequality_term():
    robot = make_robot("panda")
    start, goal = free_space_problem(robot, batch=1)
    hand = robot.link_index("panda_hand")
    z_free = robot.link_poses(start[0] + 0.5 * (goal[0] - start[0]))[hand, 2, 3]
    floor = float(z_free) + 0.05  # the hand must stay 5 cm above its straight-line height

    def above(traj, problem):
        z = problem.robot.link_poses(traj[:, 1:-1])[..., hand, 2, 3]  # (B, T-2)
        return floor - z  # <= 0

    res = _planner(robot, collision=None, terms=[UserTerm(above, kind="ineq")], n_steps=8)(start, goal)
    z = robot.link_poses(res.traj[0, 1:-1])[:, hand, 2, 3]
    assert res.status[0] == Status.CONVERGED and z.min() >= floor - 1e-4


def test_success_requires_the_user_constraints():
    """A racing call's exact checks (a stopped start before its refill, the late check) pass the
    validator in free space; an unreachable user constraint must still make the problem fail."""
    robot = make_robot("panda")
    start, goal = free_space_problem(robot, batch=1)
    hand = robot.link_index("panda_hand")

    def unreachable(traj, problem):
        z = problem.robot.link_poses(traj[:, 1:-1])[..., hand, 2, 3]  # (B, T-2)
        return 5.0 - z  # <= 0: the hand 5 m up, out of the arm's reach

    res = _planner(robot, collision=None, terms=[UserTerm(unreachable, kind="ineq")], n_steps=8,
                   search="race")(start, goal)
    assert bool(res.validation.valid[0])  # the validator alone would call it a success
    assert not bool(res.success[0])


@pytest.mark.parametrize(
    "make, exc, match",
    [
        (lambda s, g: (s[:, :6], g), ValueError, "start"),
        (lambda s, g: (s, g[:1]), ValueError, "goal"),
        (lambda s, g: (s, g.float()), TypeError, "goal"),
        (lambda s, g: (s.tolist(), g), TypeError, "start"),
    ],
)
def test_bad_input(make, exc, match):
    robot = make_robot("panda")
    start, goal = make(*free_space_problem(robot, batch=2))
    with pytest.raises(exc, match=match):
        _planner(robot, collision=None)(start, goal)


def test_bad_settings():
    robot = make_robot("panda")
    with pytest.raises(ValueError, match="n_steps"):
        Planner(robot, n_steps=2)
    with pytest.raises(ValueError, match="backend"):
        Planner(robot, collision="bullet")
    with pytest.raises(ValueError, match="backward"):
        Planner(robot, backward="magic")
    with pytest.raises(TypeError, match="world"):
        _planner(robot, collision=None)(*free_space_problem(robot), world="scene.yaml")
    with pytest.raises(ValueError, match="world"):
        _planner(robot, collision=None)(*free_space_problem(robot, batch=3), world=World.empty(2, dtype=torch.float64))


@pytest.mark.parametrize("backend", ["spheres", "fcl"])
def test_dtypes_do_not_leak_between_calls(backend):
    """A float32 robot's planner takes float64 inputs (and back), for both backends; one float32
    call never changes a later float64 call; robot.to() after building the planner works too."""
    robot = torchtraj.robots.panda()  # float32
    planner = Planner(robot, n_steps=6, collision=backend, backward="none", settings=SCOSettings(max_iter=3))
    start, goal, world = sphere_obstacle_problem(make_robot("panda"))
    r64 = planner(start, goal, world)
    r32 = planner(start.float(), goal.float(), world)
    again = planner(start, goal, world)
    assert r64.traj.dtype == torch.float64 and r32.traj.dtype == torch.float32 and again.traj.dtype == torch.float64
    assert torch.allclose(r64.traj, again.traj, atol=1e-5)
    planner.robot.to(torch.float64)
    after = planner(start, goal, world)
    assert after.traj.dtype == torch.float64 and torch.allclose(after.traj, r64.traj, atol=1e-5)


def test_state_dict_holds_the_robot_once_and_loads_into_both_references():
    """The collision model refers to the planner's Robot: saved once ("robot.*"), loaded into both,
    and `.to()` after `load_state_dict` keeps the loaded values."""
    planner = Planner(torchtraj.robots.panda())
    sd = planner.state_dict()
    assert not any(k.startswith("collision.model.robot.") for k in sd) and "robot.upper" in sd
    sd["robot.upper"] = sd["robot.upper"] - 0.5
    other = Planner(torchtraj.robots.panda())
    other.load_state_dict(sd)
    other.to(torch.float64)
    assert torch.allclose(other.robot.upper, sd["robot.upper"].double(), atol=1e-6)
    assert other.collision.model.robot is other.robot


def test_racing_calls_check_nearly_feasible_points_and_stop_polishing_at_diminishing_returns(monkeypatch):
    """Planner(robot) racing defaults: check_violation = d_safe (the sphere cover is conservative,
    the exact validator decides), polish_tol = POLISH_TOL and abandon_raises = ABANDON_RAISES; settings the user gives are kept, and
    a converging call gets neither."""
    import torchtraj.planner as plan_mod

    seen = []

    class Recording(plan_mod.SCOSolver):
        def __init__(self, settings=None):
            seen.append(settings)
            super().__init__(settings)

    monkeypatch.setattr(plan_mod, "SCOSolver", Recording)
    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    res = Planner(robot, d_safe=0.015)(start, goal, world)
    assert res.success[0] and seen[-1].check_violation == 0.015 and seen[-1].polish_tol == plan_mod.POLISH_TOL
    assert seen[-1].polish_iters == plan_mod.POLISH_ITERS and seen[-1].abandon_raises == plan_mod.ABANDON_RAISES
    assert (seen[-1].polish_shrink_ratio, seen[-1].polish_rejects) == (plan_mod.POLISH_SHRINK, plan_mod.POLISH_REJECTS)
    Planner(robot, settings=SCOSettings(check_violation=0.0, polish_iters=3, abandon_raises=0))(start, goal, world)
    assert seen[-1].check_violation == 0.0 and seen[-1].polish_iters == 3 and seen[-1].polish_tol == 0.0
    assert seen[-1].abandon_raises == 0 and seen[-1].polish_shrink_ratio is None and seen[-1].polish_rejects is None
    Planner(robot, search="converge", backward="none")(start, goal, world)
    assert seen[-1].check_violation is None and seen[-1].polish_tol == 0.0
    assert seen[-1].polish_shrink_ratio is None and seen[-1].polish_rejects is None
    assert seen[-1].abandon_after == 0  # a converging call abandons nothing (abandon_raises included)


def test_a_problem_that_needs_refills_runs_its_spare_rows_at_once(monkeypatch):
    """REFILL_WIDTH: a problem whose first start stopped without a valid point gets its spare rows
    at its first refill, so its max_starts seeds take fewer global SCO steps than 2 at a time; its
    seeds and work are its own (the same alone and beside a problem solved at once)."""
    import torchtraj.planner as plan_mod

    robot = make_robot("panda")
    start, goal = free_space_problem(robot, batch=2, seed=3)
    hand = robot.link_index("panda_hand")
    s0 = start[0].clone()

    def unreachable_for_the_first(traj, problem):
        z = problem.robot.link_poses(traj[:, 1:-1])[..., hand, 2, 3]  # (B, T-2)
        first = (problem.start - s0).abs().amax(-1) == 0  # (B,) rows of problem 0
        return torch.where(first, 5.0, -5.0)[:, None] - z  # <= 0: problem 0's hand 5 m up

    def run(width, rows):
        monkeypatch.setattr(plan_mod, "REFILL_WIDTH", width)
        planner = _planner(robot, collision=None, terms=[UserTerm(unreachable_for_the_first, kind="ineq")],
                           n_steps=8, search="race", n_starts=2, max_starts=8)
        return planner(start[rows], goal[rows])

    wide, narrow = run(4, [0]), run(2, [0])
    assert not wide.success[0] and not narrow.success[0]
    assert int(wide.sco.attempts[0]) == 8 and int(narrow.sco.attempts[0]) == 8  # all seeds, none twice
    assert wide.timings["sco_steps"] < narrow.timings["sco_steps"]
    both = run(4, [0, 1])
    assert bool(both.success[1]) and not bool(both.success[0])
    assert int(both.sco.attempts[0]) == 8 and int(both.sco.attempts[1]) == 2  # its 2 first starts: no spare row used
    assert both.qp_solves_all[0] == wide.qp_solves_all[0] and both.start_index[0] == wide.start_index[0]
    assert both.status[1] != Status.WAITING and both.start_index[1] < 2


def test_the_obstacle_table_is_built_once_per_call(monkeypatch):
    """`Planner.forward` builds the sphere model's obstacle table on the call's world: the start
    rows, the roadmap's and the SCO's sub-batches select from it (`World.derived`); the plan is
    the same as with a table built per sub-batch."""
    from torchtraj.collision import spheres

    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    start, goal = start.expand(2, -1), goal.expand(2, -1)
    built = []
    orig = spheres.ObstacleTable.from_world.__func__

    def counting(cls, w):
        built.append(w.batch_size)
        return orig(cls, w)

    monkeypatch.setattr(spheres.ObstacleTable, "from_world", classmethod(counting))
    planner = _planner(robot, d_safe=0.02, n_steps=12)
    res = planner(start, goal, world)
    assert bool(res.success.all()) and built == [2]  # the call's world, expanded to the batch
    # the table of each sub-batch built on its own gives the same plan
    monkeypatch.setattr(spheres.SphereCollisionModel, "_table", lambda self, w: spheres.ObstacleTable.from_world(w))
    again = planner(start, goal, world)
    assert len(built) > 2 and again.traj.equal(res.traj) and again.success.equal(res.success)


def test_start_and_goal_are_checked_by_one_state_validator(monkeypatch):
    """The exact check of start and goal before planning prepares one `StateValidator` (its fcl
    objects) and calls it for both; the verdicts are those of `validate_states`."""
    import importlib

    validate_mod = importlib.import_module("torchtraj.collision.validate")
    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    called = []
    orig = validate_mod.StateValidator.__call__

    def recording(self, q):
        called.append(self)  # (held: no id reuse)
        return orig(self, q)

    monkeypatch.setattr(validate_mod.StateValidator, "__call__", recording)
    res = _planner(robot, d_safe=0.02, n_steps=12)(start, goal, world)
    assert len(called) == 2 and called[0] is called[1]
    monkeypatch.undo()
    assert res.valid_start.equal(validate_mod.validate_states(robot, world, start))
    assert res.valid_goal.equal(validate_mod.validate_states(robot, world, goal))


def test_validate_in_worlds_by_index_with_a_prepared_checker_gives_the_sub_batch_verdicts():
    """`validate(world, traj, world_index=, checker=)` checks trajectory b in world[world_index[b]]
    with the fcl objects of a `StateValidator` of ``world``: the verdicts, first hits and pairs of
    ``validate(world[world_index], traj)``; a checker of another world is refused."""
    from torchtraj.collision.validate import StateValidator, validate

    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    _, _, other = sphere_obstacle_problem(robot, offset=(0.0, 0.0, 0.5))
    worlds = World.stack([world, other])  # (2,): the sphere on the path, then above it
    line = start + torch.linspace(0, 1, 10, dtype=start.dtype)[:, None] * (goal - start)  # (10, n)
    traj = torch.stack([line, line, line])  # (3, 10, n)
    index = torch.tensor([1, 0, 1])
    checker = StateValidator(robot, worlds)
    got = validate(robot, worlds, traj, world_index=index, checker=checker)
    want = validate(robot, worlds[index], traj)
    assert got.valid.tolist() == want.valid.tolist() == [True, False, True]
    assert got.first_time.equal(want.first_time) and got.first_s.equal(want.first_s)
    assert got.first_pair == want.first_pair and got.reason == want.reason and got.checks.equal(want.checks)
    with pytest.raises(ValueError, match="checker"):
        validate(robot, worlds, traj, world_index=index, checker=StateValidator(robot, world))
    with pytest.raises(ValueError, match="world_index"):
        validate(robot, worlds, traj, world_index=torch.tensor([0, 2, 1]))


def test_the_calls_exact_checks_reuse_one_state_validator(monkeypatch):
    """A call prepares one `StateValidator` (its fcl objects): the start and goal check's, which
    every exact check of the search reuses (each check used to build its own); the
    plan is that of a validator prepared for each check."""
    import importlib

    import torchtraj.planner as plan_mod

    validate_mod = importlib.import_module("torchtraj.collision.validate")
    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    _, _, other = sphere_obstacle_problem(robot, offset=(0.0, 0.05, 0.0))
    start, goal, worlds = start.expand(2, -1), goal.expand(2, -1), World.stack([world, other])
    planner = _planner(robot, d_safe=0.02, n_steps=12)
    built, checks = [], []
    orig_init, orig_validate = validate_mod.StateValidator.__init__, plan_mod.validate

    def counted_init(self, *args, **kwargs):
        built.append(1)
        orig_init(self, *args, **kwargs)

    def counted_validate(*args, **kwargs):
        checks.append(1)
        return orig_validate(*args, **kwargs)

    monkeypatch.setattr(validate_mod.StateValidator, "__init__", counted_init)
    monkeypatch.setattr(plan_mod, "validate", counted_validate)
    res = planner(start, goal, worlds)
    assert len(checks) >= 2 and len(built) == 1

    def fresh_validate(robot, world, traj, world_index=None, checker=None, **kwargs):  # the sub-batch, prepared anew
        return orig_validate(robot, world if world_index is None else world[world_index], traj, **kwargs)

    monkeypatch.setattr(plan_mod, "validate", fresh_validate)
    again = planner(start, goal, worlds)
    assert len(built) > 2
    assert again.traj.equal(res.traj) and again.success.equal(res.success) and bool(res.success.all())
    assert again.validation.first_s.equal(res.validation.first_s)


def test_the_first_seeds_select_no_identity_sub_batch(monkeypatch):
    """With two starts per problem, seed 1 of problems 0..B-1 is wanted for all of them in order:
    `Planner._seeds` hands the problem itself to the seeds (no `Problem.select`, no sub-batch
    world); the seeds are those of a selected copy."""
    from torchtraj.optim.problem import Problem

    robot = make_robot("panda")
    start, goal, world = sphere_obstacle_problem(robot)
    planner = _planner(robot, d_safe=0.02, n_steps=12)
    start, goal = start.expand(2, -1), goal.expand(2, -1)
    robot, coll = planner._robot_like(start)
    problem = Problem(robot, start, goal, None, world.expand(2).to(start.dtype), planner.n_steps)
    selected = []
    orig = Problem.select
    monkeypatch.setattr(Problem, "select", lambda self, index: (selected.append(index.tolist()), orig(self, index))[1])
    seeds = planner._seeds(problem, None, 2, coll)
    assert selected == [] and seeds.shape == (2, 2, 12, robot.n)
    copy = planner._seeds(orig(problem, torch.arange(2)), None, 2, coll)
    assert copy.equal(seeds)
    three = planner._seeds(problem, None, 3, coll)  # seeds 1 and 2 of each problem: a selection
    assert selected[0] == [0, 0, 1, 1] and three[:, :2].equal(seeds)


@pytest.mark.parametrize("retry", [False, True])
def test_the_kept_starts_clipped_retries_reach_the_result(retry):
    """`PlanResult.sco.retries` holds the kept start's clipped retries (`SCOSettings.retry_clipped`),
    one per problem; none without retry_clipped."""
    robot = make_robot("panda", torch.float64)
    start, goal, world = sphere_obstacle_problem(robot)
    start, goal = start.double().expand(2, -1), goal.double().expand(2, -1)
    planner = _planner(robot, d_safe=0.02, n_steps=12, settings=SCOSettings(retry_clipped=retry))
    res = planner(start, goal, world.to(torch.float64))
    retries = res.sco.retries
    assert retries is not None and retries.shape == (2,) and retries.dtype == torch.long
    assert (retries >= 0).all()
    if not retry:
        assert (retries == 0).all()


@pytest.mark.parametrize("hold", [(), (2,)])
def test_a_held_seed_waits_until_the_problems_other_rows_stopped(hold):
    """`StartRows.refill` gives a stopped row its problem's next seed at once, except a held seed
    (the planner's roadmap seed, `ROADMAP_HOLD`): that one waits while another row of the problem
    still runs (is not offered), and then goes to the first stopped row, the next seed to the other."""
    from torchtraj.optim.search import StartRows

    layout = StartRows.layout(2, 2, 8, 2, True, hold=hold)
    seeds = lambda rows, js: torch.tensor(js, dtype=torch.float64)[:, None, None].expand(len(rows), 3, 2)  # noqa: E731
    timings = {"seeds": 0.0}
    first = layout.refill([0, 3], seeds, timings)  # row 0 of problem 0 and row 1 of problem 1 stopped
    if hold:
        assert first == {} and layout.used == [2, 2] and layout.seed_of == [0, 1, 0, 1]
        later = layout.refill([0, 1, 3], seeds, timings)  # problem 0's other row stopped too
        assert sorted(later) == [0, 1] and layout.seed_of == [2, 3, 0, 1] and layout.used == [4, 2]
        assert float(later[0][0][0, 0]) == 2 and float(later[1][0][0, 0]) == 3
    else:
        assert sorted(first) == [0, 3] and layout.seed_of == [2, 1, 0, 2] and layout.used == [3, 3]
