"""Discrete-time dynamics ``x[t+1] = f(x[t], u[t]; θ)`` as batched torch modules.

Shapes: a dynamics module is called as ``f(x, u)`` with ``x (..., B, n)`` and
``u (..., B, m)``: the last batch dim is the problem index ``B``; rollouts call it with
``(B, n)``, derivative passes with time-major ``(T, B, n)``. A per-problem parameter of
shape ``(B,)`` therefore broadcasts against ``x[..., i]``.

θ (what gradients reach): every parameter and every buffer of the module that requires
grad (see :meth:`Dynamics.theta`). A tensor only captured in a closure is invisible.
"""
from __future__ import annotations

import math
import numbers
from typing import Callable

import torch
from torch import Tensor, nn

from torchtraj.control._derivatives import dynamics_jacobians, grad_tensors

__all__ = [
    "Dynamics", "ContinuousDynamics", "FunctionDynamics", "Pendulum", "CartPole",
    "DoubleIntegrator", "KinematicIntegrator", "INTEGRATORS",
]


def _euler(fc: Callable, x: Tensor, u: Tensor, dt: float) -> Tensor:
    return x + dt * fc(x, u)


def _rk4(fc: Callable, x: Tensor, u: Tensor, dt: float) -> Tensor:
    k1 = fc(x, u)
    k2 = fc(x + 0.5 * dt * k1, u)
    k3 = fc(x + 0.5 * dt * k2, u)
    k4 = fc(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _midpoint(fc: Callable, x: Tensor, u: Tensor, dt: float) -> Tensor:
    return x + dt * fc(x + 0.5 * dt * fc(x, u), u)


INTEGRATORS: dict[str, Callable] = {"euler": _euler, "midpoint": _midpoint, "rk4": _rk4}


def _check_dt(dt, name: str = "dt") -> float:
    """A time step: a finite real number > 0."""
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real):
        raise TypeError(f"{name}: expected a float > 0, received {type(dt).__name__} {dt!r}")
    if not (math.isfinite(float(dt)) and float(dt) > 0.0):
        raise ValueError(f"{name}: expected a finite float > 0, received {dt}")
    return float(dt)


def _check_dim(v, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise TypeError(f"{name}: expected an int >= 1, received {type(v).__name__} {v!r}")
    if v < 1:
        raise ValueError(f"{name}: expected an int >= 1, received {v}")
    return int(v)


def _as_param(value, name: str) -> Tensor:
    """Float or tensor -> tensor (a tensor keeps its graph so gradients can reach it)."""
    if isinstance(value, Tensor):
        if not value.is_floating_point():
            raise TypeError(f"{name}: expected a floating tensor, received {value.dtype}")
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name}: expected finite values, received NaN/inf")
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite number, received {value}")
        return torch.tensor(float(value), dtype=torch.get_default_dtype())
    raise TypeError(f"{name}: expected a float or a torch.Tensor, received {type(value).__name__}")


class Dynamics(nn.Module):
    """Base class: discrete-time dynamics with ``n_state`` states and ``n_control`` controls.

    Subclasses implement :meth:`step`. :meth:`jacobians` comes from autograd unless a
    subclass overrides it with an analytic one.
    """

    def __init__(self, n_state: int, n_control: int):
        super().__init__()
        self.n_state, self.n_control = _check_dim(n_state, "n_state"), _check_dim(n_control, "n_control")

    def step(self, x: Tensor, u: Tensor) -> Tensor:  # pragma: no cover - abstract
        """Next state ``(..., n)`` from ``x (..., n)`` and ``u (..., m)``."""
        raise NotImplementedError

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        return self.step(x, u)

    def jacobians(self, X: Tensor, U: Tensor) -> tuple[Tensor, Tensor]:
        """``f_x (B,T,n,n)`` and ``f_u (B,T,n,m)`` at ``X (B,T,n)``, ``U (B,T,m)``."""
        fx, fu = dynamics_jacobians(self, X.transpose(0, 1), U.transpose(0, 1))  # (T, B, ...)
        return fx.transpose(0, 1), fu.transpose(0, 1)

    def theta(self) -> list[Tensor]:
        """Tensors that gradients of a differentiable solve reach (parameters and buffers requiring grad)."""
        return grad_tensors(self)


class ContinuousDynamics(Dynamics):
    """``ẋ = f_c(x, u)`` discretized with step ``dt`` by ``method`` (one of :data:`INTEGRATORS`).

    Subclasses implement :meth:`derivative`.
    """

    def __init__(self, n_state: int, n_control: int, dt: float, method: str = "rk4"):
        super().__init__(n_state, n_control)
        if not isinstance(method, str) or method not in INTEGRATORS:
            raise ValueError(f"method: expected one of {sorted(INTEGRATORS)}, received {method!r}")
        self.dt, self.method = _check_dt(dt), method

    def derivative(self, x: Tensor, u: Tensor) -> Tensor:  # pragma: no cover - abstract
        """Time derivative ``ẋ (..., n)``."""
        raise NotImplementedError

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        return INTEGRATORS[self.method](self.derivative, x, u, self.dt)


class FunctionDynamics(ContinuousDynamics):
    """Any torch function as dynamics.

    Args:
        fn: ``fn(x, u) -> x_next`` (discrete, ``dt=None``) or ``-> ẋ`` (continuous, ``dt`` given).
        n_state, n_control: dimensions.
        dt: step of the discretization; ``None`` means ``fn`` is already discrete.
        method: integrator name when ``dt`` is given.
        params: tensors ``fn`` reads that gradients should reach (kept as buffers, name ``p0``, ``p1``...).
    """

    def __init__(self, fn: Callable, n_state: int, n_control: int, dt: float | None = None,
                 method: str = "rk4", params: list[Tensor] | tuple[Tensor, ...] = ()):
        super().__init__(n_state, n_control, 1.0 if dt is None else dt, method)
        if not callable(fn):
            raise TypeError(f"fn: expected a callable, received {type(fn).__name__}")
        self.fn, self.discrete = fn, dt is None
        for i, p in enumerate(params):
            if isinstance(p, nn.Parameter):
                self.register_parameter(f"p{i}", p)
            else:
                self.register_buffer(f"p{i}", _as_param(p, f"params[{i}]"))

    def derivative(self, x: Tensor, u: Tensor) -> Tensor:
        return self.fn(x, u)

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        return self.fn(x, u) if self.discrete else super().step(x, u)


class Pendulum(ContinuousDynamics):
    """Todorov's pendulum: ``ẋ1 = x2``, ``ẋ2 = k sin(x1) + u``; ``x1 = 0`` is upright.

    Args:
        k: gravity over length, float or tensor (scalar or ``(B,)``; may require grad).
        dt: time step. method: integrator.
    """

    def __init__(self, k: float | Tensor = 1.0, dt: float = 0.05, method: str = "rk4"):
        super().__init__(2, 1, dt, method)
        self.register_buffer("k", _as_param(k, "k"))

    def derivative(self, x: Tensor, u: Tensor) -> Tensor:
        return torch.stack([x[..., 1], self.k * torch.sin(x[..., 0]) + u[..., 0]], -1)  # (..., 2)


class CartPole(ContinuousDynamics):
    """Cart-pole (Barto, Sutton & Anderson; gymnasium's physics), ``θ = 0`` upright.

    State ``(p, θ, ṗ, θ̇)``, control: horizontal force on the cart. Parameters (float or
    tensor): ``gravity``, ``mass_cart``, ``mass_pole``, ``half_length``.
    """

    def __init__(self, gravity=9.8, mass_cart=1.0, mass_pole=0.1, half_length=0.5,
                 dt: float = 0.05, method: str = "rk4"):
        super().__init__(4, 1, dt, method)
        for name, v in (("gravity", gravity), ("mass_cart", mass_cart), ("mass_pole", mass_pole),
                        ("half_length", half_length)):
            self.register_buffer(name, _as_param(v, name))

    def derivative(self, x: Tensor, u: Tensor) -> Tensor:
        th, pd, thd, F = x[..., 1], x[..., 2], x[..., 3], u[..., 0]
        mp, l = self.mass_pole, self.half_length
        M = self.mass_cart + mp
        s, c = torch.sin(th), torch.cos(th)
        temp = (F + mp * l * thd * thd * s) / M
        thdd = (self.gravity * s - c * temp) / (l * (4.0 / 3.0 - mp * c * c / M))
        pdd = temp - mp * l * thdd * c / M
        return torch.stack([pd, thd, pdd, thdd], -1)  # (..., 4)


class DoubleIntegrator(Dynamics):
    """``p' = p + dt v + dt²/2 u``, ``v' = v + dt u`` in ``dim`` dimensions (exact, linear).

    State ``(p, v)`` of size ``2 dim``, control ``u`` of size ``dim``.
    """

    def __init__(self, dim: int = 1, dt: float = 0.1):
        dim = _check_dim(dim, "dim")
        super().__init__(2 * dim, dim)
        self.dim, self.dt = dim, _check_dt(dt)

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        p, v = x[..., : self.dim], x[..., self.dim:]
        return torch.cat([p + self.dt * v + 0.5 * self.dt ** 2 * u, v + self.dt * u], -1)

    def jacobians(self, X: Tensor, U: Tensor) -> tuple[Tensor, Tensor]:
        d, h = self.dim, self.dt
        eye = torch.eye(d, dtype=X.dtype, device=X.device)
        A = torch.cat([torch.cat([eye, h * eye], 1), torch.cat([0 * eye, eye], 1)], 0)  # (n, n)
        Bm = torch.cat([0.5 * h * h * eye, h * eye], 0)  # (n, m)
        shape = X.shape[:-1]
        return A.expand(*shape, 2 * d, 2 * d), Bm.expand(*shape, 2 * d, d)


class KinematicIntegrator(Dynamics):
    """The planner's kinematic model ``q[t+1] = q[t] + dt·u[t]`` in ``dim`` joints."""

    def __init__(self, dim: int, dt: float = 1.0):
        super().__init__(_check_dim(dim, "dim"), dim)
        self.dt = _check_dt(dt)

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        return x + self.dt * u

    def jacobians(self, X: Tensor, U: Tensor) -> tuple[Tensor, Tensor]:
        eye = torch.eye(self.n_state, dtype=X.dtype, device=X.device)
        shape = X.shape[:-1] + (self.n_state, self.n_state)
        return eye.expand(shape), (self.dt * eye).expand(shape)
