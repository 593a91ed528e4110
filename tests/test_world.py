"""World: construction, batching, PlanningScene parsing, the bundled MBM problems, bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchtraj.collision.world import ObstacleKind, World, quaternion_to_matrix
from torchtraj.collision import parse_planning_scene
from torchtraj.data import load_mbm_problems, mbm_families, stack_problems

F64 = torch.float64

SCENE = """\
world:
  collision_objects:
    - id: shelf
      primitives:
        - type: box
          dimensions: [0.4, 0.6, 0.02]
        - type: cylinder
          dimensions: [0.3, 0.05]
      primitive_poses:
        - position: [0.5, 0.0, 0.2]
          orientation: [0, 0, 0.3826834, 0.9238795]
        - position: [0.5, 0.1, 0.4]
          orientation: [0, 0, 0, 1]
    - id: ball
      primitives:
        - type: sphere
          dimensions: [0.07]
      primitive_poses:
        - position: [0.1, -0.3, 0.6]
          orientation: [0, 0, 0, 1]
"""


def _write(tmp_path, text, name="scene.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_planning_scene_conventions(tmp_path):
    w = World.from_planning_scene(_write(tmp_path, SCENE), dtype=F64)
    assert w.batch_size == 1 and w.num_slots == 3
    assert w.names[0] == ["shelf/0", "shelf/1", "ball"]
    assert w.kind[0].tolist() == [ObstacleKind.BOX, ObstacleKind.CYLINDER, ObstacleKind.SPHERE]
    assert torch.allclose(w.size[0, 0], torch.tensor([0.2, 0.3, 0.01], dtype=F64))  # full sides -> half extents
    assert torch.allclose(w.size[0, 1], torch.tensor([0.05, 0.15, 0.0], dtype=F64))  # [height, radius]
    assert torch.allclose(w.size[0, 2], torch.tensor([0.07, 0.0, 0.0], dtype=F64))
    # x y z w in the file -> w x y z in the World
    assert torch.allclose(w.quaternion[0, 0], torch.tensor([0.9238795, 0, 0, 0.3826834], dtype=F64), atol=1e-7)
    R = w.rotations()[0, 0].numpy()
    assert np.allclose(R, Rotation.from_euler("z", math.pi / 4).as_matrix(), atol=1e-6)
    assert w.mask.all()


def test_object_pose_composes_with_primitive_poses():
    scene = {"world": {"collision_objects": [{
        "id": "o", "pose": {"position": [1.0, 0.0, 0.0], "orientation": [0, 0, 0.7071068, 0.7071068]},
        "primitives": [{"type": "box", "dimensions": [0.1, 0.1, 0.1]}],
        "primitive_poses": [{"position": [0.5, 0.0, 0.0], "orientation": [0, 0, 0, 1]}]}]}}
    w = World.from_planning_scene(scene, dtype=F64)
    assert torch.allclose(w.position[0, 0], torch.tensor([1.0, 0.5, 0.0], dtype=F64), atol=1e-6)


def test_quaternion_to_matrix_matches_scipy():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(20, 4, generator=g, dtype=F64)
    R = quaternion_to_matrix(q).numpy()
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_matrix()  # scipy: x y z w
    assert np.allclose(R, ref, atol=1e-12)


def test_stack_expand_index_to_and_poses():
    a = World.from_obstacles([{"kind": "box", "size": [0.1, 0.2, 0.3], "position": [1, 0, 0], "name": "b"}])
    b = World.from_obstacles([{"kind": "sphere", "size": [0.1], "position": [0, 1, 0]},
                              {"kind": "capsule", "size": [0.05, 0.2], "position": [0, 0, 1]}])
    w = World.stack([a, b])
    assert (w.batch_size, w.num_slots) == (2, 2)
    assert w.mask.tolist() == [[True, False], [True, True]]
    assert w.names[0] == ["b", ""]
    assert w[1].num_slots == 2 and w[1].kind[0].tolist() == [1, 3]
    assert w[[1, 0]].names[1] == ["b", ""]
    P = w.poses()
    assert P.shape == (2, 2, 4, 4) and torch.allclose(P[0, 0, :3, 3], torch.tensor([1.0, 0, 0]))
    e = a.expand(5)
    assert e.batch_size == 5 and e.position.shape == (5, 1, 3)
    w64 = w.to(F64)
    assert w64.dtype == F64 and w64.kind.dtype == torch.long
    assert World.empty(3).num_slots == 0


def test_a_sub_batch_is_not_checked_again(monkeypatch):
    """``world[index]`` takes rows of a checked World: no `_check_values` again (the planner selects
    sub-batches of one world again and again); the public constructor and ``replace`` still check."""
    a = World.from_obstacles([{"kind": "box", "size": [0.1, 0.2, 0.3], "position": [1, 0, 0], "name": "b"}])
    b = World.from_obstacles([{"kind": "sphere", "size": [0.1], "position": [0, 1, 0]},
                              {"kind": "capsule", "size": [0.05, 0.2], "position": [0, 0, 1]}])
    w = World.stack([a, b])
    checked = []
    orig = World._check_values
    monkeypatch.setattr(World, "_check_values", lambda self: (checked.append(self.batch_size), orig(self))[1])
    sub = w[[1, 0, 1]]
    one = w[1]
    assert checked == []
    assert sub.names == [w.names[1], w.names[0], w.names[1]] and sub.position.equal(w.position[[1, 0, 1]])
    assert one.kind.equal(w.kind[1:]) and one.mask.equal(w.mask[1:]) and one.quaternion.equal(w.quaternion[1:])
    assert one.mesh_vertices == [w.mesh_vertices[1]] and one.size.equal(w.size[1:]) and one._derived == {}
    assert sub == World(sub.kind, sub.size, sub.position, sub.quaternion, sub.mask, sub.names, sub.mesh_vertices)
    assert checked == [3]  # the public constructor checks
    with pytest.raises(ValueError, match=r"World.size\[0, 0\]"):
        one.replace(size=-one.size)
    assert checked == [3, 1]


def test_gradients_reach_world_tensors():
    """d poses / d (position, quaternion) against finite differences (gradcheck, float64), and the
    position part exactly: the translation column moves one for one."""
    w = World.from_obstacles([{"kind": "box", "size": [0.1, 0.2, 0.3], "position": [1, 0, 0],
                               "quaternion": [0.1, 0.7, -0.2, 0.6]}], dtype=F64)
    pos = w.position.clone().requires_grad_(True)
    quat = w.quaternion.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p, q: w.replace(position=p, quaternion=q).poses(), (pos, quat))
    P = w.replace(position=pos, quaternion=quat).poses()
    P[..., :3, 3].sum().backward()
    torch.testing.assert_close(pos.grad, torch.ones_like(pos))
    assert float(quat.grad.abs().max()) == 0.0  # rotation does not move the origin


def test_all_mbm_dev_scenes_load():
    fams = mbm_families()
    assert fams == ["bookshelf_small", "bookshelf_tall", "bookshelf_thin", "box", "cage", "table_pick",
                    "table_under_pick"]
    probs = load_mbm_problems()
    assert len(probs) == 350
    for p in probs:
        assert p.world.batch_size == 1 and p.world.num_slots > 0 and p.world.mask.all()
        assert p.start.shape == (7,) and p.goal.shape == (7,)
        assert (p.world.size[0, :, 0] > 0).all()
        entries, matrix = p.allowed_collision
        assert matrix.shape == (len(entries), len(entries))
    world, start, goal = stack_problems(probs[:64])
    assert world.batch_size == 64 and start.shape == (64, 7) and goal.shape == (64, 7)
    assert world.num_slots == max(p.world.num_slots for p in probs[:64])


def test_load_mbm_problems_checks_families():
    with pytest.raises(ValueError, match="families"):
        load_mbm_problems(["kitchen"])


def _one(prim: str, pose: str = "position: [0, 0, 0]\n          orientation: [0, 0, 0, 1]") -> str:
    return ("world:\n  collision_objects:\n    - id: thing\n      primitives:\n        - " + prim
            + "\n      primitive_poses:\n        - " + pose + "\n")


@pytest.mark.parametrize("text, match", [
    (_one("type: cone\n          dimensions: [0.1, 0.1]"), r"collision_objects\[0\] \(id 'thing'\)\.primitives\[0\]\.type"),
    (_one("type: box\n          dimensions: [0.1, -0.2, 0.1]"), r"primitives\[0\]\.dimensions: expected sizes >= 0"),
    (_one("type: box\n          dimensions: [0.1, 0.2]"), r"primitives\[0\]\.dimensions: expected 3 numbers"),
    (_one("type: sphere\n          dimensions: [0.1]", "position: [0, .nan, 0]\n          orientation: [0, 0, 0, 1]"),
     r"primitive_poses\[0\]\.position: expected finite"),
    (_one("type: sphere\n          dimensions: [0.1]", "position: [0, 0, 0]\n          orientation: [0, 0, 0, 0]"),
     r"primitive_poses\[0\]\.orientation: expected a nonzero quaternion"),
    ("world:\n  collision_objects: [\n    - id: x\n", r"malformed YAML"),
    ("- just\n- a list\n", r"expected a YAML mapping"),
], ids=["unknown-type", "negative-size", "short-dimensions", "nan-position", "zero-quaternion", "malformed-yaml",
        "not-a-mapping"])
def test_bad_scenes_name_the_field(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        World.from_planning_scene(_write(tmp_path, text))


@pytest.mark.parametrize("field, value, match", [
    ("size", [[[0.1, -0.1, 0.1]]], r"World\.size\[0, 0\].*sizes >= 0"),
    ("position", [[[0.0, float("nan"), 0.0]]], r"World\.position\[0, 0\].*finite"),
    ("quaternion", [[[0.0, 0.0, 0.0, 0.0]]], r"World\.quaternion\[0, 0\].*nonzero"),
    ("kind", [[7]], r"World\.kind\[0, 0\]"),
])
def test_bad_world_tensors_name_the_field(field, value, match):
    w = World.from_obstacles([{"kind": "box", "size": [0.1, 0.1, 0.1], "position": [0, 0, 0]}])
    bad = torch.tensor(value, dtype=torch.long if field == "kind" else torch.float32)
    with pytest.raises(ValueError, match=match):
        w.replace(**{field: bad})


def test_bad_obstacle_dicts():
    with pytest.raises(ValueError, match=r"obstacles\[0\]\.kind"):
        World.from_obstacles([{"kind": "torus", "size": [1.0]}])
    with pytest.raises(ValueError, match=r"World\.size"):
        World.from_obstacles([{"kind": "sphere", "size": [-1.0]}])
    with pytest.raises(ValueError, match=r"mesh_vertices"):
        World.from_obstacles([{"kind": "mesh"}])
    with pytest.raises(ValueError, match="World.position: expected shape"):
        w = World.empty(1)
        World(w.kind, w.size, torch.zeros(1, 1, 3), w.quaternion, w.mask)
    with pytest.raises(TypeError, match="worlds"):
        World.stack([1])


def test_parse_planning_scene_returns_obstacle_dicts(tmp_path):
    obs = parse_planning_scene(_write(tmp_path, SCENE))
    assert [o["kind"] for o in obs] == ["box", "cylinder", "sphere"]
