"""Soak: memory over long runs of the environment and of the planner with backward.

Two loops, RSS (resident set size, from /proc/self/status) recorded every `--every` steps:

1. ``env``: ``gymnasium.make_vec("torchtraj/PandaReach-v0", num_envs=N)`` with seeded random
   actions for `--steps` vector steps (each one batched planner call; N sub-environments).
2. ``planner``: `--calls` calls of `Planner(robot)` on one MotionBenchMaker problem per call
   (cycling through the bundled problems, float64, obstacle positions requiring grad) followed by
   ``loss.backward()``.

Memory is flat when RSS grows by at most `--tolerance-mb` over the last 90% of the run
(after warm-up: allocator pools, caches of sphere fits and fcl objects, torch's first-use
buffers). Output: JSON (``--out``, default ``benchmarks/results/soak.json``) with the RSS
series, the growth over the last 90% and the verdict per loop.

Run: ``python -m benchmarks.soak`` (10^4 of each; about 30 min on 2 cores),
``python -m benchmarks.soak --quick`` (a smoke run).
"""
from __future__ import annotations

import argparse
import gc
import time

import gymnasium
import numpy as np
import torch

import envs  # noqa: F401  (registers the ids)
import torchtraj
from benchmarks._common import add_common_args, machine_info, write_json
from torchtraj.data import load_mbm_problems


def rss_mb() -> float:
    """Resident set size of this process (MB)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("VmRSS not found in /proc/self/status")


def verdict(series: list[tuple[int, float]], tolerance_mb: float) -> dict:
    """Growth of RSS over the last 90% of the run (after a 10% warm-up)."""
    steps = np.array([s for s, _ in series])
    rss = np.array([r for _, r in series])
    tail = rss[steps >= 0.1 * steps[-1]]
    growth = float(tail[-1] - tail[0]) if len(tail) > 1 else 0.0
    slope = float(np.polyfit(steps[steps >= 0.1 * steps[-1]], tail, 1)[0] * 1000) if len(tail) > 2 else 0.0
    return {"growth_last_90pct_mb": growth, "slope_mb_per_1000": slope, "flat": growth <= tolerance_mb}


def soak_env(steps: int, num_envs: int, every: int, seed: int) -> list[tuple[int, float]]:
    env = gymnasium.make_vec("torchtraj/PandaReach-v0", num_envs=num_envs)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    series = [(0, rss_mb())]
    t0 = time.perf_counter()
    for i in range(1, steps + 1):
        env.step(env.action_space.sample())
        if i % every == 0:
            gc.collect()
            series.append((i, rss_mb()))
            print(f"env step {i}: {series[-1][1]:.1f} MB, {i / (time.perf_counter() - t0):.1f} steps/s", flush=True)
    env.close()
    return series


def soak_planner(calls: int, every: int, n_steps: int | None) -> list[tuple[int, float]]:
    robot = torchtraj.robots.panda().to(torch.float64)
    problems = load_mbm_problems(joint_names=robot.joint_names, dtype=torch.float64)
    planner = torchtraj.Planner(robot) if n_steps is None else torchtraj.Planner(robot, n_steps=n_steps)
    series = [(0, rss_mb())]
    t0 = time.perf_counter()
    for i in range(1, calls + 1):
        p = problems[(i - 1) % len(problems)]
        position = p.world.position.clone().requires_grad_(True)
        world = p.world.replace(position=position)
        result = planner(p.start[None], p.goal[None], world)
        result.traj.square().sum().backward()
        del result, world, position
        if i % every == 0:
            gc.collect()
            series.append((i, rss_mb()))
            print(f"planner call {i}: {series[-1][1]:.1f} MB, {i / (time.perf_counter() - t0):.2f} calls/s", flush=True)
    return series


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_args(parser, default_out="benchmarks/results/soak.json")
    parser.add_argument("--steps", type=int, default=10_000, help="vector-env steps")
    parser.add_argument("--calls", type=int, default=10_000, help="planner calls with backward")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--every", type=int, default=500)
    parser.add_argument("--tolerance-mb", type=float, default=5.0)
    parser.add_argument("--parts", nargs="+", default=["env", "planner"], choices=["env", "planner"])
    parser.add_argument("--n-steps", type=int, default=None, help="planner waypoints (default: Planner's)")
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.calls, args.every = 200, 40, 20
    out = {"machine": machine_info(), "args": vars(args)}
    if "env" in args.parts:
        series = soak_env(args.steps, args.num_envs, args.every, args.seed)
        out["env"] = {"rss_mb": series, **verdict(series, args.tolerance_mb)}
    if "planner" in args.parts:
        series = soak_planner(args.calls, args.every, args.n_steps)
        out["planner"] = {"rss_mb": series, **verdict(series, args.tolerance_mb)}
    write_json(out, args)
    for part in args.parts:
        print(f"{part}: growth over the last 90% {out[part]['growth_last_90pct_mb']:+.1f} MB "
              f"({out[part]['slope_mb_per_1000']:+.2f} MB per 1000), flat: {out[part]['flat']}")


if __name__ == "__main__":
    main()
