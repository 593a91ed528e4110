"""Soak: memory over long runs of the environment and of the planner with backward.

Two loops, RSS (resident set size, from /proc/self/status) recorded every `--every` steps:

1. ``env``: ``gymnasium.make_vec("torchtraj/PandaReach-v0", num_envs=N)`` with seeded random
   actions for `--steps` environment steps (`--steps / N` vector steps, each one batched planner
   call for the N sub-environments).
2. ``planner``: `--calls` calls of `Planner(robot)` on one problem per call followed by
   ``loss.backward()`` (float64, obstacle positions requiring grad). ``--problem arm`` (default):
   a planar 2-link arm with one box obstacle, 16 seeded start/goal pairs in turn, small enough for
   10^4 calls in about 20 minutes on 2 shared cores; ``--problem mbm``: the bundled Panda
   MotionBenchMaker problems in turn (about 1 s a call: 10^4 calls take hours).

Memory is flat when RSS grows by at most `--tolerance-mb` over the last 90% of the run
(after warm-up: allocator pools, caches of sphere fits and fcl objects, torch's first-use
buffers). Two series are recorded: the raw RSS, and the RSS after glibc's ``malloc_trim(0)``
(memory the process has freed but glibc's arenas still hold, which fragmentation by many
short-lived numpy/torch buffers keeps resident; measured: over 150 vector steps of 8
sub-environments the raw RSS grew 8.5 MB and the trimmed one 2.6 MB, with no new Python
objects). A leak grows both; allocator retention only the raw one. Output: JSON (``--out``, default ``benchmarks/results/soak.json``) with the RSS
series, the growth over the last 90% and the verdict per loop.

Run: ``python -m benchmarks.soak`` (10^4 of each; about an hour on 2 busy cores; the JSON is
rewritten at every sample, ``complete`` false until a loop ends),
``python -m benchmarks.soak --quick`` (a smoke run).
"""
from __future__ import annotations

import argparse
import ctypes
import ctypes.util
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


def trimmed_rss_mb() -> float:
    """RSS after returning glibc's free arena memory to the system (raw RSS where glibc is absent)."""
    name = ctypes.util.find_library("c")
    if name:
        try:
            ctypes.CDLL(name).malloc_trim(0)
        except (OSError, AttributeError):
            pass
    return rss_mb()


def sample(i: int) -> tuple[int, float, float]:
    gc.collect()
    raw = rss_mb()
    return i, raw, trimmed_rss_mb()


def verdict(series: list[tuple[int, float, float]], tolerance_mb: float) -> dict:
    """Growth of the raw and the trimmed RSS over the last 90% of the run (after a 10% warm-up)."""
    steps = np.array([s[0] for s in series])
    keep = steps >= 0.1 * steps[-1]
    out = {}
    for col, name in ((1, "raw"), (2, "trimmed")):
        tail = np.array([s[col] for s in series])[keep]
        growth = float(tail[-1] - tail[0]) if len(tail) > 1 else 0.0
        slope = float(np.polyfit(steps[keep], tail, 1)[0] * 1000) if len(tail) > 2 else 0.0
        out[name] = {"growth_last_90pct_mb": growth, "slope_mb_per_1000": slope, "flat": growth <= tolerance_mb}
    return out


def soak_env(steps: int, num_envs: int, every: int, seed: int, record, collision: str | None = None) -> list:
    kwargs = {} if collision is None else {"collision": collision}
    env = gymnasium.make_vec("torchtraj/PandaReach-v0", num_envs=num_envs, **kwargs)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    series = [sample(0)]
    t0 = time.perf_counter()
    for i in range(num_envs, steps + 1, num_envs):  # i: environment steps so far
        env.step(env.action_space.sample())
        if i % every < num_envs:
            series.append(sample(i))
            record(series)
            print(f"env step {i}: {series[-1][1]:.1f} MB raw, {series[-1][2]:.1f} MB trimmed, "
                  f"{i / (time.perf_counter() - t0):.1f} steps/s", flush=True)
    env.close()
    return series


_ARM = """<robot name="arm2">
  <link name="base"/>
  <link name="upper"><collision><origin xyz="0.2 0 0" rpy="0 0 0"/><geometry><box size="0.4 0.06 0.06"/></geometry></collision></link>
  <link name="fore"><collision><origin xyz="0.15 0 0" rpy="0 0 0"/><geometry><box size="0.3 0.05 0.05"/></geometry></collision></link>
  <joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/><origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="elbow" type="revolute"><parent link="upper"/><child link="fore"/><origin xyz="0.4 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-2.5" upper="2.5" effort="1" velocity="1"/></joint>
</robot>
"""


def arm_problems(count: int, seed: int):
    """The small planner-soak problems: a planar 2-link arm (box links, 0.7 m reach) and one box
    obstacle at 0.55 m; ``count`` seeded start/goal pairs valid in that world (float64)."""
    import os
    import tempfile

    path = os.path.join(tempfile.mkdtemp(prefix="torchtraj_soak_"), "arm2.urdf")
    with open(path, "w") as f:
        f.write(_ARM)
    robot = torchtraj.Robot.from_urdf(path).to(torch.float64)
    world = torchtraj.World.from_obstacles([dict(kind="box", size=(0.05, 0.05, 0.2), position=(0.55, 0.0, 0.0),
                                                 name="post")], dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    q = robot.random_configurations(8 * count, generator=g)
    q = q[torchtraj.validate_states(robot, world, q)][: 2 * count]
    return robot, [(world, q[2 * i], q[2 * i + 1]) for i in range(len(q) // 2)]


def soak_planner(calls: int, every: int, n_steps: int | None, problem: str, seed: int, record) -> list:
    if problem == "mbm":
        robot = torchtraj.robots.panda().to(torch.float64)
        problems = [(p.world, p.start, p.goal)
                    for p in load_mbm_problems(joint_names=robot.joint_names, dtype=torch.float64)]
    else:
        robot, problems = arm_problems(16, seed)
    planner = torchtraj.Planner(robot) if n_steps is None else torchtraj.Planner(robot, n_steps=n_steps)
    series = [sample(0)]
    t0 = time.perf_counter()
    for i in range(1, calls + 1):
        world0, start, goal = problems[(i - 1) % len(problems)]
        position = world0.position.clone().requires_grad_(True)
        world = world0.replace(position=position)
        result = planner(start[None], goal[None], world)
        result.traj.square().sum().backward()
        del result, world, position
        if i % every == 0:
            series.append(sample(i))
            record(series)
            print(f"planner call {i}: {series[-1][1]:.1f} MB raw, {series[-1][2]:.1f} MB trimmed, "
                  f"{i / (time.perf_counter() - t0):.2f} calls/s", flush=True)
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
    parser.add_argument("--collision", default=None, choices=["spheres", "fcl"],
                        help="the env's collision backend (default: the env's own default)")
    parser.add_argument("--problem", default="arm", choices=["arm", "mbm"],
                        help="planner soak problems: a 2-link arm and one box (default; 10^4 calls fit in "
                             "about 20 min on 2 busy cores), or the bundled Panda MBM problems")
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.calls, args.every = 160, 20, 40
    out = {"machine": machine_info(), "args": vars(args)}

    def recorder(part):
        def record(series):  # the JSON is rewritten at every sample: a cut-off run keeps its numbers
            out[part] = {"rss_mb": series, "complete": False, **verdict(series, args.tolerance_mb)}
            write_json(out, args)
        return record

    if "env" in args.parts:
        series = soak_env(args.steps, args.num_envs, args.every, args.seed, recorder("env"), args.collision)
        out["env"] = {"rss_mb": series, "complete": True, **verdict(series, args.tolerance_mb)}
    if "planner" in args.parts:
        series = soak_planner(args.calls, args.every, args.n_steps, args.problem, args.seed, recorder("planner"))
        out["planner"] = {"rss_mb": series, "complete": True, **verdict(series, args.tolerance_mb)}
    write_json(out, args)
    for part in args.parts:
        for kind in ("raw", "trimmed"):
            v = out[part][kind]
            print(f"{part} ({kind} RSS): growth over the last 90% {v['growth_last_90pct_mb']:+.1f} MB "
                  f"({v['slope_mb_per_1000']:+.2f} MB per 1000), flat: {v['flat']}")


if __name__ == "__main__":
    main()
