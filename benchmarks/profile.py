"""Profile of one batched `Planner(robot)` call on one MotionBenchMaker family.

Three views of the same call (each a separate run of it, after one warm-up call so that
caches, sphere fits and self-pair floors are built):

1. components: exclusive ms per problem by job (kinematics, collision, QP build, QP solve,
   validation, seeds, roadmap, Python), with the wrappers of `benchmarks.mbm`;
2. torch ops (``torch.profiler``): the aten operations by self CPU time and by count, and how
   many operations one collision linearization (`Collision.linearize`) dispatches;
3. Python functions (``cProfile``): the torchtraj functions by cumulative time.

    python -m benchmarks.profile --family box --batch 10
    python -m benchmarks.profile --family cage --batch 10 --top 30 --views components torch
"""
from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import time

import torch

import torchtraj
from benchmarks._common import OpCounter
from benchmarks.mbm import _instrument
from torchtraj.data.mbm import load_mbm_problems, mbm_families, stack_problems
from torchtraj.optim.terms.collision import Collision


def _problems(family: str, batch: int, half: str):
    probs = [p for p in load_mbm_problems(family)
             if half == "all" or (p.index < 50) == (half == "first")]
    return probs[:batch]


def _components(planner, args_call, B: int) -> dict:
    comp = _instrument(planner)
    comp.take()
    t0 = time.perf_counter()
    planner(*args_call)
    wall = time.perf_counter() - t0
    parts = comp.take()
    parts["python"] = wall - sum(parts.values())
    return {k: 1000 * v / B for k, v in parts.items()}, wall


def _linearize_counter():
    """Wraps `Collision.linearize` to count its calls and the aten ops each dispatches."""
    stats = {"calls": 0, "ops": 0, "time_s": 0.0}
    orig = Collision.linearize

    def counted(self, traj, problem):
        with OpCounter() as c:
            t0 = time.perf_counter()
            out = orig(self, traj, problem)
            stats["time_s"] += time.perf_counter() - t0
        stats["calls"] += 1
        stats["ops"] += c.ops
        return out

    return stats, orig, counted


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="box", choices=mbm_families())
    ap.add_argument("--batch", type=int, default=10)
    ap.add_argument("--half", choices=["all", "first", "second"], default="first")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--views", nargs="+", default=["components", "torch", "python"],
                    choices=["components", "torch", "python"])
    args = ap.parse_args(argv)

    robot = torchtraj.robots.panda().to(torch.float64)
    planner = torchtraj.Planner(robot)
    world, start, goal = stack_problems(_problems(args.family, args.batch, args.half))
    B = start.shape[0]
    call = (start.double(), goal.double(), world)
    t0 = time.perf_counter()
    planner(*call)  # warm-up
    print(f"family {args.family}, B = {B}, half {args.half}; warm-up call {time.perf_counter() - t0:.2f} s; "
          f"torch threads {torch.get_num_threads()}; load {os.getloadavg()[0]:.1f}")

    if "components" in args.views:
        fresh = torchtraj.Planner(robot)
        fresh(*call)  # its own warm-up (the wrappers go on this instance only)
        parts, wall = _components(fresh, call, B)
        print(f"\ncomponents (exclusive ms per problem; call {wall:.2f} s, {1000 * wall / B:.1f} ms per problem)")
        for k in sorted(parts, key=lambda k: -parts[k]):
            print(f"  {k:12s} {parts[k]:8.1f}")

    if "torch" in args.views:
        stats, orig, counted = _linearize_counter()
        Collision.linearize = counted
        try:
            planner(*call)
        finally:
            Collision.linearize = orig
        if stats["calls"]:
            print(f"\nCollision.linearize: {stats['calls']} calls, {stats['ops'] / stats['calls']:.0f} aten ops and "
                  f"{1000 * stats['time_s'] / stats['calls']:.2f} ms per call (ops counted under a dispatch mode: "
                  f"the time includes its overhead)")
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            planner(*call)
        ka = prof.key_averages()
        print(f"\ntorch ops by self CPU time (top {args.top})")
        print(ka.table(sort_by="self_cpu_time_total", row_limit=args.top, max_name_column_width=40))
        print(f"torch ops by count (top {args.top})")
        print(ka.table(sort_by="count", row_limit=args.top, max_name_column_width=40))

    if "python" in args.views:
        pr = cProfile.Profile()
        pr.enable()
        planner(*call)
        pr.disable()
        s = io.StringIO()
        st = pstats.Stats(pr, stream=s).sort_stats("cumulative")
        st.print_stats("torchtraj", args.top)
        print(f"\nPython functions of torchtraj by cumulative time (top {args.top})")
        print(s.getvalue())
        s = io.StringIO()
        pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(args.top)
        print(f"all functions by own time (top {args.top})")
        print(s.getvalue())


if __name__ == "__main__":
    main()
