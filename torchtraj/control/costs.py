"""Costs ``J = Σ_t l(x_t, u_t; θ) + q_T(x_T; θ)`` as batched torch modules.

Shapes: :meth:`Cost.running` receives the states ``X (B, T, n)`` (x_0 .. x_{T-1}) and
controls ``U (B, T, m)`` and returns ``(B, T)``; :meth:`Cost.terminal` receives
``x_T (B, n)`` and returns ``(B,)``. Entry ``(b, t)`` may depend only on ``X[b, t]`` and
``U[b, t]`` (and on ``t`` itself). Derivatives come from autograd unless overridden.
θ: parameters and buffers requiring grad (:meth:`Cost.theta`).
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor, nn

from torchtraj.control._derivatives import grad_tensors, running_derivatives, terminal_derivatives

__all__ = ["Cost", "FunctionCost", "QuadraticCost"]


class Cost(nn.Module):
    """Base class for running plus terminal costs."""

    def running(self, X: Tensor, U: Tensor) -> Tensor:  # pragma: no cover - abstract
        """Running cost ``(B, T)``."""
        raise NotImplementedError

    def terminal(self, xT: Tensor) -> Tensor:
        """Terminal cost ``(B,)``; zero unless overridden."""
        return xT.new_zeros(xT.shape[0])

    def total(self, X: Tensor, U: Tensor) -> Tensor:
        """Total cost ``(B,)`` of a trajectory ``X (B, T+1, n)``, ``U (B, T, m)``."""
        return self.running(X[:, :-1], U).sum(-1) + self.terminal(X[:, -1])

    def running_derivatives(self, X: Tensor, U: Tensor):
        """``l_x (B,T,n), l_u (B,T,m), l_xx (B,T,n,n), l_uu (B,T,m,m), l_ux (B,T,m,n)``."""
        return running_derivatives(self, X, U)

    def terminal_derivatives(self, xT: Tensor):
        """``q_x (B,n), q_xx (B,n,n)``."""
        return terminal_derivatives(self, xT)

    def theta(self) -> list[Tensor]:
        """Tensors that gradients of a differentiable solve reach."""
        return grad_tensors(self)

    def check_dimensions(self, n: int, m: int, B: int, T: int) -> None:
        """Raise ``ValueError`` if the cost cannot take ``n`` states, ``m`` controls, ``B``
        problems and ``T`` steps (called by the solvers before any work; no-op here)."""


class FunctionCost(Cost):
    """Costs from torch functions.

    Args:
        running: ``running(X (B,T,n), U (B,T,m)) -> (B,T)``.
        terminal: ``terminal(x_T (B,n)) -> (B,)`` or ``None`` for zero.
        params: tensors the functions read that gradients should reach (buffers ``p0``, ...).
    """

    def __init__(self, running: Callable, terminal: Callable | None = None,
                 params: list[Tensor] | tuple[Tensor, ...] = ()):
        super().__init__()
        if not callable(running) or (terminal is not None and not callable(terminal)):
            raise TypeError("running, terminal: expected callables")
        self._running, self._terminal = running, terminal
        for i, p in enumerate(params):
            if isinstance(p, nn.Parameter):
                self.register_parameter(f"p{i}", p)
            elif isinstance(p, Tensor):
                self.register_buffer(f"p{i}", p)
            else:
                raise TypeError(f"params[{i}]: expected a torch.Tensor, received {type(p).__name__}")

    def running(self, X: Tensor, U: Tensor) -> Tensor:
        return self._running(X, U)

    def terminal(self, xT: Tensor) -> Tensor:
        return super().terminal(xT) if self._terminal is None else self._terminal(xT)


def _quad(M: Tensor, e: Tensor) -> Tensor:
    """``½ eᵀ M e`` over the last dim; ``M (..., d, d)`` broadcasts against ``e (..., d)``."""
    return 0.5 * (e * (M @ e.unsqueeze(-1)).squeeze(-1)).sum(-1)


class QuadraticCost(Cost):
    """``l = ½‖x - x_ref‖²_Q + ½‖u - u_ref‖²_R``, ``q_T = ½‖x_T - x_goal‖²_{Q_T}``.

    Weights and references are tensors (may require grad) that broadcast from the right:
    ``Q (n,n) | (B,1,n,n) | (B,T,n,n)``, ``x_ref (n,) | (B,1,n) | (B,T,n)``,
    ``Q_T (n,n) | (B,n,n)``, ``x_goal (n,) | (B,n)``; likewise ``R``, ``u_ref``.
    ``None`` means zero (for ``Q_T``: no terminal cost).
    """

    def __init__(self, Q: Tensor | None, R: Tensor, Q_T: Tensor | None = None, x_ref: Tensor | None = None,
                 u_ref: Tensor | None = None, x_goal: Tensor | None = None):
        super().__init__()
        given = {}
        for name, v in (("Q", Q), ("R", R), ("Q_T", Q_T), ("x_ref", x_ref), ("u_ref", u_ref), ("x_goal", x_goal)):
            if v is None and name == "R":
                raise TypeError("R: expected a torch.Tensor (m, m), received None")
            if v is not None:
                if not isinstance(v, Tensor):
                    raise TypeError(f"{name}: expected a torch.Tensor or None, received {type(v).__name__}")
                if not v.is_floating_point():
                    raise TypeError(f"{name}: expected a floating dtype, received {v.dtype}")
                if not bool(torch.isfinite(v).all()):
                    raise ValueError(f"{name}: expected finite values, received NaN/inf")
                given[name] = v
            self.register_buffer(name, v)
        dtypes = {v.dtype for v in given.values()}
        if len(dtypes) > 1:
            raise TypeError(f"{', '.join(given)}: expected one dtype, received "
                            f"{', '.join(f'{k} {v.dtype}' for k, v in given.items())}")
        for name, max_dim in (("Q", 4), ("R", 4), ("Q_T", 3)):
            M = given.get(name)
            if M is None:
                continue
            if M.dim() < 2 or M.dim() > max_dim or M.shape[-1] != M.shape[-2]:
                raise ValueError(f"{name}: expected a square matrix (d, d) with at most {max_dim - 2} batch dims, "
                                 f"received shape {tuple(M.shape)}")
            # a QuadraticCost is convex: ½eᵀMe >= 0 needs the symmetric part of M PSD (with M
            # indefinite the problem is unbounded or needs a general Cost subclass)
            ev = torch.linalg.eigvalsh(0.5 * (M + M.transpose(-1, -2)))
            if bool((ev.amin(-1) < -1e-10 * ev.abs().amax(-1).clamp_min(1.0)).any()):
                raise ValueError(f"{name}: expected a positive semidefinite matrix (a convex QuadraticCost), "
                                 f"received smallest eigenvalue {ev.min().item():.3g}; write a Cost subclass "
                                 f"for a non-convex cost")
        n = {k: given[k].shape[-1] for k in ("Q", "Q_T", "x_ref", "x_goal") if k in given}
        if len(set(n.values())) > 1:
            raise ValueError(f"{', '.join(n)}: expected one state size n, received {n}")
        m = {k: given[k].shape[-1] for k in ("R", "u_ref") if k in given}
        if len(set(m.values())) > 1:
            raise ValueError(f"{', '.join(m)}: expected one control size m, received {m}")

    def check_dimensions(self, n: int, m: int, B: int, T: int) -> None:
        want = {"Q": ((B, T), (n, n)), "R": ((B, T), (m, m)), "Q_T": ((B,), (n, n)), "x_ref": ((B, T), (n,)),
                "u_ref": ((B, T), (m,)), "x_goal": ((B,), (n,))}
        for name, (batch, tail) in want.items():
            v = getattr(self, name)
            if v is None:
                continue
            lead = tuple(v.shape[: v.dim() - len(tail)])
            ok = tuple(v.shape[-len(tail):]) == tail and len(lead) <= len(batch)
            if ok:
                try:
                    ok = torch.broadcast_shapes(lead, batch) == batch
                except RuntimeError:
                    ok = False
            if not ok:
                dims = "(B, T)" if len(batch) == 2 else "(B,)"
                raise ValueError(f"{name}: expected shape {tail} with leading dims broadcastable to {dims} = {batch} "
                                 f"(n = {n} states, m = {m} controls), received {tuple(v.shape)}")

    def running(self, X: Tensor, U: Tensor) -> Tensor:
        ex = X if self.x_ref is None else X - self.x_ref  # (B, T, n)
        eu = U if self.u_ref is None else U - self.u_ref  # (B, T, m)
        out = _quad(self.R, eu)  # (B, T)
        return out if self.Q is None else out + _quad(self.Q, ex)

    def terminal(self, xT: Tensor) -> Tensor:
        if self.Q_T is None:
            return super().terminal(xT)
        e = xT if self.x_goal is None else xT - self.x_goal  # (B, n)
        return _quad(self.Q_T, e)

    def running_derivatives(self, X: Tensor, U: Tensor):
        Bn, T, n = X.shape
        m = U.shape[-1]
        sym = lambda M: 0.5 * (M + M.transpose(-1, -2))  # noqa: E731
        ex = X if self.x_ref is None else X - self.x_ref
        eu = U if self.u_ref is None else U - self.u_ref
        Ruu = sym(self.R).to(X).expand(Bn, T, m, m)
        lu = (Ruu @ eu.unsqueeze(-1)).squeeze(-1)  # (B, T, m)
        if self.Q is None:
            Qxx, lx = X.new_zeros(Bn, T, n, n), X.new_zeros(Bn, T, n)
        else:
            Qxx = sym(self.Q).to(X).expand(Bn, T, n, n)
            lx = (Qxx @ ex.unsqueeze(-1)).squeeze(-1)  # (B, T, n)
        return lx.detach(), lu.detach(), Qxx.detach(), Ruu.detach(), X.new_zeros(Bn, T, m, n)

    def terminal_derivatives(self, xT: Tensor):
        Bn, n = xT.shape
        if self.Q_T is None:
            return xT.new_zeros(Bn, n), xT.new_zeros(Bn, n, n)
        QT = (0.5 * (self.Q_T + self.Q_T.transpose(-1, -2))).to(xT).expand(Bn, n, n)
        e = xT if self.x_goal is None else xT - self.x_goal
        return (QT @ e.unsqueeze(-1)).squeeze(-1).detach(), QT.detach()
