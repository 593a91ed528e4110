"""The "fcl" collision backend: signed distances, normals, Jacobian rows, continuous rows."""
from __future__ import annotations

import numpy as np
import pytest
import torch

fcl = pytest.importorskip("fcl")

from tests.helpers.fcl import arm, one_obstacle, pair, slider  # noqa: E402

from torchtraj.collision import make_collision_model  # noqa: E402
from torchtraj.collision.fcl_backend import FCLCollisionModel, FCLRows  # noqa: E402
from torchtraj.collision.fcl_objects import convex, obb_overlap, signed_distance  # noqa: E402
from torchtraj.collision.world import World  # noqa: E402


def _traj(*qs) -> torch.Tensor:
    return torch.tensor(qs, dtype=torch.float64).reshape(1, len(qs), -1)


# The cube (half side 0.1) slides along x; every obstacle's near side is at x = 0.3, so the
# signed distance is 0.3 - (q + 0.1) = 0.2 - q in and out of penetration.
@pytest.mark.parametrize("kind", ["box", "sphere", "cylinder", "capsule"])
@pytest.mark.parametrize("q", [-0.2, 0.1, 0.19, 0.21, 0.25, 0.35])
def test_signed_distance_matches_analytic(kind, q):
    robot = slider()
    model = make_collision_model(robot, "fcl")
    # capsule along z: its side (radius 0.2) is the near face
    rows = model.rows(_traj([q]), one_obstacle(kind), d_max=1.0)
    assert rows.num_rows == 1
    assert rows.sd[0].item() == pytest.approx(0.2 - q, abs=1e-6)
    # moving the cube along +x decreases sd: normal -x, row d sd / dq = -1
    assert torch.allclose(rows.normal[0], torch.tensor([-1.0, 0, 0], dtype=torch.float64), atol=1e-5)
    assert rows.jac[0, 0, 0].item() == pytest.approx(-1.0, abs=1e-5)
    assert rows.jac[0, 1].abs().max().item() == 0
    assert rows.alpha[0].item() == 1.0


def test_far_pairs_give_no_rows():
    rows = FCLCollisionModel(slider()).rows(_traj([-1.0]), one_obstacle("box"), d_max=0.5)
    assert rows.num_rows == 0 and rows.jac.shape == (0, 2, 1)


def test_rows_and_dtype_follow_input():
    robot = slider().to(torch.float32)
    rows = FCLCollisionModel(robot).rows(_traj([0.1]).float(), one_obstacle("box").to(torch.float32), 1.0)
    assert rows.sd.dtype == torch.float32 and rows.jac.dtype == torch.float32


@pytest.mark.parametrize("kind", ["box", "sphere", "cylinder"])
def test_linearization_error_is_quadratic(kind):
    """sd(q0 + h d) - [sd(q0) + h jac d] = O(h^2) with fcl's true sd (contact point on the link fixed)."""
    robot = arm()
    model = FCLCollisionModel(robot)
    world = one_obstacle(kind, position=(0.45, 0.42, 0.0))
    q0 = torch.tensor([0.6, 0.4], dtype=torch.float64)
    d = torch.tensor([0.8, -0.6], dtype=torch.float64)
    r0 = model.rows(q0.reshape(1, 1, 2), world, 1.0, self_collision=False)
    fore = robot.link_index("fore")
    i0 = (r0.link == fore).nonzero()[0, 0]
    errs = []
    for h in (0.04, 0.02, 0.01):
        r = model.rows((q0 + h * d).reshape(1, 1, 2), world, 1.0, self_collision=False)
        sd = r.sd[(r.link == fore).nonzero()[0, 0]]
        errs.append(abs((sd - r0.sd[i0] - h * r0.jac[i0, 0] @ d).item()))
    assert errs[0] > 1e-7  # the test can fail: the true sd is curved here
    assert errs[1] / errs[0] < 0.35 and errs[2] / errs[1] < 0.35


def test_distance_surrogate_gradients():
    """`distance` equals sd at q0; its gradient in q equals the rows' jac; in the obstacle
    position it is -n; in a sphere's radius -1."""
    robot = arm()
    model = FCLCollisionModel(robot)
    world = one_obstacle("sphere", position=(0.45, 0.42, 0.0))
    traj = torch.tensor([[[0.6, 0.4], [0.7, 0.3], [0.8, 0.2]]], dtype=torch.float64)
    rows = model.rows(traj, world, 1.0)
    assert isinstance(rows, FCLRows) and rows.num_rows > 0
    pos = world.position.clone().requires_grad_(True)
    size = world.size.clone().requires_grad_(True)
    w = world.replace(position=pos, size=size)
    x = traj.clone().requires_grad_(True)
    sd = model.distance(x, w, rows)
    assert torch.allclose(sd, rows.sd, atol=1e-12)
    for i in range(rows.num_rows):
        gq, gp, gs = torch.autograd.grad(sd[i], (x, pos, size), retain_graph=True)
        assert torch.allclose(gq[0, rows.time[i]], rows.jac[i, 0], atol=1e-9)
        if rows.other[i] >= 0:
            assert torch.allclose(gp[0, rows.other[i]], -rows.normal[i], atol=1e-9)
            assert gs[0, rows.other[i], 0].item() == pytest.approx(-1.0, abs=1e-4)


def test_continuous_rows_catch_a_thin_obstacle():
    """Both waypoints miss a 2 mm wall; the swept hull of the segment does not."""
    robot = slider()
    model = FCLCollisionModel(robot)
    wall = World.from_obstacles([dict(kind="box", size=(0.001, 0.5, 0.5), position=(0.0, 0, 0))], dtype=torch.float64)
    traj = _traj([-0.5], [0.5])
    assert model.rows(traj, wall, 0.05).num_rows == 0
    rows = model.rows(traj, wall, 0.05, continuous=True)
    assert rows.num_rows == 1 and rows.sd[0] < 0 and rows.time[0] == 0
    # symmetric motion through the wall: the row is shared between both waypoints
    assert 0 < rows.alpha[0] < 1
    # (the swept hull escapes the wall fastest sideways, so the slider's row is zero here;
    # the rows still agree with the surrogate's gradient)
    x = traj.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(model.distance(x, wall, rows).sum(), x)
    assert torch.allclose(g[0], rows.jac[0], atol=1e-9)


def test_continuous_split_goes_to_the_closer_pose():
    robot = slider()
    model = FCLCollisionModel(robot)
    world = one_obstacle("box")
    rows = model.rows(_traj([0.0], [0.15]), world, 0.5, continuous=True)
    assert rows.num_rows == 1
    assert rows.sd[0].item() == pytest.approx(0.05, abs=1e-6)  # the pose at t+1 is the nearest
    assert rows.alpha[0].item() == 0.0 and rows.jac[0, 1, 0].item() == pytest.approx(-1.0, abs=1e-5)
    x = _traj([0.0], [0.15]).requires_grad_(True)
    sd = model.distance(x, world, rows)
    (g,) = torch.autograd.grad(sd.sum(), x)
    assert torch.allclose(g[0], rows.jac[0], atol=1e-9)


def test_self_collision_rows():
    robot = pair()
    model = FCLCollisionModel(robot)
    q = torch.tensor([[[0.35, 0.35]]], dtype=torch.float64)  # centres at -0.15 and 0.15: gap 0.1
    rows = model.rows(q, World.empty(1, torch.float64), 0.5)
    assert rows.num_rows == 1 and bool(rows.is_self[0])
    assert rows.sd[0].item() == pytest.approx(0.1, abs=1e-6)
    # both sliders approach each other as their joints grow
    assert torch.allclose(rows.jac[0, 0], torch.tensor([-1.0, -1.0], dtype=torch.float64), atol=1e-5)
    assert model.rows(q, World.empty(1, torch.float64), 0.5, self_collision=False).num_rows == 0
    q2 = torch.tensor([[[0.45, 0.45]]], dtype=torch.float64)  # penetration 0.1
    assert model.rows(q2, World.empty(1, torch.float64), 0.5).sd[0].item() == pytest.approx(-0.1, abs=1e-6)


@pytest.mark.parametrize("continuous", [False, True])
def test_self_pairs_have_their_own_cutoff(continuous):
    """``rows(d_self_max=)`` keeps self pairs below their own cut-off, obstacle pairs below d_max
    (as the sphere backend does), so the collision term need not ask for and filter the rest."""
    robot = pair()
    model = FCLCollisionModel(robot)
    q = torch.tensor([[[0.0, 0.0], [0.35, 0.35], [0.3, 0.3]]], dtype=torch.float64)  # gaps 0.8, 0.1, 0.2
    world = World.empty(1, torch.float64)
    full = model.rows(q, world, 0.5, continuous=continuous)
    for cut in (0.05, 0.15, 0.25, 0.5):
        own = model.rows(q, world, 0.5, continuous=continuous, d_self_max=cut)
        kept = full.sd < cut
        assert own.num_rows == int(kept.sum()) and torch.equal(own.sd, full.sd[kept])
    wide = model.rows(q, world, 0.05, continuous=continuous, d_self_max=0.9)  # beyond d_max too
    assert wide.num_rows == model.rows(q, world, 0.9, continuous=continuous).num_rows
    with pytest.raises(ValueError, match="d_self_max"):
        model.rows(q, world, 0.5, d_self_max=float("nan"))


def test_convex_without_faces_matches_true_hull():
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(80, 3)) * [0.1, 0.2, 0.05]
    good = fcl.CollisionObject(convex(pts, ConvexHull(pts).simplices), fcl.Transform())
    bare = fcl.CollisionObject(convex(pts), fcl.Transform())
    for i in range(40):
        box = fcl.CollisionObject(fcl.Box(0.1, 0.2, 0.3), fcl.Transform(rng.normal(size=3) * 0.25))
        assert signed_distance(good, box)[0] == pytest.approx(signed_distance(bare, box)[0], abs=1e-9)


def test_obb_overlap_is_conservative():
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation

    N = 400
    Ra, Rb = Rotation.random(N, random_state=1).as_matrix(), Rotation.random(N, random_state=2).as_matrix()
    ea, eb = rng.uniform(0.05, 0.3, (N, 3)), rng.uniform(0.05, 0.3, (N, 3))
    cb = rng.normal(size=(N, 3)) * 0.5
    ov = obb_overlap(np.zeros((N, 3)), Ra, ea, cb, Rb, eb, 0.05)
    for i in range(N):
        a = fcl.CollisionObject(fcl.Box(*(2 * ea[i])), fcl.Transform(Ra[i], np.zeros(3)))
        b = fcl.CollisionObject(fcl.Box(*(2 * eb[i])), fcl.Transform(Rb[i], cb[i]))
        if signed_distance(a, b)[0] < 0.05:
            assert ov[i]
    assert not ov.all()


def test_panda_rows_in_an_mbm_scene():
    from torchtraj.data.mbm import load_mbm_problems
    from torchtraj.kinematics.robots import panda

    robot = panda().to(torch.float64)
    prob = load_mbm_problems("box", joint_names=robot.joint_names, dtype=torch.float64)[0]
    s = torch.linspace(0, 1, 6, dtype=torch.float64)[:, None]
    traj = (prob.start * (1 - s) + prob.goal * s)[None]  # (1, 6, 7)
    model = FCLCollisionModel(robot)
    for continuous in (False, True):
        rows = model.rows(traj, prob.world, 0.1, continuous=continuous)
        assert rows.num_rows > 0 and bool((rows.sd < 0.1).all())
        x = traj.clone().requires_grad_(True)
        sd = model.distance(x, prob.world, rows)
        assert torch.allclose(sd, rows.sd, atol=1e-10)
        (g,) = torch.autograd.grad((sd * torch.arange(rows.num_rows, dtype=sd.dtype)).sum(), x)
        expect = torch.zeros_like(traj)
        w = torch.arange(rows.num_rows, dtype=sd.dtype)[:, None]
        expect[0].index_add_(0, rows.time, w * rows.jac[:, 0])
        expect[0].index_add_(0, (rows.time + 1).clamp(max=5), w * rows.jac[:, 1])
        assert torch.allclose(g, expect, atol=1e-8)
        # normals are unit vectors; the points lie sd apart along them (outside penetration)
        assert torch.allclose(rows.normal.norm(dim=-1), torch.ones(rows.num_rows, dtype=torch.float64), atol=1e-6)


@pytest.mark.parametrize("bad, err", [
    (lambda m, w: m.rows(torch.zeros(1, 2, 3, dtype=torch.float64), w, 0.1), ValueError),
    (lambda m, w: m.rows(torch.full((1, 2, 1), float("nan"), dtype=torch.float64), w, 0.1), ValueError),
    (lambda m, w: m.rows(torch.zeros(1, 2, 1, dtype=torch.float64), w, -0.1), ValueError),
    (lambda m, w: m.rows(torch.zeros(1, 2, 1, dtype=torch.float64), w, float("nan")), ValueError),
    (lambda m, w: m.rows(torch.zeros(3, 2, 1, dtype=torch.float64), World.stack([w, w]), 0.1), ValueError),
    (lambda m, w: m.rows([[0.0]], w, 0.1), TypeError),
    (lambda m, w: m.distance(torch.zeros(1, 2, 1, dtype=torch.float64), w,
                             m.rows(torch.zeros(1, 2, 1, dtype=torch.float64), w, 1.0).__class__.__base__.empty(1)),
     TypeError),
])
def test_bad_input(bad, err):
    with pytest.raises(err):
        bad(FCLCollisionModel(slider()), one_obstacle("box"))


def test_bad_options():
    with pytest.raises(ValueError, match="support_tolerance"):
        FCLCollisionModel(slider(), support_tolerance=-1)
    with pytest.raises(ValueError, match="backend"):
        make_collision_model(slider(), "bullet")


def test_continuous_self_rows_refer_to_segments():
    """Continuous rows live on segments 0..T-2; the last waypoint's self pair sits on T-2 at alpha 0."""
    robot = pair()
    model = FCLCollisionModel(robot)
    traj = torch.tensor([[[0.0, 0.0], [0.2, 0.2], [0.35, 0.35]]], dtype=torch.float64)  # gap 0.1 at the end
    rows = model.rows(traj, World.empty(1, torch.float64), 0.3, continuous=True)
    assert rows.continuous and bool((rows.time <= 1).all())
    last = (rows.time == 1) & (rows.alpha == 0)
    assert int(last.sum()) == 1 and rows.sd[last].item() == pytest.approx(0.1, abs=1e-6)
    x = traj.clone().requires_grad_(True)
    sd = model.distance(x, World.empty(1, torch.float64), rows)
    (g,) = torch.autograd.grad(sd[last].sum(), x)
    assert torch.allclose(g[0, 2], rows.jac[last][0, 1], atol=1e-9)
    assert torch.allclose(rows.jac[last][0, 1], torch.tensor([-1.0, -1.0], dtype=torch.float64), atol=1e-5)


def test_swept_hulls_of_the_previous_call_are_reused(monkeypatch):
    """Continuous rows: a segment asked again in the next call reuses its swept hull (no new
    fcl.CollisionObject: python-fcl leaks 32 B per object) and gives bitwise the rows of a fresh
    model; a segment that moved gets a new hull."""
    from torchtraj.collision import fcl_backend
    from torchtraj.data.mbm import load_mbm_problems
    from torchtraj.kinematics.robots import panda

    robot = panda().to(torch.float64)
    prob = load_mbm_problems("box", joint_names=robot.joint_names, dtype=torch.float64)[0]
    s = torch.linspace(0, 1, 6, dtype=torch.float64)[:, None]
    a = (prob.start * (1 - s) + prob.goal * s)[None]  # (1, 6, 7)
    b = a.clone()
    b[0, 2:4] += 0.05  # segments 1-3 move, segments 0 and 4 stay
    made = []
    real = fcl_backend.fcl.CollisionObject
    monkeypatch.setattr(fcl_backend.fcl, "CollisionObject", lambda *x: made.append(1) or real(*x))
    model = FCLCollisionModel(robot)
    counts = []
    for traj in (a, a, b, b):
        before = len(made)
        rows = model.rows(traj, prob.world, 0.1, continuous=True, self_collision=False)
        counts.append(len(made) - before)
        fresh = FCLCollisionModel(robot).rows(traj, prob.world, 0.1, continuous=True, self_collision=False)
        for name in ("sd", "normal", "jac", "alpha", "time", "batch"):
            assert torch.equal(getattr(rows, name), getattr(fresh, name)), name
    assert counts[0] > 0 and counts[1] == 0 and counts[3] == 0  # the same segments as the call before
    assert 0 < counts[2] < counts[0]  # b after a: only its moved segments are new
