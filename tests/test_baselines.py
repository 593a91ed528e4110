"""Tests of the benchmark baselines (benchmarks/baselines): OMPL RRTConnect and Tesseract TrajOpt.

Each group is skipped when its optional package (ompl, tesseract_robotics) is not installed.
Collision checks here use a python-fcl checker of this test suite (tests/_baselines_problems.py),
independent of torchtraj's validator.
"""
from __future__ import annotations


import numpy as np
import pytest
import torch


from tests.helpers.baselines import FclChecker, mbm_problem, panda64  # noqa: E402

from benchmarks.baselines import BaselineResult, path_length  # noqa: E402
from benchmarks.baselines.ompl_rrtconnect import densify  # noqa: E402


# ---------------------------------------------------------------------------- helpers (no extra)
def test_components_table_counts_an_unused_component_as_zero():
    """The per-component table of benchmarks/mbm.py is a mean over all batched problems: a component
    one call did not use (the roadmap of a family that never asks for it) counts 0 there."""
    from benchmarks.mbm import _components_table

    rows = [{"components_s": {"qp": 0.002, "roadmap": 0.006}}, {"components_s": {"qp": 0.004}}]
    table = _components_table(rows)
    assert table == pytest.approx({"qp": 3.0, "roadmap": 3.0})


@pytest.mark.parametrize("path, expected", [
    (np.zeros((0, 2)), 0.0),
    (np.array([[0.0, 0.0]]), 0.0),
    (np.array([[0.0, 0.0], [3.0, 4.0]]), 5.0),
    (np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0]]), 6.0),
])
def test_path_length(path, expected):
    assert path_length(path) == pytest.approx(expected)


def test_path_length_rejects_bad_shape():
    with pytest.raises(ValueError, match="path"):
        path_length(np.zeros(3))


@pytest.mark.parametrize("max_step", [0.1, 0.33, 2.0])
def test_densify_keeps_waypoints_and_length(max_step):
    p = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    d = densify(p, max_step)
    assert np.allclose(d[0], p[0]) and np.allclose(d[-1], p[-1])
    assert np.linalg.norm(np.diff(d, axis=0), axis=1).max() <= max_step + 1e-12
    assert path_length(d) == pytest.approx(path_length(p))
    assert any(np.allclose(row, p[1]) for row in d)  # the corner is kept


# ---------------------------------------------------------------------------- OMPL RRTConnect
class _PointRobot:
    """The duck-typed part of `Robot` that plan_rrtconnect reads: n and limits."""

    def __init__(self, n=2):
        self.n = n
        self.lower = -torch.ones(n, dtype=torch.float64)
        self.upper = torch.ones(n, dtype=torch.float64)


def _wall(thickness=0.02, gap_y=None):
    """Valid unless |x| < thickness/2 (a wall across the square), except a gap at y > gap_y."""
    def ok(q):
        q = np.asarray(q)
        return not (abs(q[0]) < thickness / 2 and (gap_y is None or q[1] < gap_y))
    return ok


@pytest.fixture(scope="module")
def ompl_mod():
    pytest.importorskip("ompl")
    from benchmarks.baselines import ompl_rrtconnect

    return ompl_rrtconnect


def _plan_point(ompl_mod, checker, start, goal, **kw):
    kw.setdefault("time_budget_s", 5.0)
    return ompl_mod.plan_rrtconnect(_PointRobot(), None, np.array(start), np.array(goal), checker,
                                    lipschitz=1.0, **kw)


@pytest.mark.parametrize("batched", [False, True])
def test_rrtconnect_free_space_is_straight(ompl_mod, batched):
    checker = lambda q: True  # noqa: E731
    batch = (lambda Q: np.ones(len(Q), dtype=bool)) if batched else None
    res = _plan_point(ompl_mod, checker, [-0.5, -0.5], [0.5, 0.7], seed=1, is_valid_batch=batch)
    assert isinstance(res, BaselineResult)
    assert res.success and res.status == "exact_solution"
    assert np.allclose(res.path[0], [-0.5, -0.5]) and np.allclose(res.path[-1], [0.5, 0.7])
    assert res.path_length == pytest.approx(np.hypot(1.0, 1.2), rel=1e-6)
    assert res.time_s > 0 and res.info["validity_checks"] > 0


@pytest.mark.parametrize("batched", [False, True])
def test_rrtconnect_thin_wall_is_never_crossed(ompl_mod, batched):
    """A 2 cm wall with a gap: at OMPL's default spacing (1% of the extent, 2.8 cm) motions
    could step over it; at resolution 5 mm / L = 5 mm they cannot."""
    checker = _wall(0.02, gap_y=0.6)
    batch = (lambda Q: np.array([checker(q) for q in Q])) if batched else None
    res = _plan_point(ompl_mod, checker, [-0.5, -0.5], [0.5, -0.5], seed=3, is_valid_batch=batch)
    assert res.success
    dense = densify(res.path, 0.002)
    assert all(checker(q) for q in dense)
    assert dense[:, 1].max() > 0.6 - 1e-9  # it went through the gap
    assert res.info["joint_step"] == pytest.approx(0.005)


def test_rrtconnect_seed_is_reproducible(ompl_mod):
    checker = _wall(0.2, gap_y=0.3)
    a = _plan_point(ompl_mod, checker, [-0.6, -0.6], [0.6, -0.6], seed=7, simplify=False)
    b = _plan_point(ompl_mod, checker, [-0.6, -0.6], [0.6, -0.6], seed=7, simplify=False)
    assert a.success and b.success
    assert a.path.shape == b.path.shape and np.array_equal(a.path, b.path)


@pytest.mark.parametrize("start, goal, status", [
    ([0.0, 0.0], [0.5, 0.5], "invalid_start"),
    ([0.5, 0.5], [0.0, -0.3], "invalid_goal"),
    ([1.5, 0.0], [0.5, 0.5], "invalid_start"),  # outside the joint limits
])
def test_rrtconnect_invalid_endpoints_get_a_status(ompl_mod, start, goal, status):
    res = _plan_point(ompl_mod, _wall(0.2), start, goal)
    assert not res.success and res.status == status and res.path.shape == (0, 2)


def test_rrtconnect_impossible_problem_times_out(ompl_mod):
    res = _plan_point(ompl_mod, _wall(0.2), [-0.5, 0.0], [0.5, 0.0], time_budget_s=0.3)
    assert not res.success and res.status == "timeout"
    assert res.time_s < 5.0


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(start=np.zeros(3)), ValueError, "start"),
    (dict(goal=np.array([np.nan, 0.0])), ValueError, "goal"),
    (dict(is_valid=None), TypeError, "is_valid"),
    (dict(time_budget_s=0.0), ValueError, "time_budget_s"),
    (dict(seed=-1), ValueError, "seed"),
    (dict(resolution=-0.1), ValueError, "resolution"),
    (dict(is_valid_batch=3), TypeError, "is_valid_batch"),
])
def test_rrtconnect_bad_input(ompl_mod, kwargs, error, match):
    args = dict(robot=_PointRobot(), world=None, start=np.array([-0.5, 0.0]), goal=np.array([0.5, 0.0]),
                is_valid=lambda q: True, time_budget_s=1.0, lipschitz=1.0)
    args.update(kwargs)
    with pytest.raises(error, match=match):
        ompl_mod.plan_rrtconnect(**args)


def test_link_point_lipschitz_bounds_panda_motion(ompl_mod):
    """L bounds the motion of every collision vertex over small random joint steps."""
    robot = panda64()
    L = ompl_mod.link_point_lipschitz(robot, samples=64)
    assert 0.8 < L < 2.5
    g = torch.Generator().manual_seed(0)
    q = robot.random_configurations(32, generator=g)  # (32, 7)
    dq = 1e-3 * torch.randn(32, 7, generator=g, dtype=torch.float64)
    links = [li for li in robot.collision_links for _ in robot.collision_shapes[li][0].vertices]
    pts = torch.cat([torch.as_tensor(robot.collision_shapes[li][0].vertices) for li in robot.collision_links])
    poses_a = robot.link_poses(q)[:, links]  # (32, P, 4, 4)
    poses_b = robot.link_poses(q + dq)[:, links]
    pa = (poses_a[..., :3, :3] @ pts[..., None])[..., 0] + poses_a[..., :3, 3]
    pb = (poses_b[..., :3, :3] @ pts[..., None])[..., 0] + poses_b[..., :3, 3]
    moved = (pb - pa).norm(dim=-1).max(-1).values  # (32,)
    assert bool((moved <= L * dq.norm(dim=-1) * 1.001).all())


def test_rrtconnect_panda_mbm_problem_is_collision_free(ompl_mod):
    scene, start, goal = mbm_problem("table_pick", 1)
    robot = panda64()
    checker = FclChecker(robot, scene)
    batch = lambda Q: np.array([checker(q) for q in Q])  # noqa: E731 - exercises the batched path
    res = ompl_mod.plan_rrtconnect(robot, None, start, goal, checker, 30.0, seed=0, is_valid_batch=batch,
                                   lipschitz=1.34)
    assert res.success, res.status
    assert np.allclose(res.path[0], start) and np.allclose(res.path[-1], goal)
    dense = densify(res.path, 0.005 / 1.34)  # the spacing of the motion checks
    assert all(checker(q) for q in dense[:: max(1, len(dense) // 400)])


# ---------------------------------------------------------------------------- Tesseract TrajOpt
@pytest.fixture(scope="module")
def tesseract_planner():
    pytest.importorskip("tesseract_robotics")
    from benchmarks.baselines.tesseract_trajopt import TesseractTrajOpt

    with TesseractTrajOpt() as planner:
        yield planner


def test_scene_primitives_of_an_mbm_scene():
    from benchmarks.baselines.tesseract_trajopt import scene_primitives

    scene, _, _ = mbm_problem("box", 1)
    prims = scene_primitives(scene)
    assert len(prims) == 7
    can = next(p for p in prims if p["name"] == "Can1")
    assert can["type"] == "cylinder" and can["dimensions"] == [0.14, 0.03]
    assert np.allclose(can["quaternion_xyzw"], [0, 0, 0.07406844364750122, 0.9972531602635496])


def test_scene_primitives_composes_object_pose():
    from benchmarks.baselines.tesseract_trajopt import scene_primitives

    s = np.sqrt(0.5)
    scene = {"world": {"collision_objects": [{
        "id": "a", "pose": {"position": [1, 0, 0], "orientation": [0, 0, s, s]},  # 90 deg about z
        "primitives": [{"type": "box", "dimensions": [1, 2, 3]}],
        "primitive_poses": [{"position": [1, 0, 0], "orientation": [0, 0, 0, 1]}]}]}}
    (p,) = scene_primitives(scene)
    assert np.allclose(p["position"], [1, 1, 0])
    assert np.allclose(p["quaternion_xyzw"], [0, 0, s, s])


@pytest.mark.parametrize("scene, match", [
    ([], "dict"),
    ({"world": {"collision_objects": [{"id": "m", "meshes": [{}]}]}}, "meshes"),
    ({"world": {"collision_objects": [{"id": "c", "primitives": [{"type": "cone", "dimensions": [1, 1]}],
                                       "primitive_poses": [{"position": [0, 0, 0], "orientation": [0, 0, 0, 1]}]}]}},
     "cone"),
    ({"world": {"collision_objects": [{"id": "b", "primitives": [{"type": "box", "dimensions": [1, 1]}],
                                       "primitive_poses": [{"position": [0, 0, 0], "orientation": [0, 0, 0, 1]}]}]}},
     "3 dimensions"),
])
def test_scene_primitives_rejects_bad_scenes(scene, match):
    from benchmarks.baselines.tesseract_trajopt import scene_primitives

    with pytest.raises((ValueError, TypeError), match=match):
        scene_primitives(scene)


def test_tesseract_free_space(tesseract_planner):
    start = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    goal = np.array([0.5, -0.3, 0.2, -1.8, 0.1, 1.8, 0.5])
    res = tesseract_planner.plan({"world": {}}, start, goal, n_steps=16, time_budget_s=30.0)
    assert res.success and res.status == "converged", res.info
    assert res.path.shape == (16, 7)
    assert np.abs(res.path[0] - start).max() < 1e-3 and np.abs(res.path[-1] - goal).max() < 1e-3
    assert res.path_length >= np.linalg.norm(goal - start) - 1e-6


def test_tesseract_mbm_problem_is_collision_free(tesseract_planner):
    scene, start, goal = mbm_problem("table_pick", 1)
    res = tesseract_planner.plan(scene, start, goal, n_steps=32, time_budget_s=60.0)
    assert res.success, res.info
    assert np.abs(res.path[-1] - goal).max() < 1e-3
    checker = FclChecker(panda64(), scene)
    assert all(checker(q) for q in densify(res.path, 0.02))


def test_tesseract_timeout_kills_and_restarts(tesseract_planner):
    scene, start, goal = mbm_problem("box", 1)  # TrajOpt needs seconds here
    res = tesseract_planner.plan(scene, start, goal, n_steps=32, time_budget_s=0.05)
    assert not res.success and res.status == "timeout"
    restarts = tesseract_planner.restarts
    again = tesseract_planner.plan({"world": {}}, start, start + 0.1, n_steps=8, time_budget_s=30.0)
    assert again.success and tesseract_planner.restarts == restarts


@pytest.mark.parametrize("kwargs, match", [
    (dict(start=np.zeros(6)), "start"),
    (dict(goal=np.full(7, np.nan)), "goal"),
    (dict(n_steps=2), "n_steps"),
    (dict(time_budget_s=-1.0), "time_budget_s"),
    (dict(profile={"margin": 0.1}), "profile"),
])
def test_tesseract_bad_input(tesseract_planner, kwargs, match):
    args = dict(scene_mapping={"world": {}}, start=np.zeros(7), goal=np.zeros(7) + 0.1)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        tesseract_planner.plan(**args)


def test_scene_primitives_of_a_world_match_the_scene():
    from benchmarks.baselines.tesseract_trajopt import scene_primitives
    from torchtraj.collision.world import World

    scene, _, _ = mbm_problem("table_pick", 1)
    from_scene = scene_primitives(scene)
    from_world = scene_primitives(World.from_planning_scene(scene, dtype=torch.float64))
    assert len(from_scene) == len(from_world)
    for a, b in zip(from_scene, from_world):
        assert a["type"] == b["type"] and a["name"] == b["name"]
        assert np.allclose(a["dimensions"], b["dimensions"]) and np.allclose(a["position"], b["position"])
        qa, qb = np.array(a["quaternion_xyzw"]), np.array(b["quaternion_xyzw"])
        assert min(np.abs(qa - qb).max(), np.abs(qa + qb).max()) < 1e-9
