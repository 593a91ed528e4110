"""PendulumMPC-v0: swing a torque-limited pendulum up by tuning a receding-horizon iLQR controller.

## Description

The pendulum of Todorov's lectures (`torchtraj.control.Pendulum`: `θ̈ = k sin θ + u`, θ = 0
upright, k = 6, RK4 with dt = 0.05 s) with `|u| <= 2`, too weak to lift it straight up: it must
swing. The agent does not apply torques; it sets the cost weights of a model-predictive
controller. Each step `torchtraj.control.ILQR` solves a 25-step (1.25 s) horizon from the
current state, warm-started from the previous solution shifted by the executed steps, and the
first `n_exec` = 2 torques are applied to the plant.

## Action Space

`Box(-1, 1, (3,), float32)`: log10-scales of the MPC weights, `w = default * 10 ** action`,
for the running angle cost `w_a (1 - cos θ)` (default 1), the running velocity cost
`w_v ω² / 2` (0.05) and the terminal cost `w_T ((1 - cos θ) + 0.05 ω²)` (10); the torque
cost `0.05 u² / 2` is fixed. Wrong shape, NaN/Inf or values outside the box raise ValueError.

## Observation Space

`Box(-high, high, (4,), float32)`: `cos θ`, `sin θ`, `ω` (rad/s, clipped to ±8 as in
Gymnasium's Pendulum), the last applied torque (±2).

## Rewards

Gymnasium Pendulum's, summed over the `n_exec` executed plant steps:
`-(θ² + 0.1 ω² + 0.001 u²)` with θ wrapped to [-π, π].

## Starting State

`θ ~ U(-π, π)`, `ω ~ U(-1, 1)`.

## Episode End

Never terminated; truncated after 100 steps (10 s, `max_episode_steps`).

## Info

`mpc_status` (a `torchtraj.control.SolverStatus` code; -2 if the solver raised, with
`mpc_error`, and zero torque applied), `mpc_status_name`, `mpc_iterations`, `warm_start`,
`mpc_time` (s, a `Timing`: `float()` gives seconds; the whole batch's in the vector env),
`weights` (the three weights used).

## Arguments

`gymnasium.make("envs:torchtraj/PendulumMPC-v0", render_mode=None, horizon=25, n_exec=2,
mpc_iters=10, warm_start=True, k=6.0, max_torque=2.0)`;
`gymnasium.make_vec(..., num_envs=N)` gives `PendulumMPCVectorEnv` (one batched iLQR per step).

## Version History

* v0: initial version (torchtraj 0.1.0).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from envs._checks import check_action, check_int, check_render_mode, new_rng, reset_mask, vector_reset_seed, vector_seeds
from envs._render import draw_pendulum, new_figure
from envs.pendulum_core import PendulumConfig, PendulumState, mpc_step, observe, sample_start, status_name
from torchtraj.control import Pendulum, rollout

__all__ = ["PendulumMPCEnv", "PendulumMPCVectorEnv"]


def _spaces(config: PendulumConfig):
    high = np.array([1.0, 1.0, config.max_speed, config.max_torque], dtype=np.float32)
    return spaces.Box(-1.0, 1.0, (3,), np.float32), spaces.Box(-high, high, dtype=np.float32)


def _render(fig, state: PendulumState, config: PendulumConfig, title: str) -> np.ndarray:

    plan = None
    if bool(state.has_plan[0]):
        with torch.no_grad():
            plan = rollout(Pendulum(k=config.k, dt=config.dt), state.x, state.U)[0, :, 0].numpy()
    return draw_pendulum(fig, float(state.x[0, 0]), plan, float(state.last_u[0]), title)


class PendulumMPCEnv(gym.Env):
    """The pendulum swing-up through an MPC the agent tunes (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, horizon: int = 25, n_exec: int = 2, mpc_iters: int = 10,
                 warm_start: bool = True, k: float = 6.0, max_torque: float = 2.0):
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        self.config = PendulumConfig(horizon=horizon, n_exec=n_exec, mpc_iters=mpc_iters, warm_start=warm_start,
                                     k=k, max_torque=max_torque)
        self.action_space, self.observation_space = _spaces(self.config)
        self._state, self._fig = None, None

    def step(self, action):
        a = check_action(action, self.action_space)
        if self._state is None:
            raise ResetNeeded("step: call reset() before step()")
        self._state, reward, info = mpc_step(self._state, torch.as_tensor(a)[None], self.config)
        info = {k: v[0].item() if isinstance(v[0], np.generic) else v[0] for k, v in info.items()}
        info["mpc_status_name"] = status_name(info["mpc_status"])
        return observe(self._state)[0], float(reward[0]), False, False, info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._state = sample_start(self.np_random, self.config)
        return observe(self._state)[0], {}

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render: called without a render_mode (use render_mode='rgb_array')")
            return None
        if self._state is None:
            raise ResetNeeded("render: call reset() before render()")
        self._fig = self._fig or new_figure(320, 320)
        return _render(self._fig, self._state, self.config, "PendulumMPC")

    def close(self):
        self._fig = None


class PendulumMPCVectorEnv(VectorEnv):
    """`num_envs` PendulumMPC environments: one batched iLQR solve per step.

    Seeds, autoreset (`AutoresetMode.NEXT_STEP`), partial resets (``options["reset_mask"]``) and
    truncation (``max_episode_steps``) as
    `envs.panda_reach.PandaReachVectorEnv`; sub-environment i reset with seed s makes the
    transitions of `PendulumMPCEnv` reset with s.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, max_episode_steps: int | None = None, render_mode: str | None = None,
                 horizon: int = 25, n_exec: int = 2, mpc_iters: int = 10, warm_start: bool = True, k: float = 6.0,
                 max_torque: float = 2.0):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs: expected an int >= 1, got {num_envs!r}")
        check_render_mode(render_mode, self.metadata["render_modes"])
        check_int("num_envs", num_envs, 1)
        self.num_envs, self.max_episode_steps, self.render_mode = num_envs, max_episode_steps, render_mode
        self.config = PendulumConfig(horizon=horizon, n_exec=n_exec, mpc_iters=mpc_iters, warm_start=warm_start,
                                     k=k, max_torque=max_torque)
        self.single_action_space, self.single_observation_space = _spaces(self.config)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._states = [None] * num_envs
        self._rngs = [new_rng(None) for _ in range(num_envs)]
        self._elapsed = np.zeros(num_envs, dtype=np.int64)
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._figs = [None] * num_envs

    def step(self, actions):
        a = check_action(actions, self.action_space, "actions")
        if self._states[0] is None:
            raise ResetNeeded("step: call reset() before step()")
        N = self.num_envs
        obs = np.zeros(self.observation_space.shape, dtype=np.float32)
        reward, trunc = np.zeros(N), np.zeros(N, dtype=bool)
        infos: dict = {}
        for i in np.flatnonzero(self._autoreset):
            self._states[i], self._elapsed[i] = sample_start(self._rngs[i], self.config), 0
            obs[i] = observe(self._states[i])[0]
        run = np.flatnonzero(~self._autoreset)
        if len(run):
            batch = PendulumState.cat([self._states[i] for i in run])
            new, r, info = mpc_step(batch, torch.as_tensor(a[run]), self.config)
            obs[run], reward[run] = observe(new), r
            for j, i in enumerate(run):
                self._states[i] = new.select(slice(j, j + 1))
            mask = ~self._autoreset
            for key, v in info.items():
                full = np.full(N, None, object) if v.dtype == object else np.zeros((N,) + v.shape[1:], v.dtype)
                full[run] = v
                infos[key], infos["_" + key] = full, mask.copy()
            self._elapsed[run] += 1
            if self.max_episode_steps is not None:
                trunc[run] = self._elapsed[run] >= self.max_episode_steps
        self._autoreset = trunc.copy()
        return obs, reward, np.zeros(N, dtype=bool), trunc, infos

    def reset(self, *, seed=None, options: dict | None = None):
        seeds = vector_seeds(seed, self.num_envs)  # checked before anything changes
        super().reset(seed=vector_reset_seed(seed))
        mask = reset_mask(options, self.num_envs)
        if self._states[0] is None and not mask.all():
            raise ResetNeeded("reset: the first reset must reset every sub-environment")
        for i, s in enumerate(seeds):
            if mask[i]:
                if s is not None or self._states[i] is None:
                    self._rngs[i] = new_rng(s)
                self._states[i], self._elapsed[i] = sample_start(self._rngs[i], self.config), 0
        self._autoreset[mask] = False
        return np.concatenate([observe(s) for s in self._states]), {}

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render: called without a render_mode (use render_mode='rgb_array')")
            return None
        if self._states[0] is None:
            raise ResetNeeded("render: call reset() before render()")
        frames = []
        for i in range(self.num_envs):
            self._figs[i] = self._figs[i] or new_figure(320, 320)
            frames.append(_render(self._figs[i], self._states[i], self.config, f"PendulumMPC[{i}]"))
        return tuple(frames)

    def close_extras(self, **kwargs):
        self._figs = [None] * self.num_envs
