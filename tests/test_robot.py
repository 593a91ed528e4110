"""Robot: FK against pytorch-kinematics, Jacobians against finite differences, bad input."""
import math
import os

import pytest
import torch
from tests.helpers.problems import make_robot, random_q, write_tree_robot

from torchtraj import Robot
from torchtraj.kinematics.robots import PANDA_URDF
from torchtraj.kinematics.urdf import pk_chain_float64

ROBOTS = ["panda", "tree"]


def _pk_chain(robot_name, tmp_path):
    path = PANDA_URDF if robot_name == "panda" else write_tree_robot(str(tmp_path))
    return pk_chain_float64(path)


@pytest.mark.parametrize("name", ROBOTS)
def test_fk_matches_pytorch_kinematics(name, tmp_path):
    robot = make_robot(name)
    chain = _pk_chain(name, tmp_path)
    assert chain.get_joint_parameter_names() == robot.joint_names
    q = random_q(robot, 16, seed=1)
    ref = chain.forward_kinematics(q)
    poses = robot.link_poses(q)
    assert poses.shape == (16, robot.num_links, 4, 4)
    for i, link in enumerate(robot.link_names):
        torch.testing.assert_close(poses[:, i], ref[link].get_matrix(), atol=1e-12, rtol=0)


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("batch", [(), (3,), (2, 4)])
def test_point_jacobians_match_finite_differences(name, batch):
    robot = make_robot(name)
    g = torch.Generator().manual_seed(2)
    q = random_q(robot, int(torch.tensor(batch).prod()) if batch else 1, seed=3).reshape(*batch, robot.n)
    links = torch.tensor(robot.collision_links)
    points = torch.randn(len(links), 3, generator=g, dtype=torch.float64) * 0.1
    poses, p, J = robot.kinematics(q, links, points)
    assert J.shape == (*batch, len(links), 3, robot.n)
    eps = 1e-6
    for j in range(robot.n):
        dq = torch.zeros(robot.n, dtype=torch.float64)
        dq[j] = eps
        _, pp, _ = robot.kinematics(q + dq, links, points)
        _, pm, _ = robot.kinematics(q - dq, links, points)
        torch.testing.assert_close(J[..., j], (pp - pm) / (2 * eps), atol=1e-8, rtol=0)


@pytest.mark.parametrize("name", ROBOTS)
def test_link_jacobian_matches_finite_differences(name):
    robot = make_robot(name)
    q = random_q(robot, 4, seed=4)
    link = robot.link_names[-1]
    J = robot.link_jacobian(q, link)  # (4, 6, n)
    eps = 1e-6
    li = robot.link_index(link)
    for j in range(robot.n):
        dq = torch.zeros(robot.n, dtype=torch.float64)
        dq[j] = eps
        Tp, Tm = robot.link_poses(q + dq)[:, li], robot.link_poses(q - dq)[:, li]
        lin = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * eps)
        dR = (Tp[:, :3, :3] - Tm[:, :3, :3]) / (2 * eps)
        W = dR @ robot.link_poses(q)[:, li, :3, :3].transpose(-1, -2)  # skew(omega)
        omega = torch.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], dim=-1)
        torch.testing.assert_close(J[:, :3, j], lin, atol=1e-8, rtol=0)
        torch.testing.assert_close(J[:, 3:, j], omega, atol=1e-8, rtol=0)


def test_tree_robot_structure():
    robot = make_robot("tree")
    assert robot.joint_names == ["lift", "left_shoulder", "left_elbow", "right_shoulder"]
    assert math.isinf(robot.lower[2]) and math.isinf(robot.upper[2])  # continuous joint
    assert robot.lower[0] == 0 and robot.upper[0] == 0.5
    kinds = {s.kind for shapes in robot.collision_shapes for s in shapes}
    assert kinds == {"box", "cylinder", "sphere", "mesh"}
    # the prismatic joint moves every link but the base by its axis
    q = torch.zeros(1, robot.n, dtype=torch.float64)
    dq = q.clone()
    dq[0, 0] = 0.2
    moved = robot.link_poses(dq)[0, :, :3, 3] - robot.link_poses(q)[0, :, :3, 3]
    base = robot.link_index("base")
    for i in range(robot.num_links):
        expected = torch.zeros(3, dtype=torch.float64) if i == base else torch.tensor([0, 0, 0.2], dtype=torch.float64)
        torch.testing.assert_close(moved[i], expected)
    # without an SRDF, directly connected links are not checked for self-collision
    pairs = {frozenset((robot.link_names[a], robot.link_names[b])) for a, b in robot.self_collision_pairs.tolist()}
    assert frozenset(("base", "slider")) not in pairs and frozenset(("left2", "right1")) in pairs


def test_panda_model():
    robot = make_robot("panda")
    assert robot.n == 7 and len(robot.collision_links) == 11
    assert frozenset(("panda_link0", "panda_link1")) in robot.disabled_pairs
    for a, b in robot.self_collision_pairs.tolist():
        assert frozenset((robot.link_names[a], robot.link_names[b])) not in robot.disabled_pairs
    for li in robot.collision_links:
        for shape in robot.collision_shapes[li]:
            assert shape.kind == "mesh" and shape.vertices.shape[1] == 3 and len(shape.faces) > 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_follows_to(dtype):
    robot = make_robot("panda", dtype)
    q = torch.zeros(2, 7, dtype=dtype)
    assert robot.link_poses(q).dtype == dtype and robot.lower.dtype == dtype
    other = torch.float64 if dtype == torch.float32 else torch.float32
    with pytest.raises(TypeError, match="robot.to"):
        robot.link_poses(q.to(other))


@pytest.mark.parametrize(
    "q, exc, match",
    [
        (torch.zeros(2, 6), ValueError, r"shape \(\.\.\., 7\)"),
        (torch.tensor([[0.0] * 6 + [float("nan")]]), ValueError, "NaN or Inf"),
        (torch.tensor([[0.0] * 6 + [float("inf")]]), ValueError, "NaN or Inf"),
        (torch.zeros(2, 7, dtype=torch.long), TypeError, "floating-point"),
        ([0.0] * 7, TypeError, "torch.Tensor"),
    ],
)
def test_bad_q(q, exc, match):
    robot = make_robot("panda", torch.float32)
    with pytest.raises(exc, match=match):
        robot.link_poses(q)


def test_bad_links_and_points():
    robot = make_robot("panda")
    q = torch.zeros(1, 7, dtype=torch.float64)
    with pytest.raises(ValueError, match="panda_link99"):
        robot.point_jacobians(q, ["panda_link99"], torch.zeros(1, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="points must have shape"):
        robot.point_jacobians(q, [1, 2], torch.zeros(3, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="joint_names"):
        Robot.from_urdf(PANDA_URDF, joint_names=["panda_joint1", "nope"], load_geometry=False)


def test_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="urdf path"):
        Robot.from_urdf(str(tmp_path / "none.urdf"))
    path = write_tree_robot(str(tmp_path))
    os.remove(os.path.join(str(tmp_path), "meshes", "link5.obj"))
    with pytest.raises(FileNotFoundError, match="right1.*link5.obj"):
        Robot.from_urdf(path)
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'/>")
    with pytest.raises(ValueError, match="not valid XML"):
        Robot.from_urdf(str(bad))


@pytest.mark.parametrize("name", ROBOTS)
def test_joint_frames_give_the_point_jacobians(name):
    robot = make_robot(name)
    q = random_q(robot, 3, seed=5)
    links = torch.tensor(robot.collision_links)
    points = torch.full((len(links), 3), 0.05, dtype=torch.float64)
    poses, z, o = robot.joint_frames(q)
    torch.testing.assert_close(poses, robot.link_poses(q))
    p = (poses[:, links, :3, :3] @ points[..., None])[..., 0] + poses[:, links, :3, 3]  # (3, P, 3)
    lever = p[:, :, None] - o[:, None]  # (3, P, n, 3)
    zz = z[:, None].expand_as(lever)
    col = torch.where(robot.revolute[:, None], torch.linalg.cross(zz, lever, dim=-1), zz)
    J = (col * robot.moved_by[links][..., None]).transpose(-1, -2)  # (3, P, 3, n)
    torch.testing.assert_close(J, robot.point_jacobians(q, links, points), atol=1e-14, rtol=0)


# ---------------------------------------------------------------- nn.Module conventions (issue 10)
def test_load_state_dict_then_to_keeps_the_loaded_values():
    robot = Robot.from_urdf(PANDA_URDF, load_geometry=False)
    state = robot.state_dict()
    state["upper"] = state["upper"].clone()
    state["upper"][0] = 2.4671
    fresh = Robot.from_urdf(PANDA_URDF, load_geometry=False)
    fresh.load_state_dict(state)
    assert abs(fresh.upper[0].item() - 2.4671) < 1e-6
    fresh.to(torch.float64)
    assert fresh.upper[0].item() == pytest.approx(2.4671, abs=1e-6)  # was 2.9671: the URDF's value back
    fresh.to(torch.float32).to(torch.float64)
    assert fresh.upper[0].item() == pytest.approx(2.4671, abs=1e-6)


def test_in_place_edits_survive_to():
    robot = Robot.from_urdf(PANDA_URDF, load_geometry=False)
    robot.lower.mul_(0.5)
    expect = robot.lower.clone()
    robot.to(torch.float64)
    torch.testing.assert_close(robot.lower, expect.double())
    assert robot.within_limits(expect.double()[None]).item()  # the limit test uses the edit
    assert not robot.within_limits(expect.double()[None] - 1e-3).item()


def test_float_round_trip_is_lossless_and_state_dict_has_no_duplicates():
    r64 = Robot.from_urdf(PANDA_URDF, load_geometry=False).to(torch.float64)
    ref = r64.lower.clone(), r64._offset.clone()
    r64.to(torch.float32).to(torch.float64)
    assert torch.equal(r64.lower, ref[0]) and torch.equal(r64._offset, ref[1])
    keys = list(r64.state_dict())
    assert not [k for k in keys if k.endswith("_f64")], keys
    assert "self_collision_pairs" in dict(r64.named_buffers())
    assert len(keys) == len(set(keys))


def test_self_collision_pairs_is_a_buffer():
    robot = make_robot("panda")
    assert any(b is robot.self_collision_pairs for b in robot.buffers())
    assert robot.self_collision_pairs.dtype == torch.long and robot.self_collision_pairs.shape[1] == 2


# ---------------------------------------------------------------- joint limits: one tolerance
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_limit_tolerance_accepts_mbm_goals(dtype):
    """MotionBenchMaker's -pi against a URDF limit of -3.14159 (2.65e-6 outside) is within LIMIT_TOL."""
    from torchtraj.kinematics import LIMIT_TOL
    from torchtraj.kinematics.robots import UR5_SRDF, UR5_URDF

    ur5 = Robot.from_urdf(UR5_URDF, srdf=UR5_SRDF, group="manipulator", load_geometry=False).to(dtype)
    q = torch.zeros(2, 6, dtype=dtype)
    q[0, 0] = -math.pi
    q[1, 0] = -3.14159265 - 3 * LIMIT_TOL
    assert ur5.within_limits(q).tolist() == [True, False]
    assert ur5.within_limits(q, tol=0.0).tolist() == [False, False]
    c = ur5.clamp_to_limits(q)
    assert ur5.within_limits(c, tol=0.0).all()  # inside the float64 limits, even from float32
    assert c.dtype == dtype and (c[:, 1:] == 0).all()


def _reference_frame_poses(robot: Robot, q: torch.Tensor) -> torch.Tensor:
    """The frame-by-frame FK program (one 4x4 product per frame, every frame's motion computed): the
    formulation `Robot._frame_poses` replaced (issue 11), kept here as the reference."""
    L = robot._offset.shape[0]
    qidx, kind, ax = robot._qidx, robot._kind, robot._axis
    theta = torch.where(qidx >= 0, q[..., qidx.clamp(min=0)], robot._hold)  # (..., L)
    th = theta * (kind == 1).to(q.dtype)
    c, s = torch.cos(th), torch.sin(th)
    K = torch.zeros(L, 3, 3, dtype=q.dtype)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -ax[:, 2], ax[:, 1], -ax[:, 0]
    K = K - K.transpose(-1, -2)
    R = torch.eye(3, dtype=q.dtype) + s[..., None, None] * K + (1 - c)[..., None, None] * (K @ K)
    t = (theta * (kind == 2).to(q.dtype))[..., None] * ax
    bottom = torch.zeros(*q.shape[:-1], L, 1, 4, dtype=q.dtype)
    bottom[..., 3] = 1
    local = robot._offset @ torch.cat([torch.cat([R, t[..., None]], -1), bottom], -2)
    out = []
    for i, p in enumerate(robot._parent):
        out.append(local[..., i, :, :] if p < 0 else out[p] @ local[..., i, :, :])
    return torch.stack(out, dim=-3)[..., robot._perm, :, :]


def _bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Bitwise equal, signed zeros included."""
    return a.shape == b.shape and torch.equal(a, b) and torch.equal(a.signbit(), b.signbit())


@pytest.mark.parametrize("name", ["panda", "tree", "panda_held"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("batch", [(), (1,), (37,), (3, 5)])
def test_fk_bitwise_equals_the_frame_by_frame_program(name, dtype, batch):
    """The FK (constant frames cached, one product per moving frame) gives bitwise the poses, joint
    axes and origins of the frame-by-frame program, at any batch shape (so a configuration's FK does
    not depend on its batch-mates)."""
    if name == "panda_held":  # two planned joints held at values: their frames are constants
        robot = Robot.from_urdf(PANDA_URDF, load_geometry=False, joint_names=[f"panda_joint{i}" for i in (1, 2, 4, 6, 7)],
                                fixed_positions={"panda_joint3": 0.3, "panda_joint5": -0.2}).to(dtype)
    else:
        robot = make_robot(name, dtype)
    count = int(torch.tensor(batch).prod()) if batch else 1
    q = random_q(robot, count, seed=4).reshape(*batch, robot.n)
    ref = _reference_frame_poses(robot, q)
    assert _bits(robot.link_poses(q), ref)
    poses, z, o = robot.joint_frames(q)
    assert _bits(poses, ref)
    frames = ref[..., torch.argsort(robot._perm), :, :]  # topological order
    Tj = frames[..., robot._fq, :, :]
    assert _bits(o, Tj[..., :3, 3])
    assert _bits(z, (Tj[..., :3, :3] @ robot._axis[robot._fq][..., None])[..., 0])
    one = q.reshape(-1, robot.n)[-1:]
    assert _bits(robot.link_poses(one)[0], ref.reshape(-1, *ref.shape[-3:])[-1])


def test_fk_constants_follow_edits_and_to():
    """The cached FK constants are rebuilt after an in-place edit of a buffer and after `.to()`."""
    robot = make_robot("panda", torch.float64)
    q = random_q(robot, 3, seed=5)
    robot.link_poses(q)  # builds the cache
    robot._offset[0, 2, 3] += 0.25  # the base raised by 25 cm
    assert _bits(robot.link_poses(q), _reference_frame_poses(robot, q))
    robot._hold[-1] += 0.0  # a version bump without a change
    robot.to(torch.float32)
    q32 = q.float()
    assert _bits(robot.link_poses(q32), _reference_frame_poses(robot, q32))
    assert robot.link_poses(q32).dtype == torch.float32


def test_fk_keeps_autograd():
    """Gradients flow through the FK to q (float64, against finite differences)."""
    robot = make_robot("tree", torch.float64)
    q = random_q(robot, 2, seed=6).requires_grad_(True)
    torch.autograd.gradcheck(lambda x: robot.link_poses(x)[..., :3, :].sum(-1), (q,))


def test_fk_first_called_in_inference_mode_still_differentiates():
    """Constants cached by a first call under `torch.inference_mode` are plain tensors: a later
    differentiated call works."""
    robot = make_robot("panda", torch.float64)
    with torch.inference_mode():
        robot.link_poses(torch.zeros(1, robot.n, dtype=torch.float64))
    q = random_q(robot, 2, seed=7).requires_grad_(True)
    robot.link_poses(q)[..., :3, 3].sum().backward()
    assert q.grad is not None and bool(torch.isfinite(q.grad).all()) and bool((q.grad != 0).any())
