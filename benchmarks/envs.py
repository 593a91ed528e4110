"""The environments' cost: warm against cold start inside a step, and single against vector throughput.

1. Warm vs cold (`PandaReachEnv`, `PendulumMPCEnv`): the same seeded episodes run with
   ``warm_start=True`` (each plan starts from the previous one, shifted in time) and ``False``
   (straight line / zero torques); per step the SCO iterations (accepted steps), QP solves and
   planner wall time (iLQR iterations and time for the pendulum). Two policies for the reach:
   "seek" (aims at the goal: ``action = clip((goal - q) / max_delta)``, from the observation),
   also with ``max_delta = pi`` ("far targets": the first target is the goal itself, so each plan is
   a whole MotionBenchMaker problem), and "random" (uniform actions). The first step of each
   episode is cold in both modes and is left out of the means.
2. Throughput: environment steps per second of the single env, of the natively batched vector
   env at 8 and 32 sub-environments (one planner call per step), and of Gymnasium's
   `SyncVectorEnv` of 8 single envs (a loop: one planner call per sub-environment).

Output: ``benchmarks/results/envs.json``. Run: ``python -m benchmarks.envs`` (about 5-10 min on
2 busy cores; ``--quick``: a smoke run, written to the temp folder; ``--parts throughput``: redo
one part, keep the other from the JSON).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import gymnasium
import numpy as np
import torch

import envs  # registers the ids
from benchmarks._common import add_common_args, machine_info, output_path, write_json
from torchtraj import robots
from torchtraj.data import load_mbm_problems

REACH, PENDULUM = envs.ENV_IDS


def seek(obs: np.ndarray, max_delta: float = 1.0) -> np.ndarray:
    """Aim at the goal: obs[..., 14:21] is goal - q."""
    return np.clip(obs[..., 14:21] / max_delta, -1, 1).astype(np.float32)


def warm_vs_cold(env_id, kwargs, policy, episodes, steps, seed=0):
    """Per mode, per-step means over ``episodes`` seeded episodes (first step of each left out)."""
    out = {"env_kwargs": {k: v for k, v in kwargs.items() if k not in ("robot", "problems")}}
    for warm in (True, False):
        env = gymnasium.make(env_id, warm_start=warm, **kwargs)
        rng = np.random.default_rng(seed)
        rows = []
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            for t in range(steps):
                a = policy(obs, rng, env.action_space)
                obs, r, term, trunc, info = env.step(a)
                if t > 0:
                    rows.append(info)
                if term or trunc:
                    break
        it = "planner_iterations" if env_id == REACH else "mpc_iterations"
        tm = "plan_time" if env_id == REACH else "mpc_time"
        res = {"steps": len(rows), "iterations_mean": float(np.mean([i[it] for i in rows])),
               "time_mean_s": float(np.mean([float(i[tm]) for i in rows])),
               "time_median_s": float(np.median([float(i[tm]) for i in rows]))}
        if env_id == REACH:
            res["qp_solves_mean"] = float(np.mean([i["qp_solves"] for i in rows]))
            res["plan_success_rate"] = float(np.mean([i["plan_success"] for i in rows]))
            res["blocked_rate"] = float(np.mean([i["blocked"] for i in rows]))
            res["status_counts"] = {s: int(sum(i["planner_status_name"] == s for i in rows))
                                    for s in sorted({i["planner_status_name"] for i in rows})}
        out["warm" if warm else "cold"] = res
        env.close()
    out["iteration_ratio_cold_over_warm"] = (out["cold"]["iterations_mean"] / out["warm"]["iterations_mean"]
                                             if out["warm"]["iterations_mean"] > 0 else None)
    out["time_ratio_cold_over_warm"] = out["cold"]["time_mean_s"] / out["warm"]["time_mean_s"]
    return out


def throughput(make_env, num_envs, steps, policy, seed=0):
    """Environment steps per second (all sub-environments) over ``steps`` calls after a reset (a vector
    env's autoreset steps count as steps; the single env's resets are inside the timed loop)."""
    env = make_env(num_envs)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    env.step(policy(obs, rng, env.action_space))  # first (cold) step not timed
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(policy(obs, rng, env.action_space))
        if num_envs is None and (term or trunc):  # vector envs reset themselves (NEXT_STEP)
            obs, _ = env.reset()
    dt = time.perf_counter() - t0
    env.close()
    n = 1 if num_envs is None else num_envs
    return {"num_envs": n, "calls": steps, "seconds": dt, "steps_per_s": n * steps / dt,
            "seconds_per_call": dt / steps}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="bookshelf_small")
    ap.add_argument("--problems", type=int, default=16)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--calls", type=int, default=6, help="timed vector steps per throughput case")
    ap.add_argument("--parts", nargs="+", choices=["warm", "throughput"], default=["warm", "throughput"],
                    help="what to measure (the other part is kept from an existing --out file)")
    add_common_args(ap, default_out="benchmarks/results/envs.json")
    args = ap.parse_args()
    if args.quick:  # a smoke run: never overwrites the measured results
        args.episodes, args.steps, args.calls, args.problems = 1, 3, 1, 4
    args.out = output_path(args)
    torch.set_num_threads(1)
    robot = robots.panda().to(torch.float64)
    problems = load_mbm_problems(args.family, joint_names=robot.joint_names, dtype=torch.float64)[: args.problems]
    reach_kw = {"robot": robot, "problems": problems}
    pol_seek = lambda o, rng, sp: seek(o)  # noqa: E731
    pol_rand = lambda o, rng, sp: rng.uniform(sp.low, sp.high).astype(np.float32)  # noqa: E731
    pol_zero = lambda o, rng, sp: np.zeros(sp.shape, np.float32)  # noqa: E731
    result = {"machine": machine_info(),
              "setup": {"family": args.family, "problems": len(problems), "episodes": args.episodes,
                        "steps": args.steps, "reach": "n_steps=8, n_exec=3, collision=spheres (the env default), exact fcl target checks",
                        "pendulum": "horizon=25, n_exec=2, mpc_iters=10"}}
    if os.path.exists(args.out):
        with open(args.out) as f:
            old = json.load(f)
        result.update({k: old[k] for k in ("warm_vs_cold", "throughput") if k in old})
    t_all = time.perf_counter()
    if "warm" in args.parts:
        result["warm_vs_cold"] = {
            "reach_seek": warm_vs_cold(REACH, reach_kw, pol_seek, args.episodes, args.steps),
            "reach_seek_far_targets": warm_vs_cold(REACH, {**reach_kw, "max_delta": np.pi},
                                                   lambda o, rng, sp: seek(o, np.pi), args.episodes, args.steps),
            "reach_random": warm_vs_cold(REACH, reach_kw, pol_rand, args.episodes, args.steps),
            "pendulum_default_weights": warm_vs_cold(PENDULUM, {}, pol_zero, args.episodes, 4 * args.steps),
        }
        print(json.dumps(result["warm_vs_cold"], indent=1))
    vec = lambda eid, kw: (lambda N: gymnasium.make_vec(eid, num_envs=N, **kw))  # noqa: E731
    sync = lambda eid, kw: (lambda N: gymnasium.make_vec(eid, num_envs=N, vectorization_mode="sync",  # noqa: E731
                                                       vector_kwargs={}, **kw))
    single = lambda eid, kw: (lambda N: gymnasium.make(eid, **kw))  # noqa: E731
    cases = (("reach_seek", REACH, reach_kw, pol_seek), ("reach_random", REACH, reach_kw, pol_rand),
             ("pendulum", PENDULUM, {}, pol_zero))
    for name, eid, kw, pol in cases:
        if "throughput" not in args.parts:
            break
        rows = {"single": throughput(single(eid, kw), None, 4 * args.calls, pol)}
        for N in (8, 32):
            rows[f"vector_{N}"] = throughput(vec(eid, kw), N, args.calls, pol)
        rows["sync_loop_8"] = throughput(sync(eid, kw), 8, args.calls, pol)
        result.setdefault("throughput", {})[name] = rows
        print(name, json.dumps(rows, indent=1))
    if "throughput" in args.parts:
        result["throughput"].pop("reach", None)
    result["seconds"] = time.perf_counter() - t_all
    write_json(result, args.out)


if __name__ == "__main__":
    main()
