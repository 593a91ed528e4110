"""Hostile inputs to `World`: each gets a ValueError/TypeError naming the argument, never a deep crash."""
from __future__ import annotations

import re

import pytest
import torch

from torchtraj import World

BOX = {"kind": "box", "size": [0.1, 0.2, 0.3], "position": [0.5, 0.0, 0.2]}


def _with(**changes):
    ob = dict(BOX)
    ob.update(changes)
    return ob


# (id, obstacles, exception, pattern the message must match)
BAD_OBSTACLES = [
    ("dict-not-list", {"kind": "box"}, TypeError, r"obstacles: expected a list of obstacle dicts, received dict"),
    ("string", "box", TypeError, r"obstacles: expected a list"),
    ("ints", [1, 2], TypeError, r"obstacles\[0\]: expected a dict"),
    ("none-entry", [None], TypeError, r"obstacles\[0\]: expected a dict"),
    ("unknown-kind-name", [_with(kind="torus")], ValueError, r"obstacles\[0\]\.kind: expected one of"),
    ("fractional-kind", [_with(kind=1.5)], ValueError, r"obstacles\[0\]\.kind: .*received 1\.5"),
    ("bool-kind", [_with(kind=True)], ValueError, r"obstacles\[0\]\.kind"),
    ("kind-out-of-range", [_with(kind=7)], ValueError, r"obstacles\[0\]\.kind"),
    ("missing-kind", [{"size": [0.1], "position": [0, 0, 0]}], ValueError, r"obstacles\[0\]\.kind.*None"),
    ("size-word", [_with(size="big")], ValueError, r"obstacles\[0\]\.size: expected 3 numbers for a box, received 'big'"),
    ("size-nested", [_with(size=[[0.1, 0.1, 0.1]])], ValueError, r"obstacles\[0\]\.size"),
    ("box-two-sizes", [_with(size=[0.1, 0.2])], ValueError, r"obstacles\[0\]\.size: expected 3 numbers for a box"),
    ("sphere-three-sizes", [{"kind": "sphere", "size": [0.1, 0.2, 0.3]}], ValueError,
     r"obstacles\[0\]\.size: expected 1 numbers for a sphere"),
    ("cylinder-one-size", [{"kind": "cylinder", "size": [0.1]}], ValueError, r"expected 2 numbers for a cylinder"),
    ("capsule-three-sizes", [{"kind": "capsule", "size": [0.1, 0.2, 0.3]}], ValueError, r"expected 2 numbers for a capsule"),
    ("missing-size", [{"kind": "box", "position": [0, 0, 0]}], ValueError, r"obstacles\[0\]\.size: .*received nothing"),
    ("nan-size", [_with(size=[0.1, float("nan"), 0.1])], ValueError, r"obstacles\[0\]\.size: expected finite"),
    ("inf-size", [_with(size=[0.1, float("inf"), 0.1])], ValueError, r"obstacles\[0\]\.size: expected finite"),
    ("negative-size", [_with(size=[0.1, -0.1, 0.1])], ValueError, r"World\.size\[0, 0\].*sizes >= 0"),
    ("negative-radius", [{"kind": "sphere", "size": [-1.0]}], ValueError, r"sizes >= 0"),
    ("unknown-key-radius", [{"kind": "sphere", "radius": 0.1, "size": [0.1]}], ValueError,
     r"obstacles\[0\]: unknown keys \['radius'\]"),
    ("misspelt-position", [_with(postion=[0, 0, 0])], ValueError, r"unknown keys \['postion'\]"),
    ("position-two", [_with(position=[0.0, 0.0])], ValueError, r"obstacles\[0\]\.position: expected 3 numbers"),
    ("position-word", [_with(position="here")], ValueError, r"obstacles\[0\]\.position"),
    ("position-nan", [_with(position=[0.0, float("nan"), 0.0])], ValueError, r"obstacles\[0\]\.position: expected finite"),
    ("quaternion-three", [_with(quaternion=[1.0, 0.0, 0.0])], ValueError, r"obstacles\[0\]\.quaternion: expected 4 numbers"),
    ("quaternion-zero", [_with(quaternion=[0.0, 0.0, 0.0, 0.0])], ValueError, r"nonzero quaternion"),
    ("quaternion-nan", [_with(quaternion=[float("nan"), 0.0, 0.0, 0.0])], ValueError, r"quaternion: expected finite"),
    ("mesh-without-vertices", [{"kind": "mesh"}], ValueError, r"mesh_vertices\[0\]\[0\].*\(V >= 4, 3\)"),
    ("mesh-five-number-rows", [{"kind": "mesh", "vertices": [[0, 0, 0, 0, 0]] * 4}], ValueError,
     r"obstacles\[0\]\.vertices: expected a \(V, 3\) array, received shape \(4, 5\)"),
    ("mesh-flat-list", [{"kind": "mesh", "vertices": [0, 0, 0, 1, 0, 0]}], ValueError, r"obstacles\[0\]\.vertices"),
    ("mesh-three-vertices", [{"kind": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]]}], ValueError,
     r"V >= 4"),
    ("mesh-word-vertices", [{"kind": "mesh", "vertices": "cube"}], ValueError, r"obstacles\[0\]\.vertices"),
    ("vertices-on-a-box", [_with(vertices=[[0, 0, 0]] * 4)], ValueError, r"only a mesh has vertices"),
    ("mesh-two-scales", [{"kind": "mesh", "size": [1.0, 2.0], "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]}],
     ValueError, r"expected 1 or 3 numbers for a mesh"),
    ("second-entry-bad", [BOX, _with(size="big")], ValueError, r"obstacles\[1\]\.size"),
]


@pytest.mark.parametrize("obstacles, exc, pattern", [c[1:] for c in BAD_OBSTACLES], ids=[c[0] for c in BAD_OBSTACLES])
def test_from_obstacles_refuses_bad_input_naming_it(obstacles, exc, pattern):
    with pytest.raises(exc, match=pattern):
        World.from_obstacles(obstacles)


GOOD_OBSTACLES = [
    ("box", [BOX], [0.1, 0.2, 0.3]),
    ("sphere", [{"kind": "sphere", "size": [0.1]}], [0.1, 0.0, 0.0]),
    ("sphere-scalar", [{"kind": "sphere", "size": 0.1}], [0.1, 0.0, 0.0]),
    ("kind-as-int", [{"kind": 1, "size": [0.2]}], [0.2, 0.0, 0.0]),
    ("kind-upper-case", [{"kind": "CAPSULE", "size": [0.05, 0.2]}], [0.05, 0.2, 0.0]),
    ("mesh-default-scale", [{"kind": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]}], [1.0, 1.0, 1.0]),
    ("mesh-uniform-scale", [{"kind": "mesh", "size": 2.0, "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]}],
     [2.0, 2.0, 2.0]),
]


@pytest.mark.parametrize("obstacles, size", [c[1:] for c in GOOD_OBSTACLES], ids=[c[0] for c in GOOD_OBSTACLES])
def test_from_obstacles_accepts_each_kind_with_its_own_sizes(obstacles, size):
    w = World.from_obstacles(obstacles, dtype=torch.float64)
    assert w.size[0, 0].tolist() == pytest.approx(size)


def test_empty_list_is_a_world_without_obstacles():
    w = World.from_obstacles([])
    assert (w.batch_size, w.num_slots) == (1, 0)


@pytest.mark.parametrize("batch_size", [-1, 1.5, "2", None, True])
def test_empty_refuses_a_bad_batch_size(batch_size):
    with pytest.raises(ValueError, match=r"batch_size: expected an int >= 0"):
        World.empty(batch_size)


def test_empty_batch_of_zero_worlds():
    assert World.empty(0).batch_size == 0


BAD_REPLACE = [
    ("long-position", dict(position=torch.zeros(1, 1, 3, dtype=torch.long)), TypeError,
     r"World\.position: expected a floating dtype"),
    ("position-shape", dict(position=torch.zeros(1, 2, 3)), ValueError, r"World\.position: expected shape \(1, 1, 3\)"),
    ("size-float64", dict(size=torch.zeros(1, 1, 3, dtype=torch.float64)), TypeError,
     r"World\.size: expected torch\.float32 .* like World\.position"),
    ("kind-float", dict(kind=torch.zeros(1, 1)), TypeError, r"World\.kind: expected dtype torch\.int64"),
    ("mask-int", dict(mask=torch.ones(1, 1, dtype=torch.long)), TypeError, r"World\.mask: expected dtype torch\.bool"),
    ("position-list", dict(position=[[[0.0, 0.0, 0.0]]]), TypeError, r"World\.position: expected a torch\.Tensor"),
    ("names-wrong-length", dict(names=[["a", "b"]]), ValueError, r"World\.names: expected 1 lists of 1 names"),
    ("kind-out-of-range", dict(kind=torch.full((1, 1), 9)), ValueError, r"World\.kind\[0, 0\]"),
    ("quaternion-nan", dict(quaternion=torch.full((1, 1, 4), float("nan"))), ValueError, r"World\.quaternion\[0, 0\]"),
]


@pytest.mark.parametrize("changes, exc, pattern", [c[1:] for c in BAD_REPLACE], ids=[c[0] for c in BAD_REPLACE])
def test_replace_names_the_field_that_is_wrong(changes, exc, pattern):
    w = World.from_obstacles([BOX])
    with pytest.raises(exc, match=pattern):
        w.replace(**changes)


@pytest.mark.parametrize("worlds, exc, pattern", [
    ([], ValueError, r"worlds: expected at least one World"),
    ([None], TypeError, r"worlds\[0\]: expected a World"),
    (["w"], TypeError, r"worlds\[0\]: expected a World"),
], ids=["empty", "none", "string"])
def test_stack_refuses_bad_input(worlds, exc, pattern):
    with pytest.raises(exc, match=pattern):
        World.stack(worlds)


@pytest.mark.parametrize("batch_size", [0, -3])
def test_expand_refuses_non_positive_batch(batch_size):
    with pytest.raises(ValueError, match=re.escape("batch_size: expected >= 1")):
        World.from_obstacles([BOX]).expand(batch_size)


@pytest.mark.parametrize("index", [5, -6])
def test_getitem_out_of_range(index):
    w = World.stack([World.from_obstacles([BOX])] * 5)
    with pytest.raises(IndexError, match=r"index: expected in \[-5, 5\)"):
        w[index]
