"""Signed distances of primitives, the sphere fit, and the ``spheres`` collision backend."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from torchtraj.collision import CollisionRows, make_collision_model
from torchtraj.collision.shapes import (
    closest_point_triangle,
    hull_planes,
    sd_box,
    sd_capsule,
    sd_convex,
    sd_cylinder,
    sd_of_kind,
    sd_primitive,
    sd_segment,
    sd_sphere,
    segment_closest_to_origin,
    sum3,
)
from torchtraj.collision.sphere_self import self_pair_floor
from torchtraj.collision.sphere_fit import fit_hull_spheres, fit_link_spheres
from torchtraj.collision.spheres import tangent_bound
from torchtraj.collision.world import ObstacleKind, World
from torchtraj.data import load_mbm_problems, stack_problems
from torchtraj.kinematics.robots import panda

F64 = torch.float64


def t64(x):
    return torch.tensor(x, dtype=F64)


# ---------------------------------------------------------------------- analytic distances
@pytest.mark.parametrize("point, expected", [
    ([2.0, 0.0, 0.0], 1.0),            # face region
    ([2.0, 3.0, 0.0], math.sqrt(1 + 1)),  # edge region (half extents 1, 2, 3)
    ([2.0, 3.0, 4.0], math.sqrt(3)),   # vertex region
    ([0.5, 0.0, 0.0], -0.5),           # inside, nearest face x
    ([0.0, 1.9, 0.0], -0.1),           # inside, nearest face y
    ([0.0, 0.0, 0.0], -1.0),           # centre
])
def test_sd_box_analytic(point, expected):
    sd, n = sd_box(t64(point), t64([1.0, 2.0, 3.0]))
    assert sd.item() == pytest.approx(expected, abs=1e-12)
    assert n.norm().item() == pytest.approx(1.0)


@pytest.mark.parametrize("center, radius, expected", [
    ([3.0, 0.0, 0.0], 0.5, 1.5),   # sphere outside a unit box
    ([1.2, 0.0, 0.0], 0.5, -0.3),  # sphere touching through the face
    ([0.2, 0.0, 0.0], 0.5, -1.3),  # centre inside: depth = face distance + radius
    ([2.0, 2.0, 0.0], 0.5, math.sqrt(2) - 0.5),
])
def test_sphere_box_analytic(center, radius, expected):
    sd, _ = sd_primitive(t64(center), torch.tensor(int(ObstacleKind.BOX)), t64([1.0, 1.0, 1.0]))
    assert (sd - radius).item() == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("point, expected, normal", [
    ([2.0, 0.0, 0.0], 1.0, [1, 0, 0]),                  # radial
    ([0.0, 0.0, 3.0], 1.0, [0, 0, 1]),                  # cap
    ([2.0, 0.0, 3.0], math.sqrt(2), [0.5 ** 0.5, 0, 0.5 ** 0.5]),  # rim
    ([0.0, 0.5, 0.0], -0.5, [0, 1, 0]),                 # inside, nearer the side
    ([0.0, 0.0, 1.8], -0.2, [0, 0, 1]),                 # inside, nearer the cap
])
def test_sd_cylinder_analytic(point, expected, normal):
    sd, n = sd_cylinder(t64(point), t64(1.0), t64(2.0))
    assert sd.item() == pytest.approx(expected, abs=1e-12)
    assert torch.allclose(n, t64(normal), atol=1e-12)


def test_sd_sphere_capsule_analytic():
    assert sd_sphere(t64([0.0, 3.0, 4.0]), t64(1.0))[0].item() == pytest.approx(4.0)
    assert sd_capsule(t64([3.0, 0.0, 1.0]), t64(0.5), t64(2.0))[0].item() == pytest.approx(2.5)
    assert sd_capsule(t64([0.0, 0.0, 4.0]), t64(0.5), t64(2.0))[0].item() == pytest.approx(1.5)
    assert sd_capsule(t64([0.1, 0.0, 0.0]), t64(0.5), t64(2.0))[0].item() == pytest.approx(-0.4)


def test_sd_convex_matches_box_inside_and_faces_and_bounds_corners():
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * [1, 2, 3]
    planes = t64(hull_planes(cube))
    g = torch.Generator().manual_seed(0)
    p = (torch.rand(500, 3, generator=g, dtype=F64) - 0.5) * 10
    sd_c, _ = sd_convex(p, planes)
    sd_b, _ = sd_box(p, t64([1.0, 2.0, 3.0]))
    face = (p.abs() > t64([1.0, 2.0, 3.0])).sum(-1) <= 1  # inside or in a face region
    assert torch.allclose(sd_c[face], sd_b[face], atol=1e-9)
    assert (sd_c <= sd_b + 1e-12).all()  # a lower bound elsewhere: never more clearance
    sd_s, _ = sd_convex(p, planes, scale=t64([2.0, 2.0, 2.0]))  # scaled mesh = box of half extents 2, 4, 6
    sd_b2, _ = sd_box(p, t64([2.0, 4.0, 6.0]))
    face2 = (p.abs() > t64([2.0, 4.0, 6.0])).sum(-1) <= 1
    assert torch.allclose(sd_s[face2], sd_b2[face2], atol=1e-9)


@pytest.mark.parametrize("kind", [int(k) for k in ObstacleKind if k != ObstacleKind.MESH])
def test_sd_primitive_gradcheck(kind):
    g = torch.Generator().manual_seed(kind)
    p = ((torch.rand(12, 3, generator=g, dtype=F64) - 0.5) * 3).requires_grad_(True)
    size = (torch.rand(12, 3, generator=g, dtype=F64) * 0.8 + 0.2).requires_grad_(True)
    k = torch.full((12,), kind)
    assert torch.autograd.gradcheck(lambda a, s: sd_primitive(a, k, s)[0], (p, size))
    sd, n = sd_primitive(p, k, size)
    grad, = torch.autograd.grad(sd.sum(), p)
    assert torch.allclose(grad, n, atol=1e-10)  # the normal is the gradient


def test_sd_segment_finds_the_minimum():
    g = torch.Generator().manual_seed(1)
    a = (torch.rand(100, 3, generator=g, dtype=F64) - 0.5) * 6
    b = (torch.rand(100, 3, generator=g, dtype=F64) - 0.5) * 6
    kind = torch.randint(0, 4, (100,), generator=g)
    size = torch.rand(100, 3, generator=g, dtype=F64) + 0.2
    sd, s, _ = sd_segment(a, b, kind, size, iterations=30)
    grid = torch.linspace(0, 1, 1001, dtype=F64)
    pts = a[:, None] + grid[None, :, None] * (b - a)[:, None]
    brute, _ = sd_primitive(pts, kind[:, None], size[:, None])
    assert (sd <= brute.min(1).values + 1e-9).all()
    assert (sd >= brute.min(1).values - 1e-2).all()  # the grid spacing is about 5e-3


def test_closest_point_triangle_never_beats_brute_force():
    g = torch.Generator().manual_seed(2)
    a, b, c = torch.randn(3, 3, generator=g, dtype=F64)
    p = torch.randn(300, 3, generator=g, dtype=F64) * 2
    cp = closest_point_triangle(p, a, b, c)
    u = torch.rand(50000, 2, generator=g, dtype=F64)
    flip = u.sum(1) > 1
    u[flip] = 1 - u[flip]
    samples = a + u[:, :1] * (b - a) + u[:, 1:] * (c - a)
    brute = torch.cdist(p, samples).min(1).values
    d = (cp - p).norm(dim=-1)
    assert (d <= brute + 1e-12).all() and (d >= brute - 0.02).all()


# ---------------------------------------------------------------------- sphere fit
def test_fit_covers_every_hull_vertex_and_reports_tightness(tmp_path):
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * [0.2, 0.05, 0.05]
    c, r, pm, px = fit_hull_spheres(v, max_protrusion=0.01, resolution=0.02)
    inside = (np.linalg.norm(v[:, None] - c[None], axis=-1) <= r + 1e-12).any(1)
    assert inside.all()
    assert (pm >= 0).all() and (px >= pm).all() and px.max() < 0.1


@pytest.fixture(scope="module")
def robot64():
    return panda().to(F64)


@pytest.fixture(scope="module")
def model64(robot64):
    return make_collision_model(robot64, "spheres")


def test_panda_fit_covers_all_vertices_and_caches(robot64, model64, tmp_path):
    fit = model64.fit
    for li in robot64.collision_links:
        sel = fit.links == li
        assert sel.any()
        for shape in robot64.collision_shapes[li]:
            d = np.linalg.norm(shape.vertices[:, None] - fit.centers[sel][None], axis=-1) - fit.radii[sel]
            assert (d.min(1) <= 1e-9).all(), robot64.link_names[li]
    s = fit.summary()
    assert 0 < s["protrusion_mean"] <= s["protrusion_max"] < 0.06
    again = fit_link_spheres(robot64)  # from the cache the fixture filled
    assert np.array_equal(again.centers, fit.centers) and np.array_equal(again.radii, fit.radii)


# ---------------------------------------------------------------------- the backend
@pytest.fixture(scope="module")
def mbm64():
    probs = load_mbm_problems(["box", "cage", "bookshelf_small"], dtype=F64)
    return [probs[0], probs[50], probs[100]]


def _straight(start, goal, T):
    a = torch.linspace(0, 1, T, dtype=start.dtype)[None, :, None]
    return start[:, None] + a * (goal - start)[:, None]


@pytest.mark.parametrize("continuous", [False, True])
def test_rows_jacobian_matches_autograd_of_distance(model64, mbm64, continuous):
    world, start, goal = stack_problems(mbm64)
    traj = _straight(start, goal, 6)
    rows = model64.rows(traj, world, 0.05, continuous=continuous)
    assert rows.num_rows > 0 and rows.continuous == continuous
    x = traj.clone().requires_grad_(True)
    d = model64.distance(x, world, rows)
    assert torch.allclose(d, rows.sd, atol=1e-10)
    for i in torch.randperm(rows.num_rows, generator=torch.Generator().manual_seed(0))[:25].tolist():
        g, = torch.autograd.grad(d[i], x, retain_graph=True)
        b, t = rows.batch[i], rows.time[i]
        ref = torch.stack([g[b, t], g[b, t + 1] if continuous else torch.zeros_like(g[b, t])])
        assert torch.allclose(ref, rows.jac[i], atol=1e-9)
    assert ((rows.alpha >= 0) & (rows.alpha <= 1)).all()
    assert torch.allclose(rows.normal.norm(dim=-1), torch.ones_like(rows.sd))
    gap = (rows.point_robot - rows.point_other).norm(dim=-1)
    assert torch.allclose(gap, rows.sd.abs(), atol=1e-9)


def test_linearization_error_is_quadratic(model64, mbm64):
    world, start, goal = stack_problems(mbm64)
    traj = _straight(start, goal, 5)
    rows = model64.rows(traj, world, 0.1)
    g = torch.Generator().manual_seed(3)
    dq = torch.randn(traj.shape, generator=g, dtype=F64)
    errs = []
    for h in (4e-3, 2e-3, 1e-3):
        sd_h = model64.distance(traj + h * dq, world, rows)
        lin = rows.sd + h * torch.einsum("rn,rn->r", rows.jac[:, 0], dq[rows.batch, rows.time])
        errs.append((sd_h - lin).abs())
    ratio = (errs[0] / errs[1].clamp_min(1e-15)).median(), (errs[1] / errs[2].clamp_min(1e-15)).median()
    assert 3.0 < ratio[0] < 5.0 and 3.0 < ratio[1] < 5.0  # halving h quarters the error
    assert errs[2].median() < 1e-5


def test_gradients_reach_obstacle_pose_and_size(model64, mbm64):
    world, start, goal = stack_problems(mbm64[:1])
    traj = _straight(start, goal, 4)
    rows = model64.rows(traj, world, 0.1, self_collision=False)
    rows = rows.select(torch.arange(min(rows.num_rows, 12)))
    pos = world.position.clone().requires_grad_(True)
    quat = world.quaternion.clone().requires_grad_(True)
    size = world.size.clone()
    size[..., 2] = torch.where(world.kind == int(ObstacleKind.BOX), size[..., 2], 0.5)  # unused: keep gradcheck >= 0
    size.requires_grad_(True)
    w = world.replace(position=pos, quaternion=quat, size=size)
    d = model64.distance(traj, w, rows)
    assert torch.autograd.gradcheck(lambda p, qt, s: model64.distance(traj, world.replace(position=p, quaternion=qt,
                                                                                         size=s), rows),
                                    (pos, quat, size), atol=1e-6, fast_mode=True)
    gp, = torch.autograd.grad(d.sum(), pos)
    assert gp.abs().sum() > 0


def test_continuous_rows_catch_a_thin_wall_both_waypoints_miss(robot64, model64):
    q0 = torch.tensor([-0.6, 0.3, 0.0, -1.8, 0.0, 2.0, 0.8], dtype=F64)
    q1 = q0.clone()
    q1[0] = 0.6
    hand = robot64.link_index("panda_hand")
    p0, p1 = robot64.link_poses(torch.stack([q0, q1]))[:, hand, :3, 3]
    mid = (p0 + p1) / 2  # on the chord: the sweep between waypoints is linear in the sphere centres
    yaw = math.atan2((p1 - p0)[1].item(), (p1 - p0)[0].item())  # wall normal along the motion
    quat = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    wall = World.from_obstacles([{"kind": "box", "size": [0.005, 0.05, 0.05], "position": mid.tolist(),
                                  "quaternion": quat}], dtype=F64)
    traj = torch.stack([q0, q1])[None]
    disc = model64.rows(traj, wall, 0.0, self_collision=False)
    assert disc.num_rows == 0  # no waypoint touches the wall
    cont = model64.rows(traj, wall, 0.0, continuous=True, self_collision=False)
    assert cont.num_rows > 0 and (cont.sd < 0).all()
    assert (0 < cont.alpha).any() and (cont.alpha < 1).any()


def test_self_collision_rows_follow_the_srdf_pairs(robot64, model64):
    q = torch.tensor([0.0, 0.0, 0.0, -3.0, 0.0, 0.2, 0.0], dtype=F64)  # elbow folded onto itself
    rows = model64.rows(q[None, None], World.empty(1, dtype=F64), 0.02)
    assert rows.num_rows > 0 and rows.is_self.all()
    allowed = {tuple(p) for p in robot64.self_collision_pairs.tolist()}
    got = {(a, b) for a, b in zip(rows.link.tolist(), rows.other_link.tolist())}
    assert got <= allowed
    none = model64.rows(q[None, None], World.empty(1, dtype=F64), 0.02, self_collision=False)
    assert none.num_rows == 0


def _fcl_hulls(robot):
    fcl = pytest.importorskip("fcl")
    hulls = {}
    for li in robot.collision_links:
        hulls[li] = []
        for sh in robot.collision_shapes[li]:
            faces = np.hstack([np.full((len(sh.faces), 1), 3), sh.faces]).astype(np.int64).ravel()
            hulls[li].append(fcl.Convex(np.asarray(sh.vertices, float), len(sh.faces), faces))
    return hulls


def _fcl_obstacle(world, b, k):
    import fcl

    kind, s = int(world.kind[b, k]), world.size[b, k].tolist()
    geom = {0: lambda: fcl.Box(2 * s[0], 2 * s[1], 2 * s[2]), 1: lambda: fcl.Sphere(s[0]),
            2: lambda: fcl.Cylinder(s[0], 2 * s[1]), 3: lambda: fcl.Capsule(s[0], 2 * s[1])}[kind]()
    R = world.rotations()[b, k].numpy()
    return fcl.CollisionObject(geom, fcl.Transform(R, world.position[b, k].numpy()))


def test_spheres_never_report_more_clearance_than_exact_hulls(robot64, model64, mbm64):
    fcl = pytest.importorskip("fcl")
    hulls = _fcl_hulls(robot64)
    world, _, _ = stack_problems(mbm64)
    g = torch.Generator().manual_seed(4)
    q = robot64.random_configurations(8 * len(mbm64), generator=g).reshape(len(mbm64), 8, 7)
    rows = model64.rows(q, world, 0.3, self_collision=False)
    poses = robot64.link_poses(q)
    req = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
    checked = 0
    for i in range(rows.num_rows):
        b, t, li, k = (int(x) for x in (rows.batch[i], rows.time[i], rows.link[i], rows.other[i]))
        T = poses[b, t, li].numpy()
        obs = _fcl_obstacle(world, b, k)
        exact = min(fcl.distance(fcl.CollisionObject(h, fcl.Transform(T[:3, :3], T[:3, 3])), obs, req,
                                 fcl.DistanceResult()) for h in hulls[li])
        if exact >= 0:  # separated pairs: the cover is a superset, so its distance is smaller
            assert rows.sd[i].item() <= exact + 1e-6, (b, t, robot64.link_names[li], k, rows.sd[i].item(), exact)
            checked += 1
        else:
            assert rows.sd[i].item() < 0  # a hull in contact means the cover is in contact too
    assert checked > 50


def test_rows_dtype_device_follow_inputs_and_bad_inputs(model64, mbm64):
    world, start, goal = stack_problems(mbm64)
    traj = _straight(start, goal, 3)
    rows = model64.rows(traj, world, 0.05)
    assert rows.sd.dtype == F64 and rows.jac.shape[1:] == (2, 7) and isinstance(rows, CollisionRows)
    with pytest.raises(ValueError, match="traj"):
        model64.rows(traj[..., :5], world, 0.05)
    with pytest.raises(ValueError, match="world"):
        model64.rows(traj[:2], world, 0.05)
    with pytest.raises(TypeError, match="world"):
        model64.rows(traj, world.to(torch.float32), 0.05)
    with pytest.raises(ValueError, match="backend"):
        make_collision_model(model64.robot, "bullet")


def test_mesh_obstacles_are_supported(model64):
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * 0.1
    w_mesh = World.from_obstacles([{"kind": "mesh", "vertices": cube, "position": [0.5, 0.0, 0.4]}], dtype=F64)
    w_box = World.from_obstacles([{"kind": "box", "size": [0.1, 0.1, 0.1], "position": [0.5, 0.0, 0.4]}], dtype=F64)
    q = torch.tensor([[[0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.8]]], dtype=F64)
    rm, rb = model64.rows(q, w_mesh, 0.5, self_collision=False), model64.rows(q, w_box, 0.5, self_collision=False)
    assert rm.num_rows == rb.num_rows > 0
    assert (rm.sd <= rb.sd + 1e-9).all()  # half-spaces: exact in face regions, a lower bound elsewhere


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_rows_on_cuda_match_cpu(model64, mbm64):
    world, start, goal = stack_problems(mbm64)
    traj = _straight(start, goal, 4)
    cpu = model64.rows(traj, world, 0.05).sort()
    m = make_collision_model(model64.robot.to("cuda"), "spheres")
    gpu = m.rows(traj.cuda(), world.to("cuda"), 0.05).sort()
    model64.robot.to("cpu")
    assert gpu.sd.device.type == "cuda" and torch.allclose(gpu.sd.cpu(), cpu.sd, atol=1e-9)


# ---------------------------------------------------------------------- vectorized kernels vs plain references
def _per_kind(p, kind, size, planes=None):
    """sd_primitive the plain way: one formula per kind, by a Python loop over the points' kinds."""
    sd, n = torch.zeros(p.shape[:-1], dtype=p.dtype), torch.zeros(p.shape, dtype=p.dtype)
    for k in torch.unique(kind).tolist():
        i = kind == k
        s_k, n_k = sd_of_kind(k, p[i], size[i], None if planes is None else planes[i])
        sd[i], n[i] = s_k, n_k
    return sd, n


def _sequential_segment(a, b, kind, size, planes, iterations):
    """sd_segment's bisection one step at a time (the definition `_dyadic_search` must reproduce)."""
    d = b - a
    lo, hi = torch.zeros(a.shape[0], dtype=a.dtype), torch.ones(a.shape[0], dtype=a.dtype)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        _, n = _per_kind(a + mid[:, None] * d, kind, size, planes)
        up = (n * d).sum(-1) > 0
        hi, lo = torch.where(up, mid, hi), torch.where(up, lo, mid)
    s = 0.5 * (lo + hi)
    cand = torch.stack([torch.zeros_like(s), s, torch.ones_like(s)], -1)
    sdc = torch.stack([_per_kind(a + cand[:, j, None] * d, kind, size, planes)[0] for j in range(3)], -1)
    return torch.gather(cand, -1, sdc.argmin(-1, keepdim=True)).squeeze(-1)


def _mixed_points(count, seed, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    p = (torch.rand(count, 3, generator=g, dtype=dtype) - 0.5) * 4
    e = (torch.rand(count, 3, generator=g, dtype=dtype) - 0.5) * 4
    kind = torch.randint(0, 5, (count,), generator=g)
    size = torch.rand(count, 3, generator=g, dtype=dtype) + 0.2
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * [1.0, 0.5, 0.7]
    pl = torch.tensor(hull_planes(cube), dtype=dtype)
    planes = torch.zeros(count, pl.shape[0] + 2, 4, dtype=dtype)
    planes[..., 3] = 1e9  # padding planes
    planes[:, : pl.shape[0]] = pl
    return p, e, kind, size, planes


@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_sd_primitive_all_kinds_at_once_equals_per_kind_formulas(dtype):
    p, _, kind, size, planes = _mixed_points(3000, 5, dtype)
    sd, n = sd_primitive(p, kind, size, planes)
    sd_r, n_r = _per_kind(p, kind, size, planes)
    assert torch.equal(sd, sd_r) and torch.equal(n, n_r)  # the same operations on the same numbers


def test_sd_primitive_gradients_of_mixed_kinds_are_finite_and_match():
    p, _, kind, size, planes = _mixed_points(200, 6)
    size[kind == int(ObstacleKind.SPHERE), 1:] = 0.0  # zeros in unused sizes must not poison gradients
    p.requires_grad_(True)
    size.requires_grad_(True)
    gp, gs = torch.autograd.grad(sd_primitive(p, kind, size, planes)[0].sum(), (p, size))
    rp, rs = torch.autograd.grad(_per_kind(p, kind, size, planes)[0].sum(), (p, size))
    assert torch.isfinite(gp).all() and torch.isfinite(gs).all()
    assert torch.allclose(gp, rp, atol=1e-12) and torch.allclose(gs, rs, atol=1e-12)


@pytest.mark.parametrize("count", [40, 6000])  # few segments: wide rounds; many: single steps
def test_dyadic_search_reproduces_sequential_bisection(count):
    a, b, kind, size, planes = _mixed_points(count, 7)
    _, s, _ = sd_segment(a, b, kind, size, planes, iterations=14)
    assert torch.equal(s, _sequential_segment(a, b, kind, size, planes, 14))


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("rows", [10, 5000, 100_000])  # below and above the size where sum3 adds components
def test_sum3_equals_sum_bitwise(dtype, rows):
    g = torch.Generator().manual_seed(14)
    x = torch.randn(rows, 2, 3, generator=g, dtype=dtype) * torch.logspace(-8, 8, 3, dtype=dtype)
    assert torch.equal(sum3(x), x.sum(-1))
    assert torch.equal(sum3(x.transpose(0, 1)), x.transpose(0, 1).sum(-1))  # strided too


@pytest.mark.parametrize("swept", [False, True])
def test_tangent_bound_never_exceeds_the_distance_it_bounds(swept):
    """`tangent_bound` (the sphere-level cull of obstacle rows) is a lower bound of the point sd,
    or of its minimum along a segment, for every kind, from reference points anywhere."""
    count, P = 2000, 6
    a, e, kind, size, planes = _mixed_points(count, 11)
    g = torch.Generator().manual_seed(12)
    ref = a[:, None] + 0.3 * torch.randn(count, 2, 3, generator=g, dtype=F64)  # (N, E, 3) the ball centres
    pts = a[:, None] + 0.2 * torch.randn(count, P, 3, generator=g, dtype=F64)  # (N, M, 3) sphere centres
    ends = pts + 0.3 * torch.randn(count, P, 3, generator=g, dtype=F64)
    E = 2 if swept else 1
    sd_b, n_b = sd_primitive(ref[:, :E], kind[:, None], size[:, None], planes[:, None])  # (N, E), (N, E, 3)
    lo = tangent_bound(sd_b, n_b, ref[:, :E], pts, ends if swept else None)  # (N, M)
    s = torch.linspace(0, 1, 201, dtype=F64) if swept else torch.zeros(1, dtype=F64)
    x = pts[:, :, None] + s[:, None] * (ends - pts)[:, :, None]  # (N, M, S, 3)
    true = sd_primitive(x, kind[:, None, None], size[:, None, None], planes[:, None, None])[0].amin(-1)
    if swept:  # the exact minimum along the segment is below every sample: use the search too
        sd_s, _, _ = sd_segment(pts, ends, kind[:, None], size[:, None], planes[:, None], iterations=30)
        true = torch.minimum(true, sd_s)
    assert bool((lo <= true + 1e-12).all())
    assert float((true - lo).median()) < 0.5  # and not vacuous


@pytest.mark.parametrize("continuous", [False, True])
def test_sphere_cull_gives_the_rows_of_measuring_every_sphere(robot64, mixed_world, continuous):
    """The fused path (obstacle spheres culled by `tangent_bound`, self sphere pairs by the
    separating-axis bound of `self_collision_rows`) equals the reference path that measures every
    sphere of every candidate (cull margin infinite), on straight lines and random configurations
    of the MBM scenes plus one scene of every kind, self pairs included."""
    world, start, goal = mixed_world
    fused = make_collision_model(robot64, "spheres")
    full = make_collision_model(robot64, "spheres")
    full._CULL_MARGIN = float("inf")
    g = torch.Generator().manual_seed(13)
    traj = torch.cat([_straight(start, goal, 9), robot64.random_configurations(
        world.batch_size * 6, generator=g).reshape(world.batch_size, 6, 7)], 1)
    for d_max in (0.0, 0.05, 0.2):
        a = fused.rows(traj, world, d_max, continuous=continuous).sort()
        b = full.rows(traj, world, d_max, continuous=continuous).sort()
        assert a.num_rows == b.num_rows > 20 and bool((a.other < 0).any()) and bool((a.other >= 0).any())
        for f in ("batch", "time", "link", "other"):
            assert torch.equal(getattr(a, f), getattr(b, f)), f
        for f in ("sd", "normal", "point_robot", "point_other", "alpha", "jac"):
            assert torch.allclose(getattr(a, f), getattr(b, f), rtol=0, atol=1e-12), f


# ---------------------------------------------------------------------- rows vs a dense reference
def _reference_rows(model, traj, world, d_max, continuous):
    """Every (b, t, link, obstacle) and every SRDF pair with every sphere, no broad phase, the
    per-kind formulas, sequential bisection, Jacobians from `Robot.point_jacobians`.
    Returns {(b, t, link, other): (sd, alpha, jac (2, n))}."""
    robot, fit = model.robot, model.fit
    B, T, n = traj.shape
    Tn = T - 1 if continuous else T
    poses = robot.link_poses(traj)  # (B, T, L, 4, 4)
    cen = {}
    for li in sorted(set(fit.links.tolist())):
        loc = torch.tensor(fit.centers[fit.links == li], dtype=traj.dtype)  # (m, 3)
        P = poses[:, :, li]
        cen[li] = (torch.einsum("btij,mj->btmi", P[..., :3, :3], loc) + P[..., None, :3, 3], loc,
                   torch.tensor(fit.radii[fit.links == li], dtype=traj.dtype))

    def jac_row(b, t, li, local, nrm):
        return nrm @ robot.point_jacobians(traj[b, t], [li], local[None])[0]  # (n,)

    out = {}
    rot = world.rotations()
    for b in range(B):
        for k in range(world.num_slots):
            if not bool(world.mask[b, k]):
                continue
            kind = int(world.kind[b, k])
            planes = None
            if kind == int(ObstacleKind.MESH):
                planes = torch.tensor(hull_planes(world.mesh_vertices[b][k]), dtype=traj.dtype)
            for li, (c, loc, rad) in cen.items():
                a = c[b, :Tn].reshape(-1, 3)  # (Tn*m, 3)
                e = c[b, 1:].reshape(-1, 3) if continuous else a
                la, le = (a - world.position[b, k]) @ rot[b, k], (e - world.position[b, k]) @ rot[b, k]
                m = rad.shape[0]
                kk = torch.full((la.shape[0],), kind)
                sz = world.size[b, k].expand(la.shape[0], 3)
                pl = None if planes is None else planes.expand(la.shape[0], -1, -1)
                s = _sequential_segment(la, le, kk, sz, pl, model.iterations) if continuous else torch.zeros(la.shape[0], dtype=la.dtype)
                sd, nl = _per_kind(la + s[:, None] * (le - la), kk, sz, pl)
                sd = (sd.reshape(Tn, m) - rad)
                best, j = sd.min(1)
                for t in (best < d_max).nonzero().flatten().tolist():
                    i = t * m + int(j[t])
                    nrm = rot[b, k] @ nl[i]
                    jt = jac_row(b, t, li, loc[j[t]], nrm)
                    j1 = jac_row(b, t + 1, li, loc[j[t]], nrm) if continuous else torch.zeros_like(jt)
                    out[(b, t, li, k)] = (best[t], 1 - s[i], torch.stack([(1 - s[i]) * jt, s[i] * j1]))
    for la_, lb_ in robot.self_collision_pairs.tolist():
        ca, loca, ra = cen[la_]
        cb, locb, rb = cen[lb_]
        for b in range(B):
            d0 = ca[b, :Tn, :, None] - cb[b, :Tn, None]  # (Tn, ma, mb, 3)
            s = torch.zeros(d0.shape[:-1], dtype=d0.dtype)
            if continuous:
                d1 = ca[b, 1:, :, None] - cb[b, 1:, None]
                s = segment_closest_to_origin(d0, d1)
                d0 = d0 + s[..., None] * (d1 - d0)
            sd = d0.norm(dim=-1) - ra[:, None] - rb[None]
            best, j = sd.flatten(1).min(1)
            for t in (best < d_max).nonzero().flatten().tolist():
                ia, ib = divmod(int(j[t]), rb.shape[0])
                dv = d0[t, ia, ib]
                nrm = dv / dv.norm()
                st = s[t, ia, ib]
                jt = jac_row(b, t, la_, loca[ia], nrm) - jac_row(b, t, lb_, locb[ib], nrm)
                j1 = (jac_row(b, t + 1, la_, loca[ia], nrm) - jac_row(b, t + 1, lb_, locb[ib], nrm)
                      if continuous else torch.zeros_like(jt))
                out[(b, t, la_, -1 - lb_)] = (best[t], 1 - st, torch.stack([(1 - st) * jt, st * j1]))
    return out


@pytest.fixture(scope="module")
def mixed_world(mbm64):
    """The MBM scenes plus one scene of every kind, a mesh among them."""
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * [0.08, 0.05, 0.1]
    extra = World.from_obstacles([
        {"kind": "sphere", "size": [0.1], "position": [0.45, 0.15, 0.5]},
        {"kind": "capsule", "size": [0.05, 0.15], "position": [0.45, -0.05, 0.55], "quaternion": [0.9, 0.3, 0.2, 0.1]},
        {"kind": "cylinder", "size": [0.06, 0.1], "position": [0.55, 0.0, 0.3]},
        {"kind": "box", "size": [0.1, 0.2, 0.02], "position": [0.5, 0.0, 0.7], "quaternion": [0.95, 0.0, 0.3, 0.0]},
        {"kind": "mesh", "vertices": cube, "size": [1.0, 1.5, 1.0], "position": [0.3, 0.3, 0.6],
         "quaternion": [0.8, 0.1, 0.5, 0.3]},
    ], dtype=F64)
    world, start, goal = stack_problems(mbm64)
    return World.stack([world, extra]), torch.cat([start, start[:1]]), torch.cat([goal, goal[:1]])


@pytest.mark.parametrize("continuous", [False, True])
def test_rows_equal_a_dense_reference(model64, mixed_world, continuous):
    world, start, goal = mixed_world
    g = torch.Generator().manual_seed(8)
    traj = torch.cat([_straight(start, goal, 5), model64.robot.random_configurations(
        world.batch_size * 3, generator=g).reshape(world.batch_size, 3, 7)], 1)  # (B, 8, 7)
    d_max = 0.05
    rows = model64.rows(traj, world, d_max, continuous=continuous)
    ref = _reference_rows(model64, traj, world, d_max, continuous)
    got = {(int(b), int(t), int(li), int(k)): i for i, (b, t, li, k) in
           enumerate(zip(rows.batch, rows.time, rows.link, rows.other))}
    assert set(got) == set(ref) and len(got) == rows.num_rows > 100
    assert bool((rows.other >= 0).any()) and bool((rows.other < 0).any())
    assert {int(k) for b, _, _, k in got if b == world.batch_size - 1 and k >= 0} == {0, 1, 2, 3, 4}  # every kind met
    for key, i in got.items():
        sd, alpha, jac = ref[key]
        assert abs(float(rows.sd[i] - sd)) < 1e-10, key
        assert abs(float(rows.alpha[i] - alpha)) < 1e-10, key
        assert torch.allclose(rows.jac[i], jac, atol=1e-10), key


def test_self_pair_floor_is_conservative_and_culling_keeps_the_rows():
    robot = panda().to(F64)
    ix = robot.link_index
    robot.self_collision_pairs = torch.tensor([  # two pairs that never come near, one that does, the fingers
        (ix("panda_link3"), ix("panda_link6")), (ix("panda_link4"), ix("panda_link7")),
        (ix("panda_link0"), ix("panda_link5")), (ix("panda_leftfinger"), ix("panda_rightfinger"))])
    cut = make_collision_model(robot, "spheres", cull_self_pairs=False)
    floor = self_pair_floor(cut, target=0.05)
    assert torch.isfinite(floor).tolist() == [True, True, False, True]  # link0-link5 collide (SRDF pair)
    # conservative: no sampled configuration beats a certified floor
    g = torch.Generator().manual_seed(9)
    q = robot.random_configurations(4000, generator=g)
    kin = cut.sphere_kinematics(q, jacobian=False)
    for p, (a, b) in enumerate(cut.self_pairs.tolist()):
        ia, ib = cut.pad_index[a], cut.pad_index[b]
        d = torch.cdist(kin.centers[:, ia], kin.centers[:, ib]) - cut.sphere_radius[ia][:, None] \
            - cut.sphere_radius[ib][None]
        d = d.masked_fill(~(cut.pad_valid[a][:, None] & cut.pad_valid[b][None]), float("inf"))
        assert float(d.flatten(1).min()) >= float(floor[p]) - 1e-12
    # the culled model gives exactly the uncut rows, at every check distance
    culled = make_collision_model(robot, "spheres")
    assert bool(torch.isfinite(culled.self_pair_floor).any())
    traj = q[:600].reshape(30, 20, 7)
    empty = World.empty(30, dtype=F64)
    for d_max in (0.02, 0.12, 0.3):
        for cont in (False, True):
            a, b = culled.rows(traj, empty, d_max, continuous=cont).sort(), cut.rows(traj, empty, d_max,
                                                                                     continuous=cont).sort()
            assert a.num_rows == b.num_rows and torch.equal(a.other, b.other) and torch.equal(a.sd, b.sd)
    assert culled.active_self_pairs(0.02).shape[0] < cut.self_pairs.shape[0]


@pytest.mark.parametrize("vertices, name", [
    (np.zeros((4, 3)) + [0.5, 0.0, 0.4], "4 equal"),
    (np.array([[0.4, -0.1, 0.4], [0.6, -0.1, 0.4], [0.4, 0.1, 0.4], [0.6, 0.1, 0.4]]), "4 coplanar"),
    (np.array([[0.4, 0.0, 0.4], [0.5, 0.0, 0.4], [0.55, 0.0, 0.4], [0.6, 0.0, 0.4]]), "4 collinear"),
])
def test_degenerate_mesh_obstacles_give_conservative_distances(model64, vertices, name):
    w = World.from_obstacles([{"kind": "mesh", "vertices": vertices, "position": [0.0, 0.0, 0.0]}], dtype=F64)
    q = torch.tensor([[[0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.8], [0.1, 0.3, 0.0, -1.8, 0.0, 2.0, 0.8]]], dtype=F64)
    for cont in (False, True):
        rows = model64.rows(q, w, 1.0, continuous=cont, self_collision=False)
        assert rows.num_rows > 0 and torch.isfinite(rows.sd).all() and torch.isfinite(rows.jac).all(), name
    # point distances against the exact distance to the (flat) set, sampled densely
    planes = torch.tensor(hull_planes(vertices), dtype=F64)
    g = torch.Generator().manual_seed(10)
    p = torch.tensor(vertices.mean(0)) + (torch.rand(400, 3, generator=g, dtype=F64) - 0.5) * 0.6
    sd, _ = sd_convex(p, planes)
    u = torch.rand(20000, 2, generator=g, dtype=F64)
    v = torch.tensor(vertices)
    if name == "4 coplanar":  # a rectangle: v0 + u0 (v1 - v0) + u1 (v2 - v0)
        pts = v[0] + u[:, :1] * (v[1] - v[0]) + u[:, 1:] * (v[2] - v[0])
    else:
        pts = v[0] + u[:, :1] * (v[3] - v[0])
    exact = torch.cdist(p, pts).min(1).values
    assert (sd <= exact + 1e-9).all(), name  # never more clearance than the truth
    ratio = {"4 equal": 0.88, "4 coplanar": 0.0, "4 collinear": 0.7}[name]
    assert (sd >= ratio * exact - 5e-3).all(), name  # and close to it (the sampling is ~3 mm)
    if name == "4 collinear":  # beside the segment: within cos(pi / 16) of the distance to it
        beside = (p[:, 0] >= 0.4) & (p[:, 0] <= 0.6)
        assert (sd[beside] >= 0.98 * exact[beside] - 5e-3).all()
    if name == "4 coplanar":  # exact above and below the polygon
        over = (p[:, 0] - 0.5).abs().le(0.1) & (p[:, 1]).abs().le(0.1)
        assert torch.allclose(sd[over], (p[over, 2] - 0.4).abs(), atol=1e-12)


def test_model_refuses_robots_without_joint_axes():
    class Bare(torch.nn.Module):
        dtype = F64
    with pytest.raises(TypeError, match="robot"):
        make_collision_model(Bare(), "spheres", fit=object())


_ROW_FIELDS = ("batch", "time", "link", "other", "sd", "normal", "point_robot", "point_other", "alpha", "jac")


def _same_rows(a, b, atol=0.0):
    """Rows equal field by field: the integer fields exactly, the floats within ``atol`` (0: bitwise)."""
    for f in _ROW_FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        if x.shape != y.shape or not (torch.equal(x, y) if atol == 0 or not x.is_floating_point()
                                      else torch.allclose(x, y, rtol=0, atol=atol)):
            return False
    return True


def _rows_of(rows, idx):
    """The rows of problems ``idx`` (in that order, renumbered 0..) in `rows`'s own order: obstacle rows
    before self rows, each by problem."""
    sel = [torch.nonzero((rows.batch == j) & (rows.other >= 0 if part else rows.other < 0)).flatten()
           for part in (1, 0) for j in idx]
    out = rows.select(torch.cat(sel))
    out.batch = torch.cat([torch.full_like(x, k) for part in (1, 0) for k, x in enumerate(sel[:len(idx)] if part
                           else sel[len(idx):])])
    return out


@pytest.mark.parametrize("T", [1, 2])
def test_memoized_discrete_rows_equal_measured_rows_in_any_sub_batch(robot64, mbm64, T):
    """`SphereCollisionModel._memo_rows`: a discrete call of few waypoints (the SCO's end poses) gives each
    configuration the rows of the call that first measured it, in `_rows`'s order, in any sub-batch; a
    configuration measured in another sub-batch has the same rows up to the last bits (sin and cos of
    vectorized and scalar loops differ in the last bit, so a batch's composition reaches the floats)."""
    model = make_collision_model(robot64, "spheres")  # an empty memo
    world, start, goal = stack_problems(mbm64)
    ends = torch.stack([start, goal], 1)[:, :T]  # (3, T, n) the fixed end poses
    fresh = lambda q, w, d=0.05: model._rows(q, w, d, False, True, -0.01)  # noqa: E731  (no memo)
    first = model.rows(ends, world, 0.05, d_self_max=-0.01)  # all measured, remembered
    assert first.num_rows > 0 and _same_rows(first, fresh(ends, world))
    for idx in ([2, 0], [1], [0, 1, 2], [2, 1, 0]):  # sub-batches in other orders: from the memo
        i = torch.tensor(idx)
        got = model.rows(ends[i], world[i], 0.05, d_self_max=-0.01)
        assert _same_rows(got, _rows_of(first, idx)), idx
        assert _same_rows(got, fresh(ends[i], world[i]), atol=1e-12), idx
    mixed = torch.stack([ends[0], ends[1] + 0.05, ends[2]])  # one problem new: measured, the others remembered
    ref = fresh(mixed, world)
    got = model.rows(mixed, world, 0.05, d_self_max=-0.01)
    assert _same_rows(got, ref, atol=1e-12) and _same_rows(_rows_of(got, [0, 2]), _rows_of(first, [0, 2]))
    assert not _same_rows(_rows_of(got, [1]), _rows_of(first, [1]), atol=1e-12)
    # a configuration known at another waypoint (the goal of a pose target moves, the start stays)
    swap = torch.stack([ends[:, -1], ends[:, 0] + 0.01], 1)[:, :T]  # (3, T, n)
    got = model.rows(swap, world, 0.05, d_self_max=-0.01)
    assert _same_rows(got, fresh(swap, world), atol=1e-12)
    # other settings, or a scene changed in place, are measured again
    assert _same_rows(model.rows(ends, world, 0.02, d_self_max=-0.01), fresh(ends, world, 0.02))
    moved = world[[0, 1, 2]]
    moved.position.add_(0.03)
    assert _same_rows(model.rows(ends, moved, 0.05, d_self_max=-0.01), fresh(ends, moved))
    assert not _same_rows(fresh(ends, moved), first, atol=1e-12)
    # a full memo starts again (with a call whose other configurations it knew)
    model._MEMO_SIZE = len(model._memo) + 1
    swap2 = torch.stack([swap[0], swap[1] + 0.01, swap[2] + 0.01])  # problem 0 known, the others new
    assert _same_rows(model.rows(swap2, world, 0.05, d_self_max=-0.01), fresh(swap2, world))
    assert len(model._memo) == swap2.shape[0] * T
    # a copy (the planner's dtype copies) or a conversion starts empty and measures the same rows
    twin = copy.deepcopy(model)
    assert model._memo and not twin._memo and _same_rows(twin.rows(ends, world, 0.05, d_self_max=-0.01), first)
    assert twin._memo and not twin.to(torch.float32)._memo  # (the twin's own robot converted)


def _mixed_worlds():
    """Four scenes of every obstacle kind (meshes and cylinders in some of them only), float64."""
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * 0.08
    tet = np.array([[0, 0, 0], [0.2, 0, 0], [0, 0.2, 0], [0, 0, 0.2]], float)
    scenes = [
        [{"kind": "box", "size": [0.1, 0.2, 0.05], "position": [0.5, 0.0, 0.4], "quaternion": [0.9, 0.1, 0.3, 0.2]},
         {"kind": "cylinder", "size": [0.05, 0.2], "position": [0.3, 0.3, 0.3]}],
        [{"kind": "mesh", "vertices": cube, "position": [0.4, -0.2, 0.5], "quaternion": [0.7, 0.0, 0.7, 0.1]},
         {"kind": "sphere", "size": [0.1], "position": [0.2, 0.4, 0.6]},
         {"kind": "capsule", "size": [0.04, 0.1], "position": [0.6, 0.1, 0.2]}],
        [{"kind": "box", "size": [0.3, 0.3, 0.02], "position": [0.4, 0.0, 0.1]}],
        [{"kind": "mesh", "vertices": tet, "position": [0.3, 0.2, 0.4]},
         {"kind": "cylinder", "size": [0.03, 0.3], "position": [0.5, -0.3, 0.5], "quaternion": [0.8, 0.6, 0.0, 0.0]}],
    ]
    return World.stack([World.from_obstacles(s, dtype=F64) for s in scenes])


def _same_table(a, b) -> bool:
    fields = ("rot", "pos", "half", "rad", "cyl", "mesh", "planes", "bound")
    same = lambda x, y: (x is None and y is None) or (x is not None and y is not None and torch.equal(x, y))  # noqa: E731
    return a.cylinders == b.cylinders and all(same(getattr(a, f), getattr(b, f)) for f in fields)


@pytest.mark.parametrize("idx", [[0, 2], [2], [3, 1, 1], [2, 0]])
def test_obstacle_table_is_built_once_and_selected_for_sub_batches(model64, idx):
    """`World.derived`: the sphere backend's `ObstacleTable` of a world is built once; each sub-batch
    (the SCO's running problems, also sub-batches of sub-batches) gets its rows selected, equal to building
    it for the sub-batch (bitwise; a sub-batch without meshes or cylinders gets none), and the rows of a
    linearization are those of a fresh world; a changed field, a gradient or a copy builds it again."""
    import pickle

    from torchtraj.collision.spheres import ObstacleTable, _TABLE

    world = _mixed_worlds()
    built = []

    def build(w):
        built.append(w.batch_size)
        return ObstacleTable.from_world(w)

    with torch.no_grad():
        full = world.derived(_TABLE, build)
        assert world.derived(_TABLE, build) is full and built == [4]
        i = torch.tensor(idx)
        sub = world[i][torch.arange(len(idx))]  # a sub-batch of a sub-batch
        got = sub.derived(_TABLE, build)
        assert built == [4] and _same_table(got, ObstacleTable.from_world(world[i]))
        if idx == [2]:
            assert got.planes is None and not got.cylinders
        # a linearization of the sub-batch: the rows of a fresh world with the same fields
        q = torch.tensor([[0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.8]], dtype=F64).expand(len(idx), 3, 7).contiguous()
        q = q + 0.1 * torch.arange(3, dtype=F64)[:, None]
        fresh = sub.replace(position=sub.position)  # a new World: no table yet
        for cont in (False, True):
            assert _same_rows(model64.rows(q, sub, 0.3, continuous=cont), model64.rows(q, fresh, 0.3, continuous=cont))
        sub.position.add_(0.01)  # changed in place: built again
        assert _same_table(sub.derived(_TABLE, build), ObstacleTable.from_world(sub)) and built == [4, len(idx)]
        assert pickle.loads(pickle.dumps(world))._derived == {}  # a pickle starts cold
    assert world.derived(_TABLE, build) is not full and built[-1] == 4  # under gradient: never kept
