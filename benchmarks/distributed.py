"""Planning the bundled MotionBenchMaker Panda problems with `torchtraj.distributed.plan_many` on a
local Ray, side by side with the plain single-process batched loop, and Ray's overhead per task.

Measured in one run, on the same problems, batches and planner config:

1. "loop": one process, one `Planner` (built before the clock starts), the batches one after
   another: what a user writes without Ray. Torch on 1 thread, like each Ray worker.
2. "ray, 1 worker" and "ray, 2 workers": `plan_many(..., num_workers=k)` on a local Ray
   (``ray.init(num_cpus=2)``), every worker's Planner already built (a warm-up run plans a
   throw-away set first), shards written by the driver. Ray's start and the workers' first Planner
   are reported apart (they are paid once per run, not per problem).
3. Overhead per task: empty Ray tasks (submitted together: throughput; one at a time: round trip);
   plan_many against the in-process loop on tiny free-space batches (one problem per batch), which
   gives the whole cost a batch pays for being distributed (serialization, scheduling, the result's
   transfer, the driver's shard write); and the shard write alone.

From 3 and the loop's CPU seconds per problem t_p, the batch size that keeps the overhead under 5%
is B = c / (0.05 t_p), with c the per-batch overhead.

    python benchmarks/distributed.py --quick        # 4 problems per family (28), batch 4
    python benchmarks/distributed.py                # all 350, batch 16

Writes benchmarks/results/distributed[_quick].json and prints markdown tables. The machine these
sessions run on has 2 shared cores: the 2-worker figure is bounded by them (the driver, Ray's own
processes and other jobs share them too). "CPU s / problem" (process CPU time of the planning
processes: the loop's, or the workers' summed from the shards) does not depend on that load;
"cores used" = CPU s / problem x problems/s tells how much of the machine the run got.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from torchtraj.distributed import ProblemSet, normalize_config, plan_batch, plan_many  # noqa: E402
from torchtraj.distributed.config import build_planner  # noqa: E402
from torchtraj.distributed.shards import write_shard  # noqa: E402


def _subset(ps: ProblemSet, per_family: int | None) -> ProblemSet:
    if per_family is None:
        return ps
    keep, count = [], {}
    for i, pid in enumerate(ps.ids):
        fam = pid.split("/")[0]
        if count.get(fam, 0) < per_family:
            keep.append(i)
            count[fam] = count.get(fam, 0) + 1
    return ps.select(keep)


def _free(n: int, seed: int = 0) -> ProblemSet:
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-2.0, -1.2, -2.0, -2.6, -2.0, 0.8, -2.0], dtype=torch.float64)
    hi = torch.tensor([2.0, 1.2, 2.0, -0.8, 2.0, 3.0, 2.0], dtype=torch.float64)
    q = lo + (hi - lo) * torch.rand(2, n, 7, generator=g, dtype=torch.float64)
    return ProblemSet([f"free/{seed}/{i:04d}" for i in range(n)], q[0], q[1], None, source=f"free:{n}:{seed}")


def run_loop(config: dict, ps: ProblemSet, batch_size: int) -> dict:
    """The plain single-process batched loop (Planner built before the clock)."""
    torch.set_num_threads(config.get("threads", 1))
    cfg = normalize_config(config)
    t0 = time.perf_counter()
    planner = build_planner(cfg)
    build = time.perf_counter() - t0
    success, t0, c0 = 0, time.perf_counter(), time.process_time()
    for s in range(0, len(ps), batch_size):
        b = ps.select(range(s, min(s + batch_size, len(ps))))
        with torch.no_grad():
            r = planner(b.start, b.goal, b.world)
        success += int(r.success.sum())
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"wall_s": wall, "problems_per_s": len(ps) / wall, "success": success, "planner_build_s": build,
            "cpu_s_per_problem": cpu / len(ps)}


def run_ray(config: dict, ps: ProblemSet, batch_size: int, workers: int) -> dict:
    out = tempfile.mkdtemp(prefix="torchtraj_dist_bench_")
    try:
        s = plan_many(ps, config, out, batch_size=batch_size, num_workers=workers, progress=False)
        cpu = 0.0
        for shard in glob.glob(os.path.join(out, "shard-*.npz")):
            with np.load(shard) as data:
                cpu += float(data["cpu"])
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return {"wall_s": s.wall_s, "problems_per_s": s.problems_per_s, "success": s.success,
            "failed_batches": len(s.failed_batches), "cpu_s_per_problem": cpu / len(ps)}


def task_overhead(ray, n_empty: int, n_round_trips: int) -> dict:
    @ray.remote(num_cpus=1)
    def empty():
        return None

    ray.get([empty.remote() for _ in range(20)])  # workers started
    t0 = time.perf_counter()
    ray.get([empty.remote() for _ in range(n_empty)])
    together = (time.perf_counter() - t0) / n_empty
    t0 = time.perf_counter()
    for _ in range(n_round_trips):
        ray.get(empty.remote())
    round_trip = (time.perf_counter() - t0) / n_round_trips
    return {"empty_task_s_submitted_together": together, "empty_task_s_round_trip": round_trip}


def batch_overhead(free_config: dict, n_batches: int) -> dict:
    """plan_many with 1 worker against the in-process plan_batch loop, one free-space problem a batch."""
    cfg = normalize_config(free_config)
    ps = _free(n_batches, seed=7)
    plan_batch(cfg, ps.select([0]), 0)  # this process's planner built
    t0 = time.perf_counter()
    arrays = []
    for i in range(n_batches):
        arrays.append(plan_batch(cfg, ps.select([i]), i))
    local = (time.perf_counter() - t0) / n_batches
    out = tempfile.mkdtemp(prefix="torchtraj_dist_bench_")
    try:
        s = plan_many(ps, free_config, out, batch_size=1, num_workers=1, progress=False)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    distributed = s.wall_s / n_batches
    return {"free_batch_local_s": local, "free_batch_ray_s": distributed,
            "overhead_per_batch_s": distributed - local}


def echo_overhead(ray, ps: ProblemSet, sizes, T: int, repeats: int) -> dict:
    """Round trip of a task that takes a batch of MBM problems and returns a result of its size
    without planning: the scheduling and transfer a batch pays, apart from the planning."""
    @ray.remote(num_cpus=1)
    def echo(config, batch, index):
        B = len(batch)
        return {"ids": np.array(batch.ids), "traj": np.zeros((B, T, 7)), "success": np.zeros(B, bool),
                "status": np.zeros(B, np.int64), "merit": np.zeros(B), "batch": np.array(index)}

    out = {}
    for B in sizes:
        batch = ps.select(range(min(B, len(ps))))
        ray.get(echo.remote({}, batch, 0))
        t0 = time.perf_counter()
        for r in range(repeats):
            ray.get(echo.remote({}, batch, r))
        out[int(B)] = (time.perf_counter() - t0) / repeats
    return out


def shard_write_time(T: int, batch_size: int, repeats: int = 20) -> float:
    rng = np.random.default_rng(0)
    arrays = {"ids": np.array([f"fam/{i:04d}" for i in range(batch_size)]), "index": np.arange(batch_size),
              "traj": rng.standard_normal((batch_size, T, 7)), "success": np.ones(batch_size, bool),
              "status": np.zeros(batch_size, np.int64), "iterations": np.zeros(batch_size, np.int64),
              "qp_solves": np.zeros(batch_size, np.int64), "merit": np.zeros(batch_size),
              "violation": np.zeros(batch_size), "valid_start": np.ones(batch_size, bool),
              "valid_goal": np.ones(batch_size, bool), "error": np.array([""] * batch_size)}
    folder = tempfile.mkdtemp(prefix="torchtraj_dist_bench_")
    try:
        t0 = time.perf_counter()
        for r in range(repeats):
            write_shard(os.path.join(folder, f"shard-{r:06d}.npz"), arrays)
        return (time.perf_counter() - t0) / repeats
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="4 problems per family (28), batch size 4")
    p.add_argument("--per-family", type=int, default=None, help="problems per family (default all 50)")
    p.add_argument("--batch-size", type=int, default=None, help="default 16 (4 with --quick)")
    p.add_argument("--n-steps", type=int, default=12)
    p.add_argument("--overhead-batches", type=int, default=40)
    p.add_argument("--rounds", type=int, default=2, help="interleaved rounds of loop / 1 worker / 2 workers")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    per_family = args.per_family if args.per_family is not None else (4 if args.quick else None)
    batch_size = args.batch_size or (4 if args.quick else 16)
    config = {"robot": "panda", "planner": {"n_steps": args.n_steps}}
    free_config = {"robot": "panda", "planner": {"n_steps": args.n_steps, "collision": None}}
    ps = _subset(ProblemSet.from_mbm(), per_family)
    print(f"{len(ps)} MBM Panda problems, batch size {batch_size}, n_steps {args.n_steps}, planner defaults otherwise")

    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    ray_start = time.perf_counter() - t0
    results = {"problems": len(ps), "batch_size": batch_size, "n_steps": args.n_steps, "ray_init_s": ray_start,
               "cpu_count": os.cpu_count(), "load_avg_start": os.getloadavg()}
    try:
        # warm-up: both workers build their planners (the first Planner of a process) on a throw-away set
        t0 = time.perf_counter()
        run_ray(config, _subset(ProblemSet.from_mbm("box"), 2).select([0, 1]), 1, 2)
        run_ray(free_config, _free(2, seed=99), 1, 2)
        results["warmup_s"] = time.perf_counter() - t0
        rounds = {"loop": [], "ray_1": [], "ray_2": []}
        for r in range(args.rounds):  # interleaved: the machine's load drifts
            for key, fn in (("loop", lambda: run_loop(config, ps, batch_size)),
                            ("ray_1", lambda: run_ray(config, ps, batch_size, 1)),
                            ("ray_2", lambda: run_ray(config, ps, batch_size, 2))):
                rounds[key].append(fn())
                print(f"round {r} {key}: {rounds[key][-1]}  (load {os.getloadavg()[0]:.1f})", flush=True)
        results["rounds"] = rounds
        for key, runs in rounds.items():  # the best round of each (the least disturbed by other jobs)
            best = max(runs, key=lambda x: x["problems_per_s"])
            results[key] = dict(best, problems_per_s_all=[x["problems_per_s"] for x in runs])
        results["tasks"] = task_overhead(ray, 200, 50)
        results["tasks"]["echo_round_trip_s"] = echo_overhead(ray, ps, (1, 16, 64), args.n_steps, 20)
        results["tasks"].update(batch_overhead(free_config, args.overhead_batches))
        results["tasks"]["shard_write_s"] = shard_write_time(args.n_steps, batch_size)
    finally:
        ray.shutdown()
    results["load_avg_end"] = os.getloadavg()

    loop = results["loop"]["problems_per_s"]
    # t_p: CPU seconds per problem of the loop: a core's cost, not inflated by the other jobs' load
    t_p = results["loop"]["cpu_s_per_problem"]
    # per-batch overhead: the larger of the measured end-to-end difference (plan_many against the
    # in-process loop, one batch in flight, fixed costs of the call spread over its batches) and
    # the echo round trip of a 16-problem batch plus the driver's shard write
    tk = results["tasks"]
    echo = tk["echo_round_trip_s"]
    c = max(tk["overhead_per_batch_s"], echo[16] + tk["shard_write_s"])
    results["overhead_per_batch_s"] = c
    results["seconds_per_problem"] = t_p
    results["batch_size_for_5pct"] = int(np.ceil(max(c, 0.0) / (0.05 * t_p)))
    print("\n| run | problems/s, best round (all rounds) | vs loop | success | wall s | CPU s / problem | cores used |\n"
          "|---|---|---|---|---|---|---|")
    for key, name in (("loop", "single-process batched loop"), ("ray_1", "plan_many, 1 worker"),
                      ("ray_2", "plan_many, 2 workers")):
        r = results[key]
        print(f"| {name} | {r['problems_per_s']:.3f} ({', '.join(f'{x:.3f}' for x in r['problems_per_s_all'])}) | "
              f"{r['problems_per_s'] / loop:.2f}x | {r['success']}/{len(ps)} | {r['wall_s']:.1f} | "
              f"{r['cpu_s_per_problem']:.3f} | {r['cpu_s_per_problem'] * r['problems_per_s']:.2f} |")
    print("\n| Ray overhead | seconds |\n|---|---|")
    print(f"| ray.init (local, 2 CPUs) | {ray_start:.2f} |")
    print(f"| warm-up: 2 workers' first Planner | {results['warmup_s']:.2f} |")
    print(f"| empty task, 200 submitted together (per task) | {tk['empty_task_s_submitted_together'] * 1e3:.2f} ms |")
    print(f"| empty task, one round trip | {tk['empty_task_s_round_trip'] * 1e3:.2f} ms |")
    print(f"| 1-problem free-space batch in process | {tk['free_batch_local_s'] * 1e3:.1f} ms |")
    print(f"| the same through plan_many (1 worker) | {tk['free_batch_ray_s'] * 1e3:.1f} ms |")
    print(f"| difference (plan_many - in process) per batch | {tk['overhead_per_batch_s'] * 1e3:.1f} ms |")
    for B, v in echo.items():
        print(f"| task round trip carrying {B} MBM problems and their results, no planning | {v * 1e3:.2f} ms |")
    print(f"| shard write, batch of {batch_size} (T = {args.n_steps}) | {tk['shard_write_s'] * 1e3:.2f} ms |")
    print(f"\nloop: {1 / loop:.3f} s per problem wall, {t_p:.3f} CPU s per problem; overhead per batch c = {c * 1e3:.1f} ms; "
          f"batch size for overhead < 5%: {results['batch_size_for_5pct']}")
    path = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                    "distributed_quick.json" if args.quick else "distributed.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(results, f, indent=1)
    print(f"wrote {path}")
    return results


if __name__ == "__main__":
    main()
