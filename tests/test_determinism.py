"""Determinism: identical inputs give bitwise identical results in one process, and a problem's
result does not depend on its batch-mates (to round-off: `test_alone_equals_inside_batch`).

The source that was found and fixed: proxsuite's AVX2 / AVX-512 builds, whose QP solutions
depend on where their buffers lie in memory (last-bit differences that the SCO's accept / reject
decisions grew to 3e-10 rad between two identical planner calls); torchtraj loads proxsuite's
portable build (`torchtraj.optim.qp._proxsuite`). Every test here fails with
``TORCHTRAJ_PROXSUITE=native`` (proxsuite's own choice of build, AVX-512 on this machine), the
first one by construction, the others by measured differences (3.8e-15 for the QPs, 1e-10 to
1e-13 rad for the planner).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.helpers.problems import mbm_batch
from tests.helpers.qp import perturbed, random_qp
from torchtraj import Planner
from torchtraj.optim.qp import BatchQPSolver, QPSettings
from torchtraj.optim.qp import _proxsuite


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Bitwise equality of two tensors (floats compared by their bits: NaN equals NaN at the same
    place, -0.0 and 0.0 differ)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.is_floating_point():
        bits = {torch.float64: torch.int64, torch.float32: torch.int32}[a.dtype]
        a, b = a.reshape(-1).contiguous().view(bits), b.reshape(-1).contiguous().view(bits)
    return bool((a == b).all())


def test_portable_proxsuite_build_is_loaded():
    assert _proxsuite.PORTABLE, (f"proxsuite build {_proxsuite.BUILD}: QP solutions then depend on memory "
                                 f"addresses (torchtraj.optim.qp._proxsuite)")


@pytest.mark.parametrize("dims", [(30, 0, 12), (75, 3, 20), (140, 7, 60)])
def test_qp_solution_bitwise_repeatable(dims):
    """The same QP (cold, then a warm-started perturbed one) from fresh copies of its arrays, with
    the heap shifted between repeats, gives bitwise the same solutions."""
    n, me, mi = dims
    first, second = random_qp(n, me, mi, seed=n), None
    second = perturbed(first, seed=n + 1)
    rng = np.random.default_rng(0)
    ref, keep = None, []
    for _ in range(24):
        keep.append(np.empty(int(rng.integers(1, 4000))))  # allocations that move later buffers
        solver = BatchQPSolver(QPSettings(warm_start="previous"))
        out = [solver.solve([p])[0] for p in (first, second)]
        x = np.concatenate([np.r_[r.x, r.y, r.z, r.z_box] for r in out])
        if ref is None:
            ref = x
        assert np.array_equal(x, ref), f"QP solutions differ by {np.abs(x - ref).max():.3g}"


@pytest.fixture(scope="module")
def mbm_small(panda64):
    """Five bundled MBM problems (table_pick 1-3, box 1-2): converged, FEASIBLE and replaced starts."""
    probs, world, start, goal = mbm_batch(panda64, per_family=3, families=["table_pick", "box"])
    keep = torch.tensor([0, 1, 2, 3, 4])
    return world[keep], start[keep], goal[keep]


_FIELDS = ("traj", "status", "success", "iterations", "qp_solves", "qp_solves_all", "merit", "violation",
           "start_index")


def test_planner_repeat_bitwise(panda64, mbm_small):
    """Planner(robot) defaults (racing search), the same call three times: every field bitwise."""
    world, start, goal = mbm_small
    planner = Planner(panda64)
    runs = [planner(start[:4], goal[:4], world[torch.arange(4)]) for _ in range(3)]
    for r in runs[1:]:
        for name in _FIELDS:
            a, b = getattr(runs[0], name), getattr(r, name)
            assert _same(a, b), f"{name} differs: {(a.double() - b.double()).abs().max().item():.3g}"
    # a fresh Planner: the same numbers (no state kept between planners)
    again = Planner(panda64)(start[:4], goal[:4], world[torch.arange(4)])
    assert _same(again.traj, runs[0].traj) and _same(again.status, runs[0].status)


def test_gradient_repeat_bitwise(panda64, mbm_small):
    """A differentiated call (converging search, Newton polish, adjoint) twice: traj, status,
    gradient status and the gradients of start, goal and obstacle positions bitwise identical."""
    world0, start0, goal0 = mbm_small
    planner = Planner(panda64)
    outs = []
    for _ in range(2):
        start, goal = start0[:1].clone().requires_grad_(True), goal0[:1].clone().requires_grad_(True)
        position = world0.position[:1].clone().requires_grad_(True)
        world = world0[torch.tensor([0])].replace(position=position)
        res = planner(start, goal, world)
        (res.traj.square().sum() + res.traj[:, 1:-1].sin().sum()).backward()
        outs.append((res.traj.detach(), res.status, res.gradient, res.backward_status, start.grad, goal.grad,
                     position.grad))
    for name, a, b in zip(("traj", "status", "gradient", "backward_status", "d/dstart", "d/dgoal", "d/dposition"),
                          outs[0], outs[1]):
        assert _same(a, b), f"{name} differs: {(a.double() - b.double()).abs().max().item():.3g}"
    assert bool(outs[0][6].abs().sum() > 0), "no gradient reached the obstacles: the test would prove nothing"


def test_alone_equals_inside_batch(panda64, mbm_small):
    """A problem solved alone and inside a batch of 5: the same search (status, success, iteration
    and QP counts, chosen start bitwise) and the same trajectory to round-off. The via-point draws
    depend on the problem's own data and QPs run per problem; torch's vectorized CPU kernels,
    though, may round a row differently by where it falls in a batched tensor (vector body or
    scalar tail, with or without FMA): measured on an AMD EPYC (AVX2), the second iterate's
    collision Jacobian rows of a problem differ by 3.6e-16 between B = 1 and B = 5 and the final
    trajectory by 9.8e-14 rad (bitwise equal on the AVX-512 machine the test was written on).
    Repeated calls of one batch are bitwise (`test_planner_repeat_bitwise`)."""
    world, start, goal = mbm_small
    planner = Planner(panda64)
    batch = planner(start, goal, world)
    for i in (1, 3):
        alone = planner(start[i:i + 1], goal[i:i + 1], world[torch.tensor([i])])
        for name in _FIELDS:
            a, b = getattr(alone, name)[0], getattr(batch, name)[i]
            if a.is_floating_point():
                err = (a - b).abs().max().item()
                assert err <= 1e-9 * (1.0 + b.abs().max().item()), f"problem {i}, {name} differs: {err:.3g}"
            else:
                assert _same(a, b), f"problem {i}, {name} differs: {a} vs {b}"


@pytest.mark.slow
def test_alone_equals_inside_batch_of_nine(panda64):
    """Nine problems of three families (table_pick, box, cage 1-5), each alone and in the batch."""
    probs, world, start, goal = mbm_batch(panda64, per_family=3, families=["table_pick", "box", "cage"])
    planner = Planner(panda64)
    batch = planner(start, goal, world)
    for i in range(len(probs)):
        alone = planner(start[i:i + 1], goal[i:i + 1], world[torch.tensor([i])])
        for name in _FIELDS:
            a, b = getattr(alone, name)[0], getattr(batch, name)[i]
            assert _same(a, b), f"{probs[i].name}, {name} differs"
