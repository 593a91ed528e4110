"""The Gymnasium environments (envs/): registration, checker, seeding, vector = single, bad actions, failures."""
from __future__ import annotations

import os
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env, data_equivalence

import envs
from torchtraj.data.mbm import load_mbm_problems
from torchtraj.kinematics.robots import panda

REACH, PENDULUM = envs.ENV_IDS
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def shared():
    """A float64 Panda and three MotionBenchMaker problems, loaded once for every PandaReach env here."""
    robot = panda().to(torch.float64)
    problems = load_mbm_problems("bookshelf_small", joint_names=robot.joint_names, dtype=torch.float64)[:3]
    return {"robot": robot, "problems": problems}


def kwargs_for(env_id, shared):
    """Shared loaded data for PandaReach; a shorter MPC for PendulumMPC (check_env runs the defaults)."""
    return dict(shared) if env_id == REACH else {"horizon": 12, "mpc_iters": 5}


def make(env_id, shared, **kw):
    return gymnasium.make(env_id, **kwargs_for(env_id, shared), **kw)


def make_vec(env_id, shared, num_envs, **kw):
    return gymnasium.make_vec(env_id, num_envs=num_envs, **kwargs_for(env_id, shared), **kw)


def actions(space, steps, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(space.low, space.high).astype(space.dtype) for _ in range(steps)]


def test_make_without_import_in_a_fresh_interpreter():
    code = ("import gymnasium\n"
            "env = gymnasium.make('envs:torchtraj/PendulumMPC-v0')\n"
            "vec = gymnasium.make_vec('envs:torchtraj/PendulumMPC-v0', num_envs=2)\n"
            "spec = gymnasium.spec('torchtraj/PandaReach-v0')\n"
            "assert spec.vector_entry_point == 'envs.panda_reach:PandaReachVectorEnv', spec\n"
            "print(type(env.unwrapped).__name__, type(vec).__name__, env.spec.max_episode_steps)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=os.path.expanduser("~"), capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert "PendulumMPCEnv PendulumMPCVectorEnv 100" in out.stdout


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_check_env(env_id, shared):
    env = gymnasium.make(env_id, render_mode="rgb_array", **(shared if env_id == REACH else {}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # clean: no checker warning either
        check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_same_seed_same_rollout(env_id, shared):
    env = make(env_id, shared)
    acts = actions(env.action_space, 3)
    runs = []
    for _ in range(2):
        obs, info = env.reset(seed=123)
        steps = [(obs, info)] + [env.step(a) for a in acts]
        runs.append(steps)
    assert data_equivalence(runs[0], runs[1], exact=True)
    other, _ = env.reset(seed=124)
    assert not np.array_equal(other, runs[0][0][0])


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_vector_env_matches_single_envs(env_id, shared):
    N, seed, steps = 3, 7, 3
    vec = make_vec(env_id, shared, N)
    assert type(vec).__name__.endswith("VectorEnv") and vec.num_envs == N
    singles = [make(env_id, shared) for _ in range(N)]
    vobs, _ = vec.reset(seed=seed)
    sobs = [e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]
    np.testing.assert_array_equal(vobs, np.stack(sobs))
    key = "planner_status" if env_id == REACH else "mpc_status"
    for a in actions(vec.action_space, steps, seed=1):
        vo, vr, vt, vtr, vinfo = vec.step(a)
        for i, e in enumerate(singles):
            o, r, t, tr, info = e.step(a[i])
            np.testing.assert_allclose(vo[i], o, rtol=1e-5, atol=1e-5)
            assert vr[i] == pytest.approx(r, abs=1e-6)
            assert bool(vt[i]) == t and bool(vtr[i]) == tr
            assert vinfo[key][i] == info[key] and vinfo["_" + key][i]
            assert bool(vinfo["warm_start"][i]) == info["warm_start"]


@pytest.mark.parametrize("vector", [False, True])
@pytest.mark.parametrize("env_id", envs.ENV_IDS)
@pytest.mark.parametrize("bad", ["shape", "nan", "outside"])
def test_bad_actions_raise(env_id, vector, bad, shared):
    env = make_vec(env_id, shared, 2) if vector else make(env_id, shared).unwrapped
    env.reset(seed=0)
    a = np.zeros(env.action_space.shape, dtype=np.float32)
    if bad == "shape":
        a = np.zeros(a.shape + (1,), dtype=np.float32)
    elif bad == "nan":
        a.flat[0] = np.nan
    else:
        a.flat[0] = 1.5
    match = {"shape": "expected shape", "nan": "finite", "outside": "action space"}[bad]
    with pytest.raises(ValueError, match=match):
        env.step(a)


def test_step_before_reset_raises(shared):
    env = make(PENDULUM, shared).unwrapped
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(np.zeros(3, dtype=np.float32))


def test_planner_exception_is_a_status_not_a_crash(shared, monkeypatch):
    env = make(REACH, shared).unwrapped
    obs, _ = env.reset(seed=0)

    def boom(*args, **kwargs):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(env.planner, "forward", boom)
    obs2, reward, term, trunc, info = env.step(np.full(7, 0.5, dtype=np.float32))
    assert info["planner_status"] == -1 and info["planner_status_name"] == "PLANNER_ERROR"
    assert "solver exploded" in info["planner_error"] and info["blocked"]
    np.testing.assert_array_equal(obs2[:7], obs[:7])  # the robot held still
    assert np.isfinite(reward)


def test_planner_failure_status_in_info(shared):
    from torchtraj import SCOSettings, Status

    env = make(REACH, shared).unwrapped
    env.reset(seed=0)
    env.planner.settings = SCOSettings(max_iter=0)
    for a in actions(env.action_space, 2, seed=3):
        _, reward, _, _, info = env.step(a)
        assert info["planner_status_name"] in Status.__members__ and np.isfinite(reward)
        assert info["planner_iterations"] == 0


def test_mpc_exception_is_a_status_not_a_crash(shared, monkeypatch):
    import torchtraj.control as control

    env = make(PENDULUM, shared).unwrapped
    env.reset(seed=0)

    def boom(*args, **kwargs):
        raise FloatingPointError("diverged")

    monkeypatch.setattr(control.ILQR, "solve", boom)
    _, reward, _, _, info = env.step(np.zeros(3, dtype=np.float32))
    assert info["mpc_status_name"] == "ILQR_ERROR" and "diverged" in info["mpc_error"]
    assert np.isfinite(reward)


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_info_reports_warm_start_and_render(env_id, shared):
    env = make(env_id, shared, render_mode="rgb_array")
    env.reset(seed=5)
    warm = []
    for a in actions(env.action_space, 2, seed=2):
        _, _, _, _, info = env.step(a)
        warm.append(info["warm_start"])
        assert float(info["plan_time" if env_id == REACH else "mpc_time"]) > 0
    assert warm[0] is False
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0


def test_vector_env_autoresets_next_step(shared):
    vec = make_vec(PENDULUM, shared, 2, max_episode_steps=2)
    vec.reset(seed=0)
    zero = np.zeros((2, 3), dtype=np.float32)
    vec.step(zero)
    _, _, _, trunc, _ = vec.step(zero)
    assert trunc.all()
    _, reward, _, trunc, info = vec.step(zero)  # the reset step: action ignored, no reward, no info
    assert not trunc.any() and (reward == 0).all() and "mpc_status" not in info


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_vector_partial_reset(env_id, shared):
    vec = make_vec(env_id, shared, 2)
    obs, _ = vec.reset(seed=11)
    a = actions(vec.action_space, 1, seed=4)[0]
    moved, *_ = vec.step(a)
    again, _ = vec.reset(seed=11, options={"reset_mask": np.array([True, False])})
    np.testing.assert_array_equal(again[0], obs[0])  # sub-env 0 back at its seeded start
    np.testing.assert_array_equal(again[1], moved[1])  # sub-env 1 untouched
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": [True, False]})


def test_train_reach_example_runs(tmp_path, shared):
    pytest.importorskip("stable_baselines3")
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_reach", os.path.join(ROOT, "examples", "train_reach.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    curves = mod.main(["--timesteps", "8", "--num-envs", "2", "--eval-episodes", "1", "--episode-steps", "2",
                       "--problems", "2", "--out", str(tmp_path)], shared=shared)
    assert set(curves) == {"random", "agent"} and os.path.exists(tmp_path / "train_reach.png")


def test_reach_steps_make_no_fcl_collision_objects(shared, monkeypatch):
    """python-fcl 0.7 leaks 32 B per fcl.CollisionObject made (torchtraj/collision/fcl_objects.py):
    PandaReach's default path (spheres planner, exact checks with pooled fcl objects) makes none
    per step once warm, so its memory stays flat (benchmarks/soak.py). With the former default
    (collision="fcl": a swept hull per candidate segment) this counted about 58 per step."""
    from torchtraj.collision import fcl_backend, fcl_objects

    made = []
    real = fcl_objects.fcl.CollisionObject

    def counting(*args):
        made.append(1)
        return real(*args)

    vec = make_vec(REACH, shared, 2)
    vec.action_space.seed(0)
    vec.reset(seed=0)
    vec.step(vec.action_space.sample())  # warm: the pools hold this scene's objects now
    monkeypatch.setattr(fcl_objects.fcl, "CollisionObject", counting)  # one fcl module: both see it
    assert fcl_backend.fcl is fcl_objects.fcl
    for _ in range(4):
        vec.step(vec.action_space.sample())
    assert len(made) == 0, f"{len(made)} fcl.CollisionObject made in 4 warm steps"
