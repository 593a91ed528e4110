"""Batched IK (torchtraj.optim.ik) and the named errors of PoseTarget."""
import math

import pytest
import torch
from pytorch_kinematics.transforms import matrix_to_quaternion

import torchtraj
from torchtraj.collision.validate import validate_states
from torchtraj.collision.world import World
from torchtraj.optim.ik import goal_candidates, nearest_turn, solve_ik
from torchtraj.optim.problem import PoseTarget, Problem
from torchtraj.optim.seeds import penetration

HAND = {"panda": "panda_hand", "ur5": "ee_link", "fetch": "gripper_link"}


@pytest.fixture(scope="module", params=["panda", "ur5", "fetch"])
def robot64(request):
    r = getattr(torchtraj.robots, request.param)(load_geometry=request.param == "panda").to(torch.float64)
    r.hand = HAND[request.param]
    return r


def _targets(robot, count, seed, orientation, tol=1e-5):
    q = robot.random_configurations(count, generator=torch.Generator().manual_seed(seed))
    T = robot.link_poses(q)[:, robot.link_index(robot.hand)]
    quat = matrix_to_quaternion(T[:, :3, :3]) if orientation else None
    return q, PoseTarget(robot.hand, T[:, :3, 3], quat, position_tolerance=tol, orientation_tolerance=1e-4)


@pytest.mark.parametrize("orientation", [False, True])
def test_ik_reaches_fk_targets_within_limits(robot64, orientation):
    _, target = _targets(robot64, 8, seed=3, orientation=orientation)
    res = solve_ik(robot64, target, num_solutions=2, restarts=16, generator=torch.Generator().manual_seed(0))
    assert res.success.all(), res.position_error
    assert res.q.shape == (8, 2, robot64.n) and res.valid[:, 0].all()
    best = res.best
    T = robot64.link_poses(best)[:, robot64.link_index(robot64.hand)]
    assert float((T[:, :3, 3] - target.position).norm(dim=-1).max()) <= 1e-5  # measured, not reported
    pos, rot = target.errors(robot64, best)
    assert float(pos.max()) <= 1e-5 and (not orientation or float(rot.max()) <= 1e-4)
    assert robot64.within_limits(res.q[res.valid], tol=0.0).all()
    # distinct solutions really are distinct
    two = res.valid.all(1)
    if two.any():
        assert float((res.q[two, 0] - res.q[two, 1]).norm(dim=-1).min()) > 1e-2


def test_ik_is_deterministic_with_a_generator(robot64):
    _, target = _targets(robot64, 4, seed=5, orientation=True)
    a = solve_ik(robot64, target, generator=torch.Generator().manual_seed(7))
    b = solve_ik(robot64, target, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a.q, b.q) and torch.equal(a.valid, b.valid)


def test_ik_target_is_independent_of_its_batch_mates(robot64):
    """With one generator per target, a target's solutions are the same alone and in a batch
    (its draws are its own, and a finished target's seeds are frozen while others iterate)."""
    _, target = _targets(robot64, 4, seed=11, orientation=True)
    gens = lambda: [torch.Generator().manual_seed(100 + b) for b in range(4)]  # noqa: E731
    batch = solve_ik(robot64, target, num_solutions=2, restarts=8, generator=gens())
    for b in (0, 3):
        one = PoseTarget(target.link, target.position[b:b + 1], target.quaternion[b:b + 1],
                         position_tolerance=target.position_tolerance, orientation_tolerance=target.orientation_tolerance)
        alone = solve_ik(robot64, one, num_solutions=2, restarts=8, generator=[gens()[b]])
        assert torch.equal(alone.q[0], batch.q[b]) and torch.equal(alone.valid[0], batch.valid[b])


def test_ik_seed_configuration_is_returned_first():
    r = torchtraj.robots.panda(load_geometry=False).to(torch.float64)
    r.hand = "panda_hand"
    q, target = _targets(r, 3, seed=9, orientation=True)
    res = solve_ik(r, target, seed_q=q, restarts=4, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(res.best, q, atol=1e-9, rtol=0)  # the seed already solves it: kept, nearest


def test_ik_unreachable_target_is_a_per_target_failure():
    r = torchtraj.robots.panda(load_geometry=False).to(torch.float64)
    pos = torch.tensor([[0.5, 0.0, 0.5], [5.0, 0.0, 0.5]], dtype=torch.float64)  # 5 m: out of reach
    res = solve_ik(r, PoseTarget("panda_hand", pos), restarts=8, generator=torch.Generator().manual_seed(0))
    assert res.success.tolist() == [True, False]
    assert res.count[1] == 0 and not res.valid[1].any()
    assert torch.isfinite(res.q).all()


def test_ik_rejects_solutions_in_collision():
    r = torchtraj.robots.panda().to(torch.float64)
    q = torch.tensor([[0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]], dtype=torch.float64)
    p = r.link_poses(q)[:, r.link_index("panda_hand"), :3, 3]
    target = PoseTarget("panda_hand", p)
    free = solve_ik(r, target, num_solutions=8, restarts=32, generator=torch.Generator().manual_seed(0))
    assert free.count.item() >= 2
    # a box around the upper arm of the first free solution: that solution must be rejected
    elbow = r.link_poses(free.best)[0, r.link_index("panda_link4"), :3, 3]
    world = World.from_obstacles([{"kind": "box", "position": elbow.tolist(), "size": [0.05, 0.05, 0.05]}],
                                 dtype=torch.float64)
    blocked = solve_ik(r, target, num_solutions=8, restarts=32, world=world, generator=torch.Generator().manual_seed(0))
    assert not validate_states(r, world, free.best).item()
    got = blocked.q[0, blocked.valid[0]]
    assert 1 <= len(got) < free.count.item()  # measured: 8 free, 5 left beside the box
    assert validate_states(r, world.expand(len(got)), got).all()
    assert float((got - free.best).norm(dim=-1).min()) > 1e-3  # the colliding one is gone


IK_BAD = [
    (dict(target="x"), TypeError, r"target: expected a PoseTarget"),
    (dict(num_solutions=0), ValueError, r"num_solutions: expected an int >= 1"),
    (dict(restarts=1.5), ValueError, r"restarts: expected an int >= 1"),
    (dict(damping=-1.0), ValueError, r"damping: expected a finite number > 0"),
    (dict(rounds=0), ValueError, r"rounds: expected an int >= 1"),
    (dict(seed_q=torch.zeros(2, 7, dtype=torch.float64)), ValueError, r"seed_q: expected shape \(1, 7\)"),
    (dict(seed_q=torch.zeros(1, 7)), TypeError, r"seed_q has dtype torch.float32"),
    (dict(world="box"), TypeError, r"world: expected a torchtraj World"),
    (dict(generator=[torch.Generator(), torch.Generator()]), ValueError, r"generator: expected a torch.Generator or a list of B = 1"),
    (dict(near=1.5), ValueError, r"near: expected a number in \[0, 1\]"),
    (dict(spread=0.0), ValueError, r"spread: expected a finite number > 0"),
]


@pytest.mark.parametrize("kwargs,exc,pattern", IK_BAD)
def test_ik_bad_arguments(kwargs, exc, pattern):
    r = torchtraj.robots.panda(load_geometry=False).to(torch.float64)
    args = dict(target=PoseTarget("panda_hand", torch.tensor([[0.5, 0.0, 0.5]], dtype=torch.float64)))
    args.update(kwargs)
    with pytest.raises(exc, match=pattern):
        solve_ik(r, **args)


# ---------------------------------------------------------------- PoseTarget: named errors
P = torch.tensor([[0.5, 0.0, 0.5]])
POSE_BAD = [
    (lambda: PoseTarget("panda_hand", [0.5, 0, 0.5]), TypeError, r"PoseTarget.position: expected a floating-point"),
    (lambda: PoseTarget("panda_hand", torch.zeros(1, 3, dtype=torch.long)), TypeError, r"PoseTarget.position"),
    (lambda: PoseTarget("panda_hand", torch.zeros(3)), ValueError, r"PoseTarget.position: expected shape \(B, 3\)"),
    (lambda: PoseTarget("panda_hand", torch.tensor([[math.nan, 0, 0]])), ValueError, r"PoseTarget.position: contains NaN"),
    (lambda: PoseTarget("panda_hand", P, torch.zeros(1, 4)), ValueError, r"PoseTarget.quaternion: rows \[0\] are zero"),
    (lambda: PoseTarget("panda_hand", P, torch.tensor([[math.nan, 0, 0, 1.0]])), ValueError, r"quaternion: contains NaN"),
    (lambda: PoseTarget("panda_hand", P, torch.tensor([[math.inf, 0, 0, 1.0]])), ValueError, r"quaternion: contains NaN or Inf"),
    (lambda: PoseTarget("panda_hand", P, torch.ones(2, 4)), ValueError, r"quaternion: expected shape \(B, 4\) = \(1, 4\)"),
    (lambda: PoseTarget("panda_hand", P, torch.ones(1, 4, dtype=torch.float64)), TypeError, r"like position"),
    (lambda: PoseTarget("panda_hand", P, position_tolerance=-1e-3), ValueError, r"position_tolerance: expected a finite number >= 0"),
    (lambda: PoseTarget("panda_hand", P, orientation_tolerance=-0.1), ValueError, r"orientation_tolerance: expected"),
    (lambda: PoseTarget("panda_hand", P, position_tolerance=math.nan), ValueError, r"position_tolerance"),
    (lambda: PoseTarget("panda_hand", P, position_tolerance="1cm"), ValueError, r"position_tolerance"),
]


@pytest.mark.parametrize("make,exc,pattern", POSE_BAD)
def test_pose_target_bad_input(make, exc, pattern):
    with pytest.raises(exc, match=pattern):
        make()


@pytest.fixture(scope="module")
def panda32():
    return torchtraj.robots.panda(load_geometry=False)


def test_pose_target_on_a_link_no_joint_moves(panda32):
    """Was CONVERGED with violation 0 while the link stayed 0.71 m from the target."""
    start = torch.zeros(1, 7)
    with pytest.raises(ValueError, match=r"PoseTarget.link: 'panda_link0' is not moved by any planned joint"):
        Problem(panda32, start, None, PoseTarget("panda_link0", P), None, 8)
    with pytest.raises(ValueError, match=r"link 'nope' is not a link"):
        Problem(panda32, start, None, PoseTarget("nope", P), None, 8)
    with pytest.raises(ValueError, match=r"expected B = 2 rows, received 1"):
        Problem(panda32, torch.zeros(2, 7), None, PoseTarget("panda_hand", P), None, 8)


def test_planner_refuses_bad_pose_targets(panda32):
    planner = torchtraj.Planner(panda32, collision=None, n_steps=6, n_starts=1)
    with pytest.raises(ValueError, match=r"not moved by any planned joint"):
        planner(torch.zeros(1, 7), PoseTarget("panda_link0", P), None)


def test_pose_target_reached_uses_its_tolerances(panda32):
    q = torch.zeros(1, 7)
    T = panda32.link_poses(q)[:, panda32.link_index("panda_hand")]
    t = PoseTarget("panda_hand", T[:, :3, 3] + torch.tensor([[0.004, 0.0, 0.0]]), matrix_to_quaternion(T[:, :3, :3]))
    assert t.reached(panda32, q).item()
    t2 = PoseTarget("panda_hand", t.position, t.quaternion, position_tolerance=0.003)
    assert not t2.reached(panda32, q).item()
    assert t.select(torch.tensor([0])).position_tolerance == t.position_tolerance


# ---------------------------------------------------------------- goal candidates of pose-goal seeds
def test_goal_candidates_are_distinct_valid_and_ranked():
    r = torchtraj.robots.panda().to(torch.float64)
    q = torch.tensor([[0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]], dtype=torch.float64)
    T = r.link_poses(q)[:, r.link_index("panda_hand")]
    target = PoseTarget("panda_hand", T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3]))
    start = torch.zeros(1, 7, dtype=torch.float64)
    world = World.from_obstacles([{"kind": "box", "position": [0.45, 0.25, 0.45], "size": [0.08, 0.08, 0.08]}],
                                 dtype=torch.float64)
    model = torchtraj.collision.make_collision_model(r, "spheres")
    c = goal_candidates(r, target, start, world, num=4, model=model, generator=torch.Generator().manual_seed(0))
    k = int(c.count[0])
    assert c.q.shape == (1, 4, 7) and k >= 3  # measured: 4
    got = c.q[0, :k]
    assert validate_states(r, world.expand(k), got).all()
    pos, rot = target.errors(r, got)
    assert float(pos.max()) <= 5e-3 and float(rot.max()) <= 0.05
    d = torch.cdist(got, got) + 10 * torch.eye(k, dtype=torch.float64)
    assert float(d.min()) > 0.5  # at least `distinct` apart
    # the nearest to the start first, then the least penetrating straight line of the others,
    # then the rest by distance
    lines = Problem(r, start.expand(k, 7), got, None, world.expand(k), 12).straight_line()
    score = penetration(model, world.expand(k), lines, 0.01)
    torch.testing.assert_close(score, c.score[0, :k])
    dist = (got - start).norm(dim=-1)
    assert int(dist.argmin()) == 0
    assert float(score[1]) <= float(score[2:].min())
    assert bool((dist[3:] >= dist[2:-1]).all())


def test_near_restarts_find_solutions_nearer_the_start():
    """On the redundant Fetch (8 joints), LM from uniform restarts lands far along the self-motion
    manifold or on other branches; restarts drawn around the start (``near``) find solutions a
    shorter motion away (fails without them: near = 0 gives the uniform draws only)."""
    r = torchtraj.robots.fetch(load_geometry=False).to(torch.float64)
    g = torch.Generator().manual_seed(3)
    goal = r.random_configurations(6, generator=g)
    start = r.clamp_to_limits(goal + 1.0 * torch.randn(6, r.n, generator=g, dtype=torch.float64))
    T = r.link_poses(goal)[:, r.link_index("gripper_link")]
    target = PoseTarget("gripper_link", T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3]))
    nearest = {}
    for near in (0.0, 0.5):
        ik = solve_ik(r, target, num_solutions=4, restarts=16, seed_q=start, near=near,
                      generator=torch.Generator().manual_seed(0))
        assert ik.success.all()
        d = torch.where(ik.valid, (ik.q - start[:, None]).norm(dim=-1), torch.full_like(ik.valid, math.inf, dtype=start.dtype))
        nearest[near] = d.min(dim=1).values  # (6,)
    assert float(nearest[0.5].mean()) < 0.9 * float(nearest[0.0].mean()), nearest  # measured: 2.23 against 2.67 rad
    assert bool((nearest[0.5] <= nearest[0.0] + 1e-9).all()), nearest


def test_pose_goal_seeds_cycle_over_the_two_promising_candidates():
    """Seeds 0 and 1 of a pose goal: straight lines to its first two IK candidates (the nearest and
    the least penetrating); seed j >= 2 is the joint-goal seed j // 2 (via points, the roadmap) to
    candidate j mod 2, so far candidates get no starts."""
    from torchtraj.optim.ik import SEED_CANDIDATES

    assert SEED_CANDIDATES == 2
    r = torchtraj.robots.panda().to(torch.float64)
    q = torch.tensor([[0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]] * 2, dtype=torch.float64)
    T = r.link_poses(q)[:, r.link_index("panda_hand")]
    target = PoseTarget("panda_hand", T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3]))
    start = torch.zeros(2, 7, dtype=torch.float64)
    planner = torchtraj.Planner(r, n_steps=8)
    world = World.empty(2, dtype=torch.float64)
    problem = Problem(r, start, None, target, world, 8)
    paths = planner._ik_seed_problem(r, problem, target, 8, planner.collision)
    bs, js = [0, 0, 1, 1, 0, 0, 0, 0], [0, 1, 0, 1, 2, 3, 4, 5]
    out = paths(bs, js)
    assert out.shape == (8, 8, 7)
    torch.testing.assert_close(out[:, 0], start[bs])
    ends = out[:, -1]
    assert target.select(torch.tensor(bs)).reached(r, ends).all()  # every seed ends at an IK solution
    for b in range(2):  # seeds 0, 1 of a problem: straight lines to two distinct IK solutions
        g = ends[2 * b: 2 * b + 2]
        assert float((g[0] - g[1]).norm()) > 0.5
        torch.testing.assert_close(out[2 * b: 2 * b + 2, 4], start[b] + 4 / 7 * (g - start[b]))
    # seeds 2..5 of problem 0 go back to candidates 0, 1, 0, 1, off the straight line
    torch.testing.assert_close(ends[4:], ends[[0, 1, 0, 1]])
    line = start[0] + 4 / 7 * (ends[4:] - start[0])
    assert float((out[4:, 4] - line).norm(dim=-1).min()) > 1e-3


def test_pose_goal_seeds_do_not_depend_on_batch_mates():
    """A problem's IK candidates (and so its seeds) are the same alone and beside another problem
    (one generator per problem; a shared one made them depend on the batch)."""
    r = torchtraj.robots.panda().to(torch.float64)
    q = torch.tensor([[0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8], [0.5, 0.2, -0.3, -1.5, 0.2, 1.6, 0.0]], dtype=torch.float64)
    T = r.link_poses(q)[:, r.link_index("panda_hand")]
    target = PoseTarget("panda_hand", T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3]))
    start = torch.zeros(2, 7, dtype=torch.float64)
    planner = torchtraj.Planner(r, n_steps=8)
    both = planner._ik_seed_problem(r, Problem(r, start, None, target, World.empty(2, dtype=torch.float64), 8),
                                    target, 8, planner.collision)
    one = target.select(torch.tensor([1]))
    alone = planner._ik_seed_problem(r, Problem(r, start[1:], None, one, World.empty(1, dtype=torch.float64), 8),
                                     one, 8, planner.collision)
    torch.testing.assert_close(both([1, 1], [0, 1]), alone([0, 0], [0, 1]))


def test_pose_goal_beside_an_obstacle_is_reached():
    """A grasp pose of MBM table_under_pick, its hand 1-2 cm from the shelf: planned from the same
    straight line, the joint goal succeeded while the pose goal ended 1.3-9 cm off the target
    (the collision rows, weighted 20 mu, bought off the pose rows, weighted mu)."""
    from torchtraj.data.mbm import load_mbm_problems, stack_problems

    r = torchtraj.robots.panda().to(torch.float64)
    world, start, goal = stack_problems(load_mbm_problems("table_under_pick", joint_names=r.joint_names)[:2])
    start, goal = start.double(), goal.double()
    T = r.link_poses(goal)[:, r.link_index("panda_hand")]
    target = PoseTarget("panda_hand", T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3]))
    line = Problem(r, start, goal, None, None, 12).straight_line()
    planner = torchtraj.Planner(r, n_starts=1, max_starts=1)
    joint = planner(start, goal, world, init=line)
    pose = planner(start, target, world, init=line)
    assert joint.success.all()
    pos, rot = target.errors(r, pose.traj[:, -1])
    assert float(pos.max()) <= 5e-3 and float(rot.max()) <= 0.05, pos  # measured before: 0.013, 0.090 m
    assert pose.success.all()


def test_nearest_turn_keeps_poses_and_limits():
    r = torchtraj.robots.panda(load_geometry=False).to(torch.float64)
    wide = torchtraj.robots.panda(load_geometry=False).to(torch.float64)
    # a Panda whose first and last joints turn +-2 pi (as a UR5's may): same links, wider limits
    lo, hi = wide.lower.clone(), wide.upper.clone()
    lo[[0, 6]], hi[[0, 6]] = -2 * math.pi, 2 * math.pi
    wide.lower.copy_(lo), wide.upper.copy_(hi)
    q = torch.tensor([[5.5, 0.1, 0.2, -1.5, 0.0, 1.5, -5.9], [-1.0, 0.1, 0.2, -1.5, 0.0, 1.5, 0.3]], dtype=torch.float64)
    ref = torch.zeros(2, 7, dtype=torch.float64)
    out = nearest_turn(wide, q, ref)
    torch.testing.assert_close(out[:, [0, 6]], torch.tensor([[5.5 - 2 * math.pi, 2 * math.pi - 5.9], [-1.0, 0.3]],
                                                             dtype=torch.float64))
    torch.testing.assert_close(out[:, 1:6], q[:, 1:6])
    torch.testing.assert_close(wide.link_poses(out), wide.link_poses(q))
    assert wide.within_limits(out).all()
    # within the Panda's own limits (+-2.9) no turn fits: unchanged
    q2 = torch.tensor([[2.5, 0.1, 0.2, -1.5, 0.0, 1.5, 2.5]], dtype=torch.float64)
    torch.testing.assert_close(nearest_turn(r, q2, -torch.ones(1, 7, dtype=torch.float64) * 2.5), q2)


def _hand_beside_a_ball(clearance: float):
    """A Panda pose goal whose hand and fingers end ``clearance`` (sphere model) from a ball
    beside them, the rest of the arm farther than d_safe: (robot, planner, q_goal, target, world)."""
    r = torchtraj.robots.panda().to(torch.float64)
    planner = torchtraj.Planner(r)
    model = planner.collision.model
    q = torch.tensor([[0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]], dtype=torch.float64)
    T = r.link_poses(q)[:, r.link_index("panda_hand")]  # (1, 4, 4)
    centre = T[0, :3, 3] + 0.10 * T[0, :3, 2] + 0.12 * T[0, :3, 0]  # beside the fingers
    probe = World.from_obstacles([{"kind": "sphere", "position": centre.tolist(), "size": [0.02]}], dtype=torch.float64)
    rows = model.rows(q[:, None], probe, 1.0, continuous=False, self_collision=False)
    radius = 0.02 + float(rows.sd.min()) - clearance  # sphere-sphere sd is linear in the radius
    world = World.from_obstacles([{"kind": "sphere", "position": centre.tolist(), "size": [radius]}],
                                 dtype=torch.float64)
    target = PoseTarget("panda_hand", T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3]))
    return r, planner, q, target, world


@pytest.mark.parametrize("orientation", [True, False])
def test_pose_goal_relaxes_the_end_rows_of_the_links_fixed_to_the_target(orientation):
    """With a pose goal the hand's pose at the goal is the target's whatever the configuration, so
    the last segment's obstacle rows of the links rigidly attached to the target link ask for the
    clearance the hand has at the trajectory's last waypoint (below d_safe here: 5 mm), not d_safe
    (which no trajectory ending at the target meets); the other links, self pairs and a
    position-only target keep d_safe. Without the relaxation no row of the last segment is relaxed."""
    r, planner, q, target, world = _hand_beside_a_ball(0.005)
    if not orientation:
        target = PoseTarget(target.link, target.position)
    coll = planner.collision
    start = torch.zeros(1, 7, dtype=torch.float64)
    problem = Problem(r, start, None, target, world, 12)
    traj = Problem(r, start, q, None, world, 12).straight_line()  # (1, 12, 7) ending at the goal
    rows = coll.linearize(traj, problem)
    Rd = 0 if rows.discrete is None else len(rows.discrete)
    cont = rows.continuous
    link = cont.link[rows.key[Rd:] - Rd]
    last = rows.time[Rd:, 0] == 10
    relaxed = rows.end_index[Rd:] >= 0
    moved = r.moved_by
    rigid = (moved == moved[r.link_index("panda_hand")]).all(-1)[link]
    hand_last = last & rigid & (cont.other[rows.key[Rd:] - Rd] >= 0)
    assert bool(hand_last.any())
    if not orientation:
        assert not bool((relaxed & last).any())
        return
    assert bool(relaxed[hand_last].any()) and not bool((relaxed & last & ~hand_last).any())
    # the relaxed margin is the pair's clearance at the last waypoint (5 mm for the nearest pair)
    # less the term's end_slack, below d_safe; the rows of pairs that are farther than d_safe at the
    # end keep d_safe
    eff = rows.value[Rd:] + cont.sd[rows.key[Rd:] - Rd]  # value = margin_eff - sd
    assert float(eff[relaxed & last].min()) == pytest.approx(0.005 - coll.end_slack, abs=1e-6)
    assert bool((eff[relaxed] < coll.d_safe).all())
    torch.testing.assert_close(eff[~relaxed], rows.margin[Rd:][~relaxed])
    hand_last = hand_last & relaxed
    # row_values recomputes that margin at the trajectory: moving the last waypoint moves it
    # (a function of the free end, so differentiated there); the SCO's merit uses the same values
    torch.testing.assert_close(coll.row_values(traj, problem, rows), rows.value)
    moved_traj = traj.clone()
    moved_traj[:, -1] += 0.01
    v2 = coll.row_values(moved_traj, problem, rows)
    end = rows.end_rows.select(rows.end_index[Rd:][hand_last])
    cap2 = coll.model.distance(moved_traj[:, [0, 11]], world, end)
    sd2 = coll.model.distance(coll._fine(moved_traj), world, cont.select(rows.key[Rd:][hand_last] - Rd))
    torch.testing.assert_close(v2[Rd:][hand_last], cap2 - coll.end_slack - sd2)
