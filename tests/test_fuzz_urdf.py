"""Hostile inputs of `Robot.from_urdf`, `link_poses`, `point_jacobians`, `check_q` and friends.

Each case asserts the exact exception type and that the message names the problem; every URDF
case here loaded silently wrong, or failed with a parser-internal message, before the checks of
`torchtraj.kinematics.urdf.check_urdf_structure` and `Robot.__init__`.
"""
from __future__ import annotations

import math
import warnings

import pytest
import torch

from torchtraj import Robot
from torchtraj.kinematics.robots import PANDA_SRDF, PANDA_URDF

LINK = '<link name="{0}"/>'
GEOM_LINK = '<link name="{0}"><collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>'


def _joint(name, parent, child, kind="revolute", limit='<limit lower="-1" upper="1" effort="1" velocity="1"/>',
           origin='<origin xyz="0 0 0.1" rpy="0 0 0"/>', axis='<axis xyz="0 0 1"/>'):
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'{origin}{axis}{limit}</joint>')


def _urdf(*parts, root="robot"):
    return f'<?xml version="1.0"?><{root} name="t">' + "".join(parts) + f"</{root}>"


GOOD = [LINK.format("a"), GEOM_LINK.format("b"), LINK.format("c"), _joint("j1", "a", "b"), _joint("j2", "b", "c")]

URDF_CASES = [
    # (id, urdf text, exception, message regex)
    ("lower_gt_upper", _urdf(LINK.format("a"), LINK.format("b"),
                             _joint("j1", "a", "b", limit='<limit lower="1" upper="-1" effort="1" velocity="1"/>')),
     ValueError, r"joint 'j1'.*lower=1.0 > upper=-1.0"),
    ("nan_origin", _urdf(LINK.format("a"), LINK.format("b"), _joint("j1", "a", "b", origin='<origin xyz="nan 0 0"/>')),
     ValueError, r"joint 'j1'.*<origin xyz>.*finite"),
    ("inf_rpy", _urdf(LINK.format("a"), LINK.format("b"), _joint("j1", "a", "b", origin='<origin rpy="0 inf 0"/>')),
     ValueError, r"joint 'j1'.*<origin rpy>.*finite"),
    ("origin_two_numbers", _urdf(LINK.format("a"), LINK.format("b"), _joint("j1", "a", "b", origin='<origin xyz="0 0"/>')),
     ValueError, r"joint 'j1'.*must hold 3 numbers"),
    ("origin_words", _urdf(LINK.format("a"), LINK.format("b"), _joint("j1", "a", "b", origin='<origin xyz="a b c"/>')),
     ValueError, r"joint 'j1'.*not 3 numbers"),
    ("collision_nan_origin", _urdf(LINK.format("a"),
                                   '<link name="b"><collision><origin xyz="0 nan 0"/><geometry><box size="1 1 1"/></geometry></collision></link>',
                                   _joint("j1", "a", "b")),
     ValueError, r"link 'b' <collision>.*finite"),
    ("two_parents_loop", _urdf(LINK.format("a"), LINK.format("b"), LINK.format("c"), _joint("j1", "a", "b"),
                               _joint("j2", "b", "c"), _joint("j3", "a", "c")),
     ValueError, r"link 'c' has two parent joints, 'j2' and 'j3' \(a kinematic loop\)"),
    ("cycle_no_root", _urdf(LINK.format("a"), LINK.format("b"), _joint("j1", "a", "b"), _joint("j2", "b", "a")),
     ValueError, r"kinematic loop"),
    ("duplicate_link", _urdf(LINK.format("a"), LINK.format("b"), LINK.format("b"), _joint("j1", "a", "b")),
     ValueError, r"duplicate link name 'b'"),
    ("duplicate_joint", _urdf(LINK.format("a"), LINK.format("b"), LINK.format("c"), _joint("j1", "a", "b"),
                              _joint("j1", "b", "c")),
     ValueError, r"duplicate joint name 'j1'"),
    ("second_root_with_geometry", _urdf(*GOOD, GEOM_LINK.format("floating_box")),
     ValueError, r"2 root links \['a', 'floating_box'\].*\['floating_box'\] carry collision geometry"),
    ("second_root_plain", _urdf(*GOOD, LINK.format("z")),
     ValueError, r"2 root links \['a', 'z'\]"),
    ("revolute_without_limit", _urdf(LINK.format("a"), LINK.format("b"), _joint("j1", "a", "b", limit="")),
     ValueError, r"joint 'j1' \(revolute\) has no <limit>.*continuous"),
    ("prismatic_without_limit", _urdf(LINK.format("a"), LINK.format("b"), _joint("j1", "a", "b", "prismatic", limit="")),
     ValueError, r"joint 'j1' \(prismatic\) has no <limit>"),
    ("limit_without_effort", _urdf(LINK.format("a"), LINK.format("b"),
                                   _joint("j1", "a", "b", limit='<limit lower="-1" upper="1"/>')),
     ValueError, r"joint 'j1': <limit> lacks the attribute\(s\) \['effort', 'velocity'\]"),
    ("limit_nan", _urdf(LINK.format("a"), LINK.format("b"),
                        _joint("j1", "a", "b", limit='<limit lower="nan" upper="1" effort="1" velocity="1"/>')),
     ValueError, r"joint 'j1'.*<limit lower>.*finite"),
    ("not_robot_root", _urdf(LINK.format("a"), root="sdf"), ValueError, r"root element is <sdf>, expected <robot>"),
    ("not_xml", "this is not xml <", ValueError, r"is not valid XML"),
    ("empty_robot", _urdf(), ValueError, r"has no <link>"),
    ("one_link", _urdf(LINK.format("a")), ValueError, r"1 link\(s\) and no joints; a Robot needs at least one movable joint"),
    ("fixed_only", _urdf(LINK.format("a"), LINK.format("b"), _joint("j1", "a", "b", "fixed", limit="")),
     ValueError, r"no movable joints"),
    ("floating_joint", _urdf(LINK.format("a"), LINK.format("b"), _joint("j1", "a", "b", "floating", limit="")),
     ValueError, r"joint 'j1' has unsupported joint type 'floating'; supported: revolute, continuous, prismatic, fixed"),
    ("planar_joint", _urdf(LINK.format("a"), LINK.format("b"), _joint("j1", "a", "b", "planar", limit="")),
     ValueError, r"joint 'j1' has unsupported joint type 'planar'"),
    ("no_type", _urdf(LINK.format("a"), LINK.format("b"),
                      '<joint name="j1"><parent link="a"/><child link="b"/></joint>'),
     ValueError, r"joint 'j1' has unsupported joint type None"),
    ("unknown_child", _urdf(LINK.format("a"), _joint("j1", "a", "ghost")),
     ValueError, r"joint 'j1' names unknown child link 'ghost'"),
    ("unknown_parent", _urdf(LINK.format("a"), _joint("j1", "ghost", "a")),
     ValueError, r"joint 'j1' names unknown parent link 'ghost'"),
    ("no_child", _urdf(LINK.format("a"), '<joint name="j1" type="fixed"><parent link="a"/></joint>'),
     ValueError, r"joint 'j1' has no <child link=...>"),
    ("link_without_name", _urdf("<link/>"), ValueError, r"a <link> has no name"),
    ("joint_without_name", _urdf(LINK.format("a"), LINK.format("b"),
                                 '<joint type="fixed"><parent link="a"/><child link="b"/></joint>'),
     ValueError, r"a <joint> has no name"),
    ("zero_axis", _urdf(LINK.format("a"), LINK.format("b"), _joint("j1", "a", "b", axis='<axis xyz="0 0 0"/>')),
     ValueError, r"joint 'j1': <axis xyz> is zero"),
    ("nan_axis", _urdf(LINK.format("a"), LINK.format("b"), _joint("j1", "a", "b", axis='<axis xyz="0 nan 1"/>')),
     ValueError, r"joint 'j1'.*<axis xyz>.*finite"),
    ("box_negative", _urdf(LINK.format("a"),
                           '<link name="b"><collision><geometry><box size="-1 1 1"/></geometry></collision></link>',
                           _joint("j1", "a", "b")),
     ValueError, r"box size must be positive"),
    ("missing_mesh", _urdf(LINK.format("a"),
                           '<link name="b"><collision><geometry><mesh filename="nope.stl"/></geometry></collision></link>',
                           _joint("j1", "a", "b")),
     FileNotFoundError, r"link 'b'.*nope.stl.*not found"),
    ("mimic", _urdf(LINK.format("a"), LINK.format("b"), LINK.format("c"), _joint("j1", "a", "b"),
                    _joint("j2", "b", "c").replace("</joint>", '<mimic joint="j1"/></joint>')),
     ValueError, r"joint 'j2' is a mimic joint"),
]


@pytest.mark.parametrize("text,exc,pattern", [c[1:] for c in URDF_CASES], ids=[c[0] for c in URDF_CASES])
def test_bad_urdf(tmp_path, text, exc, pattern):
    path = tmp_path / "robot.urdf"
    path.write_text(text)
    with pytest.raises(exc, match=pattern):
        Robot.from_urdf(str(path))


@pytest.mark.parametrize("path,exc,pattern", [
    (None, TypeError, r"path: expected a file path"),
    (3, TypeError, r"path: expected a file path"),
    ("/nonexistent/robot.urdf", FileNotFoundError, r"urdf path '/nonexistent/robot.urdf' does not exist"),
])
def test_bad_urdf_path(path, exc, pattern):
    with pytest.raises(exc, match=pattern):
        Robot.from_urdf(path)


def test_good_urdf_of_the_table_loads(tmp_path):
    """The base of the table is a valid robot (so the cases above fail for their one defect)."""
    path = tmp_path / "robot.urdf"
    path.write_text(_urdf(*GOOD))
    r = Robot.from_urdf(str(path))
    assert r.n == 2 and r.link_names == ["a", "b", "c"]
    assert r.lower.tolist() == [-1.0, -1.0] and r.upper.tolist() == [1.0, 1.0]


@pytest.fixture(scope="module")
def panda():
    return Robot.from_urdf(PANDA_URDF, srdf=PANDA_SRDF, load_geometry=False)


ARM = [f"panda_joint{i}" for i in range(1, 8)]

ARG_CASES = [
    ("joint_names_duplicate", dict(joint_names=["panda_joint1", "panda_joint1"]), ValueError,
     r"joint_names: \['panda_joint1'\] listed more than once"),
    ("joint_names_unknown", dict(joint_names=["panda_joint1", "nope"]), ValueError, r"joint_names: \['nope'\] are not movable"),
    ("joint_names_str", dict(joint_names="panda_joint1"), TypeError, r"joint_names: expected a list of joint names"),
    ("joint_names_ints", dict(joint_names=[1, 2]), TypeError, r"joint_names: expected a list of joint names"),
    ("fixed_nan", dict(joint_names=["j1"], fixed_positions={"j2": math.nan}), ValueError,
     r"fixed_positions\['j2'\]: expected a finite value, received nan"),
    ("fixed_inf", dict(joint_names=["j1"], fixed_positions={"j2": math.inf}), ValueError,
     r"fixed_positions\['j2'\]: expected a finite value"),
    ("fixed_outside_limits", dict(joint_names=["j1"], fixed_positions={"j2": 1.5}), ValueError,
     r"fixed_positions\['j2'\] = 1.5 is outside the joint's limits \[-1.0, 1.0\]"),
    ("fixed_names_planned", dict(joint_names=ARM, fixed_positions={"panda_joint1": 0.1}), ValueError,
     r"fixed_positions: 'panda_joint1' is a planned joint"),
    ("fixed_unknown", dict(joint_names=ARM, fixed_positions={"nope": 0.1}), ValueError,
     r"fixed_positions: 'nope' is not a movable joint"),
    ("fixed_not_number", dict(joint_names=["j1"], fixed_positions={"j2": "open"}), TypeError,
     r"fixed_positions\['j2'\]: expected a number"),
    ("fixed_not_dict", dict(joint_names=ARM, fixed_positions=[0.1]), TypeError, r"fixed_positions: expected a dict"),
    ("group_without_srdf", dict(group="panda_arm", srdf=None), ValueError, r"group: 'panda_arm' needs the srdf"),
    ("group_unknown", dict(group="nope"), ValueError, r"group: 'nope' is not a planning group of the srdf; groups: \["),
    ("group_not_str", dict(group=3), TypeError, r"group: expected an SRDF group name"),
    ("srdf_not_path", dict(srdf=3), TypeError, r"srdf: expected a file path"),
    ("srdf_missing", dict(srdf="/nonexistent.srdf"), FileNotFoundError, r"srdf path '/nonexistent.srdf' does not exist"),
    ("package_dirs_list", dict(package_dirs=["a"]), TypeError, r"package_dirs: expected a dict"),
    ("group_and_joint_names", dict(group="panda_arm", joint_names=ARM), ValueError, r"pass one of them, not both"),
]


@pytest.fixture(scope="module")
def small_urdf(tmp_path_factory):
    path = tmp_path_factory.mktemp("small") / "small.urdf"
    path.write_text(_urdf(*GOOD))
    return str(path)


@pytest.mark.parametrize("kwargs,exc,pattern", [c[1:] for c in ARG_CASES], ids=[c[0] for c in ARG_CASES])
def test_bad_from_urdf_arguments(small_urdf, kwargs, exc, pattern):
    kwargs = dict(kwargs)
    if "fixed_positions" in kwargs and kwargs.get("joint_names") == ["j1"]:
        path = small_urdf
    else:
        path = PANDA_URDF
        kwargs.setdefault("srdf", PANDA_SRDF)
    with pytest.raises(exc, match=pattern):
        Robot.from_urdf(path, load_geometry=False, **kwargs)


def test_fixed_positions_hold_the_joint(small_urdf):
    r = Robot.from_urdf(small_urdf, joint_names=["j1"], fixed_positions={"j2": 0.5})
    free = Robot.from_urdf(small_urdf)
    assert r.n == 1
    q = torch.tensor([[0.3]])
    assert torch.allclose(r.link_poses(q), free.link_poses(torch.tensor([[0.3, 0.5]])))


def _q(r, *shape, dtype=torch.float32):
    return torch.zeros(*shape, r.n, dtype=dtype)


CALL_CASES = [
    ("q_list", lambda r: r.link_poses([0.0] * 7), TypeError, r"q must be a torch.Tensor"),
    ("q_int", lambda r: r.link_poses(torch.zeros(1, 7, dtype=torch.long)), TypeError, r"q must be a floating-point tensor"),
    ("q_float64", lambda r: r.link_poses(torch.zeros(1, 7, dtype=torch.float64)), TypeError, r"q has dtype torch.float64 but the robot is torch.float32"),
    ("q_wrong_n", lambda r: r.link_poses(torch.zeros(1, 6)), ValueError, r"q must have shape \(\.\.\., 7\)"),
    ("q_scalar", lambda r: r.link_poses(torch.tensor(0.0)), ValueError, r"q must have shape"),
    ("q_nan", lambda r: r.link_poses(torch.full((1, 7), math.nan)), ValueError, r"q contains NaN or Inf"),
    ("q_inf", lambda r: r.check_q(torch.full((2, 7), math.inf)), ValueError, r"q contains NaN or Inf"),
    ("check_q_name", lambda r: r.check_q(torch.zeros(3), name="start"), ValueError, r"start must have shape"),
    ("points_nan", lambda r: r.point_jacobians(_q(r, 1), ["panda_hand"], torch.tensor([[math.nan, 0.0, 0.0]])),
     ValueError, r"points contains NaN or Inf"),
    ("points_inf", lambda r: r.kinematics(_q(r, 1), ["panda_hand"], torch.tensor([[0.0, math.inf, 0.0]])),
     ValueError, r"points contains NaN or Inf"),
    ("points_shape", lambda r: r.point_jacobians(_q(r, 1), ["panda_hand"], torch.zeros(2, 3)), ValueError,
     r"points must have shape \(P, 3\) with P = len\(links\) = 1"),
    ("points_dtype", lambda r: r.point_jacobians(_q(r, 1), ["panda_hand"], torch.zeros(1, 3, dtype=torch.float64)),
     TypeError, r"points must match q's dtype"),
    ("points_list", lambda r: r.point_jacobians(_q(r, 1), ["panda_hand"], [[0.0, 0.0, 0.0]]), TypeError,
     r"points must be a torch.Tensor"),
    ("link_unknown", lambda r: r.point_jacobians(_q(r, 1), ["nope"], torch.zeros(1, 3)), ValueError,
     r"link 'nope' is not a link of robot"),
    ("link_index_range", lambda r: r.link_index(99), ValueError, r"link index 99 out of range"),
    ("links_float_tensor", lambda r: r.link_indices(torch.tensor([0.5])), TypeError, r"links must be a 1-D integer tensor"),
    ("links_tensor_range", lambda r: r.link_indices(torch.tensor([99])), ValueError, r"indices must lie in"),
    ("link_jacobian_unknown", lambda r: r.link_jacobian(_q(r, 1), "nope"), ValueError, r"link 'nope'"),
    ("within_limits_negative_tol", lambda r: r.within_limits(_q(r, 1), tol=-1.0), ValueError, r"tol: expected a number >= 0"),
    ("within_limits_nan_q", lambda r: r.within_limits(torch.full((1, 7), math.nan)), ValueError, r"q contains NaN"),
    ("clamp_nan_q", lambda r: r.clamp_to_limits(torch.full((1, 7), math.nan)), ValueError, r"q contains NaN"),
]


@pytest.mark.parametrize("call,exc,pattern", [c[1:] for c in CALL_CASES], ids=[c[0] for c in CALL_CASES])
def test_bad_calls(panda, call, exc, pattern):
    with pytest.raises(exc, match=pattern):
        call(panda)


@pytest.mark.parametrize("batch", [(0,), (0, 5), (3, 0)])
def test_empty_batch_works(panda, batch):
    q = torch.zeros(*batch, 7)
    assert panda.check_q(q) is q
    assert panda.link_poses(q).shape == (*batch, panda.num_links, 4, 4)
    assert panda.point_jacobians(q, ["panda_hand"], torch.zeros(1, 3)).shape == (*batch, 1, 3, 7)
    assert panda.link_jacobian(q, "panda_hand").shape == (*batch, 6, 7)
    assert panda.within_limits(q).shape == batch
    assert panda.clamp_to_limits(q).shape == q.shape


def test_srdf_unknown_links_warn_and_skip(tmp_path):
    """An SRDF entry naming a link the URDF lacks: one warning listing it, the entry skipped (MoveIt)."""
    text = open(PANDA_SRDF).read().replace(
        "</robot>", '<disable_collisions link1="panda_link0" link2="bellows_link2" reason="Never"/></robot>')
    path = tmp_path / "panda.srdf"
    path.write_text(text)
    with pytest.warns(UserWarning, match=r"skipped 1 entries.*bellows_link2"):
        r = Robot.from_urdf(PANDA_URDF, srdf=str(path), load_geometry=False)
    ref = Robot.from_urdf(PANDA_URDF, srdf=PANDA_SRDF, load_geometry=False)
    assert r.disabled_pairs == ref.disabled_pairs


@pytest.mark.parametrize("text,pattern", [
    ("<robot", r"srdf .* is not valid XML"),
    ("<sdf/>", r"root element is <sdf>, expected <robot>"),
    ('<robot><disable_collisions link1="a"/></robot>', r"lacks link1 or link2"),
    ('<robot><group_state name="s" group="g"><joint name="j" value="x"/></group_state></robot>', r"has value 'x', expected a number"),
])
def test_bad_srdf(tmp_path, text, pattern):
    path = tmp_path / "x.srdf"
    path.write_text(text)
    with pytest.raises(ValueError, match=pattern):
        Robot.from_urdf(PANDA_URDF, srdf=str(path), load_geometry=False)


def test_no_parser_noise(capfd):
    """pytorch-kinematics' `Unknown tag "material"` reports are silenced at the source."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Robot.from_urdf(PANDA_URDF, srdf=PANDA_SRDF, load_geometry=False)
    out, err = capfd.readouterr()
    assert "Unknown tag" not in err and "Unknown tag" not in out
