"""The faster sphere backend gives the rows of the formulation before it (issue 11, collision speed).

Reference: the backend and the collision term of commit c5b3be4 (before the group level of the
broad phase, the per-link centre products, the obstacle-table cache and the pruned dip search),
read from git and loaded as private modules (`benchmarks.collision.load_baseline`); and, apart
from any implementation, central finite differences of `distance` for the Jacobian rows. Inputs:
MotionBenchMaker Panda scenes of every family in one batch, the straight line start -> goal,
perturbed lines and random configurations; float64 and float32; the calls the planner makes
(continuous rows of the 4-substep trajectory, discrete rows of the end poses, the roadmap's
collision checks at d_max ~ 0).
"""
from __future__ import annotations

import functools
import subprocess
import sys
import types

import numpy as np
import pytest
import torch

from torchtraj.collision import make_collision_model
from torchtraj.data import load_mbm_problems, stack_problems
from torchtraj.data.mbm import mbm_families
from torchtraj.kinematics.robots import panda
from torchtraj.optim.terms.collision import Collision

BASE = "c5b3be46e391643b2c72d68e2ce4a19070712a8f"
FIELDS = ("sd", "normal", "point_robot", "point_other", "alpha", "jac")


def _git_show(path: str) -> str:
    try:
        out = subprocess.run(["git", "show", f"{BASE}:{path}"], check=True, capture_output=True, text=True)
    except (OSError, subprocess.CalledProcessError) as exc:  # a checkout without the history
        pytest.skip(f"reference commit {BASE[:7]} not available: {exc}")
    return out.stdout


@pytest.fixture(scope="module")
def base_classes():
    """(SphereCollisionModel, Collision) of the reference commit."""
    from benchmarks.collision import load_baseline

    _git_show("torchtraj/collision/spheres.py")  # skips cleanly without the history
    model_cls = load_baseline(BASE)
    mod = types.ModuleType("_baseline_term_collision")
    sys.modules[mod.__name__] = mod
    exec(compile(_git_show("torchtraj/optim/terms/collision.py"), f"<{BASE[:7]}:collision.py>", "exec"), mod.__dict__)
    return model_cls, mod.Collision


@functools.lru_cache(maxsize=2)
def _inputs(dtype):
    """(robot, world, {name: (B, T, 7) trajectory}) of one dtype, shared by the tests (read only)."""
    probs = [p for f in mbm_families() for p in load_mbm_problems(f, dtype=dtype)[::17][:2]]
    world, start, goal = stack_problems(probs)
    B, T = start.shape[0], 12
    a = torch.linspace(0, 1, T, dtype=dtype)[None, :, None]
    line = start[:, None] + a * (goal - start)[:, None]  # (B, T, 7)
    g = torch.Generator().manual_seed(5)
    wiggle = line + 0.25 * torch.randn(line.shape, generator=g, dtype=dtype) * torch.sin(a * np.pi)
    robot = panda().to(dtype)
    rand = robot.random_configurations(B * T, generator=g).reshape(B, T, 7).to(dtype)
    return robot, world, {"line": line, "wiggle": wiggle, "random": rand}


def _fine(traj, k=4):
    s = torch.arange(k, dtype=traj.dtype) / k
    B, T, n = traj.shape
    fine = traj[:, :-1, None] * (1 - s)[:, None] + traj[:, 1:, None] * s[:, None]
    return torch.cat([fine.reshape(B, (T - 1) * k, n), traj[:, -1:]], 1)


CALLS = {  # (continuous, d_max, on the 4-substep trajectory)
    "planner_continuous": (True, 0.05, True),
    "end_poses": (False, 0.05, False),
    "roadmap_check": (False, 1e-9, False),
    "wide_continuous": (True, 0.2, False),
}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_rows_equal_the_base_formulation(base_classes, dtype):
    model_cls, _ = base_classes
    robot, world, trajs = _inputs(dtype)
    new, old = make_collision_model(robot, "spheres"), model_cls(robot)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    total = {"obstacle": 0, "self": 0}
    for name, traj in trajs.items():
        for call, (cont, d_max, fine) in CALLS.items():
            if name == "random" and cont:  # random jumps sweep through everything: slow, and covered by
                continue  # test_spheres.py's dense reference
            q = _fine(traj) if fine else (traj[:, [0, -1]] if call == "end_poses" else traj)
            a = new.rows(q, world, d_max, continuous=cont)
            b = old.rows(q, world, d_max, continuous=cont)
            # the same rows, in the same order: no row dropped, none added
            assert a.num_rows == b.num_rows, (name, call)
            for f in ("batch", "time", "link", "other"):
                assert torch.equal(getattr(a, f), getattr(b, f)), (name, call, f)
            for f in FIELDS:
                assert torch.allclose(getattr(a, f), getattr(b, f), rtol=0, atol=tol), (name, call, f)
            total["obstacle"] += int((a.other >= 0).sum())
            total["self"] += int((a.other < 0).sum())
    assert total["obstacle"] > 1000 and total["self"] > 500  # not vacuous


def test_linearize_equals_the_base_term(base_classes):
    """`Collision.linearize` (the planner's term, defaults) with the new backend and term against the
    reference backend and term: the same rows, values, times and Jacobians."""
    model_cls, old_term_cls = base_classes
    robot, world, trajs = _inputs(torch.float64)

    class _Problem:  # what linearize reads
        def __init__(self):
            self.world, self.robot, self.fixed_end = world, robot, True

    new = Collision(make_collision_model(robot, "spheres"), d_self=-0.02)
    # deliberate change (issue 12): relaxed end rows sit end_slack below the end pose's clearance;
    # the reference has no slack, so it is compared with the slack off
    new.end_slack = 0.0
    old = old_term_cls(model_cls(robot), d_self=-0.02)
    dropped = 0
    for name, traj in trajs.items():
        a, b = new.linearize(traj, _Problem()), old.linearize(traj, _Problem())
        # deliberate change (issue 11, speed2): self pairs are cut at their own d_self + d_check,
        # the reference cut them at max(d_safe, d_self) + d_check; every other row is the same
        keep = _within_own_cutoff(b, d_check=new.d_check, d_self=new.d_self)
        dropped += int((~keep).sum())
        assert len(a) == int(keep.sum()) > 100, name
        for f in ("batch", "time"):
            assert torch.equal(getattr(a, f), getattr(b, f)[keep]), (name, f)
        # the end-pose tables differ (self end pairs beyond d_self are no longer asked for): the
        # same rows relaxed, each to the same end pair
        ea, eb = a.end_index, b.end_index[keep]
        assert torch.equal(ea >= 0, eb >= 0) and int((ea >= 0).sum()) > 0, name
        for f in ("batch", "time", "link", "other", "sd"):
            assert torch.equal(getattr(a.end_rows, f)[ea[ea >= 0]], getattr(b.end_rows, f)[eb[eb >= 0]]), (name, f)
        assert torch.equal(a.key, torch.arange(len(a)))
        for f in ("value", "jac", "margin"):
            assert torch.allclose(getattr(a, f), getattr(b, f)[keep], rtol=0, atol=1e-12), (name, f)
    assert dropped > 50  # the change is exercised


def _within_own_cutoff(rows, d_check, d_self):
    """(R,) bool: the rows of a reference `CollisionTermRows` that are not self rows beyond d_self + d_check."""
    Rd = 0 if rows.discrete is None else len(rows.discrete)
    parts = [p for p in (rows.discrete, rows.continuous) if p is not None]
    sd = torch.cat([p.sd for p in parts])
    other = torch.cat([p.other for p in parts])
    assert sd.shape[0] == len(rows) and torch.equal(rows.key, torch.arange(len(rows))) and Rd <= len(rows)
    return ~((other < 0) & (sd >= d_self + d_check))


@pytest.mark.parametrize("continuous", [False, True])
def test_self_cutoff_drops_only_far_self_rows(continuous):
    """``rows(d_max, d_self_max=x)`` is ``rows(d_max)`` less the self rows with sd >= x (same order,
    bitwise the same fields)."""
    robot, world, trajs = _inputs(torch.float64)
    model = make_collision_model(robot, "spheres")
    q = _fine(trajs["wiggle"]) if continuous else trajs["wiggle"]
    full = model.rows(q, world, 0.05, continuous=continuous)
    cut = model.rows(q, world, 0.05, continuous=continuous, d_self_max=0.02)
    keep = (full.other >= 0) | (full.sd < 0.02)
    assert 0 < int((~keep).sum()) and int((full.other < 0)[keep].sum()) > 10
    sub = full.select(keep)
    for f in ("batch", "time", "link", "other") + FIELDS:
        assert torch.equal(getattr(cut, f), getattr(sub, f)), f
    with pytest.raises(ValueError, match="d_self_max"):
        model.rows(q, world, 0.05, continuous=continuous, d_self_max=float("nan"))


def test_term_filters_a_model_without_its_own_self_cutoff():
    """A backend whose `rows` has no ``d_self_max`` (the fcl one) gets the larger cut-off and the
    term filters: the same linearization as the sphere model's own cut-off."""
    robot, world, trajs = _inputs(torch.float64)
    model = make_collision_model(robot, "spheres")

    class _Plain:  # the sphere model behind a `rows` without d_self_max
        def __init__(self):
            self.robot = robot

        def rows(self, traj, world, d_max, continuous=False, self_collision=True):
            return model.rows(traj, world, d_max, continuous=continuous, self_collision=self_collision)

        def distance(self, traj, world, rows):
            return model.distance(traj, world, rows)

    class _Problem:
        def __init__(self):
            self.world, self.robot, self.fixed_end = world, robot, True

    native, plain = Collision(model, d_self=-0.02), Collision(_Plain(), d_self=-0.02)
    assert native._own_self_cutoff and not plain._own_self_cutoff
    a, b = native.linearize(trajs["wiggle"], _Problem()), plain.linearize(trajs["wiggle"], _Problem())
    assert len(a) == len(b) > 100
    for f in ("batch", "time", "key", "end_index", "value", "jac", "margin"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f


@pytest.mark.parametrize("continuous", [False, True])
def test_jacobian_rows_match_finite_differences(continuous):
    """Each row's Jacobian against central differences of the re-measured pair (float64, batched, MBM
    scenes of all families; the exact sweep, as the planner's differentiated calls use it)."""
    robot, world, trajs = _inputs(torch.float64)
    model = make_collision_model(robot, "spheres")
    model.exact_sweep = True
    traj = trajs["wiggle"]
    rows = model.rows(traj, world, 0.05, continuous=continuous)
    assert rows.num_rows > 100
    # one row per problem (its first), so that each row's finite step moves only its own problem
    first = torch.full((traj.shape[0],), rows.num_rows, dtype=torch.long).scatter_reduce(
        0, rows.batch, torch.arange(rows.num_rows), "amin")
    sub = rows.select(first[first < rows.num_rows])
    assert sub.num_rows >= 10
    h = 1e-6
    worst = 0.0
    for side in ((0, 1) if continuous else (0,)):
        for j in range(traj.shape[-1]):
            e = torch.zeros_like(traj)
            e[sub.batch, sub.time + side, j] = h
            fd = (model.distance(traj + e, world, sub) - model.distance(traj - e, world, sub)) / (2 * h)
            worst = max(worst, float((fd - sub.jac[:, side, j]).abs().max()))
    assert worst < 1e-6, worst


def test_group_layout_covers_every_sphere_once_and_balls_enclose_them():
    robot = panda().to(torch.float64)
    model = make_collision_model(robot, "spheres")
    fit = model.fit
    G = model.group_center.shape[1]
    Mg = model.pad_index.shape[1] // G
    centers = model.pad_center.reshape(-1, G, Mg, 3)
    radius = model.sphere_radius.reshape(-1, G, Mg)
    valid = model.pad_valid.reshape(-1, G, Mg)
    assert int(model.pad_valid.sum()) == len(fit.radii)
    for s, li in enumerate(model.link_ids.tolist()):
        got = sorted(map(tuple, np.round(centers[s][valid[s]].numpy(), 12).tolist()))
        want = sorted(map(tuple, np.round(fit.centers[fit.links == li], 12).tolist()))
        assert got == want  # each sphere of the link once
        for g in range(G):
            if not bool(valid[s, g].any()):
                assert not bool(model.group_valid[s, g])
                continue
            reach = (centers[s, g][valid[s, g]] - model.group_center[s, g]).norm(dim=-1) + radius[s, g][valid[s, g]]
            assert float(reach.max()) <= float(model.group_radius[s, g]) + 1e-12


def _run_kept(rows, k, tie):
    """(R,) bool: the continuous rows `Collision._segment_rows` keeps of each run of k sub-segments of a
    (problem, link, other) pair, those with sd <= the run's smallest + tie."""
    key = ((rows.batch * 1000 + torch.div(rows.time, k, rounding_mode="floor")) * 100 + rows.link) * 100 + rows.other
    _, g = torch.unique(key, return_inverse=True)
    best = torch.full((int(g.max()) + 1,), float("inf"), dtype=rows.sd.dtype).scatter_reduce(0, g, rows.sd, "amin")
    return rows.sd <= best[g] + tie


@pytest.mark.parametrize("tie", [0.0, 0.005])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_runs_leave_out_only_rows_the_term_drops(dtype, tie):
    """``rows(run=k, run_tie=tie)`` (continuous) is ``rows()`` less some of the rows above their run's
    smallest + tie: every row the term keeps is there, bitwise, in the same order, and fewer rows are
    made (the change: the model measures the sub-segment rows `_segment_rows` would drop; fails
    before it, where `rows` has no ``run``)."""
    robot, world, trajs = _inputs(dtype)
    model = make_collision_model(robot, "spheres")
    made = full_made = 0
    left = [0, 0]  # obstacle and self rows left out
    for name in ("line", "wiggle"):
        q = _fine(trajs[name])
        full = model.rows(q, world, 0.05, continuous=True, d_self_max=0.02)
        part = model.rows(q, world, 0.05, continuous=True, d_self_max=0.02, run=4, run_tie=tie)
        kept = _run_kept(full, 4, tie)
        # part is a subsequence of full holding every kept row
        key = lambda r: ((r.batch * 1000 + r.time) * 100 + r.link) * 100 + r.other  # noqa: E731
        index = {int(v): i for i, v in enumerate(key(full))}
        assert len(index) == full.num_rows
        at = torch.tensor([index[int(v)] for v in key(part)], dtype=torch.long)
        assert bool((at[1:] > at[:-1]).all()), name  # the same order
        sub = full.select(at)
        for f in ("batch", "time", "link", "other") + FIELDS:
            assert torch.equal(getattr(part, f), getattr(sub, f)), (name, f)
        mine = torch.zeros(full.num_rows, dtype=torch.bool)
        mine[at] = True
        assert bool(mine[kept].all()), name  # every row the term keeps
        made, full_made = made + part.num_rows, full_made + full.num_rows
        for i, side in enumerate((full.other >= 0, full.other < 0)):
            left[i] += int((side & ~mine).sum())
    if tie == 0:  # (the planner's default) both kinds of rows are left out
        assert made < 0.8 * full_made and min(left) > 5, (made, full_made, left)
    with pytest.raises(ValueError, match="run"):
        model.rows(_fine(trajs["line"]), world, 0.05, continuous=True, run=0)
    with pytest.raises(ValueError, match="run_tie"):
        model.rows(_fine(trajs["line"]), world, 0.05, continuous=True, run=4, run_tie=-1.0)


@pytest.mark.parametrize("tie", [0.0, 0.005])
def test_linearize_with_runs_equals_linearize_without(tie):
    """`Collision.linearize` (defaults) asking the model for runs gives bitwise the linearization of
    asking for every sub-segment row."""
    robot, world, trajs = _inputs(torch.float64)
    model = make_collision_model(robot, "spheres")

    class _Problem:
        def __init__(self):
            self.world, self.robot, self.fixed_end = world, robot, True

    runs, every = Collision(model, d_self=-0.02, tie=tie), Collision(model, d_self=-0.02, tie=tie)
    every._runs = False
    assert runs._runs
    for name in ("line", "wiggle"):
        a, b = runs.linearize(trajs[name], _Problem()), every.linearize(trajs[name], _Problem())
        assert len(a) == len(b) > 100, name
        for f in ("batch", "time", "key", "end_index", "value", "jac", "margin"):
            assert torch.equal(getattr(a, f), getattr(b, f)), (name, f)
        for f in ("batch", "time", "link", "other") + FIELDS:
            assert torch.equal(getattr(a.continuous, f), getattr(b.continuous, f)), (name, f)
