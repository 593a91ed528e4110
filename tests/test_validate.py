"""The exact validator: joint limits, collisions between waypoints, self-collision, MBM scenes."""
from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("fcl")

from tests.helpers.fcl import one_obstacle, pair, slider  # noqa: E402

from torchtraj.collision.fcl_backend import FCLCollisionModel  # noqa: E402
from torchtraj.collision.validate import StateValidator, _substeps, validate, validate_states  # noqa: E402
from torchtraj.collision.world import World  # noqa: E402
from torchtraj.data.mbm import load_mbm_problems, stack_problems  # noqa: E402
from torchtraj.kinematics.robots import panda  # noqa: E402


def _traj(*qs) -> torch.Tensor:
    return torch.tensor(qs, dtype=torch.float64).reshape(1, len(qs), -1)


def _wall(thickness=0.002):
    return World.from_obstacles([dict(kind="box", size=(thickness / 2, 0.5, 0.5), position=(0.0, 0, 0),
                                      name="wall")], dtype=torch.float64)


def test_thin_obstacle_between_waypoints_is_caught():
    robot = slider()
    res = validate(robot, _wall(), _traj([-0.5], [0.5]))
    assert not res.valid[0] and res.in_limits[0] and not res.collision_free[0]
    assert res.first_time[0] == 0 and res.first_pair[0] == ("cube", "wall")
    assert 0.39 <= res.first_s[0].item() <= 0.41  # the cube's face reaches the wall at q = -0.101
    assert "cube / wall" in res.reason[0]
    # the waypoints themselves are free
    assert validate_states(robot, _wall(), torch.tensor([[-0.5], [0.5]], dtype=torch.float64)).all()


def test_free_trajectory_is_valid_and_checked_finely():
    robot = slider()
    res = validate(robot, one_obstacle("box"), _traj([-1.0], [0.0], [0.15]))
    assert res.valid[0] and res.first_time[0] == -1 and res.first_pair[0] is None and res.reason[0] == ""
    # a slider point moves exactly |dq|: 1.15 m at 5 mm per check
    assert res.checks[0].item() >= 1.15 / 0.005


@pytest.mark.parametrize("resolution", [0.02, pytest.param(0.005, marks=pytest.mark.slow)])
def test_substeps_bound_the_motion_of_every_link_point(resolution):
    robot = panda().to(torch.float64)
    g = torch.Generator().manual_seed(0)
    a = robot.random_configurations(4, generator=g)
    traj = torch.stack([a, a + 0.3 * (torch.rand(4, 7, generator=g, dtype=torch.float64) - 0.5)], 1)  # (4, 2, 7)
    model = FCLCollisionModel(robot)
    N, _ = _substeps(robot, model.hulls, traj, resolution)
    verts = [torch.as_tensor(v) for v in model.hulls.vertices]
    for b in range(4):
        n = int(N[b, 0])
        s = torch.linspace(0, 1, 8 * n + 1, dtype=torch.float64)[:, None]
        poses = robot.link_poses(traj[b, 0] * (1 - s) + traj[b, 1] * s)  # (8n+1, L, 4, 4)
        worst = 0.0
        for li, v in zip(model.hulls.link.tolist(), verts):
            p = poses[:, li, :3, :3] @ v.T + poses[:, li, :3, 3:]  # (8n+1, 3, V)
            checks = p[::8]  # the positions at the n + 1 checks
            for j in range(8):  # any fine sample against the check before it
                worst = max(worst, (p[j::8][: n] - checks[:n]).norm(dim=1).max().item())
        assert worst <= resolution
        assert n >= 1


def test_joint_limit_violation():
    robot = slider()
    res = validate(robot, World.empty(1, torch.float64), _traj([0.0], [2.5]))
    assert not res.valid[0] and not res.in_limits[0] and res.collision_free[0]
    assert "joint limits" in res.reason[0] and "x" in res.reason[0]
    assert not validate_states(robot, World.empty(1, torch.float64), torch.tensor([[2.5]], dtype=torch.float64))[0]
    ok = validate_states(robot, World.empty(1, torch.float64), torch.tensor([[2.5]], dtype=torch.float64),
                         check_limits=False)
    assert ok[0]


def test_self_collision_and_allowed_pairs():
    robot = pair()
    empty = World.empty(1, torch.float64)
    traj = _traj([0.0, 0.0], [0.9, 0.9])  # the two cubes pass through each other
    res = validate(robot, empty, traj)
    assert not res.valid[0] and res.first_pair[0] == ("a", "b")
    assert validate(robot, empty, traj, allowed=[("a", "b")]).valid[0]
    assert validate(robot, empty, traj, self_collision=False).valid[0]
    q = torch.tensor([[0.0, 0.0], [0.45, 0.45]], dtype=torch.float64)
    assert validate_states(robot, empty, q).tolist() == [True, False]


def test_allowed_obstacle_pair_and_acm_matrix():
    robot = slider()
    traj = _traj([-0.5], [0.5])
    assert validate(robot, _wall(), traj, allowed=[("cube", "wall")]).valid[0]
    acm = (["cube", "wall"], np.array([[False, True], [True, False]]))
    assert validate(robot, _wall(), traj, allowed=acm).valid[0]


def test_batch_of_worlds_and_first_collision_per_problem():
    robot = slider()
    worlds = World.stack([_wall(), World.empty(1, torch.float64), one_obstacle("sphere")])
    traj = torch.tensor([[[-0.5], [0.5]], [[-0.5], [0.5]], [[0.0], [0.5]]], dtype=torch.float64)
    res = validate(robot, worlds, traj)
    assert res.valid.tolist() == [False, True, False]
    assert res.first_pair[2] == ("cube", "sphere") and res.first_time[2] == 0
    assert 0.39 <= res.first_s[2].item() <= 0.41  # contact at q = 0.2, 40% along the segment
    sv = StateValidator(robot, worlds)
    assert sv(torch.tensor([[0.0], [0.0], [0.25]], dtype=torch.float64)).tolist() == [False, True, False]


def test_validator_agrees_with_fcl_rows_on_random_panda_states():
    robot = panda().to(torch.float64)
    prob = load_mbm_problems("table_pick", joint_names=robot.joint_names, dtype=torch.float64)[0]
    q = robot.random_configurations(48, generator=torch.Generator().manual_seed(3))
    rows = FCLCollisionModel(robot).rows(q[:, None], prob.world, 0.0)
    hit = torch.zeros(48, dtype=torch.bool)
    hit[rows.batch[rows.sd < -1e-6]] = True
    ok = validate_states(robot, prob.world, q, check_limits=False)
    assert not (ok & hit).any()  # penetration found by the rows is a collision for the validator
    assert (~ok).any() and ok.any()


def test_all_mbm_dev_problems_run_through_the_validator():
    robot = panda().to(torch.float64)
    probs = load_mbm_problems(joint_names=robot.joint_names, dtype=torch.float64)
    assert len(probs) == 350
    world, start, goal = stack_problems(probs)
    ok_start = validate_states(robot, world, start)
    ok_goal = validate_states(robot, world, goal)
    # MotionBenchMaker made its starts and goals valid; the project's model agrees on nearly all
    assert ok_start.float().mean() > 0.95 and ok_goal.float().mean() > 0.95
    # short straight-line trajectories of one problem per family, with each scene's ACM
    sel = list(range(0, 350, 50))
    s = torch.linspace(0, 0.2, 3, dtype=torch.float64)[:, None]
    traj = (start[sel, None] * (1 - s) + goal[sel, None] * s)  # (7, 3, 7)
    for i, b in enumerate(sel):
        res = validate(robot, world[b], traj[i:i + 1], allowed=probs[b].allowed_collision)
        assert res.valid.shape == (1,) and (res.reason[0] == "") == bool(res.valid[0])


@pytest.mark.slow
def test_all_mbm_straight_lines():
    robot = panda().to(torch.float64)
    probs = load_mbm_problems(joint_names=robot.joint_names, dtype=torch.float64)
    world, start, goal = stack_problems(probs)
    s = torch.linspace(0, 1, 24, dtype=torch.float64)[:, None]
    traj = start[:, None] * (1 - s) + goal[:, None] * s  # (350, 24, 7)
    res = validate(robot, world, traj)
    assert res.valid.shape == (350,) and (res.checks > 24).all()
    # verdicts: a straight line with an invalid waypoint is invalid; a valid one has only valid
    # waypoints; and both kinds occur (cluttered scenes: most straight lines collide)
    B, T, n = traj.shape
    states = validate_states(robot, world[torch.arange(B).repeat_interleave(T)], traj.reshape(B * T, n)).reshape(B, T)
    assert not (res.valid & ~states.all(1)).any()
    assert (~res.valid[~states.all(1)]).all()
    assert 0 < int(res.valid.sum()) < B
    assert res.first_time[~res.valid].ge(0).all() and all(r for r, v in zip(res.reason, res.valid.tolist()) if not v)


def test_single_state_result_is_a_scalar():
    sv = StateValidator(slider(), one_obstacle("box"))
    assert sv(torch.tensor([0.0], dtype=torch.float64)).dim() == 0
    assert not sv(torch.tensor([0.25], dtype=torch.float64))


@pytest.mark.parametrize("call, err, match", [
    (lambda r, w: validate(r, w, torch.zeros(1, 2, 3, dtype=torch.float64)), ValueError, "traj"),
    (lambda r, w: validate(r, w, torch.zeros(2, 1, dtype=torch.float64)), ValueError, "traj"),
    (lambda r, w: validate(r, w, torch.full((1, 2, 1), float("nan"), dtype=torch.float64)), ValueError, "traj"),
    (lambda r, w: validate(r, w, torch.zeros(1, 2, 1, dtype=torch.float32)), TypeError, "traj"),
    (lambda r, w: validate(r, w, [[0.0]]), TypeError, "traj"),
    (lambda r, w: validate(r, w, torch.zeros(1, 2, 1, dtype=torch.float64), resolution=0), ValueError, "resolution"),
    (lambda r, w: validate(r, World.stack([w, w]), torch.zeros(3, 2, 1, dtype=torch.float64)), ValueError, "world"),
    (lambda r, w: validate(r, "scene", torch.zeros(1, 2, 1, dtype=torch.float64)), TypeError, "world"),
    (lambda r, w: validate(r, w, torch.zeros(1, 2, 1, dtype=torch.float64), allowed=[("a",)]), ValueError, "allowed"),
    (lambda r, w: validate_states(r, w, torch.zeros(1, 2, dtype=torch.float64)), ValueError, "q"),
    (lambda r, w: validate_states(r, World.stack([w, w]), torch.zeros(3, 1, dtype=torch.float64)), ValueError,
     "world"),
])
def test_bad_input(call, err, match):
    with pytest.raises(err, match=match):
        call(slider(), one_obstacle("box"))


def test_single_state_fast_path_agrees_with_the_batch_path():
    """`StateValidator.is_valid` (numpy FK + fcl managers) against the batched check, with the ACM."""
    robot = panda().to(torch.float64)
    prob = load_mbm_problems("cage", joint_names=robot.joint_names, dtype=torch.float64)[0]
    sv = StateValidator(robot, prob.world, allowed=prob.allowed_collision)
    q = robot.random_configurations(64, generator=torch.Generator().manual_seed(5))
    batch = sv(q)
    single = torch.tensor([sv.is_valid(x) for x in q])
    assert torch.equal(batch, single) and batch.any() and (~batch).any()
    assert sv.is_valid(prob.start.tolist()) and bool(sv(prob.start))
    from torchtraj.collision.fcl_objects import _numpy_fk

    assert np.allclose(_numpy_fk(robot)(q[0].numpy()), robot.link_poses(q[0]).numpy(), atol=1e-12)


def _mbm_trajectories(family, count, seed, T=12):
    """Straight lines and smooth random detours between MBM starts and goals (free and colliding)."""
    robot = panda().to(torch.float64)
    probs = load_mbm_problems(family, joint_names=robot.joint_names, dtype=torch.float64)[:count]
    g = torch.Generator().manual_seed(seed)
    s = torch.linspace(0, 1, T, dtype=torch.float64)[:, None]
    out = []
    for p in probs:
        line = p.start * (1 - s) + p.goal * s
        bump = torch.sin(torch.pi * s) * 0.8 * (torch.rand(1, robot.n, generator=g, dtype=torch.float64) - 0.5)
        out += [(p, line), (p, torch.minimum(torch.maximum(line + bump, robot.lower_f64), robot.upper_f64))]
        for reach in (0.3, 0.05):  # near the (valid) start: mostly free
            out.append((p, p.start + reach * s * (p.goal - p.start)))
    return robot, out


@pytest.mark.parametrize("family", ["table_pick", "bookshelf_small", "cage"])
def test_verdicts_equal_the_plain_single_pass(family):
    """Piece broadphase, chunked early exit, gap skipping and numpy FK change no verdict: the
    first colliding check and pair equal those of the plain pass over every check."""
    from tests.helpers.fcl import plain_first_hits

    robot, items = _mbm_trajectories(family, 3, seed=7)
    kinds = set()
    for p, tr in items:
        res = validate(robot, p.world, tr[None], allowed=p.allowed_collision)
        ref = plain_first_hits(robot, p.world, tr[None], allowed=p.allowed_collision)[0]
        kinds.add(ref is None)
        assert bool(res.collision_free[0]) == (ref is None)
        if ref is not None:
            assert res.first_s[0].item() == ref[0] and res.first_pair[0] == ref[1]
    assert kinds == {True, False}  # both free and colliding trajectories were compared


def test_verdicts_equal_the_plain_pass_batched_and_with_self_pairs():
    from tests.helpers.fcl import plain_first_hits

    robot, items = _mbm_trajectories("box", 3, seed=11)
    world, _, _ = stack_problems([p for p, _ in items])
    traj = torch.stack([tr for _, tr in items])  # (9, 12, 7)
    res = validate(robot, world, traj)
    ref = plain_first_hits(robot, world, traj)
    assert res.collision_free.tolist() == [r is None for r in ref]
    assert [(s, p) for s, p, ok in zip(res.first_s.tolist(), res.first_pair, res.collision_free.tolist()) if not ok] \
        == [r for r in ref if r is not None]
    # random Panda motions in an empty world: only self-collisions (SRDF pairs) can stop them
    g = torch.Generator().manual_seed(2)
    a, b = robot.random_configurations(12, generator=g), robot.random_configurations(12, generator=g)
    s = torch.linspace(0, 1, 4, dtype=torch.float64)[:, None]
    traj = a[:, None] * (1 - s) + b[:, None] * s  # (12, 4, 7)
    empty = World.empty(1, torch.float64)
    res, ref = validate(robot, empty, traj), plain_first_hits(robot, empty, traj)
    assert res.collision_free.tolist() == [r is None for r in ref]
    assert any(r is not None for r in ref) and any(r is None for r in ref)
    for i, r in enumerate(ref):
        if r is not None:
            assert (res.first_s[i].item(), res.first_pair[i]) == r
    # a float32 robot keeps its own FK: the same verdicts as its plain pass
    r32 = robot.to(torch.float32)
    res32, ref32 = validate(r32, empty, traj.float()), plain_first_hits(r32, empty, traj.float())
    assert res32.collision_free.tolist() == [r is None for r in ref32]


def test_gap_skipping_is_needed_by_the_thin_wall_only_where_it_is_sound():
    """A cube sliding past a 2 mm wall at every gap size: skipping from a measured gap never
    jumps over the wall (the last check before contact is at most one resolution away)."""
    from tests.helpers.fcl import plain_first_hits

    robot = slider()
    for x0 in (-1.7, -0.9, -0.5031, -0.3):
        res = validate(robot, _wall(), _traj([x0], [0.5]))
        assert not res.valid[0] and res.first_pair[0] == ("cube", "wall")
        # the cube's face (x + 0.1) reaches the wall's face (-0.001) at x = -0.101: the first
        # colliding check is at most one resolution (5 mm) later
        x_first = x0 + (0.5 - x0) * res.first_s[0].item()
        assert -0.101 - 1e-9 <= x_first <= -0.101 + 0.005
        assert plain_first_hits(robot, _wall(), _traj([x0], [0.5]))[0] == (res.first_s[0].item(), ("cube", "wall"))


def test_fcl_objects_are_made_once_and_reused():
    """python-fcl 0.7 leaks 32 bytes per CollisionObject made: repeated checks of new worlds of
    the same kinds make none after the first; a long-lived validator keeps its own objects."""
    from torchtraj.collision import fcl_objects

    robot = panda().to(torch.float64)
    prob = load_mbm_problems("table_pick", joint_names=robot.joint_names, dtype=torch.float64)[0]
    q = robot.random_configurations(16, generator=torch.Generator().manual_seed(4))
    s = torch.linspace(0, 1, 4, dtype=torch.float64)[:, None]
    traj = prob.start * (1 - s) + prob.goal * s
    held = StateValidator(robot, prob.world)
    before = held(q)
    validate_states(robot, prob.world, q)
    validate(robot, prob.world, traj[None])
    made = fcl_objects._POOL.made
    for i in range(20):
        world = prob.world.replace(size=prob.world.size * (1 + 0.05 * i), position=prob.world.position + 0.01 * i)
        validate_states(robot, world, q)
        validate(robot, world, traj[None])
        FCLCollisionModel(robot).rows(traj[None], world, 0.05)
    assert fcl_objects._POOL.made == made
    assert torch.equal(held(q), before)  # its objects were not resized or moved by the others
    assert torch.equal(StateValidator(robot, prob.world)(q), before)
