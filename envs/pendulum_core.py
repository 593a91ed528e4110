"""PendulumMPC mechanics as one pure batched function, shared by the single and the vector env.

The plant is `torchtraj.control.Pendulum` (``θ̈ = k sin θ + u``, θ = 0 upright, RK4); the
controller is receding-horizon iLQR (`torchtraj.control.ILQR`) whose cost weights the agent
chooses. All B sub-environments are solved in one batched iLQR call.

Notation: B sub-environments, H MPC horizon (steps), state (θ, ω), control u.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from envs._checks import Timing, check_bool, check_int, check_number
from torchtraj.control import ILQR, FunctionCost, ILQRSettings, Pendulum, SolverStatus

__all__ = ["PendulumConfig", "PendulumState", "mpc_step", "sample_start", "observe", "weights",
           "ILQR_ERROR"]

ILQR_ERROR = -2  # info["mpc_status"] when the solver raised (zero torque is applied)


@dataclass(frozen=True)
class PendulumConfig:
    """Constants of PendulumMPC (see the env docstring)."""

    k: float = 6.0
    dt: float = 0.05
    max_torque: float = 2.0
    max_speed: float = 8.0
    horizon: int = 25
    n_exec: int = 2
    mpc_iters: int = 10
    control_weight: float = 0.05
    angle_weight: float = 1.0
    velocity_weight: float = 0.05
    terminal_weight: float = 10.0
    weight_range: float = 1.0
    warm_start: bool = True

    def __post_init__(self):
        check_int("horizon", self.horizon, 1)
        check_int("n_exec", self.n_exec, 1, self.horizon, what=f" (horizon = {self.horizon})")
        check_int("mpc_iters", self.mpc_iters, 1)
        if not self.max_torque > 0:  # NaN fails here too
            raise ValueError(f"max_torque: expected > 0, got {self.max_torque!r}")
        check_number("max_torque", self.max_torque)
        for name in ("k", "dt", "max_speed"):
            if not math.isfinite(float(getattr(self, name))):
                raise ValueError(f"{name}: expected a finite number, got {getattr(self, name)!r}")
        check_number("dt", self.dt)
        check_bool("warm_start", self.warm_start)


@dataclass
class PendulumState:
    """x: (B, 2) (θ, ω); U: (B, H, 1) the last MPC controls; has_plan: (B,) bool; last_u: (B,)."""

    x: Tensor
    U: Tensor
    has_plan: Tensor
    last_u: Tensor

    def select(self, index) -> "PendulumState":
        return PendulumState(self.x[index], self.U[index], self.has_plan[index], self.last_u[index])

    @staticmethod
    def cat(states: list["PendulumState"]) -> "PendulumState":
        return PendulumState(*(torch.cat([getattr(s, f) for s in states]) for f in ("x", "U", "has_plan", "last_u")))


def sample_start(rng: np.random.Generator, config: PendulumConfig) -> PendulumState:
    """θ ~ U(-π, π), ω ~ U(-1, 1) (Gymnasium's Pendulum), no plan yet (batch 1, float64)."""
    x = torch.tensor([[rng.uniform(-math.pi, math.pi), rng.uniform(-1.0, 1.0)]], dtype=torch.float64)
    return PendulumState(x, torch.zeros(1, config.horizon, 1, dtype=torch.float64), torch.zeros(1, dtype=torch.bool),
                         torch.zeros(1, dtype=torch.float64))


def observe(state: PendulumState) -> np.ndarray:
    """(B, 4) float32: cos θ, sin θ, ω, the last torque."""
    th, om = state.x[:, 0], state.x[:, 1]
    return torch.stack([torch.cos(th), torch.sin(th), om, state.last_u], 1).numpy().astype(np.float32)


def weights(action: Tensor, config: PendulumConfig) -> Tensor:
    """(B, 3) MPC weights (angle, velocity, terminal) = defaults * 10 ** (weight_range * action)."""
    base = action.new_tensor([config.angle_weight, config.velocity_weight, config.terminal_weight])
    return base * 10.0 ** (config.weight_range * action)  # (B, 3)


def _wrap(th: Tensor) -> Tensor:
    return torch.remainder(th + math.pi, 2 * math.pi) - math.pi


def mpc_step(state: PendulumState, action: Tensor, config: PendulumConfig):
    """One step of B sub-environments: solve the MPC (one batched iLQR), apply its first n_exec torques.

    Args:
        state: `PendulumState` (B). action: (B, 3) in [-1, 1] (log-scaled cost weights, see `weights`).
        config: `PendulumConfig`.

    Returns:
        (new state, reward (B,) numpy, info: dict of (B,) numpy arrays).
    """
    B, n_exec = state.x.shape[0], config.n_exec
    w = weights(action, config)  # (B, 3)
    wa, wv, wt = w[:, 0:1], w[:, 1:2], w[:, 2]
    r = config.control_weight
    cost = FunctionCost(
        running=lambda X, U: wa * (1 - torch.cos(X[..., 0])) + 0.5 * wv * X[..., 1] ** 2 + 0.5 * r * U[..., 0] ** 2,
        terminal=lambda x: wt * ((1 - torch.cos(x[:, 0])) + 0.05 * x[:, 1] ** 2))
    plant = Pendulum(k=config.k, dt=config.dt)
    U0 = torch.zeros_like(state.U)
    if config.warm_start:  # the previous plan shifted by the executed steps, its last torque held
        shifted = torch.cat([state.U[:, n_exec:], state.U[:, -1:].expand(B, n_exec, 1)], 1)  # (B, H, 1)
        U0 = torch.where(state.has_plan[:, None, None], shifted, U0)
    warm = state.has_plan & config.warm_start
    t0 = time.perf_counter()
    try:
        res = ILQR(plant, cost, u_lower=-config.max_torque, u_upper=config.max_torque,
                   settings=ILQRSettings(max_iter=config.mpc_iters, tol_grad=1e-6)).solve(state.x, U_init=U0)
        U, status, iters = res.U, res.status, res.iterations
        error = ""
    except Exception as err:  # a solver failure is reported in info, never raised from step
        U, status = torch.zeros_like(U0), torch.full((B,), ILQR_ERROR)
        iters, error = torch.zeros(B, dtype=torch.long), f"{type(err).__name__}: {err}"
    mpc_time = time.perf_counter() - t0
    x, reward = state.x, torch.zeros(B, dtype=torch.float64)
    with torch.no_grad():
        for t in range(n_exec):  # the true plant, the same model as the MPC's
            u = U[:, t].clamp(-config.max_torque, config.max_torque)  # (B, 1)
            reward = reward - (_wrap(x[:, 0]) ** 2 + 0.1 * x[:, 1] ** 2 + 0.001 * u[:, 0] ** 2)
            x = plant(x, u)  # (B, 2)
            x = torch.stack([x[:, 0], x[:, 1].clamp(-config.max_speed, config.max_speed)], 1)
    x = torch.stack([_wrap(x[:, 0]), x[:, 1]], 1)
    new = PendulumState(x, U.detach(), torch.ones(B, dtype=torch.bool), u[:, 0].detach().clone())
    info = {
        "mpc_status": status.numpy().astype(np.int64),
        "mpc_iterations": iters.numpy().astype(np.int64),
        "warm_start": warm.numpy().astype(bool),
        "mpc_time": np.array([Timing(mpc_time)] * B, dtype=object),
        "weights": w.numpy(),
    }
    if error:
        info["mpc_error"] = np.array([error] * B, dtype=object)
    return new, reward.numpy(), info


def status_name(code: int) -> str:
    """The `SolverStatus` name of an iLQR status code (or "ILQR_ERROR")."""
    return "ILQR_ERROR" if code == ILQR_ERROR else SolverStatus(int(code)).name
