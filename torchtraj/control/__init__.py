"""Dynamics-based optimal control: dynamics, costs, costate gradients, LQR, iLQR/DDP, differentiable.

Batch first everywhere: ``x0 (B, n)``, ``U (B, T, m)``, ``X (B, T+1, n)``.
"""
# dynamics and costs
from torchtraj.control.boxqp import box_qp
from torchtraj.control.costs import Cost, FunctionCost, QuadraticCost

# differentiable solutions
from torchtraj.control.diff_ilqr import DifferentiableILQR, ILQRFunction
from torchtraj.control.dynamics import (
                       INTEGRATORS,
                       CartPole,
                       ContinuousDynamics,
                       DoubleIntegrator,
                       Dynamics,
                       FunctionDynamics,
                       KinematicIntegrator,
                       Pendulum,
)
from torchtraj.control.first_order import FirstOrderResult, FirstOrderSettings, conjugate_gradient, steepest_descent
from torchtraj.control.ilqr import ILQR, ILQRResult, ILQRSettings, SolverStatus

# solvers
from torchtraj.control.lqr import LQRGains, LQRSolution, lqr_backward, lqr_costates, lqr_rollout, lqr_solve
from torchtraj.control.param import BSplineControl, ChebyshevControl, ControlParametrization, PiecewiseConstantControl

# gradients and control parametrizations
from torchtraj.control.pmp import CostateGradient, costate_gradient, costates, rollout

__all__ = [
    # dynamics and costs
    "Dynamics", "ContinuousDynamics", "FunctionDynamics", "Pendulum", "CartPole", "DoubleIntegrator",
    "KinematicIntegrator", "INTEGRATORS", "Cost", "FunctionCost", "QuadraticCost",
    # gradients and parametrizations
    "rollout", "costates", "costate_gradient", "CostateGradient",
    "ControlParametrization", "PiecewiseConstantControl", "BSplineControl", "ChebyshevControl",
    # solvers
    "lqr_solve", "lqr_backward", "lqr_rollout", "lqr_costates", "LQRGains", "LQRSolution", "box_qp",
    "steepest_descent", "conjugate_gradient", "FirstOrderSettings", "FirstOrderResult",
    "ILQR", "ILQRSettings", "ILQRResult", "SolverStatus",
    # differentiable
    "DifferentiableILQR", "ILQRFunction",
]
