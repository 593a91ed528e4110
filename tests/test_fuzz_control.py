"""Fuzz suite of torchtraj.control: bad and edge inputs a hostile user would try.

Each case asserts the exact outcome: a ``ValueError``/``TypeError`` (that exact class) whose
message names the argument, raised before any solver work, or a per-problem result
(status, empty batch). Cases marked "defect" failed before the fix (issue 14): a raw error
deep inside (``expected scalar type Double``, a ``torch.stack`` or ``bmm`` error), a late
NONFINITE, or a 5 s MAX_ITER.
"""
import time

import numpy as np
import pytest
import torch

from torchtraj.control import (
    ILQR,
    BSplineControl,
    CartPole,
    ChebyshevControl,
    ControlParametrization,
    DifferentiableILQR,
    DoubleIntegrator,
    Dynamics,
    FirstOrderSettings,
    FunctionCost,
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
    steepest_descent,
)

F64, F32 = torch.float64, torch.float32
NAN, INF = float("nan"), float("inf")


def eye(d, dtype=F64):
    return torch.eye(d, dtype=dtype)


def cost(dtype=F64, **kw):
    args = dict(Q=None, R=0.01 * eye(1, dtype), Q_T=100 * eye(2, dtype))
    args.update(kw)
    return QuadraticCost(args.pop("Q"), args.pop("R"), **args)


def x0(dtype=F64, B=1):
    return torch.tensor([[0.5, 0.1]], dtype=dtype).repeat(B, 1)


def solve(dyn=None, c=None, lo=None, hi=None, x=None, settings=ILQRSettings(max_iter=3), **kw):
    dyn = Pendulum(k=1.0) if dyn is None else dyn
    c = cost() if c is None else c
    kw = kw or {"horizon": 5}
    return ILQR(dyn, c, lo, hi, settings).solve(x0() if x is None else x, **kw)


class WrongShape(Dynamics):
    """Returns one state too many."""

    def __init__(self):
        super().__init__(2, 1)

    def step(self, x, u):
        return torch.cat([x, u], -1)


class TwoDimOnly(Dynamics):
    """Indexes the batch dim explicitly: breaks on the time-major (T, B, n) calls."""

    def __init__(self):
        super().__init__(2, 1)

    def step(self, x, u):
        return torch.stack([x[:, 0] + 0.1 * x[:, 1], x[:, 1] + 0.1 * u[:, 0]], 1)


def fdyn(fn, n=2, m=1):
    return FunctionDynamics(fn, n, m)


def meta_cost():
    return cost().to("meta")


# ---------------------------------------------------------------- refused inputs
# (id, thunk, exception class, words the message must contain)
RAISES = [
    # ILQR constructor: dynamics, cost, settings
    ("ilqr_dynamics_lambda", lambda: ILQR(lambda x, u: x, cost()), TypeError, "dynamics: expected a torchtraj.control.Dynamics"),
    ("ilqr_dynamics_none", lambda: ILQR(None, cost()), TypeError, "dynamics: expected"),
    ("ilqr_cost_function", lambda: ILQR(Pendulum(), lambda X, U: X.sum()), TypeError, "cost: expected a torchtraj.control.Cost"),
    ("ilqr_cost_none", lambda: ILQR(Pendulum(), None), TypeError, "cost: expected"),
    ("ilqr_settings_dict", lambda: ILQR(Pendulum(), cost(), settings={"max_iter": 3}), TypeError, "settings: expected ILQRSettings"),
    # control limits (defect: NaN limits were accepted, NONFINITE or garbage later)
    ("u_lower_nan", lambda: ILQR(Pendulum(), cost(), u_lower=NAN), ValueError, "u_lower: expected numbers or ±inf"),
    ("u_upper_nan", lambda: ILQR(Pendulum(), cost(), u_upper=NAN), ValueError, "u_upper: expected numbers or ±inf"),
    ("u_lower_nan_tensor", lambda: ILQR(Pendulum(), cost(), u_lower=torch.tensor([NAN], dtype=F64)), ValueError, "u_lower: expected numbers"),
    ("u_upper_nan_in_time_varying", lambda: ILQR(Pendulum(), cost(), u_upper=torch.tensor([[[1.0], [NAN]]], dtype=F64)), ValueError, "u_upper"),
    ("u_lower_above_upper", lambda: ILQR(Pendulum(), cost(), 1.0, -1.0), ValueError, "u_lower, u_upper: expected u_lower <= u_upper"),
    ("u_lower_above_upper_one_step", lambda: solve(lo=torch.tensor([[[-1.0], [2.0], [-1.0], [-1.0], [-1.0]]], dtype=F64), hi=1.0),
     ValueError, "u_lower, u_upper: expected u_lower <= u_upper"),
    ("u_lower_plus_inf", lambda: ILQR(Pendulum(), cost(), u_lower=INF), ValueError, "u_lower: expected a limit that leaves some control"),
    ("u_upper_minus_inf", lambda: ILQR(Pendulum(), cost(), u_upper=-INF), ValueError, "u_upper: expected a limit"),
    ("u_lower_string", lambda: ILQR(Pendulum(), cost(), u_lower="-1"), TypeError, "u_lower: expected None, a float or a torch.Tensor"),
    ("u_upper_bool", lambda: ILQR(Pendulum(), cost(), u_upper=True), TypeError, "u_upper: expected None, a float"),
    ("u_lower_list", lambda: ILQR(Pendulum(), cost(), u_lower=[-1.0]), TypeError, "u_lower: expected None, a float"),
    ("u_lower_complex", lambda: ILQR(Pendulum(), cost(), u_lower=torch.tensor([-1 + 1j])), TypeError, "u_lower: expected a real tensor"),
    ("u_lower_wrong_shape", lambda: solve(lo=torch.zeros(3, dtype=F64)), ValueError, "u_lower: expected a float or a tensor broadcastable to (1, 5, 1)"),
    ("u_upper_wrong_batch", lambda: solve(hi=torch.ones(2, 5, 1, dtype=F64)), ValueError, "u_upper: expected a float or a tensor broadcastable"),
    ("u_lower_other_device", lambda: solve(lo=torch.zeros(1, device="meta")), TypeError, "u_lower: expected a tensor on cpu"),
    # ILQRSettings
    ("settings_hessian", lambda: ILQRSettings(hessian="bfgs"), ValueError, "hessian: expected one of ['gauss_newton', 'newton']"),
    ("settings_max_iter_negative", lambda: ILQRSettings(max_iter=-1), ValueError, "max_iter, line_search_steps: expected >= 0"),
    ("settings_max_iter_float", lambda: ILQRSettings(max_iter=10.5), TypeError, "max_iter: expected an int"),
    ("settings_line_search_zero", lambda: ILQRSettings(line_search_steps=0), ValueError, "line_search_steps"),
    ("settings_tol_grad_negative", lambda: ILQRSettings(tol_grad=-1e-8), ValueError, "tol_grad: expected a finite number >= 0"),
    ("settings_tol_grad_nan", lambda: ILQRSettings(tol_grad=NAN), ValueError, "tol_grad: expected a finite number"),
    ("settings_tol_cost_inf", lambda: ILQRSettings(tol_cost=INF), ValueError, "tol_cost: expected a finite number"),
    ("settings_reg_factor_one", lambda: ILQRSettings(reg_factor=1.0), ValueError, "reg_factor: expected > 1"),
    ("settings_reg_init_above_max", lambda: ILQRSettings(reg_init=1e12), ValueError, "reg_min, reg_init, reg_max"),
    ("settings_armijo_one", lambda: ILQRSettings(armijo=1.0), ValueError, "armijo: expected 0 < armijo < 1"),
    ("settings_reg_string", lambda: ILQRSettings(reg_init="small"), ValueError, "reg_init: expected a finite number"),
    # x0
    ("x0_list", lambda: solve(x=[[0.5, 0.1]]), TypeError, "x0: expected a torch.Tensor of shape (B, 2)"),
    ("x0_numpy", lambda: solve(x=x0().numpy()), TypeError, "x0: expected a torch.Tensor"),
    ("x0_1d", lambda: solve(x=torch.tensor([0.5, 0.1], dtype=F64)), ValueError, "x0: expected shape (B, 2), received (2,)"),
    ("x0_3d", lambda: solve(x=x0()[None]), ValueError, "x0: expected shape (B, 2), received (1, 1, 2)"),
    ("x0_wrong_n", lambda: solve(x=torch.zeros(1, 3, dtype=F64)), ValueError, "x0: expected shape (B, 2), received (1, 3)"),
    ("x0_int", lambda: solve(x=torch.zeros(1, 2, dtype=torch.long)), TypeError, "x0: expected a floating dtype"),
    ("x0_bool", lambda: solve(x=torch.zeros(1, 2, dtype=torch.bool)), TypeError, "x0: expected a floating dtype"),
    ("x0_complex", lambda: solve(x=torch.zeros(1, 2, dtype=torch.complex128)), TypeError, "x0: expected a floating dtype"),
    ("x0_nan", lambda: solve(x=torch.tensor([[0.5, 0.1], [NAN, 0.0]], dtype=F64)), ValueError, "x0: expected finite values, received NaN/inf in problems [1]"),
    ("x0_inf", lambda: solve(x=torch.tensor([[INF, 0.1]], dtype=F64)), ValueError, "x0: expected finite values"),
    # horizon / U_init
    ("horizon_zero", lambda: solve(horizon=0), ValueError, "horizon: expected T >= 1, received 0"),
    ("horizon_negative", lambda: solve(horizon=-3), ValueError, "horizon: expected T >= 1, received -3"),
    ("horizon_float", lambda: solve(horizon=10.0), TypeError, "horizon: expected an int, received float"),
    ("horizon_string", lambda: solve(horizon="10"), TypeError, "horizon: expected an int, received str"),
    ("horizon_bool", lambda: solve(horizon=True), TypeError, "horizon: expected an int, received bool"),
    ("horizon_tensor", lambda: solve(horizon=torch.tensor(5)), TypeError, "horizon: expected an int"),
    ("neither_U_init_nor_horizon", lambda: ILQR(Pendulum(), cost()).solve(x0()), ValueError, "U_init, horizon: expected one of them"),
    ("U_init_wrong_m", lambda: solve(U_init=torch.zeros(1, 5, 2, dtype=F64)), ValueError, "U_init: expected shape (1, T, 1), received (1, 5, 2)"),
    ("U_init_wrong_B", lambda: solve(U_init=torch.zeros(3, 5, 1, dtype=F64)), ValueError, "U_init: expected shape (1, T, 1)"),
    ("U_init_2d", lambda: solve(U_init=torch.zeros(5, 1, dtype=F64)), ValueError, "U_init: expected shape (1, T, 1)"),
    ("U_init_empty_horizon", lambda: solve(U_init=torch.zeros(1, 0, 1, dtype=F64)), ValueError, "U_init.shape[1] (the horizon): expected T >= 1"),
    ("U_init_nan", lambda: solve(U_init=torch.full((1, 5, 1), NAN, dtype=F64)), ValueError, "U_init: expected finite values"),
    ("U_init_float32", lambda: solve(U_init=torch.zeros(1, 5, 1, dtype=F32)), TypeError, "U_init: expected dtype torch.float64"),
    ("U_init_numpy", lambda: solve(U_init=torch.zeros(1, 5, 1, dtype=F64).numpy()), TypeError, "U_init: expected a torch.Tensor"),
    ("U_init_and_other_horizon", lambda: solve(U_init=torch.zeros(1, 5, 1, dtype=F64), horizon=7), ValueError, "horizon: expected 5 (from U_init), received 7"),
    # dtype / device of the modules (defect: float32 x0 with a float64 cost -> "expected scalar type Double")
    ("x0_float32_cost_float64", lambda: solve(x=x0(F32)), TypeError, "cost: tensor 'R' is torch.float64 but x0 is torch.float32"),
    ("x0_float64_cost_float32", lambda: solve(c=cost(F32)), TypeError, "cost: tensor 'R' is torch.float32 but x0 is torch.float64"),
    ("dynamics_float64_x0_float32", lambda: solve(dyn=FunctionDynamics(lambda x, u: x + 0.1 * torch.cat([x[..., 1:], u], -1), 2, 1,
                                params=[torch.ones(2, dtype=F64)]), x=x0(F32), c=cost(F32)),
     TypeError, "dynamics: tensor 'p0' is torch.float64 but x0 is torch.float32"),
    ("cost_on_other_device", lambda: solve(c=meta_cost()), TypeError, "cost: tensor 'R' is on meta but x0 is on cpu"),
    # dynamics output (defect: a torch.stack error in pmp.py)
    ("dynamics_output_too_long", lambda: solve(dyn=WrongShape()), ValueError, "dynamics: dynamics(x (1, 2), u (1, 1)): expected shape (1, 2), received (1, 3)"),
    ("dynamics_output_unbatched", lambda: solve(dyn=fdyn(lambda x, u: x[0] + u[0, 0])), ValueError, "dynamics: dynamics(x (1, 2), u (1, 1)): expected shape (1, 2), received (2,)"),
    ("dynamics_not_time_major", lambda: solve(dyn=TwoDimOnly()), ValueError, "time-major"),
    ("dynamics_returns_tuple", lambda: solve(dyn=fdyn(lambda x, u: (x, u))), TypeError, "dynamics: dynamics(x (1, 2), u (1, 1)): expected a torch.Tensor"),
    ("dynamics_returns_float32", lambda: solve(dyn=fdyn(lambda x, u: (x + 0.1).float())), TypeError, "expected dtype torch.float64"),
    ("dynamics_inner_shape_error", lambda: solve(dyn=fdyn(lambda x, u: x @ torch.ones(3, 2, dtype=F64))), ValueError, "dynamics: dynamics(x (1, 2), u (1, 1)) failed (RuntimeError"),
    ("dynamics_wrong_n_declared", lambda: solve(dyn=fdyn(lambda x, u: x, n=3)), ValueError, "x0: expected shape (B, 3)"),
    # cost shapes (defect: a 3x3 R for m = 1 gave a bmm error during the solve)
    ("quadratic_R_3x3_for_m1", lambda: solve(c=cost(R=eye(3))), ValueError, "R: expected shape (1, 1) with leading dims broadcastable"),
    ("quadratic_Q_3x3_for_n2", lambda: solve(c=cost(Q=eye(3), Q_T=None)), ValueError, "Q: expected shape (2, 2)"),
    ("quadratic_Q_T_wrong_batch", lambda: solve(c=cost(Q_T=eye(2).repeat(3, 1, 1))), ValueError, "Q_T: expected shape (2, 2) with leading dims broadcastable to (B,) = (1,)"),
    ("quadratic_x_ref_wrong_horizon", lambda: solve(c=cost(Q=eye(2), x_ref=torch.zeros(1, 7, 2, dtype=F64))), ValueError, "x_ref: expected shape (2,) with leading dims broadcastable to (B, T) = (1, 5)"),
    ("quadratic_u_ref_wrong_m", lambda: solve(c=cost(R=eye(2), u_ref=torch.zeros(2, dtype=F64))), ValueError, "R: expected shape (1, 1)"),
    ("function_cost_running_wrong_shape", lambda: solve(c=FunctionCost(lambda X, U: (U ** 2).sum((-1, -2)))), ValueError, "cost: cost.running(X (1, 5, 2), U (1, 5, 1)): expected shape (1, 5), received (1,)"),
    ("function_cost_terminal_wrong_shape", lambda: solve(c=FunctionCost(lambda X, U: (U ** 2).sum(-1), lambda x: x ** 2)), ValueError, "cost: cost.terminal(x_T (1, 2)): expected shape (1,), received (1, 2)"),
    ("function_cost_returns_float", lambda: solve(c=FunctionCost(lambda X, U: 1.0)), TypeError, "cost: cost.running(X (1, 5, 2), U (1, 5, 1)): expected a torch.Tensor"),
    ("function_cost_inner_error", lambda: solve(c=FunctionCost(lambda X, U: (U @ torch.ones(3, 1, dtype=F64))[..., 0])), ValueError, "cost: cost.running"),
    # QuadraticCost constructor (defect: Q_T = NaN gave NONFINITE later; negative-definite R MAX_ITER after 5.5 s)
    ("quadratic_Q_T_nan", lambda: cost(Q_T=torch.full((2, 2), NAN, dtype=F64)), ValueError, "Q_T: expected finite values"),
    ("quadratic_R_inf", lambda: cost(R=torch.full((1, 1), INF, dtype=F64)), ValueError, "R: expected finite values"),
    ("quadratic_x_goal_nan", lambda: cost(x_goal=torch.tensor([NAN, 0.0], dtype=F64)), ValueError, "x_goal: expected finite values"),
    ("quadratic_R_negative_definite", lambda: cost(R=-eye(1)), ValueError, "R: expected a positive semidefinite matrix"),
    ("quadratic_Q_indefinite", lambda: cost(Q=torch.diag(torch.tensor([1.0, -1.0], dtype=F64))), ValueError, "Q: expected a positive semidefinite matrix"),
    ("quadratic_Q_T_negative_batch_entry", lambda: cost(Q_T=torch.stack([eye(2), -eye(2)])), ValueError, "Q_T: expected a positive semidefinite"),
    ("quadratic_R_none", lambda: QuadraticCost(None, None), TypeError, "R: expected a torch.Tensor (m, m), received None"),
    ("quadratic_R_list", lambda: QuadraticCost(None, [[1.0]]), TypeError, "R: expected a torch.Tensor or None, received list"),
    ("quadratic_R_int", lambda: QuadraticCost(None, torch.eye(1, dtype=torch.long)), TypeError, "R: expected a floating dtype"),
    ("quadratic_R_not_square", lambda: QuadraticCost(None, torch.ones(1, 2, dtype=F64)), ValueError, "R: expected a square matrix"),
    ("quadratic_R_1d", lambda: QuadraticCost(None, torch.ones(1, dtype=F64)), ValueError, "R: expected a square matrix"),
    ("quadratic_Q_5d", lambda: cost(Q=eye(2).expand(1, 1, 1, 2, 2)), ValueError, "Q: expected a square matrix (d, d) with at most 2 batch dims"),
    ("quadratic_mixed_dtypes", lambda: QuadraticCost(None, eye(1, F32), Q_T=eye(2)), TypeError, "expected one dtype"),
    ("quadratic_n_mismatch", lambda: cost(x_goal=torch.zeros(3, dtype=F64)), ValueError, "Q_T, x_goal: expected one state size n"),
    ("quadratic_m_mismatch", lambda: cost(u_ref=torch.zeros(2, dtype=F64)), ValueError, "R, u_ref: expected one control size m"),
    # dynamics constructors
    ("function_dynamics_not_callable", lambda: FunctionDynamics("x + u", 2, 1), TypeError, "fn: expected a callable, received str"),
    ("function_dynamics_n_zero", lambda: FunctionDynamics(lambda x, u: x, 0, 1), ValueError, "n_state: expected an int >= 1, received 0"),
    ("function_dynamics_m_float", lambda: FunctionDynamics(lambda x, u: x, 2, 1.5), TypeError, "n_control: expected an int >= 1"),
    ("function_dynamics_param_string", lambda: FunctionDynamics(lambda x, u: x, 2, 1, params=["a"]), TypeError, "params[0]: expected a float or a torch.Tensor"),
    ("dt_zero", lambda: Pendulum(dt=0.0), ValueError, "dt: expected a finite float > 0, received 0.0"),
    ("dt_negative", lambda: FunctionDynamics(lambda x, u: x, 2, 1, dt=-0.1), ValueError, "dt: expected a finite float > 0"),
    ("dt_nan", lambda: CartPole(dt=NAN), ValueError, "dt: expected a finite float > 0"),
    ("dt_inf", lambda: Pendulum(dt=INF), ValueError, "dt: expected a finite float > 0"),
    ("dt_string", lambda: Pendulum(dt="0.05"), TypeError, "dt: expected a float > 0, received str"),
    ("dt_double_integrator", lambda: DoubleIntegrator(dt=0.0), ValueError, "dt: expected a finite float > 0"),
    ("dt_kinematic", lambda: KinematicIntegrator(2, dt=-1.0), ValueError, "dt: expected a finite float > 0"),
    ("double_integrator_dim_zero", lambda: DoubleIntegrator(dim=0), ValueError, "dim: expected an int >= 1"),
    ("method_unknown", lambda: Pendulum(method="rk5"), ValueError, "method: expected one of ['euler', 'midpoint', 'rk4']"),
    ("method_not_string", lambda: Pendulum(method=4), ValueError, "method: expected one of"),
    ("pendulum_k_string", lambda: Pendulum(k="1"), TypeError, "k: expected a float or a torch.Tensor"),
    ("pendulum_k_nan", lambda: Pendulum(k=NAN), ValueError, "k: expected a finite number"),
    ("cartpole_mass_nan_tensor", lambda: CartPole(mass_pole=torch.tensor(NAN)), ValueError, "mass_pole: expected finite values"),
    ("function_cost_not_callable", lambda: FunctionCost("u^2"), TypeError, "running, terminal: expected callables"),
    ("function_cost_param_float", lambda: FunctionCost(lambda X, U: U.sum(-1), params=[1.0]), TypeError, "params[0]: expected a torch.Tensor"),
    # costate gradient and first-order methods
    ("costate_dynamics_lambda", lambda: costate_gradient(lambda x, u: x, cost(), x0(), torch.zeros(1, 5, 1, dtype=F64)), TypeError, "dynamics: expected a torchtraj.control.Dynamics"),
    ("costate_U_wrong_shape", lambda: costate_gradient(Pendulum(), cost(), x0(), torch.zeros(1, 5, 2, dtype=F64)), ValueError, "U: expected shape (1, T, 1)"),
    ("costate_dynamics_wrong_output", lambda: costate_gradient(WrongShape(), cost(), x0(), torch.zeros(1, 5, 1, dtype=F64)), ValueError, "dynamics: dynamics(x (1, 2), u (1, 1)): expected shape (1, 2)"),
    ("costate_float32_x0", lambda: costate_gradient(Pendulum(), cost(), x0(F32), torch.zeros(1, 5, 1, dtype=F32)), TypeError, "cost: tensor 'R' is torch.float64 but x0 is torch.float32"),
    ("sd_w0_wrong_shape", lambda: steepest_descent(Pendulum(), cost(), x0(), torch.zeros(1, 5, dtype=F64)), ValueError, "w0: expected shape (1, T, 1)"),
    ("cg_float32_x0", lambda: conjugate_gradient(Pendulum(), cost(), x0(F32), torch.zeros(1, 5, 1, dtype=F32)), TypeError, "cost: tensor 'R' is torch.float64"),
    ("cg_cost_not_cost", lambda: conjugate_gradient(Pendulum(), "cost", x0(), torch.zeros(1, 5, 1, dtype=F64)), TypeError, "cost: expected a torchtraj.control.Cost"),
    ("sd_parametrization_wrong_K", lambda: steepest_descent(Pendulum(), cost(), x0(), torch.zeros(1, 4, 1, dtype=F64), parametrization=BSplineControl(10, 6)), ValueError, "w: expected shape (B, 6, m)"),
    ("sd_parametrization_not_module", lambda: steepest_descent(Pendulum(), cost(), x0(), torch.zeros(1, 4, 1, dtype=F64), parametrization=torch.ones(10, 4)), TypeError, "parametrization: expected a ControlParametrization"),
    ("first_order_settings_max_iter", lambda: FirstOrderSettings(max_iter=-1), ValueError, "max_iter, ls_steps, restart"),
    ("first_order_settings_shrink", lambda: FirstOrderSettings(shrink=1.5), ValueError, "shrink: expected a finite number in (0, 1)"),
    ("first_order_settings_step_nan", lambda: FirstOrderSettings(step_init=NAN), ValueError, "step_init: expected a finite number > 0"),
    ("first_order_settings_dict", lambda: steepest_descent(Pendulum(), cost(), x0(), torch.zeros(1, 5, 1, dtype=F64), settings={}), TypeError, "settings: expected FirstOrderSettings"),
    # control parametrizations
    ("bspline_horizon_zero", lambda: BSplineControl(0, 4), ValueError, "horizon: expected T >= 1"),
    ("bspline_too_few_points", lambda: BSplineControl(10, 3, degree=3), ValueError, "n_control_points, degree: expected n_control_points > degree >= 0"),
    ("chebyshev_negative_order", lambda: ChebyshevControl(10, -1), ValueError, "order: expected >= 0"),
    ("chebyshev_horizon_float", lambda: ChebyshevControl(10.0, 3), TypeError, "horizon: expected an int"),
    ("basis_1d", lambda: ControlParametrization(torch.ones(5)), ValueError, "basis: expected a tensor of shape (T, K)"),
    # LQR and box QP
    ("lqr_x0_1d", lambda: lqr_solve(*_lqr(x0=torch.zeros(2, dtype=F64))), ValueError, "x0: expected shape (B, n)"),
    ("lqr_R_wrong_shape", lambda: lqr_solve(*_lqr(R=torch.ones(1, 4, 2, 2, dtype=F64))), ValueError, "R: expected shape (1, 4, 1, 1)"),
    ("lqr_horizon_zero", lambda: lqr_solve(*_lqr(T=0)), ValueError, "A: expected horizon T >= 1"),
    ("box_qp_lower_above_upper", lambda: box_qp(eye(1)[None], torch.zeros(1, 1, dtype=F64), torch.ones(1, 1, dtype=F64), torch.zeros(1, 1, dtype=F64)), ValueError, "lower, upper: expected lower <= upper"),
    ("box_qp_nan_bound", lambda: box_qp(eye(1)[None], torch.zeros(1, 1, dtype=F64), torch.full((1, 1), NAN, dtype=F64), torch.zeros(1, 1, dtype=F64)), ValueError, "lower, upper: expected numbers or ±inf"),
    ("box_qp_H_wrong_shape", lambda: box_qp(eye(2)[None], torch.zeros(1, 1, dtype=F64), -torch.ones(1, 1, dtype=F64), torch.ones(1, 1, dtype=F64)), ValueError, "H: expected shape (1, 1, 1)"),
    ("box_qp_x0_wrong_shape", lambda: box_qp(eye(1)[None], torch.zeros(1, 1, dtype=F64), -torch.ones(1, 1, dtype=F64), torch.ones(1, 1, dtype=F64), x0=torch.zeros(2, dtype=F64)), ValueError, "x0: expected shape (1, 1)"),
    ("box_qp_g_list", lambda: box_qp(eye(1)[None], [[0.0]], -torch.ones(1, 1, dtype=F64), torch.ones(1, 1, dtype=F64)), TypeError, "g: expected a torch.Tensor"),
    # differentiable iLQR: the same boundary
    ("diff_dynamics_lambda", lambda: DifferentiableILQR(lambda x, u: x, cost()), TypeError, "dynamics: expected a torchtraj.control.Dynamics"),
    ("diff_x0_wrong_shape", lambda: DifferentiableILQR(Pendulum(), cost())(torch.zeros(1, 3, dtype=F64), horizon=5), ValueError, "x0: expected shape (B, 2)"),
    ("diff_float32_x0", lambda: DifferentiableILQR(Pendulum(), cost())(x0(F32), horizon=5), TypeError, "cost: tensor 'R' is torch.float64 but x0 is torch.float32"),
    ("diff_u_lower_nan", lambda: DifferentiableILQR(Pendulum(), cost(), u_lower=NAN), ValueError, "u_lower: expected numbers or ±inf"),
    ("diff_horizon_zero", lambda: DifferentiableILQR(Pendulum(), cost())(x0(), horizon=0), ValueError, "horizon: expected T >= 1"),
]


def _lqr(B=1, T=4, n=2, m=1, **over):
    z = dict(Q=eye(n).expand(B, T, n, n), R=eye(m).expand(B, T, m, m), S=None, q=None, r=None,
             A=eye(n).expand(B, T, n, n), Bm=torch.ones(B, T, n, m, dtype=F64), x0=torch.ones(B, n, dtype=F64),
             Q_T=eye(n).expand(B, n, n))
    z.update(over)
    return z["Q"], z["R"], z["S"], z["q"], z["r"], z["A"], z["Bm"], z["x0"], z["Q_T"]


@pytest.mark.parametrize("thunk,exc,words", [pytest.param(t, e, w, id=i) for i, t, e, w in RAISES])
def test_bad_input_is_refused_with_a_clear_error(thunk, exc, words):
    with pytest.raises((ValueError, TypeError)) as info:
        thunk()
    assert type(info.value) is exc, f"{type(info.value).__name__}: {info.value}"
    assert words in str(info.value), str(info.value)


def test_case_ids_are_unique():
    ids = [c[0] for c in RAISES] + [c[0] for c in OUTCOMES]
    assert len(ids) == len(set(ids))


# ---------------------------------------------------------------- accepted inputs with an exact per-problem outcome
def _empty_ilqr():
    res = ILQR(Pendulum(k=1.0), cost(), -1.0, 1.0).solve(torch.zeros(0, 2, dtype=F64), horizon=6)
    assert res.X.shape == (0, 7, 2) and res.U.shape == (0, 6, 1) and res.status.shape == (0,)
    assert res.cost.shape == (0,) and res.K.shape == (0, 6, 1, 2) and res.free.shape == (0, 6, 1)


def _empty_newton_box():
    res = ILQR(DoubleIntegrator(2), cost(R=eye(2), Q_T=eye(4)), -1.0, 1.0,
               ILQRSettings(hessian="newton")).solve(torch.zeros(0, 4, dtype=F64), horizon=4)
    assert res.U.shape == (0, 4, 2) and res.iterations.shape == (0,)


def _empty_differentiable():
    k = torch.tensor(1.0, dtype=F64, requires_grad=True)
    x = torch.zeros(0, 2, dtype=F64, requires_grad=True)
    res = DifferentiableILQR(Pendulum(k=k), cost())(x, horizon=5)
    assert res.X.shape == (0, 6, 2) and res.grad_ok.shape == (0,)
    gx, gk = torch.autograd.grad(res.X.sum() + res.cost.sum(), (x, k))
    assert gx.shape == (0, 2) and gk.item() == 0.0


def _empty_costate():
    r = costate_gradient(Pendulum(), cost(), torch.zeros(0, 2, dtype=F64), torch.zeros(0, 5, 1, dtype=F64))
    assert r.grad.shape == (0, 5, 1) and r.lam.shape == (0, 6, 2)


def _empty_first_order():
    for method in (steepest_descent, conjugate_gradient):
        r = method(Pendulum(), cost(), torch.zeros(0, 2, dtype=F64), torch.zeros(0, 5, 1, dtype=F64))
        assert r.U.shape == (0, 5, 1) and r.status.shape == (0,)


def _empty_lqr():
    sol = lqr_solve(*_lqr(B=0))
    assert sol.X.shape == (0, 5, 2) and sol.gains.ok.shape == (0,)


def _empty_box_qp():
    x, free, L, ok = box_qp(torch.zeros(0, 2, 2, dtype=F64), torch.zeros(0, 2, dtype=F64),
                            torch.zeros(0, 2, dtype=F64), torch.zeros(0, 2, dtype=F64))
    assert x.shape == (0, 2) and ok.shape == (0,) and L.shape == (0, 2, 2)


def _nonfinite_dynamics_one_problem():
    dyn = FunctionDynamics(lambda x, u: x + 0.1 * (torch.exp(x) + u), 1, 1)
    c = QuadraticCost(eye(1), eye(1))
    res = ILQR(dyn, c).solve(torch.tensor([[0.1], [800.0]], dtype=F64), horizon=5)
    assert res.status.tolist() == [SolverStatus.CONVERGED, SolverStatus.NONFINITE]
    assert bool(torch.isfinite(res.U[0]).all())


def _nonfinite_differentiable_gets_zero_gradient_and_flag():
    a = torch.tensor(0.1, dtype=F64, requires_grad=True)
    dyn = FunctionDynamics(lambda x, u: x + a * (torch.exp(x) + u), 1, 1, params=[a])
    x = torch.tensor([[0.1], [800.0]], dtype=F64, requires_grad=True)
    res = DifferentiableILQR(dyn, QuadraticCost(eye(1), eye(1)))(x, horizon=5)
    assert res.grad_ok.tolist() == [True, False]
    (gx,) = torch.autograd.grad(res.X[0].sum(), (x,))
    assert gx[1].abs().max() == 0 and gx[0].abs().max() > 0


def _equal_limits_fixed_control():
    res = solve(lo=0.3, hi=0.3, horizon=10)
    assert res.status.tolist() == [SolverStatus.CONVERGED] and res.iterations.tolist() == [0]
    assert bool((res.U == 0.3).all()) and not bool(res.free.any())


def _u_init_outside_limits_is_projected():
    res = solve(lo=-0.5, hi=0.5, U_init=torch.full((1, 5, 1), 7.0, dtype=F64), settings=ILQRSettings())
    assert res.status.item() == SolverStatus.CONVERGED and res.U.abs().max() <= 0.5


def _max_iter_zero():
    res = solve(settings=ILQRSettings(max_iter=0))
    assert res.status.tolist() == [SolverStatus.MAX_ITER] and res.iterations.tolist() == [0]
    assert res.history.shape == (1, 1)


def _negative_curvature_user_cost_with_limits():
    """A user cost concave in u, bounded by limits: a vertex solution, found at once."""
    c = FunctionCost(lambda X, U: -(U ** 2).sum(-1) + (X ** 2).sum(-1), lambda x: (x ** 2).sum(-1))
    t = time.perf_counter()
    for hessian in ("gauss_newton", "newton"):
        res = ILQR(Pendulum(k=1.0), c, -1.0, 1.0, ILQRSettings(hessian=hessian)).solve(x0(), horizon=30)
        assert res.status.item() == SolverStatus.CONVERGED and bool((res.U.abs() == 1.0).all())
    assert time.perf_counter() - t < 5.0


def _negative_curvature_user_cost_unbounded():
    """Unbounded below (no limits): never reported CONVERGED; the cost keeps falling.
    (From U = 0, a stationary point, CONVERGED is right: the test is first-order.)"""
    c = FunctionCost(lambda X, U: -(U ** 2).sum(-1), None)
    res = ILQR(DoubleIntegrator(1), c, settings=ILQRSettings(max_iter=8)).solve(
        x0(), U_init=torch.full((1, 5, 1), 0.1, dtype=F64))
    assert res.status.item() in (SolverStatus.MAX_ITER, SolverStatus.STALLED, SolverStatus.NONFINITE)
    assert bool((res.history[1:] <= res.history[:-1]).all()) and res.cost.item() < res.history[0].item()


def _pendulum_float_k_runs_in_float32_and_float64():
    for dtype in (F32, F64):
        res = ILQR(Pendulum(k=1.0), cost(dtype), settings=ILQRSettings(max_iter=3)).solve(x0(dtype), horizon=5)
        assert res.X.dtype == dtype and bool(torch.isfinite(res.X).all())


def _integral_horizon_types():
    res = solve(horizon=np.int64(4))
    assert res.U.shape == (1, 4, 1)


def _lqr_nan_problem_flagged_only():
    Q = eye(2).expand(2, 4, 2, 2).clone()
    Q[1, 2, 0, 0] = NAN
    R = eye(1).expand(2, 4, 1, 1).clone()
    R[1] = NAN
    sol = lqr_solve(Q, R, None, None, None, eye(2).expand(2, 4, 2, 2), torch.ones(2, 4, 2, 1, dtype=F64),
                    torch.ones(2, 2, dtype=F64), eye(2).expand(2, 2, 2))
    assert sol.gains.ok.tolist() == [True, False] and bool(torch.isfinite(sol.X[0]).all())


def _box_qp_nan_H_flagged_only():
    H = eye(2).repeat(2, 1, 1)
    H[1, 0, 1] = NAN
    x, _, _, ok = box_qp(H, torch.ones(2, 2, dtype=F64), -torch.ones(2, 2, dtype=F64), torch.ones(2, 2, dtype=F64))
    assert ok.tolist() == [True, False] and torch.allclose(x[0], -torch.ones(2, dtype=F64))


def _box_qp_warm_start_outside_box():
    H = torch.tensor([[[-1.0, 0.0], [0.0, 1.0]]], dtype=F64)
    x, _, _, ok = box_qp(H, torch.tensor([[-1.0, 0.0]], dtype=F64), torch.tensor([[-1.0, -1.0]], dtype=F64),
                         torch.tensor([[0.0, 1.0]], dtype=F64), x0=torch.tensor([[5.0, -9.0]], dtype=F64))
    assert bool(ok.all()) and torch.allclose(x, torch.zeros(1, 2, dtype=F64))


def _batch_isolation_bad_problem():
    """One problem that cannot be solved does not change the others."""
    x = torch.tensor([[0.5, 0.1], [2.0, -1.0]], dtype=F64)
    st = ILQRSettings(max_iter=50)
    both = ILQR(Pendulum(k=1.0), cost(), -1.0, 1.0, st).solve(x, horizon=20)
    alone = ILQR(Pendulum(k=1.0), cost(), -1.0, 1.0, st).solve(x[:1], horizon=20)
    assert torch.allclose(both.U[:1], alone.U, atol=1e-9)


OUTCOMES = [
    ("empty_batch_ilqr", _empty_ilqr),
    ("empty_batch_newton_box", _empty_newton_box),
    ("empty_batch_differentiable", _empty_differentiable),
    ("empty_batch_costate_gradient", _empty_costate),
    ("empty_batch_first_order", _empty_first_order),
    ("empty_batch_lqr", _empty_lqr),
    ("empty_batch_box_qp", _empty_box_qp),
    ("nonfinite_dynamics_one_problem", _nonfinite_dynamics_one_problem),
    ("nonfinite_differentiable_flagged", _nonfinite_differentiable_gets_zero_gradient_and_flag),
    ("equal_limits_fixed_control", _equal_limits_fixed_control),
    ("u_init_outside_limits_projected", _u_init_outside_limits_is_projected),
    ("max_iter_zero", _max_iter_zero),
    ("concave_user_cost_with_limits", _negative_curvature_user_cost_with_limits),
    ("concave_user_cost_unbounded", _negative_curvature_user_cost_unbounded),
    ("pendulum_float_k_any_dtype", _pendulum_float_k_runs_in_float32_and_float64),
    ("horizon_numpy_int", _integral_horizon_types),
    ("lqr_nan_problem_flagged", _lqr_nan_problem_flagged_only),
    ("box_qp_nan_H_flagged", _box_qp_nan_H_flagged_only),
    ("box_qp_warm_start_outside_box", _box_qp_warm_start_outside_box),
    ("batch_isolation", _batch_isolation_bad_problem),
]


@pytest.mark.parametrize("check", [pytest.param(f, id=i) for i, f in OUTCOMES])
def test_edge_input_has_an_exact_outcome(check):
    check()
