"""Hostile inputs to the environments: constructor arguments, actions, seeds and call order.

Each case asserts the exact outcome: a ValueError/TypeError whose message names the argument,
or Gymnasium's ResetNeeded; never a crash deep inside the planner.
"""
from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.error import ResetNeeded

import envs  # noqa: F401  (registers the ids)
from envs.panda_reach import PandaReachEnv, PandaReachVectorEnv
from envs.pendulum_mpc import PendulumMPCEnv, PendulumMPCVectorEnv
from torchtraj.data import load_mbm_problems


@pytest.fixture(scope="module")
def reach_data(panda64):
    return panda64, load_mbm_problems("table_pick", joint_names=panda64.joint_names, dtype=torch.float64)[:2]


BAD_REACH = [
    ("render-mode", dict(render_mode="human"), ValueError, r"render_mode: expected None or one of \['rgb_array'\]"),
    ("n-steps-2", dict(n_steps=2), ValueError, r"n_steps: expected an int >= 3"),
    ("n-steps-float", dict(n_steps=8.5), TypeError, r"n_steps: expected an int"),
    ("n-steps-str", dict(n_steps="8"), TypeError, r"n_steps: expected an int"),
    ("n-exec-0", dict(n_exec=0), ValueError, r"n_exec: expected an int in \[1, 7\] \(n_steps - 1 = 7\)"),
    ("n-exec-too-big", dict(n_steps=5, n_exec=5), ValueError, r"n_exec: expected an int in \[1, 4\] \(n_steps - 1 = 4\)"),
    ("max-delta-0", dict(max_delta=0.0), ValueError, r"max_delta: expected > 0"),
    ("max-delta-nan", dict(max_delta=math.nan), ValueError, r"max_delta: expected > 0"),
    ("max-delta-inf", dict(max_delta=math.inf), ValueError, r"max_delta: expected a finite number > 0"),
    ("max-obstacles-neg", dict(max_obstacles=-1), ValueError, r"max_obstacles: expected an int >= 0"),
    ("max-obstacles-float", dict(max_obstacles=2.5), TypeError, r"max_obstacles: expected an int"),
    ("collision-name", dict(collision="bullet"), ValueError, r"collision: .*'bullet'"),
    ("d-safe-neg", dict(d_safe=-0.01), ValueError, r"d_safe: expected a finite number >= 0"),
    ("d-safe-nan", dict(d_safe=math.nan), ValueError, r"d_safe: expected a finite number >= 0"),
    ("validate-resolution-0", dict(validate_resolution=0.0), ValueError, r"validate_resolution: expected a finite number > 0"),
    ("warm-start-str", dict(warm_start="yes"), TypeError, r"warm_start: expected a bool"),
    ("problems-empty", dict(problems=[]), ValueError, r"problems: expected at least one MBMProblem"),
    ("problems-not-mbm", dict(problems=[1, 2]), TypeError, r"problems\[0\]: expected an MBMProblem"),
    ("robot-wrong-type", dict(robot="panda"), TypeError, r"robot: expected a torchtraj.Robot"),
    ("families-unknown", dict(families=["kitchen"]), ValueError, r"famil.*kitchen"),
]


def _reach_kwargs(reach_data, kwargs):
    robot, problems = reach_data
    base = {"robot": robot, "problems": problems}
    if "families" in kwargs:
        base.pop("problems")
    base.update(kwargs)
    return base


@pytest.mark.parametrize("kwargs, exc, pattern", [c[1:] for c in BAD_REACH], ids=[c[0] for c in BAD_REACH])
def test_panda_reach_refuses_bad_arguments(reach_data, kwargs, exc, pattern):
    with pytest.raises(exc, match=pattern):
        PandaReachEnv(**_reach_kwargs(reach_data, kwargs))


@pytest.mark.parametrize("num_envs", [0, -2, 2.5, "4"])
def test_panda_reach_vector_refuses_bad_num_envs(reach_data, num_envs):
    robot, problems = reach_data
    with pytest.raises((ValueError, TypeError), match=r"num_envs: expected an int >= 1"):
        PandaReachVectorEnv(num_envs=num_envs, robot=robot, problems=problems)


BAD_PENDULUM = [
    ("render-mode", dict(render_mode="human"), ValueError, r"render_mode: expected None or one of"),
    ("horizon-0", dict(horizon=0), ValueError, r"horizon: expected an int >= 1"),
    ("horizon-float", dict(horizon=2.5), TypeError, r"horizon: expected an int"),
    ("n-exec-0", dict(n_exec=0), ValueError, r"n_exec: expected an int in \[1, 25\] \(horizon = 25\)"),
    ("n-exec-too-big", dict(n_exec=26), ValueError, r"n_exec: expected an int in \[1, 25\] \(horizon = 25\)"),
    ("mpc-iters-0", dict(mpc_iters=0), ValueError, r"mpc_iters: expected an int >= 1"),
    ("max-torque-0", dict(max_torque=0.0), ValueError, r"max_torque: expected > 0"),
    ("max-torque-nan", dict(max_torque=math.nan), ValueError, r"max_torque: expected > 0"),
    ("k-nan", dict(k=math.nan), ValueError, r"k: expected a finite number"),
    ("warm-start-int", dict(warm_start=3), TypeError, r"warm_start: expected a bool"),
]


@pytest.mark.parametrize("kwargs, exc, pattern", [c[1:] for c in BAD_PENDULUM], ids=[c[0] for c in BAD_PENDULUM])
def test_pendulum_refuses_bad_arguments(kwargs, exc, pattern):
    with pytest.raises(exc, match=pattern):
        PendulumMPCEnv(**kwargs)


BAD_ACTIONS = [
    ("wrong-shape", lambda n: np.zeros(n + 1, np.float32), ValueError, r"action: expected shape"),
    ("matrix", lambda n: np.zeros((1, n), np.float32), ValueError, r"action: expected shape"),
    ("nan", lambda n: np.full(n, np.nan, np.float32), ValueError, r"action: expected finite values"),
    ("inf", lambda n: np.full(n, np.inf, np.float32), ValueError, r"action: expected finite values"),
    ("outside", lambda n: np.full(n, 1.5, np.float32), ValueError, r"action: expected values in the action space"),
    ("strings", lambda n: ["a"] * n, TypeError, r"action: expected an array of shape"),
    ("none", lambda n: None, (TypeError, ValueError), r"action: expected"),
    ("dict", lambda n: {"a": 1}, (TypeError, ValueError), r"action: expected"),
]


@pytest.fixture(scope="module")
def reach_env(reach_data):
    robot, problems = reach_data
    env = PandaReachEnv(robot=robot, problems=problems)
    env.reset(seed=0)
    return env


@pytest.mark.parametrize("make, exc, pattern", [c[1:] for c in BAD_ACTIONS], ids=[c[0] for c in BAD_ACTIONS])
@pytest.mark.parametrize("which", ["reach", "pendulum"])
def test_bad_actions_are_refused_and_leave_the_state(which, make, exc, pattern, reach_env):
    env = reach_env if which == "reach" else PendulumMPCEnv()
    if which == "pendulum":
        env.reset(seed=0)
    n = env.action_space.shape[0]
    before = env._state.q.clone() if which == "reach" else env._state.x.clone()
    with pytest.raises(exc, match=pattern):
        env.step(make(n))
    after = env._state.q if which == "reach" else env._state.x
    assert torch.equal(before, after)


@pytest.mark.parametrize("cls", [PandaReachEnv, PendulumMPCEnv])
def test_step_before_reset(cls, reach_data):
    robot, problems = reach_data
    env = cls(robot=robot, problems=problems) if cls is PandaReachEnv else cls()
    with pytest.raises(ResetNeeded, match=r"call reset\(\) before step\(\)"):
        env.step(env.action_space.sample())


@pytest.mark.parametrize("seed, exc, pattern", [
    ([1, 2, 3], ValueError, r"seed: expected an int, None or 2 seeds, received 3"),
    ("seven", (TypeError, ValueError), r"seed"),
    (1.5, (TypeError, ValueError), r"seed"),
], ids=["too-many", "string", "float"])
def test_vector_reset_refuses_bad_seeds(seed, exc, pattern):
    env = PendulumMPCVectorEnv(num_envs=2)
    with pytest.raises(exc, match=pattern):
        env.reset(seed=seed)


def test_seeded_resets_reproduce_the_episode(reach_data):
    robot, problems = reach_data
    a = gymnasium.make("torchtraj/PendulumMPC-v0")
    obs1, _ = a.reset(seed=3)
    obs2, _ = a.reset(seed=3)
    np.testing.assert_array_equal(obs1, obs2)
