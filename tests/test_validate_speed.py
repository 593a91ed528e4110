"""The validator's fast paths keep the verdicts of the plain pass: per-shape and relative motion
bounds (the skip distances), per-pair conservative advancement, numpy FK."""
from __future__ import annotations

import types

import numpy as np
import pytest
import torch

pytest.importorskip("fcl")

from tests.helpers.fcl import plain_first_hits  # noqa: E402

from torchtraj.collision.fcl_objects import RobotHulls, numpy_fk_batch  # noqa: E402
from torchtraj.collision.validate import _motion_bound, validate  # noqa: E402
from torchtraj.data.mbm import load_mbm_problems, stack_problems  # noqa: E402
from torchtraj.kinematics.robots import panda  # noqa: E402


def _path_lengths(robot, hulls, seg, fine=200):
    """``(L,)`` world and ``{(la, lb): length}`` relative path lengths (sampled, a lower bound of
    the true ones) of the hull vertices of each link along the straight segment ``seg (2, n)``."""
    s = torch.linspace(0, 1, fine + 1, dtype=torch.float64)[:, None]
    poses = robot.link_poses(seg[0] * (1 - s) + seg[1] * s)  # (fine+1, L, 4, 4)
    verts = {}
    for li, v in zip(hulls.link.tolist(), hulls.vertices):
        verts[li] = torch.cat([verts.get(li, torch.zeros(0, 3, dtype=torch.float64)), torch.as_tensor(v)])
    world = {}
    for li, v in verts.items():
        p = poses[:, li, :3, :3] @ v.T + poses[:, li, :3, 3:]  # (fine+1, 3, V)
        world[li] = (p[1:] - p[:-1]).norm(dim=1).sum(0).max().item()
    rel = {}
    for la, lb in robot.self_collision_pairs.tolist():
        for a, b in ((la, lb), (lb, la)):  # b's vertices in a's frame
            if b not in verts:
                continue
            inv = torch.linalg.inv(poses[:, a])
            Tab = inv @ poses[:, b]
            p = Tab[:, :3, :3] @ verts[b].T + Tab[:, :3, 3:]
            rel[(a, b)] = (p[1:] - p[:-1]).norm(dim=1).sum(0).max().item()
    return world, rel


def test_per_link_and_relative_bounds_cover_the_motion():
    """The skip distances' bounds: each link's bound covers the path of its points, the relative
    bound of a self pair the path of one link's points in the other's frame (the larger of the
    two directions), and both are at most the whole robot's bound."""
    robot = panda().to(torch.float64)
    hulls = RobotHulls(robot)
    g = torch.Generator().manual_seed(3)
    a = robot.random_configurations(6, generator=g)
    b = a + 0.2 * (torch.rand(6, 7, generator=g, dtype=torch.float64) - 0.5)
    traj = torch.stack([a, b], 1)  # (6, 2, 7)
    bound, _, links = _motion_bound(robot, hulls, traj, per_link=True)
    assert links is not None
    tight = 0
    for i in range(6):
        world, rel = _path_lengths(robot, hulls, traj[i])
        for li, length in world.items():
            lb = links.world([li])[i, 0, 0]
            assert length <= lb <= bound[i, 0] * (1 + 1e-12)
        for (la, lb_), length in rel.items():
            r = links.relative([[la, lb_]])[i, 0, 0]
            assert np.isfinite(r)  # the Panda's self pairs are links of one chain
            assert max(length, rel.get((lb_, la), 0.0)) <= r <= bound[i, 0] * (1 + 1e-12)
            tight += r < 0.5 * bound[i, 0]
    assert tight > 0  # the relative bounds are tighter than the robot's for some pairs


def test_numpy_fk_equals_the_robot_fk():
    robot = panda().to(torch.float64)
    q = robot.random_configurations(64, generator=torch.Generator().manual_seed(5))
    ref = robot.link_poses(q).numpy()
    out = numpy_fk_batch(robot)(q.numpy())
    assert out.shape == ref.shape
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-14)


def test_numpy_fk_links_and_columns_are_the_same_numbers():
    """``fk(q, links)`` and ``fk(q, links, columns=True)`` (validate's shape poses, checks last) hold
    bitwise the numbers of ``fk(q)[:, links]``; so does the torch fallback's column layout."""
    robot = panda().to(torch.float64)
    q = robot.random_configurations(37, generator=torch.Generator().manual_seed(6)).numpy()
    links = RobotHulls(robot).link
    fk = numpy_fk_batch(robot)
    full = fk(q)[:, links]  # (M, S, 4, 4)
    assert np.array_equal(fk(q, links), full)
    cols = fk(q, links, columns=True)  # (S, 3, 4, M)
    assert cols.shape == (len(links), 3, 4, len(q))
    assert np.array_equal(cols, full[:, :, :3].transpose(1, 2, 3, 0))
    bare = types.SimpleNamespace(dtype=robot.dtype, device=robot.device, link_poses=robot.link_poses)
    slow = numpy_fk_batch(bare)  # no frame buffers: the torch fallback
    assert np.array_equal(slow(q, links, columns=True), robot.link_poses(torch.as_tensor(q)).numpy()[:, links][
        :, :, :3].transpose(1, 2, 3, 0))


def _near_contact(robot, p, eps):
    """Straight lines from the start towards the goal that stop just before, at, and just after
    the first colliding check of the full line (near misses and near hits at the 5 mm spacing)."""
    line = torch.stack([p.start, p.goal])[None]  # (1, 2, n)
    ref = plain_first_hits(robot, p.world, line)[0]
    if ref is None:
        return []
    s0 = ref[0]
    out = []
    for ds in eps:
        s = min(max(s0 + ds, 1e-3), 1.0)
        end = p.start + s * (p.goal - p.start)
        out.append(torch.stack([p.start, p.start + 0.5 * (end - p.start), end]))
    return out


@pytest.mark.parametrize("family", ["box", "cage", "table_pick", "bookshelf_small"])
def test_verdicts_equal_the_plain_pass_near_contact(family):
    """Trajectories that end a hair before or after the first contact of their line (within the
    check spacing and within fcl's touch tolerance): same verdict, first check and pair as the
    plain pass over every check; batched and alone."""
    robot = panda().to(torch.float64)
    probs = load_mbm_problems(family, joint_names=robot.joint_names, dtype=torch.float64)[:6]
    eps = (-2e-3, -2e-4, -1e-6, 0.0, 1e-6, 2e-4)
    items = [(p, tr) for p in probs for tr in _near_contact(robot, p, eps)]
    assert len(items) >= 6
    world, _, _ = stack_problems([p for p, _ in items])
    traj = torch.stack([tr for _, tr in items])  # (N, 3, 7)
    res = validate(robot, world, traj)
    ref = plain_first_hits(robot, world, traj)
    assert res.collision_free.tolist() == [r is None for r in ref]
    assert {r is None for r in ref} == {True, False}  # near misses and near hits
    for i, r in enumerate(ref):
        if r is not None:
            assert (res.first_s[i].item(), res.first_pair[i]) == r
    for i in range(0, len(items), 5):  # alone: the same verdicts
        one = validate(robot, items[i][0].world, traj[i:i + 1])
        assert one.collision_free[0] == res.collision_free[i] and one.first_pair[0] == res.first_pair[i]
        assert one.first_s[0] == res.first_s[i] and one.checks[0] == res.checks[i]


def test_first_hits_makes_one_distance_result_per_call(monkeypatch):
    """The runs' fcl distances share one result (min_distance -inf: fcl never copies nearest points
    into it) instead of one `fcl.DistanceResult` per distance; the verdicts are the plain pass's."""
    import fcl

    robot = panda().to(torch.float64)
    p = load_mbm_problems("box", joint_names=robot.joint_names, dtype=torch.float64)[0]
    traj = torch.stack([p.start, p.goal])[None]  # (1, 2, n): many checks, many distances
    made, calls, orig, dist = [], [], fcl.DistanceResult, fcl.distance

    def counted(*a, **k):
        made.append(1)
        return orig(*a, **k)

    def distance(*a, **k):
        calls.append(1)
        return dist(*a, **k)

    monkeypatch.setattr(fcl, "DistanceResult", counted)
    monkeypatch.setattr(fcl, "distance", distance)
    res = validate(robot, p.world, traj)
    monkeypatch.undo()
    assert len(calls) > 10 and len(made) == 1
    ref = plain_first_hits(robot, p.world, traj)[0]
    assert bool(res.collision_free[0]) == (ref is None)
    if ref is not None:
        assert (res.first_s[0].item(), res.first_pair[0]) == ref
