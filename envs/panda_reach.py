"""PandaReach-v0: the Franka Panda reaches a goal among MotionBenchMaker obstacles, through the planner.

## Description

The bundled 7-DOF Panda stands in a scene drawn from the MotionBenchMaker families
(`torchtraj.data.mbm`: bookshelves, boxes, cages, tables) with seeded random perturbations
(MotionBenchMaker's idea: the nominal scene shifted and turned a little as a whole, and every
small object moved on its own). The goal is the problem's joint goal, valid in the perturbed
scene, so it is reachable. The agent does not command joints directly: it says what to aim
for. Each step `torchtraj.Planner` plans from the current configuration to that target,
warm-started from the previous plan shifted in time (its unexecuted part, re-timed and bent to
the new target), the first `n_exec` segments of the plan are checked exactly and executed,
and the step is rewarded for progress, clearance and smoothness.

## Action Space

`Box(-1, 1, (7,), float32)`: the target is `q + max_delta * action` (rad), clipped to the
joint limits and, if it is in collision, pulled towards `q` (by 3/4, 1/2, 1/4, or all the way)
until it keeps 1 cm from obstacles and the robot itself, so the planner always gets a valid
goal. Actions of the wrong shape, with NaN/Inf, or outside the box raise ValueError.

## Observation Space

`Box(low, high, (34 + 7 * max_obstacles,), float32)` (202 by default; bounds in
`envs.reach_core.obs_bounds`, values clipped to them):

| Index | Observation |
|-------|-------------|
| 0-6   | joint positions scaled to [-1, 1] by the limits |
| 7-13  | joint goal, scaled the same way |
| 14-20 | goal - q (rad) |
| 21-27 | the last executed joint motion (rad) |
| 28-30 | hand (`panda_grasptarget`) position (m) |
| 31-33 | hand position at the goal (m) |
| 34-   | `max_obstacles` obstacles nearest the hand's goal, 7 numbers each: center (3), axis-aligned half extents (3), 1 if present; zeros pad |

## Rewards

`r = (d_prev - d) - w_clearance * max(0, c_safe - c) / c_safe - w_smooth * |dq - dq_prev|^2
- blocked_penalty * blocked + success_bonus * reached`, with `d` the joint distance to the
goal (rad), `c` the robot-obstacle clearance after the step (m, capped at 0.1; `c_safe` = 0.05),
`dq` the executed motion, `blocked` when the executed segments of the plan were not valid
(the robot then holds still), `reached` when `d <= goal_tolerance` (0.05 rad).

## Starting State

The start configuration of a MotionBenchMaker problem drawn uniformly from `families`, in its
perturbed scene (perturbations are redrawn until the start and the goal are collision-free;
the nominal scene after 10 tries).

## Episode End

Terminated when the goal is reached; truncated after 50 steps (`max_episode_steps`).

## Info

`planner_status` (a `torchtraj.Status` code; -1 if the planner raised, with `planner_error`),
`planner_status_name`, `planner_iterations` (accepted SCO steps), `qp_solves`, `plan_success`
(the exact validator's verdict on the whole plan), `warm_start`, `plan_time` (s, of the planner
call; the whole batch's in the vector env; a `Timing`, `float()` gives seconds), `blocked`,
`clearance`, `distance`, `target_scale` (how far the target was pulled in: 1 = not); after reset
`problem` (e.g. `"table_pick/0003"`).

## Arguments

`gymnasium.make("envs:torchtraj/PandaReach-v0", render_mode=None, families=None, n_steps=8,
n_exec=3, max_delta=1.0, collision="spheres", d_safe=0.01, warm_start=True,
validate_resolution=0.02, max_obstacles=24, problems=None, robot=None)`; `collision` is the
planner's collision backend ("spheres", the `Planner`'s default; "fcl"; or a `CollisionModel`),
while the env's own checks (target pull-in, clearance) are always exact (python-fcl hulls at the
configurations). With `collision="fcl"` memory grows by about 1.3 MB per 1000 steps: python-fcl
0.7 leaks 32 bytes for every `fcl.CollisionObject`, and the fcl backend makes one per swept hull
(about 58 per step). `problems` (a list
of `MBMProblem`) and `robot` (a float64 Panda) let several environments share loaded data.
`gymnasium.make_vec(..., num_envs=N)` gives `PandaReachVectorEnv`: all N plan in one batched
planner call.

## Version History

* v0: initial version (torchtraj 0.1.0). Later in 0.1: the planner's collision backend defaults to
  "spheres" (was "fcl", whose swept hulls leak python-fcl objects), and the target and clearance
  checks are exact fcl checks whatever the planner's backend.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from envs._checks import (check_action, check_int, check_number, check_render_mode, new_rng, reset_mask,
                          vector_reset_seed, vector_seeds)
from envs._render import draw_reach, new_figure
from envs.reach_core import ReachConfig, ReachState, obs_bounds, observe, reach_step, sample_scene, status_name
from torchtraj import COLLISION_BACKENDS, CollisionModel, Planner, Robot, World, make_collision_model, robots
from torchtraj.data import MBMProblem, load_mbm_problems

__all__ = ["PandaReachEnv", "PandaReachVectorEnv"]


def _build(families, problems, robot, collision, n_steps, n_exec, max_delta, d_safe, warm_start,
           validate_resolution, max_obstacles):
    """(config, robot, problems, collision model, planner) shared by the single and the vector env."""
    config = ReachConfig(n_steps=n_steps, n_exec=n_exec, max_delta=max_delta, warm_start=warm_start,
                         max_obstacles=max_obstacles)
    if robot is not None and not isinstance(robot, Robot):
        raise TypeError(f"robot: expected a torchtraj.Robot (the Panda) or None, received {type(robot).__name__}")
    check_number("d_safe", d_safe, 0.0, strict=False)
    check_number("validate_resolution", validate_resolution)
    robot = robots.panda().to(torch.float64) if robot is None else robot
    if problems is None:
        problems = load_mbm_problems(families, joint_names=robot.joint_names, dtype=torch.float64)
    if len(problems) == 0:
        raise ValueError("problems: expected at least one MBMProblem, received none")
    for i, p in enumerate(problems):
        if not isinstance(p, MBMProblem):
            raise TypeError(f"problems[{i}]: expected an MBMProblem (torchtraj.data.load_mbm_problems), "
                            f"received {type(p).__name__}")
    if not isinstance(collision, (str, CollisionModel)):
        raise TypeError(f"collision: expected one of {sorted(COLLISION_BACKENDS)} or a CollisionModel, "
                        f"received {type(collision).__name__}")
    if isinstance(collision, str) and collision not in COLLISION_BACKENDS:
        raise ValueError(f"collision: expected one of {sorted(COLLISION_BACKENDS)} or a CollisionModel, "
                         f"received {collision!r}")
    # the planner builds a named backend itself, so that it gets that backend's defaults (d_self of
    # the spheres' conservative cover). The env's own checks (target pull-in, clearance reward) are
    # exact whatever the planner's model: python-fcl hulls at single configurations (pooled
    # objects, no swept hulls: nothing leaks, see torchtraj/collision/fcl_objects.py); with the
    # spheres' conservative cover they pulled targets in where the exact check does not
    # (measured, seeking the goal: mean target scale 0.08 against 0.21, 1 goal reached in 320
    # steps against 4)
    planner = Planner(robot, n_steps=n_steps, collision=collision, d_safe=d_safe, backward="none",
                      validate_resolution=validate_resolution)
    return config, robot, list(problems), make_collision_model(robot, "fcl"), planner


def _spaces(robot, config):
    action = spaces.Box(-1.0, 1.0, (robot.n,), np.float32)
    obs = spaces.Box(*obs_bounds(robot, config), dtype=np.float32)
    return action, obs


def _render(fig, robot, state: ReachState, title: str) -> np.ndarray:
    with torch.no_grad():
        links = robot.link_poses(state.q)[0, :, :3, 3].cpu().numpy()  # (L, 3)
        plan = robot.link_poses(state.plan[0])[:, -1, :3, 3].cpu().numpy() if bool(state.has_plan[0]) else None
    return draw_reach(fig, links, plan, state.ee_goal[0].cpu().numpy(), state.obstacles[0].cpu().numpy(), title)


class PandaReachEnv(gym.Env):
    """The Panda reaching through the planner (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None, families=None, n_steps: int = 8, n_exec: int = 3,
                 max_delta: float = 1.0, collision="spheres", d_safe: float = 0.01, warm_start: bool = True,
                 validate_resolution: float = 0.02, max_obstacles: int = 24, problems=None, robot=None):
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        self.config, self.robot, self.problems, self.collision, self.planner = _build(
            families, problems, robot, collision, n_steps, n_exec, max_delta, d_safe, warm_start,
            validate_resolution, max_obstacles)
        self.action_space, self.observation_space = _spaces(self.robot, self.config)
        self._state, self._world, self._problem, self._fig = None, None, "", None

    def step(self, action):
        a = check_action(action, self.action_space)
        if self._state is None:
            raise ResetNeeded("step: call reset() before step()")
        act = torch.as_tensor(a, dtype=self._state.q.dtype)[None]  # (1, n)
        self._state, reward, terminated, info = reach_step(self._state, self._world, act, self.planner,
                                                           self.collision, self.config)
        info = {k: v[0].item() if isinstance(v[0], np.generic) else v[0] for k, v in info.items()}
        info["planner_status_name"] = status_name(info["planner_status"])
        return observe(self._state, self.robot, self.config)[0], float(reward[0]), bool(terminated[0]), False, info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._state, self._world, self._problem = sample_scene(self.problems, self.np_random, self.robot, self.config)
        return observe(self._state, self.robot, self.config)[0], {"problem": self._problem}

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render: called without a render_mode (use render_mode='rgb_array')")
            return None
        if self._state is None:
            raise ResetNeeded("render: call reset() before render()")
        if self._fig is None:
            self._fig = new_figure(640, 320)
        return _render(self._fig, self.robot, self._state, f"PandaReach {self._problem}")

    def close(self):
        self._fig = None


class PandaReachVectorEnv(VectorEnv):
    """`num_envs` PandaReach environments stepped together: one batched planner call per step.

    Sub-environment i reset with seed ``s`` (``reset(seed=s0)`` gives ``s0 + i``, as
    `gymnasium.vector.SyncVectorEnv`) makes exactly the transitions of `PandaReachEnv` reset with
    ``s``. Autoreset: `AutoresetMode.NEXT_STEP` (the step after an episode ends resets that
    sub-environment and ignores its action); ``reset(options={"reset_mask": mask})`` resets only
    the sub-environments where ``mask`` (bool, ``(num_envs,)``) is True. Arguments: those of `PandaReachEnv`, plus
    ``num_envs`` and ``max_episode_steps`` (truncation, 50 when made with `gymnasium.make_vec`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, max_episode_steps: int | None = None, render_mode: str | None = None,
                 families=None, n_steps: int = 8, n_exec: int = 3, max_delta: float = 1.0, collision="spheres",
                 d_safe: float = 0.01, warm_start: bool = True, validate_resolution: float = 0.02,
                 max_obstacles: int = 24, problems=None, robot=None):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs: expected an int >= 1, got {num_envs!r}")
        check_render_mode(render_mode, self.metadata["render_modes"])
        check_int("num_envs", num_envs, 1)
        self.num_envs, self.max_episode_steps, self.render_mode = num_envs, max_episode_steps, render_mode
        self.config, self.robot, self.problems, self.collision, self.planner = _build(
            families, problems, robot, collision, n_steps, n_exec, max_delta, d_safe, warm_start,
            validate_resolution, max_obstacles)
        self.single_action_space, self.single_observation_space = _spaces(self.robot, self.config)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._states, self._worlds, self._problems = [None] * num_envs, [None] * num_envs, [""] * num_envs
        self._rngs = [new_rng(None) for _ in range(num_envs)]
        self._stacked = None  # World.stack of the sub-environments' worlds, rebuilt after resets
        self._elapsed = np.zeros(num_envs, dtype=np.int64)
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._figs = [None] * num_envs

    def step(self, actions):
        a = check_action(actions, self.action_space, "actions")
        if self._states[0] is None:
            raise ResetNeeded("step: call reset() before step()")
        N = self.num_envs
        obs = np.zeros(self.observation_space.shape, dtype=np.float32)
        reward, term, trunc = np.zeros(N), np.zeros(N, dtype=bool), np.zeros(N, dtype=bool)
        infos: dict = {}
        for i in np.flatnonzero(self._autoreset):
            obs[i] = self._reset_one(int(i))
        run = np.flatnonzero(~self._autoreset)
        if len(run):
            if self._stacked is None:

                self._stacked = World.stack(self._worlds)
            idx = torch.as_tensor(run)
            world = self._stacked if len(run) == N else self._stacked[idx]
            batch = ReachState.cat([self._states[i] for i in run])
            act = torch.as_tensor(a[run], dtype=batch.q.dtype)  # (R, n)
            new, r, done, info = reach_step(batch, world, act, self.planner, self.collision, self.config)
            obs[run] = observe(new, self.robot, self.config)
            reward[run], term[run] = r, done
            for j, i in enumerate(run):
                self._states[i] = new.select(slice(j, j + 1))
            mask = ~self._autoreset
            for k, v in info.items():
                full = np.zeros(N, dtype=v.dtype) if v.dtype != object else np.full(N, None, dtype=object)
                full[run] = v
                infos[k], infos["_" + k] = full, mask.copy()
            self._elapsed[run] += 1
            if self.max_episode_steps is not None:
                trunc[run] = self._elapsed[run] >= self.max_episode_steps
        self._autoreset = term | trunc
        return obs, reward, term, trunc, infos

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
                self._reset_one(i)
        self._autoreset[mask] = False
        obs = np.concatenate([observe(st, self.robot, self.config) for st in self._states])
        return obs, {"problem": np.array(self._problems, dtype=object), "_problem": mask.copy()}

    def _reset_one(self, i: int) -> np.ndarray:
        self._states[i], self._worlds[i], self._problems[i] = sample_scene(self.problems, self._rngs[i], self.robot,
                                                                           self.config)
        self._elapsed[i] = 0
        self._stacked = None
        return observe(self._states[i], self.robot, self.config)[0]

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render: called without a render_mode (use render_mode='rgb_array')")
            return None
        if self._states[0] is None:
            raise ResetNeeded("render: call reset() before render()")
        frames = []
        for i in range(self.num_envs):
            self._figs[i] = self._figs[i] or new_figure(640, 320)
            title = f"PandaReach[{i}] {self._problems[i]}"
            frames.append(_render(self._figs[i], self.robot, self._states[i], title))
        return tuple(frames)

    def close_extras(self, **kwargs):
        self._figs = [None] * self.num_envs
