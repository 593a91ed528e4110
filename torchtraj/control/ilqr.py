"""iLQR / DDP for a batch of problems: Riccati backward pass, line-searched forward pass.

Each iteration, per problem: derivatives at the nominal trajectory, costates and the
gradient ``∂J/∂U`` (:mod:`.pmp`), a backward Riccati sweep (:func:`.lqr.lqr_backward`)
with ``Q_uu + μI`` and, with control limits, a box QP per step (clamped rows get no
feedback), then a closed-loop forward pass ``u = clip(ū + αk + K(x - x̄))`` for
``α = 1, ½, ¼, …`` accepted when the decrease is at least ``armijo`` times the model's.
``hessian="gauss_newton"`` is iLQR (dynamics linearized); ``"newton"`` adds the
second-order dynamics terms ``λ_{t+1}ᵀ f_zz`` with the costates of the nominal
trajectory, i.e. the exact Newton step on ``J(U)`` (DDP-like, quadratic convergence).
μ shrinks after a success and grows after a failure; past ``reg_max`` the problem stops
with ``STALLED``. Finished problems keep their solution while the rest go on.

Newton (DDP) globalization: far from a minimum the Newton model can be non-convex
(``Q_uu`` indefinite); its box-QP step is then still a descent step of the model, but
often a poor one. In an iteration where some ``Q_uu + μI`` of a problem is not positive
definite and the full Newton step is not accepted, the Gauss-Newton gains are computed as
well and join the line search: at the largest ``α`` where either meets the Armijo
condition, the one with the lower cost is taken (``ILQRResult.gn_steps`` counts the steps
won by Gauss-Newton). Where the Newton model is convex, or its full step is accepted,
only Newton runs.
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from enum import IntEnum

import torch
from torch import Tensor

from torchtraj.control._checks import check_bound, check_controls, check_horizon, check_problem, check_x0
from torchtraj.control._derivatives import lagrangian_hessian
from torchtraj.control.costs import Cost
from torchtraj.control.dynamics import Dynamics
from torchtraj.control.lqr import lqr_backward
from torchtraj.control.pmp import costates, rollout

__all__ = ["ILQR", "ILQRSettings", "ILQRResult", "SolverStatus", "broadcast_bounds"]


class SolverStatus(IntEnum):
    """Per-problem outcome."""

    RUNNING = -1
    #: ``max |∂J/∂u|`` projected on the box <= ``tol_grad``, or (only when ``tol_cost > 0``) an
    #: iteration that changed ``J`` by at most ``tol_cost·(1+|J|)``
    CONVERGED = 0
    MAX_ITER = 1  #: iteration limit reached first
    STALLED = 2  #: no descent step even with the largest regularization
    NONFINITE = 3  #: the initial rollout or cost was NaN/inf


def update_status(status: Tensor, gnorm: Tensor, tol: float, it: int, max_iter: int) -> bool:
    """Mark running problems CONVERGED (gradient norm <= tol) or, at the last iteration,
    MAX_ITER, in place; True when no problem is left running."""
    running = status == SolverStatus.RUNNING
    status[running & (gnorm <= tol)] = int(SolverStatus.CONVERGED)
    running = status == SolverStatus.RUNNING
    if not bool(running.any()):
        return True
    if it == max_iter:
        status[running] = int(SolverStatus.MAX_ITER)
        return True
    return False


@dataclass(frozen=True)
class ILQRSettings:
    """Solver settings (defaults follow Tassa, Mansard & Todorov 2014 where they give one).

    Attributes:
        max_iter: iterations at most.
        tol_grad: converged when ``max |∂J/∂u|`` (projected on the box) is below it.
        tol_cost: converged when an iteration lowers ``J`` by at most ``tol_cost·(1+|J|)``;
            ``0`` disables this test (then CONVERGED always means the gradient test held).
        reg_init, reg_min, reg_max, reg_factor: the ``μ`` schedule of ``Q_uu + μI``.
        line_search_steps: tries ``α = 1, ½, …`` per iteration.
        armijo: accept when ``J_new - J <= armijo · model decrease``.
        hessian: ``"gauss_newton"`` (iLQR) or ``"newton"`` (second-order dynamics terms).
    """

    max_iter: int = 100
    tol_grad: float = 1e-8
    tol_cost: float = 1e-12
    reg_init: float = 1e-6
    reg_min: float = 1e-9
    reg_max: float = 1e10
    reg_factor: float = 10.0
    line_search_steps: int = 12
    armijo: float = 1e-4
    hessian: str = "gauss_newton"

    def __post_init__(self):
        if self.hessian not in ("gauss_newton", "newton"):
            raise ValueError(f"hessian: expected one of ['gauss_newton', 'newton'], received {self.hessian!r}")
        for name in ("max_iter", "line_search_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"{name}: expected an int, received {type(v).__name__} {v!r}")
        if self.max_iter < 0 or self.line_search_steps < 1:
            raise ValueError(f"max_iter, line_search_steps: expected >= 0 and >= 1, received {self.max_iter}, "
                             f"{self.line_search_steps}")
        for name in ("tol_grad", "tol_cost", "reg_init", "reg_min", "reg_max", "reg_factor", "armijo"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name}: expected a finite number >= 0, received {v!r}")
        if not self.reg_min <= self.reg_init <= self.reg_max:
            raise ValueError(f"reg_min, reg_init, reg_max: expected reg_min <= reg_init <= reg_max, received "
                             f"{self.reg_min}, {self.reg_init}, {self.reg_max}")
        if self.reg_factor <= 1:
            raise ValueError(f"reg_factor: expected > 1, received {self.reg_factor}")
        if self.reg_init <= 0 and self.reg_max <= 0:
            raise ValueError("reg_max: expected > 0 (a failed step must be able to raise the regularization)")
        if not 0 < self.armijo < 1:
            raise ValueError(f"armijo: expected 0 < armijo < 1, received {self.armijo}")


@dataclass
class ILQRResult:
    """Per-problem results (batch first).

    Attributes:
        X ``(B,T+1,n)``, U ``(B,T,m)``, cost ``(B,)``, status ``(B,)`` (:class:`SolverStatus`),
        iterations ``(B,)``, grad_norm ``(B,)``, reg ``(B,)`` final μ,
        K ``(B,T,m,n)`` feedback gains of the last backward pass, lam ``(B,T+1,n)`` costates,
        free ``(B,T,m)`` controls not at a limit at the solution (a control with equal limits is
        never free), history ``(iters+1, B)`` cost per iteration,
        times ``(iters+1,)`` seconds since the start at each entry of history,
        gn_steps ``(B,)`` (``hessian="newton"``) accepted steps taken from the Gauss-Newton
        gains (see the module docstring), grad_ok ``(B,)`` (:class:`DifferentiableILQR` only)
        False where the gradient of that problem is not defined (set to zero, see there).
    """

    X: Tensor
    U: Tensor
    cost: Tensor
    status: Tensor
    iterations: Tensor
    grad_norm: Tensor
    reg: Tensor
    K: Tensor
    lam: Tensor
    free: Tensor
    history: Tensor
    times: Tensor = field(repr=False, default=None)
    gn_steps: Tensor = None
    grad_ok: Tensor = None


def broadcast_bounds(bound, B: int, T: int, m: int, like: Tensor, name: str) -> Tensor | None:
    """A float, ``(m,)``, ``(B,1,m)`` or ``(B,T,m)`` bound -> ``(B,T,m)`` (None stays None)."""
    if bound is None:
        return None
    if isinstance(bound, Tensor) and bound.device != like.device:
        raise TypeError(f"{name}: expected a tensor on {like.device} (as x0), received {bound.device}")
    b = torch.as_tensor(bound, dtype=like.dtype, device=like.device)
    try:
        return b.expand(B, T, m)
    except RuntimeError:
        raise ValueError(f"{name}: expected a float or a tensor broadcastable to ({B}, {T}, {m}), "
                         f"received shape {tuple(b.shape)}") from None


def _clip(U: Tensor, lo: Tensor | None, hi: Tensor | None) -> Tensor:
    if lo is not None:
        U = torch.maximum(U, lo)
    if hi is not None:
        U = torch.minimum(U, hi)
    return U


def _gauss_newton_candidate(nonconvex, gn_args, reg, dlo, dhi, won):
    """Gauss-Newton gains for the problems whose Newton model is not convex and whose full
    Newton step was not accepted (``won != 0``), or None when there are none."""
    want = nonconvex & (won != 0)
    if not bool(want.any()):
        return None
    gn = lqr_backward(*gn_args, reg=reg, lower=dlo, upper=dhi)
    return gn, gn.ok & want


def _select_gains(mask: Tensor, a, b):
    """Per problem: gains ``a`` where ``mask`` else ``b``."""
    out = {}
    for name in ("K", "k", "V", "v", "dV", "ok", "free", "convex"):
        ta, tb = getattr(a, name), getattr(b, name)
        out[name] = torch.where(mask.reshape(-1, *([1] * (ta.dim() - 1))), ta, tb)
    return type(a)(**out)


class ILQR:
    """Batched iLQR/DDP solver.

    Args:
        dynamics: a :class:`Dynamics`.
        cost: a :class:`Cost`.
        u_lower, u_upper: control limits (float, ``(m,)`` or ``(B,T,m)``), or None.
        settings: :class:`ILQRSettings`.

    :meth:`solve` checks its inputs once, before any work (``ValueError``/``TypeError`` naming
    the argument): ``x0``, the horizon, the limits (no NaN, ``u_lower <= u_upper``), the
    dtype/device of the dynamics' and cost's tensors against ``x0`` (no silent casting;
    0-dim tensors exempt), and one evaluation of the dynamics and the cost to check the
    shapes and dtypes they return (see :func:`torchtraj.control._checks.check_problem`).

    Example:
        >>> from torchtraj.control import ILQR, Pendulum, QuadraticCost
        >>> import torch
        >>> f64 = torch.float64
        >>> cost = QuadraticCost(None, 0.01 * torch.eye(1, dtype=f64), Q_T=100 * torch.eye(2, dtype=f64))
        >>> res = ILQR(Pendulum(k=1.0), cost).solve(torch.tensor([[3.14159, 0.0]], dtype=f64), horizon=60)
        >>> int(res.status[0]), bool(res.X[0, -1].abs().max() < 0.01)
        (0, True)
    """

    def __init__(self, dynamics: Dynamics, cost: Cost, u_lower=None, u_upper=None,
                 settings: ILQRSettings = ILQRSettings()):
        if not isinstance(dynamics, Dynamics):
            raise TypeError(f"dynamics: expected a torchtraj.control.Dynamics, received {type(dynamics).__name__}")
        if not isinstance(cost, Cost):
            raise TypeError(f"cost: expected a torchtraj.control.Cost, received {type(cost).__name__}")
        if not isinstance(settings, ILQRSettings):
            raise TypeError(f"settings: expected ILQRSettings, received {type(settings).__name__}")
        self.dynamics, self.cost, self.settings = dynamics, cost, settings
        self.u_lower, self.u_upper = check_bound(u_lower, "u_lower"), check_bound(u_upper, "u_upper")
        if u_lower is not None and u_upper is not None:
            try:
                bad = bool((torch.as_tensor(u_lower) > torch.as_tensor(u_upper)).any())
            except RuntimeError:
                bad = False  # shapes that do not broadcast here are reported at solve
            if bad:
                raise ValueError(f"u_lower, u_upper: expected u_lower <= u_upper everywhere, received {u_lower}, "
                                 f"{u_upper}")

    def solve(self, x0: Tensor, U_init: Tensor | None = None, horizon: int | None = None) -> ILQRResult:
        """Solve from ``x0 (B, n)``; warm start with ``U_init (B, T, m)`` or give ``horizon`` (zeros)."""
        dyn = self.dynamics
        check_x0(x0, dyn.n_state)
        B, m = x0.shape[0], dyn.n_control
        if U_init is None:
            if horizon is None:
                raise ValueError("U_init, horizon: expected one of them, received neither")
            U = x0.new_zeros(B, check_horizon(horizon), m)
        else:
            U = check_controls(U_init, B, m, "U_init", like=x0).detach().clone()
            if horizon is not None and horizon != U.shape[1]:
                raise ValueError(f"horizon: expected {U.shape[1]} (from U_init), received {horizon}")
        T = U.shape[1]
        lo = broadcast_bounds(self.u_lower, B, T, m, x0, "u_lower")
        hi = broadcast_bounds(self.u_upper, B, T, m, x0, "u_upper")
        if lo is not None and hi is not None and bool((lo > hi).any()):
            raise ValueError("u_lower, u_upper: expected u_lower <= u_upper everywhere")
        check_problem(dyn, self.cost, x0, U)
        with torch.no_grad():
            return self._solve(x0.detach(), _clip(U, lo, hi), lo, hi)

    def _forward(self, x0, X, U, K, k, alpha, lo, hi):
        xs, us, x = [x0], [], x0
        for t in range(U.shape[1]):
            u = U[:, t] + alpha * k[:, t] + (K[:, t] @ (x - X[:, t]).unsqueeze(-1)).squeeze(-1)  # (B, m)
            u = _clip(u, None if lo is None else lo[:, t], None if hi is None else hi[:, t])
            x = self.dynamics(x, u)  # (B, n)
            xs.append(x), us.append(u)
        Xn, Un = torch.stack(xs, 1), torch.stack(us, 1)
        return Xn, Un, self.cost.total(Xn, Un)

    def _line_search(self, x0, X, U, J, cands, lo, hi, second=None):
        """Backtracking on ``α`` over one or two candidate gains at once.

        At each ``α = 1, ½, …`` every candidate still open is tried; a problem takes the
        candidate with the lower cost among those meeting the Armijo condition, at the
        largest such ``α``. ``second()``, called after the full step of the first candidate,
        may return a second candidate ``(gains, trying)`` (or None): it joins from ``α = 1``.

        Returns ``(X, U, J)`` (unchanged where not accepted), ``won (B,)`` the index of the
        accepted candidate (-1: none) and the list of candidates.
        """
        st = self.settings
        Xn, Un, Jn = X.clone(), U.clone(), J.clone()
        won = torch.full_like(J, -1, dtype=torch.long)
        fulls = {}

        def trial(i, alpha, open_, best):
            gains, trying = cands[i]
            act = trying & open_
            if not bool(act.any()):
                return best
            Xc, Uc, Jc = self._forward(x0, X, U, gains.K, gains.k, alpha, lo, hi)
            if alpha == 1.0:
                fulls[i] = (Xc, Uc, Jc)
            model = alpha * gains.dV[:, 0] + alpha ** 2 * gains.dV[:, 1]  # (B,) predicted change (< 0)
            take = act & torch.isfinite(Jc) & (Jc < J) & (Jc - J <= st.armijo * model) & (Jc < best)
            Xn[take], Un[take], Jn[take] = Xc[take], Uc[take], Jc[take]
            won[take] = i
            return torch.where(take, Jc, best)

        alpha = 1.0
        for step in range(st.line_search_steps):
            open_ = won < 0
            best = torch.full_like(J, torch.inf)
            for i in range(len(cands)):
                best = trial(i, alpha, open_, best)
            if step == 0 and second is not None:
                extra = second(won)
                if extra is not None:
                    cands.append(extra)
                    best = trial(len(cands) - 1, alpha, open_, best)
            if not any(bool((tr & (won < 0)).any()) for _, tr in cands):
                break
            alpha *= 0.5
        for i, (gains, trying) in enumerate(cands):
            # roundoff regime: the model predicts a decrease below what J can resolve; a full
            # step that does not raise J is taken (the gradient test decides convergence)
            if i not in fulls:
                continue
            Xc, Uc, Jc = fulls[i]
            model_full = -(gains.dV.sum(-1))
            take = trying & (won < 0) & (model_full <= 1e-10 * (1 + J.abs())) & torch.isfinite(Jc) \
                & (Jc <= J + 1e-13 * (1 + J.abs()))
            Xn[take], Un[take], Jn[take] = Xc[take], Uc[take], Jc[take]
            won[take] = i
        return Xn, Un, Jn, won, cands

    def _solve(self, x0, U, lo, hi) -> ILQRResult:
        dyn, cost, st = self.dynamics, self.cost, self.settings
        B, T, m = U.shape
        t_start = time.perf_counter()
        X = rollout(dyn, x0, U)  # (B, T+1, n)
        J = cost.total(X, U)  # (B,)
        status = torch.full((B,), int(SolverStatus.RUNNING), dtype=torch.long, device=x0.device)
        status[~torch.isfinite(J) | ~torch.isfinite(X).flatten(1).all(-1)] = int(SolverStatus.NONFINITE)
        reg = torch.full((B,), st.reg_init, dtype=x0.dtype, device=x0.device)
        iters = torch.zeros(B, dtype=torch.long, device=x0.device)
        gn_steps = torch.zeros(B, dtype=torch.long, device=x0.device)
        gnorm = torch.full((B,), torch.inf, dtype=x0.dtype, device=x0.device)
        K = x0.new_zeros(B, T, m, x0.shape[1])
        history, times = [J.clone()], [0.0]
        lam = None
        for it in range(st.max_iter + 1):
            fx, fu = dyn.jacobians(X[:, :-1], U)  # (B,T,n,n), (B,T,n,m)
            lx, lu, lxx, luu, lux = cost.running_derivatives(X[:, :-1], U)
            qx, qxx = cost.terminal_derivatives(X[:, -1])
            lam, grad = costates(fx, fu, lx, lu, qx)  # (B,T+1,n), (B,T,m)
            at_lo = (U <= lo) & (grad > 0) if lo is not None else torch.zeros_like(U, dtype=torch.bool)
            at_hi = (U >= hi) & (grad < 0) if hi is not None else torch.zeros_like(U, dtype=torch.bool)
            gproj = torch.where(at_lo | at_hi, torch.zeros_like(grad), grad)
            gnorm = torch.where(status == SolverStatus.NONFINITE, gnorm, gproj.abs().flatten(1).amax(-1))
            if update_status(status, gnorm, st.tol_grad, it, st.max_iter):
                break
            running = status == SolverStatus.RUNNING
            dlo, dhi = None if lo is None else lo - U, None if hi is None else hi - U
            gn_args = (lxx, luu, lux, lx, lu, fx, fu, qxx, qx)
            offer_gn = None
            if st.hessian == "newton":  # exact Hessian of J(U) in the backward pass
                hxx, huu, hux = lagrangian_hessian(dyn, cost, X[:, :-1], U, lam[:, 1:])
                gains = lqr_backward(hxx, huu, hux, lx, lu, fx, fu, qxx, qx, reg=reg, lower=dlo, upper=dhi)
                nonconvex = running & ~(gains.ok & gains.convex)  # then Gauss-Newton may join the search
                offer_gn = functools.partial(_gauss_newton_candidate, nonconvex, gn_args, reg, dlo, dhi)
            else:
                gains = lqr_backward(*gn_args, reg=reg, lower=dlo, upper=dhi)
            Xn, Un, Jn, won, cands = self._line_search(x0, X, U, J, [(gains, gains.ok & running)], lo, hi, offer_gn)
            accepted = won >= 0
            ok = cands[0][1]
            if len(cands) > 1:  # the gains of the step taken (Newton where none was)
                gn, ok2 = cands[1]
                use2 = (won == 1) | (~accepted & ~ok & ok2)
                gains = _select_gains(use2, gn, gains)
                gn_steps = gn_steps + (won == 1).long()
                ok = ok | ok2
            model_full = -(gains.dV.sum(-1))  # (B,) predicted decrease of the full step
            K = torch.where(ok[:, None, None, None], gains.K, K)
            tiny = torch.zeros_like(ok)
            if st.tol_cost > 0:  # cost-change test; with tol_cost = 0 only the gradient test converges
                tiny = ok & ~accepted & (model_full <= st.tol_cost * (1 + J.abs())) & (reg <= 1.0)
                small = accepted & (J - Jn <= st.tol_cost * (1 + J.abs()))
                status[tiny | small] = int(SolverStatus.CONVERGED)
            X, U, J = Xn, Un, Jn
            reg = torch.where(accepted, torch.clamp(reg / st.reg_factor, min=st.reg_min), reg)
            failed = running & ~accepted & ~tiny
            reg = torch.where(failed, torch.clamp(reg * st.reg_factor, min=st.reg_factor * 1e-12), reg)
            status[failed & (reg > st.reg_max)] = int(SolverStatus.STALLED)
            iters = iters + running.long()
            history.append(J.clone()), times.append(time.perf_counter() - t_start)
        free = torch.ones_like(U, dtype=torch.bool)  # (B, T, m) not at a limit at the solution
        if lo is not None:
            free = free & (U > lo)
        if hi is not None:
            free = free & (U < hi)
        return ILQRResult(X=X, U=U, cost=J, status=status, iterations=iters, grad_norm=gnorm, reg=reg, K=K,
                          lam=lam, free=free, history=torch.stack(history), times=torch.tensor(times),
                          gn_steps=gn_steps)
