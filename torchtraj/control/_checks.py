"""Input checks at the public boundary of torchtraj.control.

Everything a solver is given is checked once, before any work, with a message that names
the argument and says what was expected and what was received (``ValueError`` for values
and shapes, ``TypeError`` for types, dtypes and devices).

dtype/device policy (no silent casting): the floating tensors of the dynamics and cost
modules must have ``x0``'s dtype and device; 0-dim tensors are exempt (PyTorch's type
promotion lets a 0-dim tensor follow the other operand, e.g. ``Pendulum(k=1.0)`` works in
float64). Move a module with ``module.to(x0.dtype)`` / ``module.to(x0.device)``.
"""
from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor

__all__ = ["check_x0", "check_controls", "check_horizon", "check_problem", "check_bound", "check_modules"]

# shape errors a user's function raises on inputs of the wrong shape
_SHAPE_ERRORS = (RuntimeError, IndexError, ValueError)


def check_x0(x0, n: int) -> Tensor:
    """``x0 (B, n)`` floating and finite."""
    if not isinstance(x0, Tensor):
        raise TypeError(f"x0: expected a torch.Tensor of shape (B, {n}), received {type(x0).__name__}")
    if not x0.is_floating_point():
        raise TypeError(f"x0: expected a floating dtype (float32 or float64), received {x0.dtype}")
    if x0.dim() != 2 or x0.shape[-1] != n:
        raise ValueError(f"x0: expected shape (B, {n}), received {tuple(x0.shape)}")
    if not bool(torch.isfinite(x0).all()):
        bad = (~torch.isfinite(x0)).any(-1).nonzero().flatten().tolist()
        raise ValueError(f"x0: expected finite values, received NaN/inf in problems {bad}")
    return x0


def check_horizon(T, name: str = "horizon") -> int:
    """Horizon ``T >= 1`` (an int or any integral number, not a bool or a float)."""
    if isinstance(T, bool) or not isinstance(T, numbers.Integral):
        raise TypeError(f"{name}: expected an int, received {type(T).__name__} {T!r}")
    if T < 1:
        raise ValueError(f"{name}: expected T >= 1, received {T}")
    return int(T)


def check_controls(U, B: int, m: int, name: str = "U", like: Tensor | None = None) -> Tensor:
    """``U (B, T, m)`` floating, finite, ``T >= 1``, same dtype/device as ``like``."""
    if not isinstance(U, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor of shape ({B}, T, {m}), received {type(U).__name__}")
    if U.dim() != 3 or U.shape[0] != B or U.shape[-1] != m:
        raise ValueError(f"{name}: expected shape ({B}, T, {m}), received {tuple(U.shape)}")
    check_horizon(int(U.shape[1]), f"{name}.shape[1] (the horizon)")
    if like is not None and (U.dtype != like.dtype or U.device != like.device):
        raise TypeError(f"{name}: expected dtype {like.dtype} on {like.device} (as x0), received {U.dtype} on {U.device}")
    if not bool(torch.isfinite(U).all()):
        raise ValueError(f"{name}: expected finite values, received NaN/inf")
    return U


def check_bound(value, name: str):
    """A control limit: None, a real number or a real tensor, never NaN. Returns it unchanged."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, Tensor)):
        raise TypeError(f"{name}: expected None, a float or a torch.Tensor, received {type(value).__name__}")
    if isinstance(value, Tensor):
        if value.is_complex() or value.dtype == torch.bool:
            raise TypeError(f"{name}: expected a real tensor, received {value.dtype}")
        if value.device.type == "meta":  # no values to check (its device is refused at solve)
            return value
        bad = bool(torch.isnan(value).any()) if value.is_floating_point() else False
    else:
        bad = math.isnan(float(value))
    if bad:
        raise ValueError(f"{name}: expected numbers or ±inf (None for no limit), received NaN")
    inf = torch.inf if name == "u_lower" else -torch.inf  # a lower limit of +inf leaves no control
    if bool((torch.as_tensor(value) == inf).any()):
        raise ValueError(f"{name}: expected a limit that leaves some control, received {inf}")
    return value


def check_modules(x0: Tensor, **modules) -> None:
    """Floating tensors of the given modules (non-0-dim) on ``x0``'s dtype and device."""
    for mod_name, mod in modules.items():
        for t_name, t in list(mod.named_parameters()) + list(mod.named_buffers()):
            if t.dim() == 0 and t.device.type == "cpu":
                continue  # 0-dim tensors follow the other operand
            if t.is_floating_point() and t.dtype != x0.dtype:
                raise TypeError(f"{mod_name}: tensor {t_name!r} is {t.dtype} but x0 is {x0.dtype}; "
                                f"use {mod_name}.to({x0.dtype}) or give x0 as {t.dtype}")
            if t.device != x0.device:
                raise TypeError(f"{mod_name}: tensor {t_name!r} is on {t.device} but x0 is on {x0.device}; "
                                f"use {mod_name}.to(x0.device)")


def _check_output(y, shape: tuple, x0: Tensor, what: str) -> None:
    if not isinstance(y, Tensor):
        raise TypeError(f"{what}: expected a torch.Tensor of shape {shape}, received {type(y).__name__}")
    if tuple(y.shape) != shape:
        raise ValueError(f"{what}: expected shape {shape}, received {tuple(y.shape)}")
    if y.dtype != x0.dtype or y.device != x0.device:
        raise TypeError(f"{what}: expected dtype {x0.dtype} on {x0.device} (as x0), received {y.dtype} on {y.device}")


def check_problem(dynamics, cost, x0: Tensor, U: Tensor) -> None:
    """Evaluate the dynamics and the cost once at ``(x0, U)`` and check what they return.

    Calls (no graph): ``dynamics(x0 (B,n), U[:,0] (B,m))`` -> ``(B, n)``, the time-major
    call of the derivative passes ``dynamics(x (1,B,n), u (1,B,m))`` -> ``(1, B, n)``,
    ``cost.running(X (B,T,n), U (B,T,m))`` -> ``(B, T)`` and ``cost.terminal(x (B,n))`` -> ``(B,)``.
    """
    check_modules(x0, dynamics=dynamics, cost=cost)
    B, T, m = U.shape
    n = x0.shape[-1]
    cost.check_dimensions(n, m, B, T)
    calls = (
        ("dynamics", f"dynamics(x ({B}, {n}), u ({B}, {m}))", lambda: dynamics(x0, U[:, 0]), (B, n)),
        ("dynamics", f"dynamics(x (1, {B}, {n}), u (1, {B}, {m})) (time-major, as the derivative passes call it)",
         lambda: dynamics(x0[None], U[None, :, 0]), (1, B, n)),
        ("cost", f"cost.running(X ({B}, {T}, {n}), U ({B}, {T}, {m}))",
         lambda: cost.running(x0[:, None].expand(B, T, n), U), (B, T)),
        ("cost", f"cost.terminal(x_T ({B}, {n}))", lambda: cost.terminal(x0), (B,)),
    )
    with torch.no_grad():
        for who, what, call, shape in calls:
            try:
                y = call()
            except _SHAPE_ERRORS as err:
                raise ValueError(f"{who}: {what} failed ({type(err).__name__}: {err}); expected it to return "
                                 f"shape {shape}") from err
            _check_output(y, shape, x0, f"{who}: {what}")
