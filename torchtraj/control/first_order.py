"""First-order methods on the costate gradient: steepest descent and nonlinear CG.

Both minimize ``J(w) = J(U = Φ w)`` (``Φ`` from a :class:`ControlParametrization`,
identity by default) for a batch of problems, each with its own step size and status,
with a backtracking Armijo line search that starts from the last accepted step times
``grow``. CG is Polak-Ribière+ with a restart to steepest descent when the direction is
not a descent direction or every ``restart`` iterations.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch
from torch import Tensor

from torchtraj.control._checks import check_controls, check_problem, check_x0
from torchtraj.control.costs import Cost
from torchtraj.control.dynamics import Dynamics
from torchtraj.control.ilqr import SolverStatus, update_status
from torchtraj.control.param import ControlParametrization
from torchtraj.control.pmp import rollout, unchecked_costate_gradient

__all__ = ["FirstOrderSettings", "FirstOrderResult", "steepest_descent", "conjugate_gradient"]


@dataclass(frozen=True)
class FirstOrderSettings:
    """Settings.

    Attributes:
        max_iter: iterations at most. tol_grad: stop when ``max |∂J/∂w|`` is below it.
        step_init: first trial step. grow, shrink: step factors. ls_steps: trials per line search.
        armijo: sufficient-decrease constant. restart: CG restart period (None: the number of weights).
        expand: after an Armijo step, keep growing it while the cost decreases (a cheap
            approximation of the exact line search that CG's theory assumes).
    """

    max_iter: int = 200
    tol_grad: float = 1e-6
    step_init: float = 1.0
    grow: float = 2.0
    shrink: float = 0.5
    ls_steps: int = 40
    armijo: float = 1e-4
    restart: int | None = None
    expand: bool = False

    def __post_init__(self):
        for name in ("max_iter", "ls_steps") + (("restart",) if self.restart is not None else ()):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"{name}: expected an int, received {type(v).__name__} {v!r}")
        if self.max_iter < 0 or self.ls_steps < 1 or (self.restart is not None and self.restart < 1):
            raise ValueError(f"max_iter, ls_steps, restart: expected >= 0, >= 1, >= 1 (or None), received "
                             f"{self.max_iter}, {self.ls_steps}, {self.restart}")
        for name, ok, want in (("tol_grad", lambda v: v >= 0, ">= 0"), ("step_init", lambda v: v > 0, "> 0"),
                               ("grow", lambda v: v >= 1, ">= 1"), ("shrink", lambda v: 0 < v < 1, "in (0, 1)"),
                               ("armijo", lambda v: 0 < v < 1, "in (0, 1)")):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not ok(v):
                raise ValueError(f"{name}: expected a finite number {want}, received {v!r}")


@dataclass
class FirstOrderResult:
    """``U (B,T,m)``, ``w (B,K,m)``, ``cost (B,)``, ``status (B,)``, ``iterations (B,)``,
    ``grad_norm (B,)``, ``history (iters+1, B)`` cost per iteration, ``times (iters+1,)`` seconds."""

    U: Tensor
    w: Tensor
    cost: Tensor
    status: Tensor
    iterations: Tensor
    grad_norm: Tensor
    history: Tensor
    times: Tensor


def _run(method: str, dynamics: Dynamics, cost: Cost, x0: Tensor, w0: Tensor,
         param: ControlParametrization | None, st: FirstOrderSettings) -> FirstOrderResult:
    if not isinstance(dynamics, Dynamics):
        raise TypeError(f"dynamics: expected a torchtraj.control.Dynamics, received {type(dynamics).__name__}")
    if not isinstance(cost, Cost):
        raise TypeError(f"cost: expected a torchtraj.control.Cost, received {type(cost).__name__}")
    if param is not None and not isinstance(param, ControlParametrization):
        raise TypeError(f"parametrization: expected a ControlParametrization, received {type(param).__name__}")
    if not isinstance(st, FirstOrderSettings):
        raise TypeError(f"settings: expected FirstOrderSettings, received {type(st).__name__}")
    check_x0(x0, dynamics.n_state)
    B, m = x0.shape[0], dynamics.n_control
    if param is None:
        check_controls(w0, B, m, "w0", like=x0)
        to_U, to_w = (lambda w: w), (lambda g: g)
    else:
        param = param.to(x0.dtype)
        to_U, to_w = param, param.grad
        if not isinstance(w0, Tensor):
            raise TypeError(f"w0: expected a torch.Tensor (B, K, m), received {type(w0).__name__}")
        check_controls(to_U(w0), B, m, "w0", like=x0)
    check_problem(dynamics, cost, x0, to_U(w0))
    t0 = time.perf_counter()
    w = w0.detach().clone()  # (B, K, m)

    def value(w_):
        with torch.no_grad():
            U_ = to_U(w_)
            return cost.total(rollout(dynamics, x0, U_), U_)  # (B,)

    def value_grad(w_):
        cg = unchecked_costate_gradient(dynamics, cost, x0, to_U(w_))
        return cg.cost, to_w(cg.grad)

    J, g = value_grad(w)
    d = -g
    step = torch.full((B,), st.step_init, dtype=x0.dtype, device=x0.device)
    status = torch.full((B,), int(SolverStatus.RUNNING), dtype=torch.long, device=x0.device)
    status[~torch.isfinite(J)] = int(SolverStatus.NONFINITE)
    iters = torch.zeros(B, dtype=torch.long, device=x0.device)
    restart = st.restart or w.shape[1] * w.shape[2]
    history, times = [J.clone()], [0.0]
    for it in range(st.max_iter + 1):
        gnorm = g.abs().flatten(1).amax(-1)
        if update_status(status, gnorm, st.tol_grad, it, st.max_iter):
            break
        running = status == SolverStatus.RUNNING
        slope = (g * d).flatten(1).sum(-1)  # (B,)
        bad = slope >= 0
        d = torch.where(bad[:, None, None], -g, d)
        slope = torch.where(bad, -(g * g).flatten(1).sum(-1), slope)
        trial = step * st.grow
        accepted = torch.zeros_like(running)
        w_new, J_new = w.clone(), J.clone()
        for _ in range(st.ls_steps):
            trying = running & ~accepted
            if not bool(trying.any()):
                break
            wc = w + trial[:, None, None] * d
            Jc = value(wc)
            take = trying & torch.isfinite(Jc) & (Jc <= J + st.armijo * trial * slope)
            w_new[take], J_new[take], step[take] = wc[take], Jc[take], trial[take]
            accepted = accepted | take
            trial = torch.where(accepted, trial, trial * st.shrink)
        if st.expand:  # approximate exact line search: grow the accepted step while the cost falls
            growing = accepted & running
            for _ in range(st.ls_steps):
                if not bool(growing.any()):
                    break
                trial = step * st.grow
                wc = w + trial[:, None, None] * d
                Jc = value(wc)
                better = growing & torch.isfinite(Jc) & (Jc < J_new)
                w_new[better], J_new[better], step[better] = wc[better], Jc[better], trial[better]
                growing = better
        status[running & ~accepted] = int(SolverStatus.STALLED)
        w = w_new
        J_new, g_new = value_grad(w)
        if method == "cg":
            y = g_new - g
            beta = ((g_new * y).flatten(1).sum(-1) / (g * g).flatten(1).sum(-1).clamp_min(1e-300)).clamp_min(0.0)
            if (it + 1) % restart == 0:
                beta = torch.zeros_like(beta)
            d = -g_new + beta[:, None, None] * d
        else:
            d = -g_new
        keep = running & accepted
        J = torch.where(keep, J_new, J)
        g = torch.where(keep[:, None, None], g_new, g)
        iters = iters + running.long()
        history.append(J.clone()), times.append(time.perf_counter() - t0)
    return FirstOrderResult(U=to_U(w).detach(), w=w, cost=J, status=status, iterations=iters, grad_norm=gnorm,
                            history=torch.stack(history), times=torch.tensor(times))


def steepest_descent(dynamics: Dynamics, cost: Cost, x0: Tensor, w0: Tensor,
                     parametrization: ControlParametrization | None = None,
                     settings: FirstOrderSettings = FirstOrderSettings()) -> FirstOrderResult:
    """Steepest descent with an Armijo line search on the costate gradient.

    Args:
        dynamics, cost: the problem. x0: ``(B, n)``.
        w0: initial controls ``(B, T, m)`` or, with ``parametrization``, weights ``(B, K, m)``.
        parametrization: optional :class:`ControlParametrization` ``U = Φ w``.
        settings: :class:`FirstOrderSettings`.
    """
    return _run("sd", dynamics, cost, x0, w0, parametrization, settings)


def conjugate_gradient(dynamics: Dynamics, cost: Cost, x0: Tensor, w0: Tensor,
                       parametrization: ControlParametrization | None = None,
                       settings: FirstOrderSettings = FirstOrderSettings()) -> FirstOrderResult:
    """Nonlinear conjugate gradient (Polak-Ribière+) with the same line search; arguments as
    :func:`steepest_descent`."""
    return _run("cg", dynamics, cost, x0, w0, parametrization, settings)
