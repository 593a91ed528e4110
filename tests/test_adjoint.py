"""Gradients through the planner (torchtraj._backward.adjoint): finite differences of re-solves, unroll,
the two KKT solvers, torch.autograd.gradcheck, the degenerate-case policy, batch isolation."""
from __future__ import annotations

import pytest
import torch
from tests.helpers.adjoint import loss_weights, make_inputs, make_planner, tight_settings, with_obstacle

from torchtraj._backward.active_set import classify_rows
from torchtraj._backward.adjoint import AdjointSettings, GradientStatus, differentiable_traj, gradient_report
from torchtraj._backward.gradcheck import check_gradients
from torchtraj._backward.kkt import band_from_dense, dense_from_band, solve_banded, solve_dense
from torchtraj.optim.problem import PoseTarget, Problem
from torchtraj.optim.sco import Status
from torchtraj.optim.terms import AutogradTerm, JointAcceleration, JointGoalCost, JointVelocity, Rows, Term, UserTerm

T = 8
RTOL = 1e-4
INPUTS = ["start", "goal", "world.position", "world.size", "smoothness.0.log_weight", "terms.1.fn.height"]


@pytest.fixture(scope="module")
def planner():
    return make_planner(T)


def _collision_active(res) -> bool:
    """At least one collision row active with a positive multiplier at the solution."""
    rows, lam = res.sco.rows[1], res.sco.multipliers[1]
    return bool(((rows.value.abs() < 1e-8) & (lam > 1e-3)).any())


@pytest.fixture(scope="module")
def fd_report(planner):
    """One analytic solve and backward; central differences along one random direction per input."""
    start, goal, world = make_inputs()
    W = loss_weights(T)
    return check_gradients(planner, start, goal, world, inputs=INPUTS, loss=lambda traj: (W * traj[0]).sum(),
                           eps=1e-5, directions=1, rtol=RTOL)


@pytest.mark.parametrize("name", INPUTS)
def test_gradient_matches_finite_differences(fd_report, name):
    assert fd_report.gradient is not None and int(fd_report.gradient[0]) == GradientStatus.OK
    assert fd_report.rel_error[name] <= RTOL, fd_report.summary()
    assert fd_report.analytic[name].abs().max() > 1e-4  # a gradient that is really there


@pytest.mark.slow
@pytest.mark.parametrize("name", INPUTS)
def test_gradient_matches_finite_differences_every_coordinate(planner, name):
    start, goal, world = make_inputs()
    W = loss_weights(T)
    report = check_gradients(planner, start, goal, world, inputs=[name], loss=lambda traj: (W * traj[0]).sum(),
                             eps=1e-5, rtol=RTOL)
    assert report.ok, report.summary()


def test_collision_is_active_at_the_solution(planner):
    start, goal, world = make_inputs()
    res = planner(start.requires_grad_(True), goal, world)
    assert int(res.status[0]) == 0 and _collision_active(res)
    straight = torch.linspace(0, 1, T, dtype=torch.float64)[:, None] * (goal - start.detach()) + start.detach()
    assert (res.traj[0] - straight).abs().max() > 0.05  # the arm was pushed away from the straight line


def test_adjoint_matches_unroll():
    grads = {}
    for mode in ("adjoint", "unroll"):
        pl = make_planner(T, backward=mode)
        start, goal, world = make_inputs()
        pos = world.position.clone().requires_grad_(True)
        start.requires_grad_(True)
        res = pl(start, goal, with_obstacle(world, position=pos))
        (loss_weights(T) * res.traj[0]).sum().backward()
        grads[mode] = torch.cat([start.grad[0], pos.grad.reshape(-1), pl.smoothness[0].log_weight.grad])
    rel = (grads["adjoint"] - grads["unroll"]).norm() / grads["adjoint"].norm()
    assert rel < RTOL


def test_dense_and_banded_solvers_agree():
    """Both KKT solvers on the same SCO solution (the planner's own run for "banded")."""
    n_steps = 12  # F = 10 free waypoints > 2b + 1 = 3: the costate sweep applies
    pl = make_planner(n_steps)
    pl.adjoint_settings = AdjointSettings(solver="banded")
    start, goal, world = make_inputs()
    start.requires_grad_(True)
    size = world.size.clone().requires_grad_(True)
    world = with_obstacle(world, size=size)
    res = pl(start, goal, world)
    assert _collision_active(res)
    W = loss_weights(n_steps)
    grads = {}
    for solver in ("banded", "dense"):
        if solver == "banded":
            traj = res.traj
        else:
            theta = Problem(pl.robot, start, goal, None, world, n_steps)
            terms = list(pl.smoothness) + list(pl.terms)
            traj, _ = differentiable_traj(theta, terms, res.sco, torch.tensor([0]), pl.settings,
                                          adjoint=AdjointSettings(solver="dense"))
        gs = torch.autograd.grad((W * traj[0]).sum(), [start, size, pl.smoothness[0].log_weight])
        grads[solver] = torch.cat([g.reshape(-1) for g in gs])
    assert torch.allclose(grads["dense"], grads["banded"], rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("b,F,M", [(1, 9, 6), (2, 11, 8), (3, 10, 4), (1, 7, 0)])
@pytest.mark.parametrize("duplicate", [False, True])
def test_kkt_solvers_agree_on_random_systems(b, F, M, duplicate):
    g = torch.Generator().manual_seed(F + b)
    P, n = 3, 3
    N = F * n
    A = torch.randn(P, N, N, generator=g, dtype=torch.float64)
    band = band_from_dense(A + A.transpose(1, 2), F, n, b)  # symmetric, indefinite, bandwidth b
    H = dense_from_band(band)
    row_time = torch.randint(0, F, (P, M), generator=g)
    J = torch.zeros(P, M, F, n, dtype=torch.float64)
    for p in range(P):
        for i in range(M):
            t = int(row_time[p, i])
            J[p, i, max(0, t - b): t + 1] = torch.randn(t + 1 - max(0, t - b), n, generator=g, dtype=torch.float64)
    if duplicate and M >= 2:
        J[0, 1], row_time[0, 1] = J[0, 0], row_time[0, 0]
    J = J.reshape(P, M, N)
    mask = torch.ones(P, M, dtype=torch.bool)
    if M:
        mask[1, M // 2:] = False
    r = torch.randn(P, N, generator=g, dtype=torch.float64)
    w1, y1, f1 = solve_dense(H, J, mask, r)
    w2, y2, f2 = solve_banded(band, J, mask, row_time, r)
    assert torch.allclose(w1, w2, atol=1e-9) and torch.allclose(y1, y2, atol=1e-9)
    assert torch.equal(f1, f2) and bool(f1[0]) == (duplicate and M >= 2)
    Jm = J * mask[..., None]
    assert (H @ w1[..., None] + Jm.transpose(1, 2) @ y1[..., None] - r[..., None]).abs().max() < 1e-9
    assert M == 0 or (Jm @ w1[..., None]).abs().max() < 1e-9


def test_torch_gradcheck_on_a_tiny_problem():
    n_steps = 6  # (at 5 two spheres of one finger touch the margin together: a kink of the sphere rows' min)
    pl = make_planner(n_steps, user_term=False)
    start, goal, world = make_inputs()
    W = loss_weights(n_steps)

    def f(s, pos):
        res = pl(s, goal, with_obstacle(world, position=pos))
        assert _collision_active(res)
        return (W * res.traj).sum((1, 2))

    assert torch.autograd.gradcheck(f, (start.clone().requires_grad_(True), world.position.clone().requires_grad_(True)),
                                    eps=1e-6, atol=1e-5, rtol=1e-4)


def test_batch_isolation_and_failed_problems():
    """Problem 1 starts inside the obstacle (INVALID): zero gradient, no NaN, the others
    unchanged against solving them alone; a shared parameter's gradient is the sum."""
    pl = make_planner(T)
    start, goal, world = make_inputs(3)
    start[1] = torch.tensor([1.3, 0.4, 0.0, -1.3, 0.0, 1.6, 0.785], dtype=torch.float64)
    pos = world.position.clone().repeat(3, 1, 1)
    pos[1, 0] = pl.robot.link_poses(start[1])[pl.robot.link_index("panda_hand"), :3, 3]  # the hand inside it
    pos[2, 0, 2] += 0.01
    world3 = with_obstacle(world.expand(3), position=pos.clone().requires_grad_(True))
    s3 = start.clone().requires_grad_(True)
    W = loss_weights(T)
    res = pl(s3, goal, world3)
    (W * res.traj).sum().backward()
    assert int(res.gradient[1]) == GradientStatus.INVALID and int(res.gradient[0]) == GradientStatus.OK
    assert torch.isfinite(s3.grad).all() and torch.isfinite(world3.position.grad).all()
    assert s3.grad[1].abs().max() == 0 and world3.position.grad[1].abs().max() == 0
    shared = pl.smoothness[0].log_weight.grad.clone()
    total = torch.zeros_like(shared)
    for b in (0, 2):
        pl.zero_grad()
        sb = start[b: b + 1].clone().requires_grad_(True)
        pb = pos[b: b + 1].clone().requires_grad_(True)
        rb = pl(sb, goal[b: b + 1], with_obstacle(world, position=pb))
        (W * rb.traj[0]).sum().backward()
        assert torch.allclose(s3.grad[b], sb.grad[0], rtol=1e-8, atol=1e-10)
        assert torch.allclose(world3.position.grad[b], pb.grad[0], rtol=1e-8, atol=1e-10)
        total += pl.smoothness[0].log_weight.grad
    assert torch.allclose(shared, total, rtol=1e-8, atol=1e-10)


def test_unconverged_problem_gets_zero_gradient():
    pl = make_planner(T, settings=tight_settings(max_iter=2))
    pl.newton_polish = False  # the polish would finish this feasible point to a KKT point (below)
    start, goal, world = make_inputs()
    start.requires_grad_(True)
    res = pl(start, goal, world)
    (loss_weights(T) * res.traj[0]).sum().backward()
    assert int(res.gradient[0]) == GradientStatus.NOT_CONVERGED
    assert start.grad.abs().max() == 0 and pl.smoothness[0].log_weight.grad.abs().max() == 0
    pl.zero_grad()
    pl.adjoint_settings = AdjointSettings(unconverged="adjoint")  # opt in: differentiate anyway
    start.grad = None
    res = pl(start, goal, world)
    (loss_weights(T) * res.traj[0]).sum().backward()
    assert torch.isfinite(start.grad).all() and start.grad.abs().max() > 0


@pytest.mark.parametrize("search,stopped", [("converge", Status.ITERATION_LIMIT), ("auto", Status.FEASIBLE)])
@pytest.mark.parametrize("max_iter", [1, 2])
def test_polish_finishes_a_feasible_iteration_limited_point(max_iter, search, stopped):
    """A feasible point stopped by the iteration limit is Newton-polished; where the polish reaches
    a KKT point (KKT_TOL), that point is returned and differentiated exactly (OK, against finite
    differences of converged re-solves); PlanResult.status still says where the SCO stopped
    (ITERATION_LIMIT converging; FEASIBLE for the race of a default differentiated call, whose
    converging continuation the same limit stopped)."""
    pl = make_planner(T, settings=tight_settings(max_iter=max_iter))
    pl.search = search
    start, goal, world = make_inputs()
    s = start.clone().requires_grad_(True)
    res = pl(s, goal, world)
    assert int(res.status[0]) == stopped and bool(res.polished[0])
    assert float(res.kkt_residual[0]) <= 1e-9 and int(res.gradient[0]) == GradientStatus.OK
    (loss_weights(T) * res.traj[0]).sum().backward()
    full = make_planner(T)
    s_full = start.clone().requires_grad_(True)
    ref = full(s_full, goal, world)
    (loss_weights(T) * ref.traj[0]).sum().backward()
    # the same KKT point as the converged solve, so the same gradient (which the finite-difference
    # tests above check against re-solves)
    assert torch.allclose(res.traj.detach(), ref.traj.detach(), atol=1e-7)
    assert torch.allclose(s.grad, s_full.grad, rtol=1e-6, atol=1e-9)


class _NaNDerivative(AutogradTerm):
    """A cost whose torch code (`row_values`, what the backward pass differentiates) has a NaN
    derivative in problem 1 only; the solver's own linearization is clean."""

    def __init__(self):
        super().__init__("cost")

    def residuals(self, traj, problem):
        return 0.1 * traj[:, 1, :1]  # (B, 1)

    def row_values(self, traj, problem, rows):
        r = self.residuals(traj, problem)  # (B, 1)
        q1 = traj[1:2, 1, :1]
        r1 = r[1:2] + torch.sqrt((q1 - q1.detach()) ** 2)  # value unchanged, d/dq = 0/0
        return torch.cat([r[:1], r1, r[2:]]).reshape(-1)[rows.key]


def test_nonfinite_derivative_is_isolated():
    pl = make_planner(T)
    pl.terms.append(_NaNDerivative())
    start, goal, world = make_inputs(2)
    s = start.clone().requires_grad_(True)
    res = pl(s, goal, world)
    before = res.gradient.clone()
    assert res.gradient_report.status is None  # filled by the backward
    (loss_weights(T) * res.traj).sum().backward()
    # the backward's findings go to the report; the status tensor the user holds is never rewritten
    assert torch.equal(res.gradient, before) and int(res.gradient[1]) == GradientStatus.OK
    assert res.backward_status.tolist() == [int(GradientStatus.OK), int(GradientStatus.NONFINITE)]
    assert res.gradient_report.backward_calls == 1
    assert torch.isfinite(s.grad).all() and s.grad[1].abs().max() == 0 and s.grad[0].abs().max() > 0
    assert all(torch.isfinite(p.grad).all() for p in pl.parameters() if p.grad is not None)


def _rows(values):
    v = torch.tensor(values, dtype=torch.float64)
    R = v.numel()
    return Rows(torch.zeros(R, dtype=torch.long), v, torch.zeros(R, 1, dtype=torch.long), torch.ones(R, 1, 1),
                torch.arange(R))


@pytest.mark.parametrize("kind", ["ineq", "eq"])
def test_row_classes(kind):
    class _T(AutogradTerm):
        def __init__(self):
            super().__init__(kind)

        def residuals(self, traj, problem):
            return traj[:, 0]

    rows = _rows([0.0, 0.0, -1e-3, 1e-3, 1e-9])
    lam = torch.tensor([0.5, 0.0, 0.2, 2.0, 1e-9], dtype=torch.float64)
    c = classify_rows([_T()], [rows], [lam], active_tol=1e-6, multiplier_tol=1e-7)
    if kind == "ineq":
        assert c.active[0].tolist() == [True, False, True, False, False]  # a positive multiplier binds
        assert c.weak[0].tolist() == [False, True, False, False, True]
        assert c.lam[0].tolist() == [0.5, 0.0, 0.2, 2.0, 0.0]  # violated rows keep their slope
    else:
        assert c.active[0].tolist() == [True, True, False, False, True]
        assert not c.weak[0].any() and c.lam[0].tolist() == lam.tolist()


def test_settings_are_checked():
    with pytest.raises(ValueError, match="solver"):
        AdjointSettings(solver="cholesky")
    with pytest.raises(ValueError, match="unconverged"):
        AdjointSettings(unconverged="maybe")


@pytest.mark.parametrize("offset", [0.0, 0.1])
def test_pose_goal_gradients(offset):
    """A PoseTarget goal (position and quaternion of the hand; the last waypoint is free). The SCO
    alone stops at its iteration limit here (its l1 steps crawl along the arm's self-motion); the
    Newton polish finishes the feasible point to a KKT point, which the adjoint differentiates
    (NOT_CONVERGED before the polish took iteration-limited points)."""
    pl = make_planner(T, user_term=False)
    start, goal, world = make_inputs()
    goal = goal + offset * torch.tensor([1.0, -1, 1, -1, 1, -1, 1], dtype=goal.dtype)[: goal.shape[-1]]
    pose = pl.robot.link_poses(goal)[0, pl.robot.link_index("panda_hand")]  # (4, 4)
    R = pose[:3, :3]
    w = torch.sqrt(1 + R.trace()) / 2
    quat = torch.stack([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])
    target = PoseTarget("panda_hand", pose[:3, 3][None].clone(), quat[None].clone())
    W = loss_weights(T)
    report = check_gradients(pl, start, target, world, inputs=["goal.position", "goal.quaternion"],
                             loss=lambda traj: (W * traj[0]).sum(), eps=1e-5, directions=1, rtol=RTOL)
    assert int(report.gradient[0]) == GradientStatus.OK
    assert report.ok, report.summary()


def test_backward_outcome_goes_to_a_report_not_the_users_tensor():
    """With a `GradientReport`, the status the forward returned is never rewritten; the report
    holds the backward's findings (NONFINITE for problem 1 here)."""
    pl = make_planner(T)
    pl.terms.append(_NaNDerivative())
    start, goal, world = make_inputs(2)
    s = start.clone().requires_grad_(True)
    with torch.no_grad():
        res = pl(start, goal, world)
    theta = Problem(pl.robot, s, goal, None, world.expand(2), T)
    terms = list(pl.smoothness) + list(pl.terms)
    report = gradient_report()
    traj, status = differentiable_traj(theta, terms, res.sco, torch.arange(2), pl.settings, report=report)
    before = status.clone()
    assert report.status is None and torch.equal(report.final, before)
    (loss_weights(T) * traj).sum().backward()
    assert torch.equal(status, before)  # untouched
    assert report.backward_calls == 1
    assert report.status.tolist() == [int(GradientStatus.OK), int(GradientStatus.NONFINITE)]


@pytest.mark.parametrize("kind", ["cost"])
def test_term_coeff_is_honoured(kind):
    """A user term's coeff changes the solution (cost: coeff * sum r^2; ineq: the l1 weight), and the
    gradient stays right: finite differences of re-solves at coeff = 100 (fails when a coeff is ignored)."""
    robot = make_planner(T).robot
    hand = robot.link_index("panda_hand")

    def height(traj, problem):  # (B, T-2) hand height above 0.3 m at the middle waypoints
        return robot.link_poses(traj[:, 1:-1])[..., hand, 2, 3] - 0.3

    def fn(traj, problem):
        return height(traj, problem) if kind == "cost" else -height(traj, problem) - 0.1  # ineq: z >= 0.4

    start, goal, world = make_inputs()
    out = []
    # (an exact l1 penalty is exact above the multiplier: the ineq's weight matters below it)
    for coeff in ((1.0, 100.0) if kind == "cost" else (1e-3, 1.0)):
        extra = UserTerm(fn, kind=kind, coeff=coeff, constraint=False)
        pl = make_planner(T, user_term=False, extra_terms=[extra])
        with torch.no_grad():
            out.append(pl(start, goal, world).traj)
    assert (out[0] - out[1]).abs().max() > 1e-3  # the coeff moved the solution
    if kind == "cost":
        W = loss_weights(T)
        extra = UserTerm(fn, kind=kind, coeff=100.0)
        pl = make_planner(T, user_term=False, extra_terms=[extra])
        # one converging start: the race's valid point here is a seed that needed no step, and
        # the optimum TrajOpt's loop converges to from it fails the exact validator, so the
        # default call keeps the valid point and says NOT_CONVERGED (zero gradient); the coeff's
        # gradient is checked at the converged point
        pl.search = "converge"
        rep = check_gradients(pl, start, goal, world, inputs=["start"], loss=lambda traj: (W * traj[0]).sum(),
                              eps=1e-5, directions=1, rtol=RTOL)
        assert rep.ok, rep.summary()


def test_rows_key_is_one_type_and_terms_follow_the_contract():
    with pytest.raises(TypeError, match="Rows.key"):
        Rows(torch.zeros(1, dtype=torch.long), torch.zeros(1), torch.zeros(1, 1, dtype=torch.long),
             torch.zeros(1, 1, 1), key=[0])
    with pytest.raises(TypeError, match="abstract"):
        Term("cost")  # two methods to implement (or AutogradTerm's one)
    goal = JointGoalCost(goal=torch.zeros(7, dtype=torch.float64))
    assert "goal" in dict(goal.named_buffers()) and goal.to(torch.float32).goal.dtype == torch.float32


def test_smoothness_with_an_empty_batch():
    for term in (JointVelocity(1.0, n=7), JointAcceleration(1.0, n=7)):
        rows = term.linearize(torch.zeros(0, T, 7, dtype=torch.float64), None)
        assert len(rows) == 0 and rows.jac.shape[1:] == (term.order + 1, 7)
        assert term.residuals(torch.zeros(0, T, 7, dtype=torch.float64), None).shape == (0, (T - term.order) * 7)


def _smooth_problem(noise: float):
    """A 7-joint problem with joint-velocity smoothness only, its trajectory perturbed by ``noise``."""
    from tests.helpers.problems import panda64

    robot = panda64()
    start = torch.zeros(1, 7, dtype=torch.float64)
    goal = torch.full((1, 7), 0.5, dtype=torch.float64)
    problem = Problem(robot, start, goal, None, None, T)
    s = torch.linspace(0, 1, T, dtype=torch.float64)[None, :, None]
    traj = start[:, None] + s * (goal - start)[:, None]
    bump = noise * torch.randn(1, T, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    bump[:, 0] = bump[:, -1] = 0.0
    terms = [JointVelocity(1.0, n=7)]
    traj = traj + bump
    rows = [t.linearize(traj, problem) for t in terms]
    return problem, terms, traj, rows


def test_a_diverging_newton_round_stops_before_building_more_matrices(monkeypatch):
    """A Newton round whose KKT residual is above max(DIVERGED · its start's, 1) stops there, builds
    no further KKT matrix, and its point is not called consistent (it is not kept). Fails without
    the stop: the round builds its matrix and reaches a consistent point."""
    import torchtraj._backward.polish as polish_mod

    problem, terms, traj, rows = _smooth_problem(0.3)
    builds = []
    real = polish_mod.build_kkt
    monkeypatch.setattr(polish_mod, "build_kkt", lambda *a, **k: builds.append(1) or real(*a, **k))
    use = torch.ones(1, dtype=torch.bool)
    mult = [torch.zeros(len(rows[0]), dtype=torch.float64)]
    out = polish_mod.polish(problem, terms, traj, rows, mult, use)
    assert float(out.residual0[0]) > 1.0 and float(out.residual[0]) < 1e-12 and bool(out.consistent[0])
    assert builds  # the quadratic cost: one Newton step
    builds.clear()
    monkeypatch.setattr(polish_mod, "DIVERGED", 1e-3)  # the start itself is then "diverged"
    out = polish_mod.polish(problem, terms, traj, rows, mult, use)
    assert not builds and not bool(out.consistent[0])
    assert torch.equal(out.traj, traj)


class _LineTerm:
    """Rows ``v_i = x[0, 1, 0] - c_i`` (inequalities) of a 3-waypoint, 1-joint trajectory."""

    kind = "ineq"

    def __init__(self, c):
        self.c = torch.tensor(c, dtype=torch.float64)

    def row_values(self, traj, problem, rows):
        return traj[0, 1, 0] - self.c


class _LineProblem:
    def free_part(self, x):
        return x[:, 1:2]

    def assemble(self, free):
        z = free.new_zeros(free.shape[0], 1, free.shape[2])
        return torch.cat([z, free, z], 1)


def test_the_active_set_step_stops_at_the_first_change():
    """`_step_to_first_change`: from x = 0 toward the Newton point x = 1 of the set {row 2}, the
    active row 2, whose multiplier goes 1 -> -3, leaves at α = 1/4, before row 0 (value -0.3 -> 0.7)
    would enter at 0.3; only the row at the first change changes class. Without that drop, row 0
    enters at its crossing and row 1 (-0.6 -> 0.4) stays out."""
    from torchtraj._backward.active_set import RowClasses
    from torchtraj._backward.polish import _step_to_first_change

    problem, term = _LineProblem(), _LineTerm([0.3, 0.6, -5.0])
    rows = type("R", (), {"batch": torch.zeros(3, dtype=torch.long), "__len__": lambda self: 3})()
    x0 = torch.zeros(1, 3, 1, dtype=torch.float64)
    x1 = x0.clone()
    x1[0, 1, 0] = 1.0
    act = torch.tensor([False, False, True])
    classes = RowClasses([torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)], [act], [torch.zeros(3, dtype=torch.bool)])
    lam_new = [torch.tensor([0.0, 0.0, -3.0], dtype=torch.float64)]
    use = torch.ones(1, dtype=torch.bool)
    add = [torch.tensor([True, True, False])]
    drop = [torch.tensor([False, False, True])]
    x, cls = _step_to_first_change(problem, [term], [rows], classes, lam_new, use, x0, x1, add, drop, 1e-6)
    assert abs(float(x[0, 1, 0]) - 0.25) < 1e-12  # the multiplier of row 2 crosses 0 at α = 1 / (1 + 3)
    assert cls.active[0].tolist() == [False, False, False] and float(cls.lam[0][2]) == 0.0
    # without the drop, the first change is row 0 entering at its crossing (α = 0.3 + 1e-6)
    x, cls = _step_to_first_change(problem, [term], [rows], classes, lam_new, use, x0, x1, add,
                                   [torch.zeros(3, dtype=torch.bool)], 1e-6)
    assert abs(float(x[0, 1, 0]) - (0.3 + 1e-6)) < 1e-12
    assert cls.active[0].tolist() == [True, False, True]
    # the active row's multiplier is interpolated to the step's end: 1 + α (-3 - 1)
    assert abs(float(cls.lam[0][2]) - (1 - 4 * (0.3 + 1e-6))) < 1e-12 and float(cls.lam[0][0]) == 0.0


def test_a_piece_closest_at_a_point_it_shares_with_the_next_piece_is_implied_by_it():
    """`_shared_point_rows`: a continuous collision row whose closest point is the fine point its
    sub-segment shares with the adjacent piece of the same pair (a row too, at least as violated)
    does not enter the active set in its place (the two would be one constraint met twice)."""
    from torchtraj._backward.polish import _shared_point_rows

    # rows: piece 26 closest at its end (alpha 0, s = 1), piece 27 interior, piece 29 closest at its
    # start (alpha 1) with no row for piece 28, and piece 26 of another link
    cont = type("C", (), {"__len__": lambda self: 4})()
    cont.time, cont.alpha = torch.tensor([26, 27, 29, 26]), torch.tensor([0.0, 0.55, 1.0, 0.0])
    cont.link, cont.other = torch.tensor([10, 10, 10, 11]), torch.tensor([0, 0, 0, 0])
    rows = type("R", (), {"__len__": lambda self: 4})()
    rows.continuous, rows.discrete = cont, None
    rows.key, rows.batch = torch.arange(4), torch.zeros(4, dtype=torch.long)
    v = torch.tensor([1e-3, 2e-3, 5e-3, 1e-3], dtype=torch.float64)
    assert _shared_point_rows(rows, v).tolist() == [True, False, False, False]
    # an adjacent piece less violated than the row does not imply it (the closest point has moved)
    v = torch.tensor([3e-3, 2e-3, 5e-3, 1e-3], dtype=torch.float64)
    assert _shared_point_rows(rows, v).tolist() == [False, False, False, False]
