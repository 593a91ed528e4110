"""The planner's own collision calls: record, replay (ops, time, outputs), compare two replays.

`record` runs `Planner(robot)` (defaults) on one MotionBenchMaker family and half and saves every
`Collision.linearize` call (trajectory, problem, term settings) and every roadmap
`sphere_check.StateCheck` call (configurations, owners, world, margins) it makes. `replay` runs
those calls again with the torchtraj of the current directory, each pass cold (an empty rows memo,
as at the start of a planner call; each recorded world's obstacle table, where the checkout hands
tables on to sub-batches, a selection made on first use, as the planner's sub-batches get it), and prints the aten operations per call (`OpCounter`), the best
wall time of ``--reps`` passes, and optionally (``--attr``) the operations per torchtraj function;
it saves every output. `compare` says how many calls of two replays differ (bitwise). Run the
replays of two checkouts one after the other, e.g.

    python -m benchmarks.collision_replay record --family box --half first --per-family 10 --out /tmp/c/box.pkl
    python -m benchmarks.collision_replay replay /tmp/c/box.pkl --out /tmp/c/new.pt
    (cd ../base && python -m benchmarks.collision_replay replay /tmp/c/box.pkl --out /tmp/c/base.pt)
    python -m benchmarks.collision_replay compare /tmp/c/base.pt /tmp/c/new.pt

For a checkout without this file (the base of a change), run it from that checkout's root:

    python -c "import sys, runpy; sys.path.insert(0, '.'); sys.argv = ['r', 'replay', '/tmp/c/box.pkl',
        '--out', '/tmp/c/base.pt']; runpy.run_path('PATH/TO/benchmarks/collision_replay.py', run_name='__main__')"

The recording is a pickle of this tree's objects: replay it with a checkout whose classes load it.
Measured (box, second half, 10 problems, float32): 2156 -> 1702 aten ops per linearization with the
rows memo of the fixed end poses (`SphereCollisionModel._memo_rows`), every output bitwise equal.
Measured (box, first half, 10 problems, float32; 17 linearizations, 162 StateCheck calls): 1644 ->
1551 aten ops per linearization and 352 -> 324 per StateCheck with the obstacle table selected for
sub-batches (`World.derived`), the self pairs' constants (`pair_constants`) and StateCheck's
constants built once, every output bitwise equal.
Measured (first half, 10 problems each, float32; box 143, table_under_pick 53, cage 5 problems 613
StateCheck calls): 334 -> 264, 349 -> 269, 312 -> 246 aten ops per StateCheck with the rows' sphere
centres (`sphere_kinematics`) and two bound levels fewer, every verdict bitwise equal; CPU per call
(best of 5, alternating with the base, load 5) 0.95-0.98x on box, 0.91-0.92x on cage.
Measured (first half, 10 problems each, float32; box 22, cage 48, table_under_pick 23 linearizations):
continuous rows made per linearization 959 -> 392, 1545 -> 601, 1544 -> 649 with the runs of
sub-segment rows (`SphereCollisionModel.rows(run=)`: the rows `Collision._segment_rows` drops left
out), aten ops 1530 -> 1566, 1433 -> 1469, 1697 -> 1731, every output bitwise equal; CPU per call
(best of 3, alternating with the base, load 3-7) 0.95-1.04x over all calls, 0.89-0.95x on the
calls of B >= 10 problems (box, table_under_pick).
"""
from __future__ import annotations

import argparse
import collections
import os
import pickle
import sys
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode

import torchtraj
from benchmarks._common import OpCounter
from torchtraj.collision import make_collision_model, sphere_check
from torchtraj.data.mbm import load_mbm_problems, stack_problems
from torchtraj.optim.terms.collision import Collision

_TERM_FIELDS = ("d_safe", "d_check", "continuous", "constraint", "coeff", "self_collision", "discrete", "d_self",
                "substeps", "tie")


class _ByFunction(TorchDispatchMode):
    """Counts the aten operations by the innermost torchtraj function that dispatched them."""

    def __init__(self):
        super().__init__()
        self.count = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        f = sys._getframe(1)
        while f is not None and "torchtraj" not in f.f_code.co_filename:
            f = f.f_back
        self.count[f"{os.path.basename(f.f_code.co_filename)}:{f.f_code.co_name}" if f else "?"] += 1
        return func(*args, **(kwargs or {}))


def record(args) -> None:
    robot = torchtraj.robots.panda().to(torch.float64)
    probs = [p for p in load_mbm_problems(args.family) if (p.index < 50) == (args.half == "first")][: args.per_family]
    world, start, goal = stack_problems(probs)
    lin, chk = [], []
    orig_lin, orig_chk = Collision.linearize, sphere_check.StateCheck.__call__

    def linearize(self, traj, problem):
        lin.append((traj.detach().clone(), problem, {k: getattr(self, k) for k in _TERM_FIELDS},
                    bool(getattr(self.model, "exact_sweep", False))))
        return orig_lin(self, traj, problem)

    def check(self, q, owner):
        chk.append((q.detach().clone(), owner.clone(), self.world, self.d_obs, self.d_self))
        return orig_chk(self, q, owner)

    Collision.linearize, sphere_check.StateCheck.__call__ = linearize, check
    try:
        torchtraj.Planner(robot)(start, goal, world)
    finally:
        Collision.linearize, sphere_check.StateCheck.__call__ = orig_lin, orig_chk
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "wb") as f:
        pickle.dump({"linearize": lin, "check": chk}, f)
    print(f"{len(lin)} Collision.linearize and {len(chk)} StateCheck calls of {len(probs)} problems -> {args.out}")


def _tables_as_in_the_planner(worlds) -> None:
    """Where the checkout hands obstacle tables on to sub-batches (`World.derived`): give each
    recorded world (a sub-batch of the planner's) its table as the planner does, a selection of its
    parent's table made on first use, so a replayed linearization pays that selection (not the
    parent's build, done once per planner call) and no table survives from an earlier pass."""
    try:
        from torchtraj.collision.spheres import _TABLE, ObstacleTable
        from torchtraj.collision.world import _Selection
    except ImportError:  # a checkout before World.derived: it builds a table per linearization itself
        return
    for w in {id(w): w for w in worlds if w is not None}.values():
        w._derived.clear()
        if w.num_slots:
            with torch.no_grad():
                parent = ObstacleTable.from_world(w)
            w._derived[_TABLE] = (w._fields_key(), _Selection(parent, torch.arange(w.batch_size, device=w.device)))


def replay(args) -> None:
    torch.set_num_threads(1)
    with open(args.recording, "rb") as f:
        rec = pickle.load(f)
    dtype = rec["linearize"][0][0].dtype if rec["linearize"] else torch.float32
    robot = torchtraj.robots.panda().to(dtype)
    model = make_collision_model(robot, "spheres")
    out = {"linearize": [], "check": []}

    def run_lin(keep: bool) -> float:
        if hasattr(model, "_memo"):
            model._memo = {}  # cold, as at the start of a planner call
        total = 0.0
        for traj, problem, settings, exact in rec["linearize"]:
            problem.robot = robot
            term = Collision(model, **settings)
            model.exact_sweep = exact
            t0 = time.perf_counter()
            r = term.linearize(traj, problem)
            total += time.perf_counter() - t0
            if keep:
                out["linearize"].append((r.batch, r.value, r.time, r.jac, r.margin, r.end_index))
        return total

    def run_chk(keep: bool) -> float:
        total, checks = 0.0, {}
        for q, owner, world, d_obs, d_self in rec["check"]:
            key = (id(world), d_obs, d_self)
            if key not in checks:
                checks[key] = sphere_check.StateCheck(model, world, d_obs, d_self)
            t0 = time.perf_counter()
            r = checks[key](q, owner)
            total += time.perf_counter() - t0
            if keep:
                out["check"].append(r)
        return total

    def prep(name: str) -> None:  # before each pass, outside its count and time
        if name == "linearize":
            _tables_as_in_the_planner([problem.world for _, problem, _, _ in rec["linearize"]])

    prep("linearize")
    run_lin(True)
    run_chk(True)
    report = {}
    for name, run in (("linearize", run_lin), ("check", run_chk)):
        calls = len(rec[name])
        if calls == 0:
            continue
        prep(name)
        with OpCounter() as c:
            run(False)
        by = None
        if args.attr:
            prep(name)
            with _ByFunction() as by:
                run(False)
        best = float("inf")
        for _ in range(args.reps):
            prep(name)
            best = min(best, run(False))
        report[name] = {"calls": calls, "ops_per_call": c.ops / calls, "ms_per_call": 1000 * best / calls}
        extra = ""
        if name == "check":
            states = sum(x[0].shape[0] for x in rec["check"])
            extra = f", {states} states, {1e6 * best / states:.1f} us per state"
        print(f"{name}: {calls} calls, {c.ops / calls:.0f} aten ops and {1000 * best / calls:.2f} ms per call{extra}")
        if by is not None:
            for k, v in by.count.most_common(args.attr):
                print(f"    {v / calls:8.1f}  {k}")
    out["report"] = report
    torch.save(out, args.out)
    print(f"torchtraj from {os.path.dirname(torchtraj.__file__)}; outputs -> {args.out}")


def compare(args) -> None:
    a, b = torch.load(args.a), torch.load(args.b)
    lin = sum(any(x.shape != y.shape or not torch.equal(x, y) for x, y in zip(u, v))
              for u, v in zip(a["linearize"], b["linearize"]))
    chk = sum(not torch.equal(u, v) for u, v in zip(a["check"], b["check"]))
    print(f"Collision.linearize calls differing: {lin} of {len(a['linearize'])}; "
          f"StateCheck calls differing: {chk} of {len(a['check'])}")
    for name in ("linearize", "check"):
        ra, rb = a["report"].get(name), b["report"].get(name)
        if ra and rb:
            print(f"{name}: ops per call {ra['ops_per_call']:.0f} -> {rb['ops_per_call']:.0f} "
                  f"({rb['ops_per_call'] / ra['ops_per_call']:.2f}x), ms per call {ra['ms_per_call']:.2f} -> "
                  f"{rb['ms_per_call']:.2f} (run apart: a ratio only on a quiet machine)")


def replay_parser(doc: str, record_out: str | None = None):
    """The command line of a record / replay / compare benchmark (this one and
    `benchmarks.validate_replay`): the parser and its three sub-parsers, with the recording's
    problem selection and compare's two files; each module adds its replay options. (Here, not in
    `benchmarks._common`: this file is run by path from older checkouts, whose `_common` lacks it.)"""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("--family", default="box")
    r.add_argument("--half", choices=["first", "second"], default="first")
    r.add_argument("--per-family", type=int, default=10)
    r.add_argument("--out", default=record_out, required=record_out is None)
    p = sub.add_parser("replay")
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    return ap, p


def main(argv=None) -> None:
    ap, p = replay_parser(__doc__)
    p.add_argument("recording")
    p.add_argument("--out", required=True)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--attr", type=int, default=0, help="print the N torchtraj functions dispatching most ops")
    args = ap.parse_args(argv)
    {"record": record, "replay": replay, "compare": compare}[args.cmd](args)


if __name__ == "__main__":
    main()
