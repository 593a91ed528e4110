"""Gradients at the configuration users run: `Planner(robot)` defaults (continuous rows,
self-collision, collision coeff 20, sphere model, the default n_steps / n_starts) on the bundled
MotionBenchMaker problems, float64, with the tolerances finite differences need (`fd_settings`)
and every solve Newton-polished on its active set (`check_gradients(polish=True)`).

A differentiated ("converge") call makes the sphere backend find swept closest points to
round-off and differentiate them (`SphereCollisionModel.exact_sweep`, `shapes._exact_closest`);
racing calls keep the 14-step bisection.
"""
from __future__ import annotations

import pytest
import torch
from tests.helpers.adjoint import default_planner, mbm_case
from tests.helpers.problems import self_contact_problem

import torchtraj
from torchtraj._backward.adjoint import GradientStatus
from torchtraj._backward.gradcheck import _polished, check_gradients
from torchtraj.data.mbm import mbm_families

RTOL = 1e-6


def _loss(T):
    W = torch.randn(T, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    return lambda traj: (W * traj[0]).sum()


def _check(family, inputs, eps=1e-4):
    pl = default_planner()
    start, goal, world = mbm_case(family)
    rep = check_gradients(pl, start, goal, world, inputs=inputs, loss=_loss(pl.n_steps), eps=eps, directions=1,
                          rtol=RTOL)
    return pl, rep


def test_default_gradient_table_under_pick():
    """In the default suite: start and obstacle position at the defaults, to 1e-6 relative."""
    pl, rep = _check("table_under_pick", ["start", "world.position"])
    assert int(rep.gradient[0]) == GradientStatus.OK
    assert rep.residual < 1e-10  # the polished solves are KKT points to round-off
    assert not any(rep.nonsmooth.values()) and rep.ok, rep.summary()
    assert all(a.abs().max() > 1e-3 for a in rep.analytic.values())


@pytest.mark.slow
@pytest.mark.parametrize("family", mbm_families())
def test_default_gradients_every_family(family):
    """Start, joint goal, obstacle position / orientation / size and the smoothness weights. A
    problem the planner does not solve gets NOT_CONVERGED and a zero gradient (policy); a family
    where the map is not smooth at the step is reported as such, never as a pass."""
    inputs = ["start", "goal", "world.position", "world.quaternion", "world.size", "smoothness.0.log_weight"]
    pl, rep = _check(family, inputs)
    st = int(rep.gradient[0])
    if st in (GradientStatus.NOT_CONVERGED, GradientStatus.INVALID, GradientStatus.QP_FAILED):
        assert all(a.abs().max() == 0 for a in rep.analytic.values())
        pytest.xfail(f"{family}: the planner did not converge here ({GradientStatus(st).name}): zero gradient by policy")
    rough = [k for k, v in rep.nonsmooth.items() if v]
    assert rep.ok, rep.summary()
    if rough:
        pytest.xfail(f"{family}: solution map not smooth at eps for {rough}\n{rep.summary()}")


def test_default_call_ends_at_a_kkt_point():
    """`Planner(robot)` at its defaults, differentiated, on bookshelf_thin problem 0: TrajOpt's
    loop stops with |∇ₓLag| 0.07 and the polish alone cannot finish it (``newton_polish=True``:
    APPROXIMATE, the status before this change); the SCO continued with the tolerances of a KKT
    point and a row per piece of each collision pair (`continuation.kink_terms`: without them the
    continued solve stalls at a kink of a continuous row), then polished, ends at a KKT point to
    round-off: status OK, and the problem still a success."""
    from torchtraj.planner import KKT_TOL

    start, goal, world = mbm_case("bookshelf_thin")
    pl = torchtraj.Planner(default_planner().robot)
    assert pl.newton_polish == "refine"
    res = pl(start.clone().requires_grad_(True), goal, world)
    assert int(res.status[0]) == torchtraj.Status.CONVERGED and bool(res.success[0])
    assert bool(res.polished[0]) and float(res.kkt_residual[0]) <= KKT_TOL
    assert int(res.gradient[0]) == GradientStatus.OK


def test_continuation_penalty_is_a_margin_above_the_multipliers():
    """`continuation_penalties`: PENALTY_MARGIN times each problem's largest |λ| / coeff of its
    constraint rows (costs and exact-penalty rows aside), capped at TrajOpt's initial penalty, and
    the cap where no row has a multiplier."""
    import types

    from torchtraj._backward.continuation import PENALTY_MARGIN, continuation_penalties
    from torchtraj.optim.terms.base import Rows

    def rows(batch):
        R = len(batch)
        return Rows(batch=torch.tensor(batch), value=torch.zeros(R, dtype=torch.float64),
                    time=torch.zeros(R, 1, dtype=torch.long), jac=torch.zeros(R, 1, 7, dtype=torch.float64),
                    key=torch.arange(R))

    terms = [types.SimpleNamespace(constraint=True, coeff=20.0), types.SimpleNamespace(constraint=False, coeff=1.0),
             types.SimpleNamespace(constraint=True, coeff=1.0)]
    sco = types.SimpleNamespace(traj=torch.zeros(4, 12, 7, dtype=torch.float64),
                                rows=[rows([0, 0, 1, 2]), rows([3]), rows([2])],
                                multipliers=[torch.tensor([0.02, -0.06, 400.0, 0.0], dtype=torch.float64),
                                             torch.tensor([5.0], dtype=torch.float64),
                                             torch.tensor([0.01], dtype=torch.float64)])
    mu0 = continuation_penalties(terms, sco, 10.0)
    expected = [PENALTY_MARGIN * 0.06 / 20, 10.0, PENALTY_MARGIN * 0.01, 10.0]
    assert torch.allclose(mu0, torch.tensor(expected, dtype=torch.float64), rtol=1e-12), mu0


def test_continuation_from_a_low_penalty_ends_at_a_kkt_point():
    """`Planner(robot)` at its defaults, differentiated, on table_under_pick problem number 3:
    continued from TrajOpt's initial penalty (mu 10 against multipliers |λ| / coeff of about 1e-2)
    the point polished only to a KKT residual of 4e-2 (APPROXIMATE, not polished: the status of
    00ff7be); continued first from `continuation_penalties` (3 max |λ| / coeff), it polishes to
    1e-14: OK, and the problem still a success (measured B = 1, load 7)."""
    from torchtraj.planner import KKT_TOL

    start, goal, world = mbm_case("table_under_pick", 1)
    pl = torchtraj.Planner(default_planner().robot)
    res = pl(start.clone().requires_grad_(True), goal, world)
    assert int(res.status[0]) == torchtraj.Status.CONVERGED and bool(res.success[0])
    assert bool(res.polished[0]) and float(res.kkt_residual[0]) <= KKT_TOL
    assert int(res.gradient[0]) == GradientStatus.OK


@pytest.mark.slow
def test_gradient_after_the_low_penalty_continuation_matches_finite_differences():
    """The KKT point the low-penalty continuation reaches (table_under_pick problem number 3, the
    test above) has an exact gradient: the default call's own gradient (what a user's
    ``loss.backward()`` gets) of start and obstacle position against central differences of
    re-solves (`check_gradients(tight=True)`) at step 1e-5, to 1e-6 relative. Measured: relative
    errors 1.2e-8 (start) and 7.8e-8 (obstacle position) at 1e-5; the differences at 1e-4 are off by
    1.3e-6 and 7.8e-6 (their O(eps²) truncation: the checker calls that NOT SMOOTH at 1e-6)."""
    pl = torchtraj.Planner(default_planner().robot, learn_weights=True)
    start, goal, world = mbm_case("table_under_pick", 1)
    rep = check_gradients(pl, start, goal, world, inputs=["start", "world.position"], loss=_loss(pl.n_steps),
                          eps=1e-4, directions=1, rtol=RTOL, tight=True)
    assert int(rep.gradient[0]) == GradientStatus.OK
    for name, a in rep.analytic.items():
        fine = rep.numeric_fine[name]
        assert float((a - fine).abs().max()) <= RTOL * float(fine.abs().max()), rep.summary()


def test_rows_of_a_polished_point_use_the_tight_tolerance():
    """At a KKT point to round-off a row 60 µm inside its boundary with a zero multiplier is
    inactive, not weakly active: `classify_rows` with a per-problem tolerance."""
    from torchtraj._backward.active_set import active_bounds, classify_rows
    from torchtraj.optim.terms.base import Rows

    class Ineq:
        kind = "ineq"

    rows = Rows(batch=torch.tensor([0, 0, 1, 1]), value=torch.tensor([1e-14, -6e-5, 1e-14, -6e-5], dtype=torch.float64),
                time=torch.zeros(4, 1, dtype=torch.long), jac=torch.zeros(4, 1, 2, dtype=torch.float64),
                key=torch.arange(4))
    lam = [torch.tensor([2.0, 0.0, 2.0, 0.0], dtype=torch.float64)]
    loose = classify_rows([Ineq()], [rows], lam, 1e-4, 1e-7)
    assert loose.weak[0].tolist() == [False, True, False, True]
    mixed = classify_rows([Ineq()], [rows], lam, torch.tensor([1e-4, 1e-8], dtype=torch.float64), 1e-7)
    assert mixed.weak[0].tolist() == [False, True, False, False]
    assert mixed.active[0].tolist() == [True, False, True, False]
    free = torch.tensor([[[0.0]], [[0.0]]], dtype=torch.float64) + torch.tensor([[[5e-5]], [[5e-5]]])
    held = active_bounds(free, torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64),
                         torch.tensor([1e-4, 1e-8], dtype=torch.float64))
    assert held.flatten().tolist() == [True, False]


def test_converging_calls_use_the_exact_sweep_and_racing_calls_the_bisection():
    start, goal, world = mbm_case("table_pick")
    pl = torchtraj.Planner(default_planner().robot, n_steps=6, settings=torchtraj.SCOSettings(max_iter=2))
    pl(start.clone().requires_grad_(True), goal, world)
    assert pl.collision.model.exact_sweep
    with torch.no_grad():
        pl(start, goal, world)
    assert not pl.collision.model.exact_sweep


def test_warm_resolve_reaches_the_perturbed_optimum():
    """A 1e-6 perturbation of the start / obstacle, re-solved warm from the solution and polished,
    moves the solution by the derivative times the perturbation, to 1e-3 relative (the SCO alone
    stops about 1e-7 short: see torchtraj._backward.polish)."""
    pl = default_planner()
    start, goal, world = mbm_case("table_under_pick")
    loss = _loss(pl.n_steps)
    s = start.clone().requires_grad_(True)
    pos = world.position.clone().requires_grad_(True)
    import dataclasses

    traj0, res0, ok0, report, _ = _polished(pl, start, goal, world, None,
                                            theta_inputs=(s, goal, dataclasses.replace(world, position=pos)))
    assert ok0 and res0 < 1e-10 and int(report.final[0]) == GradientStatus.OK
    gs, gp = torch.autograd.grad(loss(traj0), [s, pos])
    gen = torch.Generator().manual_seed(5)
    for name, grad in (("start", gs), ("world.position", gp)):
        v = torch.randn(grad.shape, generator=gen, dtype=torch.float64)
        eps = 1e-6
        args = (start + eps * v, goal, world) if name == "start" else \
            (start, goal, dataclasses.replace(world, position=world.position + eps * v))
        traj1, r1, ok1, _, _ = _polished(pl, *args, traj0.detach())
        assert ok1 and r1 < 1e-10
        moved = float(loss(traj1) - loss(traj0.detach())) / eps
        predicted = float((grad * v).sum())
        assert abs(moved - predicted) <= 1e-3 * abs(predicted), (name, moved, predicted)


@pytest.mark.slow
def test_gradient_status_on_the_bundled_problems():
    """How often each `GradientStatus` occurs at the Planner defaults (default tolerances) on the
    first problem of every family, and that each one holds for the reason it names.

    Measured (this test's batch, and benchmarks/backward.py on the first 4 problems): before the
    duplicate continuous rows at shared fine points were merged, DEGENERATE on 3 of 4 (dependent,
    identical rows); after, OK 2, WEAKLY_ACTIVE 2 (rows 2 to 70 µm inside the boundary with a zero
    multiplier, within the default cnt_tolerance 1e-4), DEGENERATE 0. With the Newton polish
    (`Planner(newton_polish=True)`, rows reclassified at the polished point), this batch of 7:
    OK 3 (table_pick, table_under_pick, bookshelf_tall), APPROXIMATE 3 (box, bookshelf_small,
    bookshelf_thin: converged by TrajOpt's tolerances with |∇ₓLag| 0.2 to 4, and no KKT point of
    a consistent active set within the polish's reach), NOT_CONVERGED 1 (cage, penalty limit),
    WEAKLY_ACTIVE 0, DEGENERATE 0. With a row per piece of each collision pair and
    ``newton_polish="refine"`` (the default since): OK 6, NOT_CONVERGED 1 (cage) in the batch of
    benchmarks/backward.py --status-counts 3 --half first (box alone: OK in 2 of 3 runs,
    APPROXIMATE otherwise, the polish from its continued point at the edge of converging).
    """
    from torchtraj._backward.active_set import classify_rows
    from torchtraj.data.mbm import load_mbm_problems, stack_problems
    from torchtraj.optim.sco import Status
    from torchtraj.planner import KKT_TOL

    pl = torchtraj.Planner(default_planner().robot)
    problems = [load_mbm_problems(f)[0] for f in mbm_families()]
    world, start, goal = stack_problems(problems)
    s = start.double().clone().requires_grad_(True)
    res = pl(s, goal.double(), world.to(dtype=torch.float64))
    (res.traj ** 2).sum().backward()
    grad = res.backward_status
    counts = {GradientStatus(int(k)).name: int(v) for k, v in zip(*torch.unique(grad, return_counts=True))}
    print("gradient status counts:", counts)
    terms = list(pl.smoothness) + [pl.collision]
    tol = max(pl.settings.cnt_tolerance, 1e-6)
    cl = classify_rows(terms, res.sco.rows, res.sco.multipliers, tol, 1e-7)
    weak = torch.zeros(len(problems), dtype=torch.bool)
    for r, w in zip(res.sco.rows, cl.weak):
        weak[r.batch[w]] = True
    for b, st in enumerate(grad.tolist()):
        if st == GradientStatus.OK:
            assert int(res.status[b]) == Status.CONVERGED and not weak[b]
        if st == GradientStatus.DEGENERATE:
            assert int(res.status[b]) == Status.CONVERGED
        if st in (GradientStatus.WEAKLY_ACTIVE, GradientStatus.APPROXIMATE):
            assert int(res.status[b]) == Status.CONVERGED
        if st == GradientStatus.WEAKLY_ACTIVE:
            assert int(res.status[b]) == Status.CONVERGED and weak[b]
        if st == GradientStatus.NOT_CONVERGED:
            # the race found no valid point (ABANDONED ...), or its valid point (FEASIBLE) was
            # not continued to a converged one the exact validator passes
            assert int(res.status[b]) != Status.CONVERGED
            assert s.grad[b].abs().max() == 0
        if st == GradientStatus.APPROXIMATE:
            # converged by TrajOpt's tolerances at a point the Newton polish could not take to a
            # KKT point (the sphere model's sweep is exact in a converging call)
            assert float(res.kkt_residual[b]) > KKT_TOL
        if st in (GradientStatus.OK, GradientStatus.WEAKLY_ACTIVE, GradientStatus.DEGENERATE):
            assert float(res.kkt_residual[b]) <= KKT_TOL  # a KKT point (polished to round-off)
    assert sum(counts.values()) == len(problems)


def test_backward_uses_the_sweep_mode_of_its_forward(monkeypatch):
    """`exact_sweep` is state of the shared collision model, set by every planner call: a racing
    call between a differentiated forward and its ``loss.backward()`` switches it to the
    bisection. The backward re-evaluates the rows in the mode its forward captured (and restores
    the model's mode after); a backward that used the racing call's mode would differ (checked
    by forcing it)."""
    import torchtraj._backward.adjoint as adj

    start, goal, world = mbm_case("table_pick")
    # stopped early and differentiated anyway: continuous rows are violated (fixed slope) and active
    pl = torchtraj.Planner(default_planner().robot, n_steps=6, settings=torchtraj.SCOSettings(max_iter=3),
                           adjoint=torchtraj.AdjointSettings(unconverged="adjoint"), newton_polish=False)
    W = torch.randn(6, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(1))

    def grad(between=None):
        s = start.clone().requires_grad_(True)
        res = pl(s, goal, world)
        if between is not None:
            between()
        (W * res.traj[0]).sum().backward()
        return s.grad

    def race():
        with torch.no_grad():
            pl(start, goal, world)
        assert not pl.collision.model.exact_sweep

    ref = grad()
    assert ref.abs().max() > 0
    assert torch.equal(grad(race), ref)
    assert not pl.collision.model.exact_sweep  # the racing call's mode is back after the backward
    capture = adj._capture_sweep_modes
    monkeypatch.setattr(adj, "_capture_sweep_modes", lambda terms: tuple((m, False) for m, _ in capture(terms)))
    assert not torch.allclose(grad(race), ref, rtol=1e-9, atol=0)


def test_newton_polish_reaches_a_kkt_point_at_default_settings():
    """At `Planner(robot)` defaults (TrajOpt's SCO tolerances) the SCO stops where its model stops
    improving, not at a KKT point; the planner's Newton polish takes the kept solution to one (to
    round-off), and the gradient changes accordingly."""
    start, goal, world = mbm_case("table_under_pick")
    out = {}
    for polish in (False, True):
        pl = torchtraj.Planner(default_planner().robot, learn_weights=True, newton_polish=polish)
        s = start.clone().requires_grad_(True)
        res = pl(s, goal, world)
        (_loss(pl.n_steps)(res.traj)).backward()
        out[polish] = (res, s.grad)
    (r0, g0), (r1, g1) = out[False], out[True]
    assert not bool(r0.polished.any()) and bool(r1.polished.all())
    assert float(r0.kkt_residual[0]) > 1e-6  # the SCO's stopping point (measured 2.8e-3)
    # ... whose gradient is not the exact derivative, and says so (it said OK before)
    assert int(r0.backward_status[0]) == GradientStatus.APPROXIMATE
    assert float(r1.kkt_residual[0]) < 1e-10
    assert int(r1.backward_status[0]) == GradientStatus.OK
    assert float((r1.traj - r0.traj).detach().abs().max()) < 1e-2  # the same local solution
    assert float((g1 - g0).norm() / g1.norm()) > 1e-6  # and a different (the exact) gradient


def test_warm_resolve_at_the_defaults_reaches_the_perturbed_optimum():
    """`Planner(robot)` at its defaults (TrajOpt's SCO tolerances, no FD settings): a converging
    re-solve (``search="converge"``, no grad), warm-started at the differentiated call's solution,
    of a problem whose start / joint goal / obstacle position moved by 1e-6, moves the solution by
    the derivative times the perturbation, to 1e-3 relative (measured: about 1e-9). Without the
    Newton polish the re-solve stops at once (the SCO's model sees no improvement above its
    tolerance) and the difference is wrong."""
    import dataclasses

    robot = default_planner().robot
    start, goal, world = mbm_case("table_under_pick")
    loss = _loss(12)
    leaves = [start.clone().requires_grad_(True), goal.clone().requires_grad_(True),
              world.position.clone().requires_grad_(True)]
    pl = torchtraj.Planner(robot)
    res = pl(leaves[0], leaves[1], dataclasses.replace(world, position=leaves[2]))
    assert int(res.gradient[0]) == GradientStatus.OK and bool(res.polished[0])
    grads = torch.autograd.grad(loss(res.traj), leaves)
    traj0 = res.traj.detach()
    gen = torch.Generator().manual_seed(5)
    eps = 1e-6
    for polish in (True, False):
        warm = torchtraj.Planner(robot, search="converge", newton_polish=polish)
        for k, grad in enumerate(grads):
            v = torch.randn(grad.shape, generator=gen, dtype=torch.float64)
            args = [start, goal, world.position]
            args[k] = args[k] + eps * v
            with torch.no_grad():
                r = warm(args[0], args[1], dataclasses.replace(world, position=args[2]), init=traj0)
            moved = float(loss(r.traj) - loss(traj0)) / eps
            predicted = float((grad * v).sum())
            if polish:
                assert bool(r.polished[0]) and float(r.kkt_residual[0]) < 1e-10
                assert abs(moved - predicted) <= 1e-3 * abs(predicted), (k, moved, predicted)
            else:
                assert abs(moved - predicted) > 1e-3 * abs(predicted), (k, moved, predicted)


def _race_then_converge_case():
    """bookshelf_tall, problem number 5 (index 2): TrajOpt's converging loop from the straight
    line ends at the penalty limit (the differentiated call before it raced: PlanResult.success
    False, NOT_CONVERGED, zero gradient); the race finds a valid point."""
    return mbm_case("bookshelf_tall", 2)


def test_differentiated_call_plans_like_a_plain_call():
    """A differentiated default call races like a plain one (same success), then continues from
    its valid point to a KKT point (TrajOpt's converging loop, the polish): converged, polished
    to round-off, still valid, and an exact gradient (OK, or WEAKLY_ACTIVE where a row sits on
    its boundary with a zero multiplier: measured WEAKLY_ACTIVE alone, OK in the batch of
    benchmarks/backward.py --status-counts 3; NOT_CONVERGED before, the converging loop from the
    straight line ending at the penalty limit)."""
    from torchtraj.planner import KKT_TOL

    start, goal, world = _race_then_converge_case()
    pl = torchtraj.Planner(default_planner().robot)
    with torch.no_grad():
        plain = pl(start, goal, world)
    res = pl(start.clone().requires_grad_(True), goal, world)
    assert bool(plain.success[0]) and bool(res.success[0])
    assert int(res.status[0]) == torchtraj.Status.CONVERGED
    assert bool(res.polished[0]) and float(res.kkt_residual[0]) <= KKT_TOL
    assert int(res.gradient[0]) in (GradientStatus.OK, GradientStatus.WEAKLY_ACTIVE)
    assert res.validation.valid.all()


@pytest.mark.slow
def test_gradient_after_the_race_matches_finite_differences():
    """The point a differentiated call reaches after its race is a KKT point whose gradient
    (start, obstacle position) agrees with central differences of converging re-solves warm-
    started there (`check_gradients`, steps 1e-4 and 1e-5). WEAKLY_ACTIVE here (a row on its
    boundary with a zero multiplier): the one-sided derivatives agree where the row stays off."""
    start, goal, world = _race_then_converge_case()
    pl = default_planner()
    rep = check_gradients(pl, start, goal, world, inputs=["start", "world.position"], loss=_loss(pl.n_steps),
                          eps=1e-4, directions=1, rtol=RTOL)
    assert int(rep.gradient[0]) in (GradientStatus.OK, GradientStatus.WEAKLY_ACTIVE), rep.summary()
    assert not any(rep.nonsmooth.values()) and rep.ok, rep.summary()


# ---------------------------------------------------------------- relaxed end-segment rows
def _goal_beside_a_ball(clearance: float, behind: float | None = None):
    """The Panda's straight line from READY swinging its base joint, ending with the hand
    ``clearance`` (m, sphere model) from a ball: ahead of the hand along its motion (the sweep
    approaches the ball up to the goal), or, with ``behind``, beside the path ``behind`` m before
    the goal (the sweep passes closest there, closer than at the goal)."""
    from tests.helpers.problems import READY, panda64

    from torchtraj import World
    from torchtraj.optim.problem import Problem

    robot = panda64()
    start = torch.tensor([READY], dtype=torch.float64)
    goal = start.clone()
    goal[0, 0] += 0.6
    hand = robot.link_index("panda_hand")
    p_goal = robot.link_poses(goal)[0, hand, :3, 3]
    before = goal.clone()
    before[0, 0] -= 0.02
    ahead = p_goal - robot.link_poses(before)[0, hand, :3, 3]
    ahead = ahead / ahead.norm()
    side = torch.linalg.cross(ahead, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    pl = torchtraj.Planner(robot)
    coll = pl.collision
    radius = 0.05

    base, move = (0.0 * ahead, ahead) if behind is None else (-behind * ahead, side)

    def world_at(d):
        centre = p_goal + base + d * move
        return World.from_obstacles([{"kind": "sphere", "size": [radius], "position": centre.tolist()}],
                                    dtype=torch.float64)

    def end_clearance(d):
        rows = coll.model.rows(goal[:, None], world_at(d), 1.0, continuous=False, self_collision=False)
        return float(rows.sd[rows.link == hand].min()) if bool((rows.link == hand).any()) else float(rows.sd.min())

    lo, hi = 0.0, 0.5  # the offset giving that clearance (bisection: monotone in d)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if end_clearance(mid) < clearance else (lo, mid)
    world = world_at(hi)
    problem = Problem(robot, start, goal, None, world, pl.n_steps)
    return coll, problem, problem.straight_line()


def test_relaxed_end_row_is_inactive_where_the_sweep_is_closest_at_the_goal():
    """A last-segment row relaxed to the goal pose's clearance asks ``cap - sd_swept <= 0``; on the
    sub-segment that ends at the goal the swept minimum is at most the goal's own distance, so
    without a slack the row is 0 exactly where the sweep's closest point is the goal (a row with a
    zero Jacobian on the free waypoints: a zero row of the KKT system, no KKT point to polish to;
    measured on MBM cage 3: APPROXIMATE). With `Collision.end_slack` it is inactive there: its
    value is ``-end_slack``, outside the backward's activity tolerance (1e-6) at a KKT point."""
    coll, problem, traj = _goal_beside_a_ball(0.004)
    rows = coll.linearize(traj, problem)
    Rd = 0 if rows.discrete is None else len(rows.discrete)
    cont = rows.continuous
    k = rows.key[Rd:] - Rd
    T = traj.shape[1]
    at_goal = (rows.end_index[Rd:] >= 0) & (cont.time[k] == (T - 1) * coll.substeps - 1) & (cont.alpha[k] <= 0)
    assert bool(at_goal.any())
    v = rows.value[Rd:][at_goal]
    torch.testing.assert_close(v, torch.full_like(v, -coll.end_slack), rtol=0, atol=1e-12)
    assert float(v.max()) < -1e-6  # inactive at the activity tolerance of a KKT point
    # its Jacobian on the free waypoint q_{T-2} is 0: the row could only be a degenerate active one
    assert float(rows.jac[Rd:][at_goal][:, 0].abs().max()) < 1e-12
    torch.testing.assert_close(coll.row_values(traj, problem, rows), rows.value, rtol=0, atol=1e-12)


def test_relaxed_end_row_is_regular_where_the_sweep_dips_before_the_goal():
    """Where the sweep passes closer than the goal pose just before it, the relaxed row's value
    is the dip less `end_slack` and its Jacobian on q_{T-2} is not 0 (a regular row), and
    `row_values` recomputes it (the margin at the moved goal: the cap moves with it)."""
    coll, problem, traj = _goal_beside_a_ball(0.004, behind=0.005)
    rows = coll.linearize(traj, problem)
    Rd = 0 if rows.discrete is None else len(rows.discrete)
    cont = rows.continuous
    k = rows.key[Rd:] - Rd
    relaxed = rows.end_index[Rd:] >= 0
    dip = relaxed & (cont.alpha[k] > 0) & (rows.time[Rd:, 0] == traj.shape[1] - 2)
    assert bool(dip.any())
    cap = rows.end_rows.sd[rows.end_index[Rd:][dip]]
    torch.testing.assert_close(rows.value[Rd:][dip], cap - coll.end_slack - cont.sd[k[dip]], rtol=0, atol=1e-12)
    assert float(rows.jac[Rd:][dip][:, 0].norm(dim=-1).min()) > 0
    torch.testing.assert_close(coll.row_values(traj, problem, rows), rows.value, rtol=0, atol=1e-12)
    # the dip is deeper than the slack here: a violated row the SCO can act on
    assert bool((rows.value[Rd:][dip] > 0).any())


@pytest.mark.slow
def test_gradient_with_the_goal_pose_within_d_safe_matches_finite_differences():
    """The goal pose 4 mm from a ball (below d_safe: the last segment's rows are relaxed to that
    clearance) and the straight line dipping below it just before the goal: at the default
    planner the adjoint agrees with central differences of re-solves (steps 1e-4 and 1e-5) to
    1e-6 for the start and the goal (measured 2.3e-8 and 1.7e-8 relative, status OK; the ball's
    position is not smooth at step 1e-4 here, 1.6e-4 against 5e-8 at 1e-5, and is reported so)."""
    coll, problem, _ = _goal_beside_a_ball(0.004, behind=0.005)
    pl = default_planner()
    rep = check_gradients(pl, problem.start, problem.goal, problem.world, inputs=["start", "goal", "world.position"],
                          loss=_loss(pl.n_steps), eps=1e-4, directions=1, rtol=RTOL)
    assert int(rep.gradient[0]) == GradientStatus.OK, rep.summary()
    assert not rep.nonsmooth["start"] and not rep.nonsmooth["goal"], rep.summary()
    assert rep.ok, rep.summary()


# ---------------------------------------------------------------- self-collision and first-segment rows
def _active_rows(pl, res):
    """(self, obstacle, relaxed first-segment) counts of the collision rows active at the solution
    (value within 1e-6 of its boundary, multiplier above 1e-6)."""
    terms = list(pl.smoothness) + [pl.collision]
    i = terms.index(pl.collision)
    rows, lam = res.sco.rows[i], res.sco.multipliers[i]
    Rd = 0 if rows.discrete is None else len(rows.discrete)
    other = torch.cat([t.other for t in (rows.discrete, rows.continuous) if t is not None])[rows.key]
    act = (rows.value > -1e-6) & (lam > 1e-6)
    first = act & (rows.time[:, 0] == 0) & (rows.end_index[rows.key] >= 0) & (rows.key >= Rd)
    return int((act & (other < 0)).sum()), int((act & (other >= 0)).sum()), int(first.sum())


@pytest.mark.slow
@pytest.mark.parametrize("case, row", [
    # the arm's straight line runs into itself (`self_contact_problem`) and a ball sits beside the
    # elbow: two self rows and a ball row active; measured 6.7e-9, 3.6e-7 and 9.0e-8 relative, ~18 s
    (self_contact_problem, "self"),
    # MotionBenchMaker table_under_pick 11: the start pose is 6.5 mm inside the table's cover (below
    # d_safe), so the first segment's rows are relaxed to its clearance (`Collision._endpoint_caps`),
    # one of them active, with obstacle rows elsewhere; measured 2.4e-9, 1.6e-9, 5.3e-8, ~26 s
    (lambda robot: mbm_case("table_under_pick", 11), "first_segment"),
], ids=["self_contact", "table_under_pick_11"])
def test_gradient_with_an_active_row_of_a_kind_matches_finite_differences(case, row):
    """At the default planner's solution a row of the given kind (self-collision, or a relaxed
    first-segment row) and an obstacle row are active (asserted, so the check covers them), and the
    adjoint agrees with central differences of re-solves (steps 1e-4 and 1e-5) to 1e-6 for the
    start (which also moves a relaxed first-segment margin), the goal and an obstacle's position,
    status OK."""
    pl = default_planner()
    start, goal, world = case(pl.robot)
    res = pl(start.clone().requires_grad_(True), goal, world)
    n_self, n_obst, n_first = _active_rows(pl, res)
    assert n_obst > 0 and {"self": n_self, "first_segment": n_first}[row] > 0, (n_self, n_obst, n_first)
    rep = check_gradients(pl, start, goal, world, inputs=["start", "goal", "world.position"],
                          loss=_loss(pl.n_steps), eps=1e-4, directions=1, rtol=RTOL)
    assert int(rep.gradient[0]) == GradientStatus.OK, rep.summary()
    assert not any(rep.nonsmooth.values()) and rep.ok, rep.summary()
    assert all(a.abs().max() > 1e-3 for a in rep.analytic.values()), rep.summary()
