"""Differentiable iLQR: gradients at the solution by one auxiliary LQR (no unrolling)."""
from __future__ import annotations

import torch
from torch import Tensor, nn

from torchtraj.control._derivatives import lagrangian_hessian
from torchtraj.control.costs import Cost
from torchtraj.control.dynamics import Dynamics
from torchtraj.control.ilqr import ILQR, ILQRResult, ILQRSettings
from torchtraj.control.lqr import lqr_backward, lqr_solve

__all__ = ["DifferentiableILQR", "ILQRFunction"]


def auxiliary_system(dynamics: Dynamics, cost: Cost, X: Tensor, U: Tensor, lam: Tensor,
                     free: Tensor) -> tuple[Tensor, ...]:
    """The matrices of the auxiliary LQR at a solution (see :meth:`ILQRFunction.backward`).

    Returns ``Hxx (B,T,n,n), Huu (B,T,m,m), Hux (B,T,m,n), fx (B,T,n,n), fu (B,T,n,m), qxx (B,n,n),
    fmask (B,T,m)``, with the clamped controls removed (``Huu`` identity, ``Hux`` and ``fu`` zero there).
    """
    m = U.shape[-1]  # X (B,T+1,n), U (B,T,m), lam (B,T+1,n), free (B,T,m): a solution and its costates
    fx, fu = dynamics.jacobians(X[:, :-1], U)  # (B,T,n,n), (B,T,n,m)
    Hxx, Huu, Hux = lagrangian_hessian(dynamics, cost, X[:, :-1], U, lam[:, 1:])  # (B,T,n,n),(B,T,m,m),(B,T,m,n)
    _, qxx = cost.terminal_derivatives(X[:, -1])  # (B, n, n)
    fmask = free.to(X.dtype)  # (B, T, m)
    ff = fmask.unsqueeze(-1) * fmask.unsqueeze(-2)  # (B, T, m, m)
    eye_m = torch.eye(m, dtype=X.dtype, device=X.device)
    Huu = Huu * ff + eye_m * (1 - fmask).unsqueeze(-1)  # clamped rows -> identity
    Hux = Hux * fmask.unsqueeze(-1)  # (B, T, m, n)
    fu_free = fu * fmask.unsqueeze(-2)  # (B, T, n, m)
    return Hxx, Huu, Hux, fx, fu_free, qxx, fmask


class ILQRFunction(torch.autograd.Function):
    """``(x0, *θ) -> (X*, U*)``: an iLQR solution, differentiated implicitly.

    ``apply(solver, result, aux, x0, *theta)``: ``solver`` the :class:`ILQR` that produced
    ``result`` (an :class:`ILQRResult` from ``x0``), ``aux`` the output of
    :func:`auxiliary_system` at that result (or None: computed in backward), ``theta`` =
    ``dynamics.theta() + cost.theta()``. The forward only attaches the solution to the graph.
    """

    @staticmethod
    def forward(ctx, solver: ILQR, result: ILQRResult, aux, x0: Tensor, *theta: Tensor):
        ctx.solver = solver
        ctx.solution = (result.X, result.U, result.lam, result.free)  # detached solver outputs
        ctx.aux = aux
        ctx.save_for_backward(x0, *theta)
        return result.X.clone(), result.U.clone()

    # Derivation (legend: B problems, T steps, n states, m controls; z = (x_0..x_T, u_0..u_{T-1})).
    #
    # The solution is a KKT point of  min J(z; θ) = Σ l(x_t,u_t;θ) + q_T(x_T;θ)
    #   s.t.  c_t = f(x_t,u_t;θ) - x_{t+1} = 0,  c_init = x̄0 - x_0 = 0,
    # with Lagrangian  Lag = J + Σ λ_{t+1}ᵀ c_t + λ_0ᵀ c_init  (λ: the PMP costates of the
    # solution, λ_t = l_x + f_xᵀλ_{t+1}; clamped controls u_i = bound are held fixed).
    # Stationarity F(z, λ; θ, x̄0) = [∇_z Lag ; c] = 0. By the implicit function theorem, for
    # a loss L(z) with g = ∂L/∂z,
    #     dL/dθ = (w; ν)ᵀ ∂F/∂θ,   where   [H  Cᵀ; C  0] (w; ν) = (-g; 0),
    # H = ∇²_zz Lag (including the second-order dynamics terms λ_{t+1}ᵀ f_zz: dropping them,
    # as the Gauss-Newton/iLQR model does, biases the gradient), C = ∂c/∂z.
    # That system is the optimality condition of the auxiliary LQR
    #     min ½ wᵀ H w + gᵀ w   s.t.  w_x,t+1 = f_x w_x,t + f_u w_u,t,  w_x,0 = 0,
    # whose costates are ν, so one Riccati sweep solves it in O(T n³) (lqr.lqr_solve).
    # Clamped controls are removed from it (R_ii = 1, S_i = 0, r_i = 0, f_u column 0 => w_u,i = 0):
    # a control at a limit at the solution (ILQRResult.free False) is held there, which is the
    # derivative of the solution map while the active set does not change (strictly active
    # limits; a control with u_lower = u_upper is always held). With every control held,
    # w = 0 and ν is the plain adjoint of the fixed-control rollout: ν_T = g_{x_T},
    # ν_t = g_{x_t} + f_xᵀ ν_{t+1}, the gradient of the map (x̄0, θ) -> X(x̄0, U fixed; θ).
    # Then
    #     dL/dx̄0 = ν_0,
    #     dL/dθ  = ∂/∂θ [ wᵀ ∇_z Lag(z*, λ*; θ) + Σ_t ν_{t+1}ᵀ f(x*_t, u*_t; θ) ]  (z*, λ*, w, ν fixed),
    # one double-backward autograd call on the user's own dynamics and cost.
    # Policy: a problem whose auxiliary LQR is not positive definite (not a strict local
    # minimum) gets a zero gradient; ILQRResult.grad_ok says which (computed in forward).
    @staticmethod
    def backward(ctx, gX: Tensor | None, gU: Tensor | None):
        x0, *theta = ctx.saved_tensors
        dyn, cost = ctx.solver.dynamics, ctx.solver.cost
        X, U, lam, free = ctx.solution  # (B,T+1,n), (B,T,m), (B,T+1,n), (B,T,m)
        gX = torch.zeros_like(X) if gX is None else gX  # (B, T+1, n)
        gU = torch.zeros_like(U) if gU is None else gU  # (B, T, m)
        if ctx.aux is None:
            ctx.aux = auxiliary_system(dyn, cost, X, U, lam, free)
        Hxx, Huu, Hux, fx, fu_free, qxx, fmask = ctx.aux
        sol = lqr_solve(Hxx, Huu, Hux, gX[:, :-1], gU * fmask, fx, fu_free, torch.zeros_like(x0),
                        qxx, gX[:, -1])
        good = (sol.gains.ok & torch.isfinite(sol.lam).flatten(1).all(-1))[:, None, None]  # (B, 1, 1)
        W_X = torch.where(good, sol.X, torch.zeros_like(sol.X))  # (B, T+1, n)
        W_U = torch.where(good, sol.U, torch.zeros_like(sol.U))  # (B, T, m)
        nu = torch.where(good, sol.lam, torch.zeros_like(sol.lam))  # (B, T+1, n)
        grad_x0 = nu[:, 0] if ctx.needs_input_grad[3] else None  # (B, n)
        zero = lambda t: torch.where(good, t, torch.zeros_like(t))  # noqa: E731  (keep NaN of bad problems out)
        X, U, lam = zero(X), zero(U), zero(lam)
        grads_theta = [None] * len(theta)
        if theta and any(ctx.needs_input_grad[4:]):
            with torch.enable_grad():
                Xl, Ul = X.detach().requires_grad_(True), U.detach().requires_grad_(True)
                f_tm = dyn(Xl[:, :-1].transpose(0, 1), Ul.transpose(0, 1)).transpose(0, 1)  # (B, T, n)
                lag = cost.total(Xl, Ul).sum() + (lam[:, 1:] * f_tm).sum()
                gXl, gUl = torch.autograd.grad(lag, (Xl, Ul), create_graph=True, allow_unused=True)
                phi = (nu[:, 1:] * f_tm).sum()
                if gXl is not None:
                    phi = phi + (gXl * W_X).sum()
                if gUl is not None:
                    phi = phi + (gUl * W_U).sum()
                wanted = [t for t, need in zip(theta, ctx.needs_input_grad[4:]) if need]
                got = iter(torch.autograd.grad(phi, wanted, allow_unused=True)) if phi.requires_grad else None
                for i, need in enumerate(ctx.needs_input_grad[4:]):
                    if need:
                        g = next(got) if got is not None else None
                        grads_theta[i] = torch.zeros_like(theta[i]) if g is None else g
        return (None, None, None, grad_x0, *grads_theta)


class DifferentiableILQR(nn.Module):
    """iLQR whose solution is differentiable w.r.t. ``x0``, cost parameters and dynamics θ.

    Settings in ``__init__``, data in :meth:`forward`. Gradients come from one auxiliary
    LQR at the solution (see :class:`ILQRFunction`), never from unrolling the iterations.
    θ = ``dynamics.theta() + cost.theta()`` (parameters and buffers that require grad).
    Shared parameters get the sum over the batch.

    Args:
        dynamics: a :class:`Dynamics`. cost: a :class:`Cost`.
        u_lower, u_upper: control limits (float, ``(m,)`` or ``(B,T,m)``) or None.
        settings: :class:`ILQRSettings`; by default here ``hessian="newton"``,
            ``tol_grad=1e-9``, ``tol_cost=0`` (stop on the gradient only): the implicit
            gradient is exact only at a stationary point, so solve tightly.
    """

    def __init__(self, dynamics: Dynamics, cost: Cost, u_lower=None, u_upper=None,
                 settings: ILQRSettings | None = None):
        super().__init__()
        settings = ILQRSettings(hessian="newton", tol_grad=1e-9, tol_cost=0.0) if settings is None else settings
        self.solver = ILQR(dynamics, cost, u_lower, u_upper, settings)
        self.dynamics, self.cost = dynamics, cost

    def forward(self, x0: Tensor, U_init: Tensor | None = None, horizon: int | None = None) -> ILQRResult:
        """Solve; ``X``, ``U`` and ``cost`` of the result carry gradients.

        Args:
            x0: ``(B, n)``. U_init: warm start ``(B, T, m)`` (detached) or None with ``horizon``.

        Returns:
            :class:`ILQRResult` (the other fields are detached). The gradient of problem ``b``
            is exact where ``status[b]`` is CONVERGED and ``grad_ok[b]``; where ``grad_ok[b]``
            is False (the solution is not a strict local minimum: the auxiliary LQR is not
            positive definite, or non-finite) it is zero. ``grad_ok`` is None when no input
            requires grad.
        """
        if U_init is not None:
            U_init = U_init.detach()
        res = self.solver.solve(x0, U_init=U_init, horizon=horizon)
        theta = self.dynamics.theta() + self.cost.theta()
        aux = None
        if torch.is_grad_enabled() and (x0.requires_grad or any(t.requires_grad for t in theta)):
            # the auxiliary LQR's Riccati sweep tells at once where the gradient is defined
            aux = auxiliary_system(self.dynamics, self.cost, res.X, res.U, res.lam, res.free)
            Hxx, Huu, Hux, fx, fu_free, qxx, _ = aux
            z = torch.zeros_like
            gains = lqr_backward(Hxx, Huu, Hux, z(res.X[:, :-1]), z(res.U), fx, fu_free, qxx, z(res.X[:, -1]))
            res.grad_ok = gains.ok & torch.isfinite(res.X).flatten(1).all(-1)
        res.X, res.U = ILQRFunction.apply(self.solver, res, aux, x0, *theta)
        res.cost = self.cost.total(res.X, res.U)  # (B,) exact gradient by the chain rule through X*, U*
        return res
