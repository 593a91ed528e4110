"""Tests of torchtraj.control: costate gradients, LQR, iLQR, differentiable solutions."""
import math

import pytest
import torch

from torchtraj.control import (
    ILQR,
    BSplineControl,
    CartPole,
    ChebyshevControl,
    Cost,
    DifferentiableILQR,
    DoubleIntegrator,
    Dynamics,
    FirstOrderSettings,
    FunctionDynamics,
    ILQRSettings,
    KinematicIntegrator,
    Pendulum,
    QuadraticCost,
    SolverStatus,
    box_qp,
    conjugate_gradient,
    costate_gradient,
    lqr_solve,
    rollout,
    steepest_descent,
)

F64 = torch.float64


# ---------------------------------------------------------------- user code, no library changes
class SpringMass(Dynamics):
    """A user's own dynamics: damped nonlinear spring, stiffness an nn.Parameter."""

    def __init__(self, dt=0.1):
        super().__init__(2, 1)
        self.stiffness = torch.nn.Parameter(torch.tensor(2.0, dtype=F64))
        self.dt = dt

    def step(self, x, u):
        p, v = x[..., 0], x[..., 1]
        a = -self.stiffness * torch.sin(p) - 0.3 * v * v * torch.tanh(v) + u[..., 0]
        return torch.stack([p + self.dt * v, v + self.dt * a], -1)


def user_unicycle(x, u):  # continuous-time, used through FunctionDynamics
    return torch.stack([u[..., 0] * torch.cos(x[..., 2]), u[..., 0] * torch.sin(x[..., 2]), u[..., 1]], -1)


class SoftCost(Cost):
    """A user's own non-quadratic cost with a learnable goal."""

    def __init__(self, n, m):
        super().__init__()
        self.goal = torch.nn.Parameter(torch.full((n,), 0.3, dtype=F64))
        self.m = m

    def running(self, X, U):
        return 0.05 * (torch.cosh(U) - 1).sum(-1) + 0.01 * ((X - self.goal) ** 2).sum(-1)

    def terminal(self, xT):
        return 5.0 * torch.log1p(((xT - self.goal) ** 2).sum(-1))


def make_dynamics(name):
    return {
        "pendulum_euler": lambda: Pendulum(k=torch.tensor(1.5, dtype=F64), dt=0.05, method="euler"),
        "pendulum_rk4": lambda: Pendulum(k=torch.tensor(1.5, dtype=F64), dt=0.05, method="rk4"),
        "cartpole": lambda: CartPole(dt=0.05).to(F64),
        "double_integrator": lambda: DoubleIntegrator(dim=2, dt=0.1),
        "kinematic": lambda: KinematicIntegrator(3),
        "user_module": lambda: SpringMass(),
        "user_function": lambda: FunctionDynamics(user_unicycle, 3, 2, dt=0.1, method="midpoint"),
    }[name]()


DYNAMICS = ["pendulum_euler", "pendulum_rk4", "cartpole", "double_integrator", "kinematic", "user_module",
            "user_function"]


def swingup_cost(r=0.01, qT=100.0):
    return QuadraticCost(None, r * torch.eye(1, dtype=F64), Q_T=qT * torch.eye(2, dtype=F64))


# ---------------------------------------------------------------- costate gradient
@pytest.mark.parametrize("dyn_name", DYNAMICS)
@pytest.mark.parametrize("cost_kind", ["quadratic", "user"])
def test_costate_gradient_equals_autograd(dyn_name, cost_kind):
    gen = torch.Generator().manual_seed(0)
    dyn = make_dynamics(dyn_name)
    n, m, B, T = dyn.n_state, dyn.n_control, 3, 15
    if cost_kind == "quadratic":
        cost = QuadraticCost(torch.eye(n, dtype=F64), 0.1 * torch.eye(m, dtype=F64), Q_T=3 * torch.eye(n, dtype=F64),
                             x_goal=torch.ones(n, dtype=F64))
    else:
        cost = SoftCost(n, m)
    x0 = 0.5 * torch.randn(B, n, generator=gen, dtype=F64)
    U = 0.5 * torch.randn(B, T, m, generator=gen, dtype=F64).requires_grad_(True)
    res = costate_gradient(dyn, cost, x0, U)
    J = cost.total(rollout(dyn, x0, U), U)
    (g,) = torch.autograd.grad(J.sum(), U)
    assert res.grad.grad_fn is None and res.cost.grad_fn is None  # no graph kept
    assert torch.allclose(res.cost, J.detach(), rtol=0, atol=1e-12)
    assert (res.grad - g).abs().max() <= 1e-10


@pytest.mark.parametrize("param_kind", ["bspline", "chebyshev"])
def test_parametrized_gradient_chain_rule(param_kind):
    gen = torch.Generator().manual_seed(1)
    T = 30
    p = BSplineControl(T, 8) if param_kind == "bspline" else ChebyshevControl(T, 6)
    dyn, cost = make_dynamics("pendulum_rk4"), swingup_cost()
    x0 = torch.tensor([[math.pi, 0.0], [2.0, 0.3]], dtype=F64)
    w = torch.randn(2, p.n_weights, 1, generator=gen, dtype=F64).requires_grad_(True)
    gw = p.grad(costate_gradient(dyn, cost, x0, p(w)).grad)
    (ref,) = torch.autograd.grad(cost.total(rollout(dyn, x0, p(w)), p(w)).sum(), w)
    assert (gw - ref).abs().max() <= 1e-10
    if param_kind == "bspline":  # partition of unity, nonnegative
        assert torch.allclose(p.basis.sum(1), torch.ones(T, dtype=F64)) and bool((p.basis >= 0).all())


def test_parametrization_fit_and_first_order_on_weights():
    T = 40
    p = BSplineControl(T, 10)
    U = torch.sin(torch.linspace(0, 3, T, dtype=F64)).reshape(1, T, 1)
    assert (p(p.fit(U)) - U).abs().max() < 1e-3  # a smooth control is represented well
    dyn, cost = make_dynamics("pendulum_rk4"), swingup_cost()
    x0 = torch.tensor([[math.pi, 0.0]], dtype=F64)
    w0 = torch.full((1, 10, 1), 0.01, dtype=F64)
    res = conjugate_gradient(dyn, cost, x0, w0, parametrization=p, settings=FirstOrderSettings(max_iter=30))
    assert res.w.shape == (1, 10, 1) and res.U.shape == (1, T, 1)
    assert res.cost.item() < 0.5 * res.history[0].item()
    assert torch.allclose(res.U, p(res.w))


# ---------------------------------------------------------------- LQR
def random_lqr(B, T, n, m, gen):
    def spd(*shape, d):
        M = torch.randn(*shape, d, d, generator=gen, dtype=F64)
        return M @ M.transpose(-1, -2) + 0.5 * torch.eye(d, dtype=F64)
    Q, R, QT = spd(B, T, d=n), spd(B, T, d=m), spd(B, d=n)
    S = 0.2 * torch.randn(B, T, m, n, generator=gen, dtype=F64)
    q, r = torch.randn(B, T, n, generator=gen, dtype=F64), torch.randn(B, T, m, generator=gen, dtype=F64)
    A = torch.eye(n, dtype=F64) + 0.3 * torch.randn(B, T, n, n, generator=gen, dtype=F64)
    Bm, c = torch.randn(B, T, n, m, generator=gen, dtype=F64), torch.randn(B, T, n, generator=gen, dtype=F64)
    x0, qT = torch.randn(B, n, generator=gen, dtype=F64), torch.randn(B, n, generator=gen, dtype=F64)
    return Q, R, S, q, r, A, Bm, x0, QT, qT, c


def dense_lqr(Q, R, S, q, r, A, Bm, x0, QT, qT, c):
    """Reference: the KKT system of the LQR solved densely, for one problem (b = 0)."""
    T, n, m = Q.shape[1], Q.shape[-1], R.shape[-1]
    nz = (T + 1) * n + T * m
    ix = lambda t: slice(t * n, (t + 1) * n)  # noqa: E731
    iu = lambda t: slice((T + 1) * n + t * m, (T + 1) * n + (t + 1) * m)  # noqa: E731
    H, g = torch.zeros(nz, nz, dtype=F64), torch.zeros(nz, dtype=F64)
    C, d = torch.zeros((T + 1) * n, nz, dtype=F64), torch.zeros((T + 1) * n, dtype=F64)
    for t in range(T):
        H[ix(t), ix(t)], H[iu(t), iu(t)] = Q[0, t], R[0, t]
        H[iu(t), ix(t)], H[ix(t), iu(t)] = S[0, t], S[0, t].T
        g[ix(t)], g[iu(t)] = q[0, t], r[0, t]
        C[ix(t + 1), ix(t)], C[ix(t + 1), iu(t)], C[ix(t + 1), ix(t + 1)] = A[0, t], Bm[0, t], -torch.eye(n, dtype=F64)
        d[ix(t + 1)] = -c[0, t]
    H[ix(T), ix(T)], g[ix(T)] = QT[0], qT[0]
    C[ix(0), ix(0)], d[ix(0)] = -torch.eye(n, dtype=F64), -x0[0]
    K = torch.cat([torch.cat([H, C.T], 1), torch.cat([C, torch.zeros(C.shape[0], C.shape[0], dtype=F64)], 1)], 0)
    sol = torch.linalg.solve(K, torch.cat([-g, d]))
    z, nu = sol[:nz], sol[nz:]
    X = z[: (T + 1) * n].reshape(T + 1, n)
    U = z[(T + 1) * n:].reshape(T, m)
    return X, U, nu.reshape(T + 1, n)


@pytest.mark.parametrize("n,m", [(2, 1), (3, 2), (4, 4)])
def test_lqr_matches_dense_kkt(n, m):
    gen = torch.Generator().manual_seed(n * 10 + m)
    prob = random_lqr(2, 6, n, m, gen)
    sol = lqr_solve(*prob[:7], prob[7], prob[8], prob[9], c=prob[10])
    X, U, nu = dense_lqr(*prob)
    assert bool(sol.gains.ok.all())
    assert torch.allclose(sol.X[0], X, atol=1e-9) and torch.allclose(sol.U[0], U, atol=1e-9)
    # the KKT multipliers of x_{t+1} = A x_t + B u_t + c_t (written as C z = d) are the costates
    assert torch.allclose(sol.lam[0], nu, atol=1e-9)


@pytest.mark.parametrize("m", [1, 2])
def test_lqr_flags_nonconvex_problem_only(m):
    gen = torch.Generator().manual_seed(3)
    Q, R, S, q, r, A, Bm, x0, QT, qT, c = random_lqr(3, 5, 2, m, gen)
    R = R.clone()
    R[1] = -10.0  # problem 1: R_uu negative definite
    sol = lqr_solve(Q, R, S, q, r, A, Bm, x0, QT, qT, c=c)
    assert sol.gains.ok.tolist() == [True, False, True]
    ref = lqr_solve(Q[[0]], R[[0]], S[[0]], q[[0]], r[[0]], A[[0]], Bm[[0]], x0[[0]], QT[[0]], qT[[0]], c=c[[0]])
    assert torch.allclose(sol.X[0], ref.X[0], atol=1e-12)


@pytest.mark.parametrize("m", [1, 3])
def test_box_qp_kkt(m):
    gen = torch.Generator().manual_seed(m)
    M = torch.randn(20, m, m, generator=gen, dtype=F64)
    H = M @ M.transpose(-1, -2) + 0.1 * torch.eye(m, dtype=F64)
    g = 3 * torch.randn(20, m, generator=gen, dtype=F64)
    lo, hi = -torch.ones(20, m, dtype=F64), torch.ones(20, m, dtype=F64)
    x, free, _, ok = box_qp(H, g, lo, hi)
    grad = (H @ x.unsqueeze(-1)).squeeze(-1) + g
    assert bool(ok.all()) and bool(((x >= lo - 1e-12) & (x <= hi + 1e-12)).all())
    assert torch.where(free, grad, torch.zeros_like(grad)).abs().max() <= 1e-9  # stationary on the free set
    clamped = ~free
    assert bool(((grad[clamped & (x <= lo)] >= 0).all()) and (grad[clamped & (x >= hi)] <= 0).all())


# ---------------------------------------------------------------- iLQR
@pytest.mark.parametrize("hessian", ["gauss_newton", "newton"])
@pytest.mark.parametrize("limit", [None, 1.2])
def test_ilqr_pendulum_swing_up(hessian, limit):
    x0 = torch.tensor([[math.pi, 0.0], [math.pi - 0.4, 0.2]], dtype=F64)  # hanging down
    lim = (None, None) if limit is None else (-limit, limit)
    solver = ILQR(Pendulum(k=1.0, dt=0.05), swingup_cost(qT=1000.0), *lim, settings=ILQRSettings(hessian=hessian, max_iter=200))
    res = solver.solve(x0, horizon=100)
    assert res.status.tolist() == [int(SolverStatus.CONVERGED)] * 2
    angle = torch.remainder(res.X[:, -1, 0] + math.pi, 2 * math.pi) - math.pi  # wrapped to (-π, π]
    assert angle.abs().max() < 0.02 and res.X[:, -1, 1].abs().max() < 0.02  # upright and at rest
    assert bool((res.history[1:] <= res.history[:-1] + 1e-12).all())  # monotone
    if limit is not None:
        assert res.U.abs().max() <= limit + 1e-12 and bool((~res.free).any())
    if hessian == "gauss_newton":
        return  # the checks below once per limit setting are enough
    # a batch is solved as its problems alone
    single = solver.solve(x0[1:], horizon=100)
    assert torch.allclose(single.U, res.U[1:], atol=1e-6)
    # warm start from the solution: done at once
    warm = solver.solve(x0, U_init=res.U)
    assert warm.iterations.max() <= 1 and bool((warm.status == SolverStatus.CONVERGED).all())


def test_ilqr_linear_quadratic_is_lqr():
    dyn = DoubleIntegrator(dim=2, dt=0.1)
    cost = QuadraticCost(torch.eye(4, dtype=F64), 0.1 * torch.eye(2, dtype=F64), Q_T=10 * torch.eye(4, dtype=F64))
    x0 = torch.tensor([[1.0, -1.0, 0.0, 0.5]], dtype=F64)
    res = ILQR(dyn, cost).solve(x0, horizon=20)
    A, Bm = dyn.jacobians(torch.zeros(1, 20, 4, dtype=F64), torch.zeros(1, 20, 2, dtype=F64))
    z = torch.zeros
    sol = lqr_solve(torch.eye(4, dtype=F64).expand(1, 20, 4, 4), 0.1 * torch.eye(2, dtype=F64).expand(1, 20, 2, 2),
                    None, None, None, A, Bm, x0, 10 * torch.eye(4, dtype=F64).expand(1, 4, 4))
    assert res.status.item() == SolverStatus.CONVERGED and res.iterations.item() <= 2
    assert torch.allclose(res.U, sol.U, atol=1e-8) and z(1).numel() == 1


def test_ilqr_per_problem_status_nonfinite():
    dyn = FunctionDynamics(lambda x, u: x + 0.1 * (torch.exp(x) + u), 1, 1)  # overflows for a huge x0
    cost = QuadraticCost(torch.eye(1, dtype=F64), torch.eye(1, dtype=F64))
    x0 = torch.tensor([[0.1], [800.0], [-0.2]], dtype=F64)
    res = ILQR(dyn, cost).solve(x0, horizon=10)
    assert res.status.tolist() == [SolverStatus.CONVERGED, SolverStatus.NONFINITE, SolverStatus.CONVERGED]
    assert torch.isfinite(res.U[[0, 2]]).all()


def test_user_dynamics_and_cost_solve_without_library_changes():
    dyn, cost = SpringMass(), SoftCost(2, 1)
    res = ILQR(dyn, cost, settings=ILQRSettings(hessian="newton")).solve(torch.tensor([[1.0, 0.0]], dtype=F64), horizon=30)
    assert res.status.item() == SolverStatus.CONVERGED and res.grad_norm.item() <= 1e-8
    uni = FunctionDynamics(user_unicycle, 3, 2, dt=0.1)
    c2 = QuadraticCost(None, 0.1 * torch.eye(2, dtype=F64), Q_T=200 * torch.eye(3, dtype=F64),
                       x_goal=torch.tensor([1.0, 1.0, 0.0], dtype=F64))
    res2 = ILQR(uni, c2).solve(torch.zeros(2, 3, dtype=F64), U_init=torch.full((2, 30, 2), 0.1, dtype=F64))
    assert bool((res2.status == SolverStatus.CONVERGED).all()) and (res2.X[:, -1, :2] - 1).abs().max() < 0.05


# ---------------------------------------------------------------- first-order methods
@pytest.mark.parametrize("method", [steepest_descent, conjugate_gradient])
def test_first_order_methods_descend(method):
    dyn = DoubleIntegrator(dim=1, dt=0.1)
    cost = QuadraticCost(torch.eye(2, dtype=F64), 0.1 * torch.eye(1, dtype=F64), Q_T=10 * torch.eye(2, dtype=F64))
    x0 = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=F64)
    res = method(dyn, cost, x0, torch.zeros(2, 15, 1, dtype=F64), settings=FirstOrderSettings(max_iter=400, tol_grad=1e-7))
    ref = ILQR(dyn, cost).solve(x0, horizon=15)
    assert bool((res.history[1:] <= res.history[:-1]).all())
    assert bool((res.status == SolverStatus.CONVERGED).all()) and torch.allclose(res.U, ref.U, atol=1e-5)


# ---------------------------------------------------------------- differentiable solutions vs finite differences
def _rel_err(a, b):
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-8)).item()


def _pendulum_problem(k, qT, goal, limit):
    cost = QuadraticCost(0.1 * torch.eye(2, dtype=F64), 0.05 * torch.eye(1, dtype=F64), Q_T=qT * torch.eye(2, dtype=F64),
                         x_goal=goal)
    lim = (None, None) if limit is None else (-limit, limit)
    return DifferentiableILQR(Pendulum(k=k, dt=0.1), cost, *lim,
                              settings=ILQRSettings(hessian="newton", tol_grad=1e-11, tol_cost=0.0))


@pytest.mark.parametrize("limit", [None, 0.8])
def test_differentiable_ilqr_matches_finite_differences(limit):
    gen = torch.Generator().manual_seed(4)
    T = 25
    x0 = torch.tensor([[math.pi - 0.5, 0.0], [1.0, 0.5]], dtype=F64)
    k0, q0, goal0 = torch.tensor(1.0, dtype=F64), torch.tensor(30.0, dtype=F64), torch.tensor([0.1, 0.0], dtype=F64)
    w = torch.randn(2, T + 1, 2, generator=gen, dtype=F64)
    loss = lambda r: (r.X * w).sum() + (r.U ** 2).sum() + r.cost.sum()  # noqa: E731
    leaves = [t.clone().requires_grad_(True) for t in (x0, k0, q0, goal0)]
    res = _pendulum_problem(leaves[1], leaves[2], leaves[3], limit)(leaves[0], horizon=T)
    assert bool((res.status == SolverStatus.CONVERGED).all())
    grads = torch.autograd.grad(loss(res), leaves)
    U_warm = res.U.detach()

    def L(vals):
        with torch.no_grad():
            r = _pendulum_problem(vals[1], vals[2], vals[3], limit)(vals[0], U_init=U_warm)
            return loss(r).item()

    h = 1e-5
    base = [x0, k0, q0, goal0]
    for i, g in enumerate(grads):
        fd = torch.zeros_like(base[i]).flatten()
        for j in range(fd.numel()):
            e = torch.zeros_like(fd)
            e[j] = h
            plus = [b if a != i else b + e.view_as(b) for a, b in enumerate(base)]
            minus = [b if a != i else b - e.view_as(b) for a, b in enumerate(base)]
            fd[j] = (L(plus) - L(minus)) / (2 * h)
        assert _rel_err(g.flatten(), fd) <= 1e-4, (i, g, fd)


def test_differentiable_user_dynamics_parameter():
    dyn, cost = SpringMass(), SoftCost(2, 1)
    solver = DifferentiableILQR(dyn, cost, settings=ILQRSettings(hessian="newton", tol_grad=1e-11, tol_cost=0.0))
    x0 = torch.tensor([[1.0, 0.0]], dtype=F64)
    res = solver(x0, horizon=20)
    loss = (res.X[:, -1] ** 2).sum() + res.U.sum()
    gs, gg = torch.autograd.grad(loss, (dyn.stiffness, cost.goal))

    def L(s, goal):
        with torch.no_grad():
            dyn.stiffness.copy_(s)
            cost.goal.copy_(goal)
            r = solver(x0, U_init=res.U.detach())
            return ((r.X[:, -1] ** 2).sum() + r.U.sum()).item()

    s0, g0, h = dyn.stiffness.detach().clone(), cost.goal.detach().clone(), 1e-5
    fd_s = (L(s0 + h, g0) - L(s0 - h, g0)) / (2 * h)
    fd_g = torch.tensor([(L(s0, g0 + h * e) - L(s0, g0 - h * e)) / (2 * h) for e in torch.eye(2, dtype=F64)])
    assert _rel_err(gs.reshape(1), torch.tensor([fd_s])) <= 1e-4 and _rel_err(gg, fd_g) <= 1e-4


def test_differentiable_bad_problem_does_not_spoil_the_batch():
    a = torch.tensor(0.1, dtype=F64, requires_grad=True)
    dyn = FunctionDynamics(lambda x, u: x + a * (torch.exp(x) + u), 1, 1, params=[a])
    cost = QuadraticCost(torch.eye(1, dtype=F64), torch.eye(1, dtype=F64))
    x0 = torch.tensor([[0.1], [800.0], [-0.2]], dtype=F64, requires_grad=True)
    res = DifferentiableILQR(dyn, cost)(x0, horizon=8)
    assert res.status.tolist() == [SolverStatus.CONVERGED, SolverStatus.NONFINITE, SolverStatus.CONVERGED]
    (res.X[[0, 2]] ** 2).sum().backward()
    assert torch.isfinite(x0.grad).all() and x0.grad[1].abs().max() == 0 and torch.isfinite(a.grad)
    assert x0.grad[[0, 2]].abs().min() > 0


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize("case,exc,words", [
    ("x0_shape", ValueError, "x0: expected shape (B, 2)"),
    ("x0_nan", ValueError, "x0: expected finite values"),
    ("horizon_zero", ValueError, "horizon: expected T >= 1"),
    ("U_shape", ValueError, "U_init: expected shape (1, T, 1)"),
    ("U_dtype", TypeError, "U_init: expected dtype"),
    ("method", ValueError, "method: expected one of"),
    ("x0_type", TypeError, "x0: expected a torch.Tensor"),
    ("bounds", ValueError, "u_lower: expected a float or a tensor broadcastable"),
])
def test_bad_input_clear_errors(case, exc, words):
    solver = ILQR(Pendulum(k=1.0), swingup_cost())
    x0 = torch.tensor([[math.pi, 0.0]], dtype=F64)
    with pytest.raises(exc) as info:
        if case == "x0_shape":
            solver.solve(torch.zeros(1, 3, dtype=F64), horizon=10)
        elif case == "x0_nan":
            solver.solve(torch.tensor([[float("nan"), 0.0]], dtype=F64), horizon=10)
        elif case == "horizon_zero":
            solver.solve(x0, horizon=0)
        elif case == "U_shape":
            solver.solve(x0, U_init=torch.zeros(1, 10, 2, dtype=F64))
        elif case == "U_dtype":
            solver.solve(x0, U_init=torch.zeros(1, 10, 1, dtype=torch.float32))
        elif case == "method":
            Pendulum(method="rk5")
        elif case == "x0_type":
            costate_gradient(Pendulum(), swingup_cost(), [[0.0, 0.0]], torch.zeros(1, 5, 1))
        elif case == "bounds":
            ILQR(Pendulum(), swingup_cost(), u_lower=torch.zeros(3)).solve(x0, horizon=10)
    assert words in str(info.value)


def test_lqr_solve_shape_error():
    gen = torch.Generator().manual_seed(0)
    Q, R, S, q, r, A, Bm, x0, QT, qT, c = random_lqr(2, 4, 3, 1, gen)
    with pytest.raises(ValueError, match=r"R: expected shape \(2, 4, 1, 1\)"):
        lqr_solve(Q, R[:, :, :1, :1].expand(2, 4, 1, 1)[:1], S, q, r, A, Bm, x0, QT, qT)


# ---------------------------------------------------------------- degenerate limits, indefinite box QPs, DDP near a bound
def test_box_qp_indefinite_from_warm_start_just_inside_a_bound():
    """The reported case: cold start solved, warm start 1e-7 inside the bound gave up."""
    H = torch.tensor([[[-1.0, 0.0], [0.0, 1.0]]], dtype=F64)
    g = torch.tensor([[-1.0, 0.0]], dtype=F64)
    lo, hi = torch.tensor([[-1.0, -1.0]], dtype=F64), torch.tensor([[0.0, 1.0]], dtype=F64)
    for x0 in (None, torch.tensor([[-1e-7, 0.0]], dtype=F64), torch.tensor([[-1.0, 0.7]], dtype=F64)):
        x, free, _, ok = box_qp(H, g, lo, hi, x0=x0)
        assert bool(ok.all()) and torch.allclose(x, torch.zeros(1, 2, dtype=F64), atol=1e-12), (x0, x)
        assert free.tolist() == [[False, True]]


@pytest.mark.parametrize("m", [1, 2, 4])
def test_box_qp_indefinite_batch_is_a_local_minimum(m):
    gen = torch.Generator().manual_seed(10 + m)
    N = 300
    M = torch.randn(N, m, m, generator=gen, dtype=F64)
    H = 0.5 * (M + M.transpose(-1, -2))  # mostly indefinite
    g = torch.randn(N, m, generator=gen, dtype=F64)
    lo, hi = -torch.rand(N, m, generator=gen, dtype=F64), torch.rand(N, m, generator=gen, dtype=F64)
    near = torch.where(torch.rand(N, m, generator=gen, dtype=F64) < 0.5, lo + 1e-9, hi - 1e-9)
    for x0 in (None, near, lo + (hi - lo) * torch.rand(N, m, generator=gen, dtype=F64)):
        x, free, L, ok = box_qp(H, g, lo, hi, x0=x0)
        assert bool(ok.all())
        grad = (H @ x.unsqueeze(-1)).squeeze(-1) + g
        assert torch.where(free, grad, torch.zeros_like(grad)).abs().max() <= 1e-9  # stationary on the free set
        assert bool((grad[~free & (x <= lo)] >= 0).all() and (grad[~free & (x >= hi)] <= 0).all())  # multipliers
        ff = free.unsqueeze(-1) & free.unsqueeze(-2)
        Hf = torch.where(ff, H, torch.eye(m, dtype=F64).expand_as(H))
        assert bool((torch.linalg.eigvalsh(Hf)[:, 0] > 0).all())  # second order: a strict local minimum
        assert torch.allclose(L @ L.transpose(-1, -2), Hf, atol=1e-10)


def test_box_qp_unbounded_is_not_ok():
    H = torch.tensor([[[-1.0]], [[2.0]]], dtype=F64)
    g = torch.tensor([[0.5], [0.5]], dtype=F64)
    x, free, _, ok = box_qp(H, g, torch.full((2, 1), -torch.inf, dtype=F64), torch.ones(2, 1, dtype=F64))
    assert ok.tolist() == [False, True] and abs(x[1, 0].item() + 0.25) < 1e-12


class Bicycle(Dynamics):
    """Kinematic bicycle: state (x, y, heading, speed), controls (acceleration, steering angle)."""

    def __init__(self, wheelbase=0.5, dt=0.1):
        super().__init__(4, 2)
        self.wheelbase = torch.nn.Parameter(torch.tensor(wheelbase, dtype=F64))
        self.dt = dt

    def step(self, x, u):
        px, py, th, v = x.unbind(-1)
        a, delta = u.unbind(-1)
        return torch.stack([px + self.dt * v * torch.cos(th), py + self.dt * v * torch.sin(th),
                            th + self.dt * v * torch.tan(delta) / self.wheelbase, v + self.dt * a], -1)


def _bicycle_solver(hessian, max_iter):
    goal = torch.tensor([-6.291, -0.227, 3.392, -0.333], dtype=F64)  # behind the car: turn around at the limits
    cost = QuadraticCost(None, 0.1 * torch.eye(2, dtype=F64), Q_T=100 * torch.eye(4, dtype=F64), x_goal=goal)
    lim = torch.tensor([1.0, 0.4], dtype=F64)
    return ILQR(Bicycle(), cost, -lim, lim, ILQRSettings(hessian=hessian, tol_grad=1e-9, tol_cost=0.0,
                                                           max_iter=max_iter))


def test_ddp_keeps_newton_gains_and_beats_gauss_newton_near_a_bound():
    """Before: each box QP failed from its warm start, DDP ran on Gauss-Newton gains and
    crawled to MAX_ITER (248.49 after 100 iterations, gradient 61). Now it converges."""
    x0 = torch.tensor([[0.310, -0.205, -0.463, -0.091]], dtype=F64)
    ddp = _bicycle_solver("newton", 40).solve(x0, horizon=40)
    assert ddp.status.item() == SolverStatus.CONVERGED and ddp.grad_norm.item() <= 1e-9
    assert bool((~ddp.free).any())  # limits active at the solution
    n_it = int(ddp.iterations.item())
    assert n_it <= 30 and 2 * ddp.gn_steps.item() < n_it  # mostly Newton steps
    gn = _bicycle_solver("gauss_newton", n_it).solve(x0, horizon=40)  # same iteration budget
    assert gn.status.item() == SolverStatus.MAX_ITER and gn.cost.item() > ddp.cost.item() + 0.1


@pytest.mark.slow
def test_ddp_beats_gauss_newton_given_100_iterations():
    x0 = torch.tensor([[0.310, -0.205, -0.463, -0.091]], dtype=F64)
    ddp = _bicycle_solver("newton", 100).solve(x0, horizon=40)
    gn = _bicycle_solver("gauss_newton", 100).solve(x0, horizon=40)
    assert ddp.status.item() == SolverStatus.CONVERGED and ddp.cost.item() < gn.cost.item()


@pytest.mark.parametrize("hessian", ["gauss_newton", "newton"])
@pytest.mark.parametrize("tol_cost", [0.0, 1e-12])
def test_converged_means_the_stated_tolerances_hold(hessian, tol_cost):
    """Before: with tol_cost = 0 a step that did not lower J counted as converged (GN here:
    CONVERGED with gradient 1.5e-13 against tol_grad 1e-15)."""
    x0 = torch.tensor([[math.pi, 0.0], [0.5, 0.1], [2.0, -1.0]], dtype=F64)
    st = ILQRSettings(hessian=hessian, tol_grad=1e-15, tol_cost=tol_cost, max_iter=40)
    res = ILQR(Pendulum(k=1.0), swingup_cost(), -1.0, 1.0, settings=st).solve(x0, horizon=60)
    for b in range(3):
        if res.status[b] != SolverStatus.CONVERGED:
            continue
        it = int(res.iterations[b])
        by_cost = tol_cost > 0 and it >= 1 and \
            abs(res.history[it, b] - res.history[it - 1, b]) <= tol_cost * (1 + res.history[it, b].abs())
        assert res.grad_norm[b] <= st.tol_grad or by_cost, (b, res.grad_norm[b])
    if tol_cost == 0:
        assert bool((res.status == SolverStatus.CONVERGED).any())  # reachable here, so it must be reached


@pytest.mark.parametrize("limits", [(1.0, 1.0), (0.3, 0.3), (0.0, 0.0), (-0.05, 0.05), (-1.0, 1.0)],
                         ids=["equal_reported", "equal", "equal_zero", "one_bound_whole_horizon", "some_steps_clamped"])
def test_differentiable_ilqr_degenerate_limits_match_finite_differences(limits):
    """Equal limits gave zero gradients with status CONVERGED (reported: u = 1, adjoint [0, 0]
    and 0); the fixed-control map (x0, k) -> X is still differentiable."""
    T = 80
    gen = torch.Generator().manual_seed(7)
    w = torch.randn(1, T + 1, 2, generator=gen, dtype=F64)
    x0 = torch.tensor([[0.5, 0.1]], dtype=F64)
    k = torch.tensor(1.0, dtype=F64)
    loss = lambda r: r.X[:, -1].pow(2).sum() + 1e-2 * (r.X * w).sum()  # noqa: E731
    xl, kl = x0.clone().requires_grad_(True), k.clone().requires_grad_(True)
    st = ILQRSettings(hessian="newton", tol_grad=1e-11, tol_cost=0.0)
    res = DifferentiableILQR(Pendulum(k=kl), swingup_cost(), *limits, settings=st)(xl, horizon=T)
    assert res.status.item() == SolverStatus.CONVERGED and bool(res.grad_ok.all())
    n_clamped = int((~res.free).sum())
    if limits[0] == limits[1]:
        assert n_clamped == T
    elif limits == (-0.05, 0.05):
        assert n_clamped == T and bool((res.U == -0.05).all())  # the lower limit through the whole horizon
    else:
        assert 0 < n_clamped < T
    if limits == (1.0, 1.0):  # the reported case (loss X[:, -1]²): finite differences [38.0, 77.2] and 57.3
        g0 = torch.autograd.grad(res.X[:, -1].pow(2).sum(), (xl, kl), retain_graph=True)
        assert [round(v, 1) for v in g0[0].flatten().tolist()] == [38.0, 77.2] and round(g0[1].item(), 1) == 57.3
    gx, gk = torch.autograd.grad(loss(res), (xl, kl))

    def L(x, kk):
        with torch.no_grad():
            r = DifferentiableILQR(Pendulum(k=kk), swingup_cost(), *limits, settings=st)(x, U_init=res.U.detach())
            return loss(r).item()

    h = 1e-6
    fd_x = torch.tensor([(L(x0 + h * e, k) - L(x0 - h * e, k)) / (2 * h) for e in torch.eye(2, dtype=F64)[:, None]])
    fd_k = (L(x0, k + h) - L(x0, k - h)) / (2 * h)
    assert gx.abs().max() > 1e-2  # not the zero gradient
    assert _rel_err(torch.cat([gx.flatten(), gk.reshape(1)]), torch.cat([fd_x, torch.tensor([fd_k], dtype=F64)])) <= 1e-5, \
        (gx, fd_x, gk, fd_k)


def test_ddp_takes_gauss_newton_steps_where_its_model_is_not_convex():
    """Hanging pendulum: the first Newton model is not convex (Q_uu < 0 at some step); the
    Gauss-Newton candidate must be taken there instead of only raising the regularization."""
    x0 = torch.tensor([[math.pi, 0.0]], dtype=F64)
    res = ILQR(Pendulum(k=1.0, dt=0.05), swingup_cost(), settings=ILQRSettings(hessian="newton", tol_grad=1e-9,
                                                                                tol_cost=0.0)).solve(x0, horizon=80)
    assert res.status.item() == SolverStatus.CONVERGED and res.gn_steps.item() >= 1 and res.iterations.item() <= 8


@pytest.mark.slow
def test_ddp_cartpole_swing_up_unconstrained():
    dyn = CartPole(mass_pole=0.1, dt=0.05).to(F64)
    cost = QuadraticCost(torch.diag(torch.tensor([0.1, 0.1, 0.01, 0.01], dtype=F64)), 0.01 * torch.eye(1, dtype=F64),
                         Q_T=100 * torch.eye(4, dtype=F64))
    res = ILQR(dyn, cost, settings=ILQRSettings(hessian="newton", max_iter=200, tol_grad=1e-11, tol_cost=0.0)).solve(
        torch.tensor([[0.0, math.pi, 0.0, 0.0]], dtype=F64), horizon=60)
    assert res.status.item() == SolverStatus.CONVERGED and res.iterations.item() <= 100
    assert abs(res.cost.item() - 21.377115) < 1e-5
