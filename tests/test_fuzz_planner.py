"""Hostile inputs to `Planner`: its constructor and its call.

Every case asserts the exact outcome: a ValueError/TypeError whose message names the argument
(before any solve), or, for a bad problem inside a good batch, a per-problem status while the
rest of the batch is planned.
"""
from __future__ import annotations

import math

import pytest
import torch

from torchtraj import Planner, PoseTarget, Status, World

F64 = torch.float64


@pytest.fixture(scope="module")
def panda(panda64):
    return panda64


@pytest.fixture(scope="module")
def planner(panda):
    return Planner(panda, n_steps=6, collision=None, backward="none")


def _problem(robot, B=2):
    mid = (robot.lower + robot.upper) / 2
    start = mid.expand(B, -1).clone()
    goal = start + 0.2
    return start, goal


BAD_CONSTRUCTOR = [
    ("robot-str", dict(robot="panda"), TypeError, r"robot: expected a torchtraj\.Robot"),
    ("n-steps-2", dict(n_steps=2), ValueError, r"n_steps: expected an int >= 3"),
    ("n-steps-float", dict(n_steps=12.0), ValueError, r"n_steps: expected an int >= 3"),
    ("n-steps-str", dict(n_steps="12"), ValueError, r"n_steps: expected an int >= 3"),
    ("n-starts-0", dict(n_starts=0), ValueError, r"n_starts: expected an int >= 1"),
    ("n-starts-float", dict(n_starts=1.5), ValueError, r"n_starts: expected an int >= 1"),
    ("collision-name", dict(collision="bullet"), ValueError, r"'bullet'"),
    ("collision-type", dict(collision=3), TypeError, r"collision: expected 'spheres', 'fcl', a CollisionModel or None"),
    ("backward-name", dict(backward="reverse"), ValueError, r"backward: expected one of"),
    ("adjoint-type", dict(adjoint={"solver": "dense"}), TypeError, r"adjoint: expected torchtraj\.AdjointSettings"),
    ("terms-not-term", dict(terms=[lambda q: q]), TypeError, r"terms\[0\]: expected a torchtraj Term"),
    ("validate-resolution-0", dict(validate_resolution=0.0), ValueError, r"validate_resolution: expected a finite number > 0"),
    ("validate-resolution-neg", dict(validate_resolution=-1.0), ValueError, r"validate_resolution: expected a finite number > 0"),
    ("validate-resolution-nan", dict(validate_resolution=math.nan), ValueError, r"validate_resolution"),
    ("acceleration-weight-neg", dict(acceleration_weight=-1.0), ValueError, r"acceleration_weight: expected .*>= 0"),
    ("velocity-weight-neg", dict(velocity_weight=-1.0), ValueError, r"velocity_weight: expected .*>= 0"),
    ("velocity-weight-nan", dict(velocity_weight=math.nan), ValueError, r"velocity_weight"),
    ("velocity-weight-shape", dict(velocity_weight=torch.ones(3)), ValueError, r"velocity_weight"),
    ("d-safe-nan", dict(d_safe=math.nan), ValueError, r"d_safe: expected a finite number"),
    ("d-check-neg", dict(d_check=-0.1), ValueError, r"d_check: expected a finite number >= 0"),
    ("collision-coeff-0", dict(collision_coeff=0.0), ValueError, r"collision_coeff: expected a finite number > 0"),
    ("collision-coeff-nan", dict(collision_coeff=math.nan), ValueError, r"collision_coeff"),
    ("d-self-nan", dict(d_self=math.nan), ValueError, r"d_self: expected a finite number"),
    ("settings-type", dict(settings={"max_iter": 3}), TypeError, r"settings: expected .*SCOSettings"),
    ("seed-str", dict(seed="a"), (TypeError, ValueError), r"seed: expected an int"),
]


@pytest.mark.parametrize("kwargs, exc, pattern", [c[1:] for c in BAD_CONSTRUCTOR], ids=[c[0] for c in BAD_CONSTRUCTOR])
def test_constructor_refuses_bad_arguments(panda, kwargs, exc, pattern):
    kwargs = dict(kwargs)
    robot = kwargs.pop("robot", panda)
    with pytest.raises(exc, match=pattern):
        Planner(robot, **kwargs)


def _bad_calls(robot):
    start, goal = _problem(robot)
    n = robot.n
    return [
        ("start-list", (start.tolist(), goal, None, None), TypeError, r"start: expected a torch\.Tensor"),
        ("start-1d", (start[0], goal, None, None), ValueError, r"start: expected a float tensor of shape \(B, 7\)"),
        ("start-wrong-n", (start[:, :5], goal, None, None), ValueError, r"start: expected a float tensor of shape \(B, 7\)"),
        ("start-int", (start.long(), goal, None, None), ValueError, r"start: expected a float tensor"),
        ("start-nan", (start.clone().fill_(math.nan), goal, None, None), ValueError, r"start: contains NaN or Inf"),
        ("goal-shape", (start, goal[:1], None, None), ValueError, r"goal: expected shape \(2, 7\) like start"),
        ("goal-dtype", (start, goal.float(), None, None), TypeError, r"goal: expected torch\.float64 on cpu like start"),
        ("goal-list", (start, goal.tolist(), None, None), TypeError, r"goal: expected a joint goal tensor"),
        ("world-type", (start, goal, "scene", None), TypeError, r"world: expected a torchtraj\.World or None"),
        ("world-batch", (start, goal, World.empty(3, dtype=F64), None), ValueError, r"world: expected batch_size 1 or B = 2"),
        ("init-shape", (start, goal, None, torch.zeros(2, 5, n, dtype=F64)), ValueError, r"init: expected a tensor of shape \(B, T, n\)"),
        ("init-nan", (start, goal, None, torch.full((2, 6, n), math.nan, dtype=F64)), ValueError, r"init: contains NaN or Inf"),
        ("pose-position-shape", (start, PoseTarget("panda_hand", torch.zeros(1, 3, dtype=F64)), None, None), ValueError,
         r"goal\.position: expected finite \(B, 3\)"),
        ("pose-unknown-link", (start, PoseTarget("nose", torch.zeros(2, 3, dtype=F64)), None, None), (ValueError, KeyError),
         r"nose"),
    ]


@pytest.mark.parametrize("case", range(14))
def test_call_refuses_bad_arguments_naming_them(panda, planner, case):
    name, args, exc, pattern = _bad_calls(panda)[case]
    with pytest.raises(exc, match=pattern):
        planner(*args)


def test_empty_batch_gives_an_empty_result(panda, planner):
    start, goal = _problem(panda, B=0)
    res = planner(start, goal, None)
    assert res.traj.shape == (0, 6, panda.n) and res.success.shape == (0,) and res.status.shape == (0,)


def test_an_invalid_goal_is_a_status_and_the_batch_goes_on(panda, planner):
    start, goal = _problem(panda, B=3)
    goal[1] = panda.upper + 1.0  # outside the joint limits: the goal is invalid, the others are fine
    res = planner(start, goal, None)
    assert res.status[1] == int(Status.INVALID_GOAL) and not res.success[1]
    assert res.success[[0, 2]].all()
    assert torch.isfinite(res.traj).all()


def test_a_nan_goal_is_a_status_and_the_batch_goes_on(panda, planner):
    start, goal = _problem(panda, B=3)
    goal[2, 3] = math.nan
    res = planner(start, goal, None)
    assert res.status[2] == int(Status.INVALID_GOAL) and not res.success[2] and not res.valid_goal[2]
    assert res.success[:2].all()
    assert torch.isfinite(res.traj).all() and torch.equal(res.traj[2, -1], start[2])
