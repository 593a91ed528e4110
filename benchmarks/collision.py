"""Collision benchmark: the time to produce all collision rows (values and Jacobian rows).

Workload: 64 trajectories x 24 waypoints of the Panda, each in its own MotionBenchMaker dev
scene (about 9 problems from each of the 7 families), the straight line from start to goal
(the usual SCO initialization, so many pairs are near or in contact); rows for every pair
within ``d_max = d_safe + d_check`` (default 0.05 m), self-collision included. Each backend
found (``spheres``; ``fcl`` when ``torchtraj.collision.fcl_backend`` imports) is timed
discrete and continuous (swept segments t -> t + 1), median over repeats, interleaved.
The spheres backend is also split into its kinematics share.

Wall and process (CPU) times are both printed: on a shared machine the CPU time of one
thread (``--threads 1``) is the steadier figure.

Usage: python benchmarks/collision.py [--repeats 10] [--threads 2] [--dtype float32]
       [--json benchmarks/results/collision.json] [--device cpu]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import torch

from torchtraj.collision import make_collision_model
from torchtraj.data import load_mbm_problems, stack_problems
from torchtraj.kinematics.robots import panda


def _problems(count: int, dtype):
    probs = load_mbm_problems(dtype=dtype)
    fams = sorted({p.family for p in probs})
    picked, i = [], 0
    while len(picked) < count:  # round robin over the families
        fam = [p for p in probs if p.family == fams[i % len(fams)]]
        picked.append(fam[(i // len(fams)) % len(fam)])
        i += 1
    return picked


def _timeit(fn, repeats: int, sync):
    """Median and min wall time, min process (CPU) time, last output."""
    out = fn()  # warm up
    ts, cs = [], []
    for _ in range(repeats):
        sync()
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        sync()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return statistics.median(ts), min(ts), min(cs), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--waypoints", type=int, default=24)
    ap.add_argument("--d-max", type=float, default=0.05)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backends", nargs="+", default=["spheres", "fcl"])
    ap.add_argument("--json", default=os.path.join(os.path.dirname(__file__), "results", "collision.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    dev = torch.device(args.device)
    sync = (lambda: torch.cuda.synchronize()) if dev.type == "cuda" else (lambda: None)

    world, start, goal = stack_problems(_problems(args.batch, dtype))
    a = torch.linspace(0, 1, args.waypoints, dtype=dtype)[None, :, None]
    traj = (start[:, None] + a * (goal - start)[:, None]).to(dev)  # (B, T, 7)
    world = world.to(dev)
    robot = panda().to(dtype).to(dev)
    results = []
    print(f"B={args.batch} T={args.waypoints} d_max={args.d_max} {args.dtype} {dev} threads={args.threads} "
          f"load={os.getloadavg()[0]:.1f}")
    print(f"{'backend':8s} {'mode':10s} {'rows':>7s} {'median ms':>10s} {'min ms':>8s} {'min cpu ms':>11s}")
    for name in args.backends:
        try:
            model = make_collision_model(robot, name)
        except ImportError as err:
            print(f"{name:8s} skipped: {err}")
            continue
        model = model.to(dev)
        for cont in (False, True):
            med, best, cpu, rows = _timeit(lambda: model.rows(traj, world, args.d_max, continuous=cont),
                                           args.repeats if name == "spheres" else max(1, args.repeats // 5), sync)
            mode = "continuous" if cont else "discrete"
            print(f"{name:8s} {mode:10s} {rows.num_rows:7d} {med * 1e3:10.1f} {best * 1e3:8.1f} {cpu * 1e3:11.1f}")
            results.append({"backend": name, "mode": mode, "rows": int(rows.num_rows),
                            "self_rows": int(rows.is_self.sum()), "median_ms": med * 1e3, "min_ms": best * 1e3,
                            "min_cpu_ms": cpu * 1e3})
        if name == "spheres":
            with torch.no_grad():
                med, best, cpu, _ = _timeit(lambda: model._spheres(traj.reshape(-1, 7), jacobian=True), args.repeats,
                                            sync)
            print(f"{name:8s} {'(FK only)':10s} {'':7s} {med * 1e3:10.1f} {best * 1e3:8.1f} {cpu * 1e3:11.1f}")
            results.append({"backend": name, "mode": "kinematics only", "median_ms": med * 1e3, "min_ms": best * 1e3,
                            "min_cpu_ms": cpu * 1e3})
            results.append({"backend": name, "fit": model.fit.summary()})
    os.makedirs(os.path.dirname(args.json), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump({"batch": args.batch, "waypoints": args.waypoints, "d_max": args.d_max, "dtype": args.dtype,
                   "device": str(dev), "threads": args.threads, "machine": platform.processor() or platform.machine(),
                   "load_average": os.getloadavg()[0], "torch": torch.__version__, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
