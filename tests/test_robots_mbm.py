"""The bundled UR5 and Fetch, their MotionBenchMaker problems, convex decomposition, fcl across dtypes."""
import copy
import os
import pickle
import sys
import time
import warnings

import fcl
import numpy as np
import pytest
import torch
import trimesh

import torchtraj
from torchtraj import Robot
from torchtraj.collision.validate import validate, validate_states
from torchtraj.collision.world import World
from torchtraj.data import MBM_ROBOTS, load_mbm_problems, mbm_families, stack_problems
from torchtraj.kinematics import LIMIT_TOL
from torchtraj.kinematics.robots import FETCH_SRDF, FETCH_URDF, UR5_SRDF, UR5_URDF

FAMILIES = ["bookshelf_small", "bookshelf_tall", "bookshelf_thin", "box", "cage", "table_pick", "table_under_pick"]


@pytest.fixture(scope="module")
def mbm64():
    """All 350 dev problems per robot, float64, loaded once for the module."""
    cache = {}

    def get(robot):  # the UR5: two families only, to keep the default suite short
        if robot not in cache:
            fams = None if robot == "fetch" else ["bookshelf_small", "box"]
            cache[robot] = load_mbm_problems(fams, robot=robot, dtype=torch.float64)
        return cache[robot]
    return get


@pytest.fixture(scope="module")
def ur5():
    return torchtraj.robots.ur5().to(torch.float64)


@pytest.fixture(scope="module")
def fetch():
    return torchtraj.robots.fetch().to(torch.float64)


def test_bundled_robots_and_groups(ur5, fetch):
    assert ur5.n == 6 and ur5.group == "manipulator"
    assert ur5.joint_names == list(MBM_ROBOTS["ur5"])
    assert fetch.n == 8 and fetch.group == "arm_with_torso" and fetch.joint_names == list(MBM_ROBOTS["fetch"])
    assert not fetch.revolute[0] and fetch.revolute[1:].all()  # torso_lift_joint is prismatic
    assert fetch.lower[0].item() == 0.0 and abs(fetch.upper[0].item() - 0.38615) < 1e-12
    with pytest.warns(UserWarning, match="skipped"):
        arm = Robot.from_urdf(FETCH_URDF, srdf=FETCH_SRDF, group="arm", load_geometry=False)
    assert arm.joint_names == list(MBM_ROBOTS["fetch"])[1:]  # arm: without the torso, held at 0


def test_fetch_srdf_unknown_links_warn_and_skip():
    """Was: ValueError "disable_collisions names link 'bellows_link2', which the urdf does not have"."""
    with pytest.warns(UserWarning, match=r"skipped \d+ entries naming links or joints the urdf does not have.*bellows"):
        r = Robot.from_urdf(FETCH_URDF, srdf=FETCH_SRDF, group="arm_with_torso", load_geometry=False)
    assert len(r.disabled_pairs) > 50
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        torchtraj.robots.fetch(load_geometry=False)  # the loader expects and silences it


@pytest.mark.parametrize("robot", ["ur5", "fetch"])
def test_mbm_problems_load(robot, mbm64):
    assert mbm_families(robot) == FAMILIES
    probs = mbm64(robot)
    assert len(probs) == (350 if robot == "fetch" else 100)
    assert [p.index for p in probs[:3]] == [1, 3, 5] and probs[-1].index == 99
    n = len(MBM_ROBOTS[robot])
    assert all(p.start.shape == (n,) and p.goal.shape == (n,) and p.robot == robot for p in probs)
    assert {p.group for p in probs} == {"manipulator" if robot == "ur5" else "arm_with_torso"}
    assert all(set(MBM_ROBOTS[robot]) <= set(p.start_state) for p in probs)
    world, start, goal = stack_problems(probs[:4])
    assert world.batch_size == 4 and start.shape == (4, n)


@pytest.mark.parametrize("robot", ["ur5", "fetch"])
def test_mbm_goals_within_the_one_limit_tolerance(robot, mbm64):
    """Some MBM goals lie a few 1e-6 rad outside the limits (-pi vs -3.14159): inside LIMIT_TOL,
    for a float32 and a float64 robot, and clamp_to_limits lands inside the float64 limits."""
    r = getattr(torchtraj.robots, robot)(load_geometry=False)
    probs = mbm64(robot)
    goal = torch.stack([p.goal for p in probs])
    start = torch.stack([p.start for p in probs])
    outside = ~r.to(torch.float64).within_limits(goal, tol=0.0)
    if robot == "fetch":
        assert int(outside.sum()) > 0  # the trap is real in the data
    for dtype in (torch.float32, torch.float64):
        rd = r.to(dtype)
        assert rd.within_limits(goal.to(dtype)).all() and rd.within_limits(start.to(dtype)).all()
        assert rd.within_limits(rd.clamp_to_limits(goal.to(dtype)), tol=0.0).all()
    worst = float(torch.maximum(r.lower_f64 - goal, goal - r.upper_f64).max())
    assert 0 < worst < LIMIT_TOL if robot == "fetch" else worst < LIMIT_TOL


def test_validate_states_accepts_limit_goals(fetch, mbm64):
    """The planner's start/goal check (validate_states) uses the same tolerance as validate."""
    probs = [p for p in mbm64("fetch")
             if not fetch.within_limits(p.goal[None], tol=0.0).item()][:3]
    assert probs
    w = World.empty(len(probs), dtype=torch.float64)
    goals = torch.stack([p.goal for p in probs])
    ok = validate_states(fetch, w, goals, self_collision=False)
    assert ok.all()
    traj = goals[:, None].expand(len(probs), 2, fetch.n).contiguous()
    assert validate(fetch, w, traj, self_collision=False).in_limits.all()


def _colliding_self_pairs(robot, q):
    """The self pairs of ``robot`` that make ``q (n,)`` invalid in free space, one at a time."""
    names = robot.link_names
    pairs = [(names[a], names[b]) for a, b in robot.self_collision_pairs.tolist()]
    empty = World.empty(1, dtype=torch.float64)
    return {frozenset(pq) for k, pq in enumerate(pairs)
            if not validate_states(robot, empty, q[None], allowed=pairs[:k] + pairs[k + 1:])[0]}


def test_fetch_invalid_problems_are_self_collisions_of_the_mbm_model(fetch, mbm64):
    """The Fetch's invalid bundled problems of 1..5 collide with the MBM model's own geometry (not
    a limit tolerance, a hull or the scene): the goal of bookshelf_tall/0003 puts the upper arm
    into the URDF's 0.2 m head sphere, the start of table_under_pick/0005 the shoulder into the
    torso's padding sphere (`torso_lift_link_collision_2`, which the SRDF exempts against the
    torso only). Both are valid with self-collision off and invalid in an empty scene."""
    probs = {(p.family, p.index): p for p in mbm64("fetch")}
    cases = {("bookshelf_tall", 3, "goal"): {frozenset(("head_pan_link", "upperarm_roll_link"))},
             ("table_under_pick", 5, "start"): {frozenset(("torso_lift_link_collision_2", "shoulder_lift_link")),
                                                frozenset(("torso_lift_link_collision_2", "upperarm_roll_link"))}}
    for (family, index, end), expected in cases.items():
        p = probs[(family, index)]
        q = getattr(p, end)
        w = p.world.to(torch.float64)
        assert not validate_states(fetch, w, q[None])[0]
        assert validate_states(fetch, w, q[None], self_collision=False)[0]
        assert _colliding_self_pairs(fetch, q) == expected
    # the other problems of 1..5 are valid at both ends
    for (family, index), p in probs.items():
        if index <= 5 and (family, index) not in {(f, i) for f, i, _ in cases}:
            w = p.world.to(torch.float64)
            assert validate_states(fetch, w, p.start[None])[0] and validate_states(fetch, w, p.goal[None])[0], p.name


@pytest.mark.parametrize("name", ["ur5", "fetch"])
def test_srdf_disabled_pairs_are_never_checked(name, ur5, fetch):
    """Every SRDF disable_collisions pair between links the URDF has is absent from the robot's
    self pairs and from the sphere model's (read from the SRDF here, apart from the loader)."""
    import xml.etree.ElementTree as ET

    from torchtraj.collision.spheres import SphereCollisionModel

    robot, srdf = (ur5, UR5_SRDF) if name == "ur5" else (fetch, FETCH_SRDF)
    have = set(robot.link_names)
    disabled = {frozenset((e.get("link1"), e.get("link2"))) for e in ET.parse(srdf).getroot().iter("disable_collisions")}
    known = {p for p in disabled if p <= have}
    assert len(known) > 20 and known < disabled if name == "fetch" else len(known) > 10
    checked = {frozenset((robot.link_names[a], robot.link_names[b])) for a, b in robot.self_collision_pairs.tolist()}
    assert checked and not checked & known
    model = SphereCollisionModel(robot)
    links = model.link_ids.tolist()
    sphere_pairs = {frozenset((robot.link_names[links[a]], robot.link_names[links[b]])) for a, b in model.self_pairs.tolist()}
    assert sphere_pairs and not sphere_pairs & known and sphere_pairs <= checked


def _mesh_distance(robot_plain, q, la, lb, urdf_dir):
    """Distance of the real (non-convex) collision meshes of links la, lb at q, with fcl BVH models."""
    poses = robot_plain.link_poses(q[None])[0].numpy()
    objs = []
    for name in (la, lb):
        li = robot_plain.link_index(name)
        objs_l = []
        for sh in robot_plain.collision_shapes[li]:
            m = trimesh.load(sh.source.split("#")[0], force="mesh")
            v = np.asarray(m.vertices) * sh.size @ sh.origin[:3, :3].T + sh.origin[:3, 3]
            bvh = fcl.BVHModel()
            bvh.beginModel(len(v), len(m.faces))
            bvh.addSubModel(v, np.asarray(m.faces, dtype=np.int64))
            bvh.endModel()
            objs_l.append(fcl.CollisionObject(bvh, fcl.Transform(poses[li][:3, :3], poses[li][:3, 3])))
        objs.append(objs_l)
    return min(fcl.distance(a, b, fcl.DistanceRequest(), fcl.DistanceResult()) for a in objs[0] for b in objs[1])


def test_decomposition_fixes_false_self_collisions(ur5):
    """Under one hull per link, UR5 goals in folded poses collide (forearm / wrist_2) while the real
    meshes are apart; the convex decomposition makes them valid, and the meshes confirm it."""
    hulls = Robot.from_urdf(UR5_URDF, srdf=UR5_SRDF, group="manipulator", decompose=False).to(torch.float64)
    assert sum(len(s) for s in hulls.collision_shapes) < sum(len(s) for s in ur5.collision_shapes)
    probs = load_mbm_problems("bookshelf_small", robot="ur5", dtype=torch.float64)[:10]
    goals = torch.stack([p.goal for p in probs])
    w = World.empty(len(probs), dtype=torch.float64)
    bad = ~validate_states(hulls, w, goals)
    assert int(bad.sum()) >= 3  # measured: 4 of these 10 (23 of the first 140)
    assert validate_states(ur5, w, goals).all()
    i = int(bad.nonzero()[0])
    res = validate(hulls, World.empty(1, dtype=torch.float64), goals[i][None, None].expand(1, 2, 6).contiguous())
    assert res.first_pair[0] == ("forearm_link", "wrist_2_link")
    d = _mesh_distance(hulls, goals[i], "forearm_link", "wrist_2_link", os.path.dirname(UR5_URDF))
    assert 0.005 < d < 0.02  # the real meshes are 5-20 mm apart


def test_decomposition_pieces_cover_the_mesh(ur5):
    li = ur5.link_index("forearm_link")
    shapes = ur5.collision_shapes[li]
    assert len(shapes) > 1 and all(s.source.endswith(f"#{k}") for k, s in enumerate(shapes))
    m = trimesh.load(shapes[0].source.split("#")[0], force="mesh")
    o = shapes[0].origin
    pts = np.asarray(m.vertices) @ o[:3, :3].T + o[:3, 3]
    from scipy.spatial import ConvexHull

    outside = np.full(len(pts), np.inf)
    for s in shapes:
        eq = ConvexHull(s.vertices).equations
        outside = np.minimum(outside, (pts @ eq[:, :3].T + eq[:, 3]).max(1))
    assert outside.max() < 1e-4  # every mesh vertex inside the union of the pieces (measured: 1.4e-5 m at most)


def test_bundled_pieces_need_no_coacd(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHTRAJ_CACHE_DIR", str(tmp_path))
    monkeypatch.setitem(sys.modules, "coacd", None)  # import coacd fails
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = torchtraj.robots.ur5()
    assert len(r.collision_shapes[r.link_index("forearm_link")]) > 1


def _l_shape_urdf(tmp_path):
    mesh = trimesh.creation.annulus(r_min=0.1, r_max=0.15, height=0.05)  # a ring: hull gap 10 cm
    mesh.export(str(tmp_path / "frame.stl"))
    (tmp_path / "r.urdf").write_text(
        '<robot name="r"><link name="a"/><link name="b"><collision><geometry><mesh filename="frame.stl"/>'
        '</geometry></collision></link><joint name="j" type="revolute"><parent link="a"/><child link="b"/>'
        '<axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>')
    return str(tmp_path / "r.urdf")


def test_decomposition_is_computed_once_and_cached(tmp_path, monkeypatch):
    pytest.importorskip("coacd")
    monkeypatch.setenv("TORCHTRAJ_CACHE_DIR", str(tmp_path / "cache"))
    path = _l_shape_urdf(tmp_path)
    t = time.perf_counter()
    r = Robot.from_urdf(path)
    first = time.perf_counter() - t
    assert len(r.collision_shapes[1]) > 1  # a ring is not convex: pieces
    assert len(os.listdir(tmp_path / "cache" / "convex")) == 1
    monkeypatch.setitem(sys.modules, "coacd", None)
    r2 = Robot.from_urdf(path)  # from the cache: CoACD not needed
    assert [s.vertices.tolist() for s in r2.collision_shapes[1]] == [s.vertices.tolist() for s in r.collision_shapes[1]]
    assert first > 0
    single = Robot.from_urdf(path, decompose=False)
    assert len(single.collision_shapes[1]) == 1


def test_missing_coacd_warns_and_keeps_the_hull(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHTRAJ_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setitem(sys.modules, "coacd", None)
    with pytest.warns(UserWarning, match=r"not convex.*pip install coacd"):
        r = Robot.from_urdf(_l_shape_urdf(tmp_path))
    assert len(r.collision_shapes[1]) == 1


@pytest.mark.parametrize("name", ["ur5", "fetch"])
def test_bundled_sphere_fits_follow_the_pieces(name, tmp_path, monkeypatch):
    from torchtraj.collision.sphere_fit import fit_link_spheres

    monkeypatch.setenv("TORCHTRAJ_CACHE_DIR", str(tmp_path))
    r = getattr(torchtraj.robots, name)()
    t = time.perf_counter()
    fit = fit_link_spheres(r)
    assert time.perf_counter() - t < 5.0  # bundled: not refitted (the fit takes ~100 s)
    assert not os.listdir(tmp_path) or not any(f.startswith("spheres-") for f in os.listdir(tmp_path))
    assert set(np.unique(fit.links).tolist()) == set(r.collision_links)


def test_sphere_fit_covers_the_decomposed_mesh(ur5):
    """The pieces of one mesh are covered as a union: every point of the real mesh lies inside the
    link's spheres, with at most max_spheres (24) spheres per link (not per piece)."""
    from torchtraj.collision.sphere_fit import fit_link_spheres

    fit = fit_link_spheres(ur5)
    assert np.bincount(fit.links).max() <= 24
    for name in ("forearm_link", "upper_arm_link", "base_link"):
        li = ur5.link_index(name)
        sh = ur5.collision_shapes[li][0]
        m = trimesh.load(sh.source.split("#")[0], force="mesh")
        pts = np.concatenate([m.vertices, m.sample(3000, seed=0)]) @ sh.origin[:3, :3].T + sh.origin[:3, 3]
        sel = fit.links == li
        gap = (np.linalg.norm(pts[:, None] - fit.centers[sel][None], axis=-1) - fit.radii[sel][None]).min(1)
        assert gap.max() <= 1e-9, (name, gap.max())


def test_union_fit_of_two_pieces():
    from torchtraj.collision.sphere_fit import fit_hull_spheres

    a = trimesh.creation.box(extents=(0.3, 0.05, 0.05)).vertices + [0.15, 0, 0]
    b = trimesh.creation.box(extents=(0.05, 0.05, 0.3)).vertices + [0.0, 0, 0.15]
    c, r, pm, px = fit_hull_spheres([a, b], max_spheres=12, resolution=0.01)
    pts = np.concatenate([trimesh.Trimesh(v, trimesh.convex.convex_hull(v).faces).sample(2000, seed=1) for v in (a, b)])
    assert ((np.linalg.norm(pts[:, None] - c[None], axis=-1) - r[None]).min(1) <= 1e-9).all()
    corner = np.array([0.25, 0.0, 0.25])  # inside the L's hull, 17 cm from the L: not covered
    assert ((np.linalg.norm(corner - c, axis=-1) - r) > 0.05).all()
    assert len(r) <= 12 and float(px.max()) < 0.05


# ---------------------------------------------------------------- fcl model across dtypes
def test_fcl_model_copies_across_dtypes():
    """Was: TypeError "no default __reduce__ due to non-trivial __cinit__" on deepcopy."""
    from torchtraj.collision.fcl_backend import FCLCollisionModel

    r = torchtraj.robots.panda()
    m = FCLCollisionModel(r)
    m64 = copy.deepcopy(m).to(torch.float64)
    assert m64.robot.dtype == torch.float64 and m.robot.dtype == torch.float32
    assert m64.hulls.objects[0] is not m.hulls.objects[0]
    assert all(np.array_equal(a, b) for a, b in zip(m64.hulls.vertices, m.hulls.vertices))
    m2 = pickle.loads(pickle.dumps(m))
    assert len(m2.hulls.objects) == len(m.hulls.objects)
    probs = load_mbm_problems("table_pick", dtype=torch.float64)[:1]
    world, start, goal = stack_problems(probs)
    traj = torch.stack([start, goal], 1)
    rows64 = m64.rows(traj, world, 0.05)
    rows32 = m.rows(traj.float(), world.to(dtype=torch.float32), 0.05)
    assert rows64.num_rows == rows32.num_rows
    torch.testing.assert_close(m64.distance(traj, world, rows64).float(),
                               m.distance(traj.float(), world.to(dtype=torch.float32), rows32), atol=1e-4, rtol=0)


def test_planner_fcl_float32_robot_float64_inputs():
    r = torchtraj.robots.panda()
    planner = torchtraj.Planner(r, collision="fcl", n_steps=6, n_starts=1)
    probs = load_mbm_problems("table_pick", dtype=torch.float64)[:1]
    world, start, goal = stack_problems(probs)
    res = planner(start, goal, world)
    assert res.traj.dtype == torch.float64 and res.status.shape == (1,)


def test_planner_accepts_goals_a_few_1e6_outside_the_limits(mbm64):
    """Was INVALID_GOAL: a goal of -pi against a limit of -3.14159 (the planner's start/goal check is
    `validate_states`, which uses LIMIT_TOL like `validate`)."""
    r = torchtraj.robots.fetch()
    probs = [p for p in mbm64("fetch") if not r.within_limits(p.goal[None].float(), tol=0.0).item()][:2]
    assert probs
    start = torch.stack([p.start for p in probs]).float()
    goal = torch.stack([p.goal for p in probs]).float()
    planner = torchtraj.Planner(r, collision=None, n_steps=6, n_starts=1)
    res = planner(start, goal, None)
    assert (res.status != 5).all(), res.status  # Status.INVALID_GOAL
    check = validate(r, World.empty(len(probs)), res.traj)
    assert check.in_limits.all()  # the exact validator agrees on the limits (collisions aside: no model here)


def test_sphere_fit_shows_progress(capfd, tmp_path):
    from torchtraj.collision.sphere_fit import fit_link_spheres

    (tmp_path / "r.urdf").write_text(
        '<robot name="boxy"><link name="a"/><link name="b"><collision><geometry><box size="0.1 0.1 0.1"/>'
        '</geometry></collision></link><joint name="j" type="continuous"><parent link="a"/><child link="b"/>'
        '</joint></robot>')
    r = Robot.from_urdf(str(tmp_path / "r.urdf"))
    fit_link_spheres(r, cache_dir=str(tmp_path), progress=True, resolution=0.05)
    err = capfd.readouterr().err
    assert "sphere fit of boxy" in err and "shape" in err
    fit_link_spheres(r, cache_dir=str(tmp_path), progress=True, resolution=0.05)
    assert "sphere fit of" not in capfd.readouterr().err  # cached: nothing to show
