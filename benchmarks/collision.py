"""Collision benchmark: one linearization (all rows within d_max with values and Jacobian rows)
of the ``spheres`` backend, this tree's code against a baseline commit, side by side in one run.

Workload: B trajectories x T waypoints of the Panda, each in its own MotionBenchMaker dev
scene (round robin over the 7 families), the straight line from start to goal (the usual SCO
initialization, so many pairs are near or in contact); rows for every pair within
``d_max = d_safe + d_check`` (0.05 m), self-collision included. Modes:

- ``discrete``: ``rows(traj, continuous=False)``;
- ``continuous``: ``rows(traj, continuous=True)`` (swept spheres, segments t -> t + 1);
- ``planner``: what ``Collision.linearize`` asks with the Planner defaults: continuous rows
  of the trajectory cut into 4 substeps per segment (``(T - 1) * 4 + 1`` waypoints) plus the
  discrete rows of its two end poses (one linearization);
- ``obstacles`` / ``self``: the ``planner`` calls with only the obstacle rows (no self pairs) /
  only the self pairs (an empty world): the two shares of a linearization;
- ``term``: ``Collision.linearize`` itself with the Planner's defaults (d_safe 0.01, d_check
  0.04, d_self -0.02, 4 substeps; a joint goal), this tree's term and backend against the term
  and backend of ``--baseline``: what one SCO linearization costs, with the term's own choices
  of cut-offs (this tree cuts self pairs at d_self + d_check, the baseline at
  max(d_safe, d_self) + d_check: the row counts differ by design, "rows" is this tree's).

The baseline is the sphere backend of another commit (files
``torchtraj/collision/{shapes,sphere_self,spheres}.py`` of ``--baseline``, read with
``git show`` and loaded as private modules; the rest of the package is this tree's): by
default the backend before the group level of the broad phase (``BASELINE``, c5b3be4);
``--baseline e9120a4`` gives the one before the sphere-level culls, ``--baseline 27cc31f``
the one before the first vectorization. For every
case both run on the same inputs, interleaved repeat by repeat; the table gives the median
wall time of each, the ratio, the number of torch operations one call dispatches (counted
with a ``TorchDispatchMode``), and the largest difference of the outputs (rows sorted; sd,
normals, points, alpha, Jacobians) or the number of rows that differ.

Usage: python -m benchmarks.collision [--quick] [--repeats 5] [--threads 1 2]
       [--dtypes float32 float64] [--batches 1 10 100] [--waypoints 12 24]
       [--modes discrete continuous planner obstacles self] [--baseline REF] [--out FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
import types

import torch

from benchmarks._common import OpCounter
from torchtraj.collision import World, make_collision_model
from torchtraj.data import load_mbm_problems, stack_problems
from torchtraj.kinematics.robots import panda
from torchtraj.optim.terms.collision import Collision

# the backend before the group level of the broad phase (sphere groups, per-link centre products,
# the obstacle-table cache, the pruned dip search; issue 11, third pass);
# e9120a4dac9fd4bdf00a9a1ca2cad2d0cca47803 is the one before the sphere-level culls (tangent-plane
# bound, sum3), 27cc31fa68e8bb5c9fa40a5b4912a82f832fbea0 the one before the first vectorization
BASELINE = "c5b3be46e391643b2c72d68e2ce4a19070712a8f"
_FILES = ("shapes", "sphere_self", "spheres")


def load_baseline(ref: str):
    """The baseline ``SphereCollisionModel`` class from commit ``ref`` (its three backend files)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    mods = {}
    for name in _FILES:
        src = subprocess.run(["git", "-C", root, "show", f"{ref}:torchtraj/collision/{name}.py"], check=True,
                             capture_output=True, text=True).stdout
        for other in _FILES:
            src = src.replace(f"from torchtraj.collision.{other} import", f"from _baseline_{other} import")
        mod = types.ModuleType(f"_baseline_{name}")
        mod.__file__ = f"<{ref[:10]}:torchtraj/collision/{name}.py>"
        sys.modules[mod.__name__] = mod
        exec(compile(src, mod.__file__, "exec"), mod.__dict__)
        mods[name] = mod
    return mods["spheres"].SphereCollisionModel


def _problems(count: int, dtype):
    probs = load_mbm_problems(dtype=dtype)
    fams = sorted({p.family for p in probs})
    picked, i = [], 0
    while len(picked) < count:  # round robin over the families
        fam = [p for p in probs if p.family == fams[i % len(fams)]]
        picked.append(fam[(i // len(fams)) % len(fam)])
        i += 1
    return picked


def _fine(traj, k: int = 4):
    """Each segment cut into k pieces, as ``Collision._fine``."""
    B, T, n = traj.shape
    s = torch.arange(k, dtype=traj.dtype) / k
    fine = traj[:, :-1, None] * (1 - s)[:, None] + traj[:, 1:, None] * s[:, None]
    return torch.cat([fine.reshape(B, (T - 1) * k, n), traj[:, -1:]], 1)


def _call(model, mode: str, traj, world, d_max: float):
    if mode == "discrete":
        return [model.rows(traj, world, d_max)]
    if mode == "continuous":
        return [model.rows(traj, world, d_max, continuous=True)]
    sc = mode != "obstacles"
    if mode == "self":
        world = World.empty(traj.shape[0], dtype=traj.dtype, device=traj.device)
    return [model.rows(_fine(traj), world, d_max, continuous=True, self_collision=sc),
            model.rows(traj[:, [0, -1]], world, d_max, self_collision=sc)]


def load_baseline_term(ref: str):
    """The baseline ``Collision`` term class from commit ``ref`` (after `load_baseline`)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    src = subprocess.run(["git", "-C", root, "show", f"{ref}:torchtraj/optim/terms/collision.py"], check=True,
                         capture_output=True, text=True).stdout
    mod = types.ModuleType("_baseline_term_collision")
    mod.__file__ = f"<{ref[:10]}:torchtraj/optim/terms/collision.py>"
    sys.modules[mod.__name__] = mod
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod.Collision


class _JointGoalProblem:
    """What `Collision.linearize` reads of a `Problem` with a joint goal."""

    def __init__(self, world, robot):
        self.world, self.robot, self.fixed_end, self.pose_goal = world, robot, True, None


def _compare(a, b) -> str:
    """Largest output difference of two row sets, or how many rows differ."""
    out = []
    for x, y in zip(a, b):
        x, y = x.sort(), y.sort()
        keys = ("batch", "time", "link", "other")
        if x.num_rows != y.num_rows or not all(torch.equal(getattr(x, k), getattr(y, k)) for k in keys):
            return f"rows differ ({x.num_rows} vs {y.num_rows})"
        if x.num_rows:
            out.append(max(float((getattr(x, f) - getattr(y, f)).abs().max())
                           for f in ("sd", "normal", "point_robot", "point_other", "alpha", "jac")))
    return f"{max(out, default=0.0):.1e}"


def _time_pair(fns, repeats: int):
    """Median wall time (s) of each function, interleaved repeat by repeat, after one warm-up."""
    for f in fns:
        f()
    ts = [[] for _ in fns]
    for _ in range(repeats):
        for i, f in enumerate(fns):
            t0 = time.perf_counter()
            f()
            ts[i].append(time.perf_counter() - t0)
    return [statistics.median(t) for t in ts]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="B = 1 and 10, T = 12, float32, 1 thread, 3 repeats")
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"], choices=["float32", "float64"])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 10, 100])
    ap.add_argument("--waypoints", type=int, nargs="+", default=[12])
    ap.add_argument("--modes", nargs="+", default=["discrete", "continuous", "planner", "obstacles", "self", "term"],
                    choices=["discrete", "continuous", "planner", "obstacles", "self", "term"])
    ap.add_argument("--d-max", type=float, default=0.05)
    ap.add_argument("--baseline", default=BASELINE, help="git ref of the baseline backend files")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "collision.json"))
    args = ap.parse_args()
    if args.quick:
        args.batches, args.waypoints, args.dtypes, args.threads, args.repeats = [1, 10], [12], ["float32"], [1], 3
    Old = load_baseline(args.baseline)
    OldTerm = load_baseline_term(args.baseline) if "term" in args.modes else None
    print(f"baseline {args.baseline[:10]} vs this tree; d_max={args.d_max}; load={os.getloadavg()[0]:.1f}; "
          f"torch {torch.__version__}; {os.cpu_count()} cores")
    print(f"{'thr':>3s} {'dtype':7s} {'B':>3s} {'T':>3s} {'mode':10s} {'rows':>6s} {'old ms':>8s} {'new ms':>8s} "
          f"{'speedup':>7s} {'old ops':>7s} {'new ops':>7s}  max |diff|")
    results = []
    init = {}
    for dname in args.dtypes:
        dtype = getattr(torch, dname)
        robot = panda().to(dtype)
        t0 = time.perf_counter()
        new = make_collision_model(robot, "spheres")
        init[dname] = {"new_init_s": time.perf_counter() - t0}
        t0 = time.perf_counter()
        old = Old(robot)
        init[dname]["old_init_s"] = time.perf_counter() - t0
        terms = {"new": Collision(new, d_self=-0.02), "old": OldTerm(old, d_self=-0.02)} if OldTerm else {}
        for B in args.batches:
            world, start, goal = stack_problems(_problems(B, dtype))
            for T in args.waypoints:
                a = torch.linspace(0, 1, T, dtype=dtype)[None, :, None]
                traj = start[:, None] + a * (goal - start)[:, None]  # (B, T, 7)
                for mode in args.modes:
                    for th in args.threads:
                        torch.set_num_threads(th)
                        if mode == "term":
                            prob = _JointGoalProblem(world, robot)
                            fo = (lambda: terms["old"].linearize(traj, prob))
                            fn = (lambda: terms["new"].linearize(traj, prob))
                        else:
                            fo = (lambda: _call(old, mode, traj, world, args.d_max))
                            fn = (lambda: _call(new, mode, traj, world, args.d_max))
                        t_old, t_new = _time_pair([fo, fn], args.repeats)
                        ops = []
                        for f in (fo, fn):
                            with OpCounter() as c:
                                f()
                            ops.append(c.ops)
                        rows = fn()
                        if mode == "term":
                            nrows, ro = len(rows), len(fo())
                            diff = "same row count" if nrows == ro else f"rows {ro} -> {nrows} (by design)"
                        else:
                            diff = _compare(rows, fo())
                            nrows = sum(r.num_rows for r in rows)
                        print(f"{th:3d} {dname:7s} {B:3d} {T:3d} {mode:10s} {nrows:6d} {t_old * 1e3:8.1f} "
                              f"{t_new * 1e3:8.1f} {t_old / t_new:6.2f}x {ops[0]:7d} {ops[1]:7d}  {diff}", flush=True)
                        results.append({"threads": th, "dtype": dname, "B": B, "T": T, "mode": mode, "rows": nrows,
                                        "old_ms": t_old * 1e3, "new_ms": t_new * 1e3, "speedup": t_old / t_new,
                                        "old_ops": ops[0], "new_ops": ops[1], "max_diff": diff})
    for dname, v in init.items():
        print(f"model construction {dname}: new {v['new_init_s']:.2f} s (incl. self-pair floors), "
              f"old {v['old_init_s']:.2f} s")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"baseline": args.baseline, "d_max": args.d_max, "repeats": args.repeats,
                   "machine": {"cores": os.cpu_count(), "load_average": os.getloadavg(),
                               "processor": platform.processor() or platform.machine(),
                               "python": platform.python_version(), "torch": torch.__version__},
                   "construction_s": init, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
