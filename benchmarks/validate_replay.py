"""The exact validator on the planner's own calls: record, replay side by side, compare verdicts.

`record` runs `Planner(robot)` (defaults) on one MotionBenchMaker family and half and saves every
`validate` call it makes (world, trajectories, resolution, verdicts). `replay` times those calls
(CPU time, best of ``--reps``) with the torchtraj of the current directory and saves every field of
each `ValidationResult`; `compare` prints two replays side by side (CPU ratio, identical verdicts).
Run the replays of two checkouts one after the other (same machine, same load), e.g.

    python -m benchmarks.validate_replay record --family box --half first --per-family 10 --out /tmp/v
    python -m benchmarks.validate_replay replay /tmp/v/calls_box_first.pt --out /tmp/v/new.pt
    (cd ../base && python -m benchmarks.validate_replay replay /tmp/v/calls_box_first.pt --out /tmp/v/base.pt)
    python -m benchmarks.validate_replay compare /tmp/v/base.pt /tmp/v/new.pt

Validation CPU per problem = a file's replay time / the problems planned (``--per-family``).
"""
from __future__ import annotations

import os
import time

import torch

import torchtraj
import torchtraj.planner as plan_mod
from benchmarks.collision_replay import replay_parser
from torchtraj.data.mbm import load_mbm_problems, stack_problems


def record(args) -> None:
    calls = []
    orig = plan_mod.validate

    def recorded(robot, world, traj, resolution=0.005, **kw):
        v = orig(robot, world, traj, resolution=resolution, **kw)
        calls.append((world, traj.detach().cpu().clone(), resolution, v.valid.cpu().clone()))
        return v

    robot = torchtraj.robots.panda().to(torch.float64)
    probs = [p for p in load_mbm_problems(args.family) if (p.index < 50) == (args.half == "first")][: args.per_family]
    world, start, goal = stack_problems(probs)
    plan_mod.validate = recorded
    try:
        t0 = time.perf_counter()
        res = torchtraj.Planner(robot)(start.double(), goal.double(), world)
        wall = time.perf_counter() - t0
    finally:
        plan_mod.validate = orig
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"calls_{args.family}_{args.half}.pt")
    torch.save(calls, path)
    print(f"{args.family} {args.half}: {len(probs)} problems, success {int(res.success.sum())}, "
          f"{len(calls)} validate calls, planner {wall:.1f} s -> {path}")


def replay(args) -> None:
    robot = torchtraj.robots.panda().to(torch.float64)
    out = {"torchtraj": torchtraj.__file__, "res": {}, "times": {}}
    for f in args.files:
        calls = torch.load(f, weights_only=False)
        best, results = None, None
        for _ in range(args.reps):
            t0 = time.process_time()
            results = [torchtraj.validate(robot, world, traj, resolution=res) for world, traj, res, _ in calls]
            t = time.process_time() - t0
            best = t if best is None else min(best, t)
        name = os.path.basename(f)
        out["times"][name] = best
        out["res"][name] = [(v.valid.tolist(), v.in_limits.tolist(), v.collision_free.tolist(), v.first_time.tolist(),
                             v.first_s.tolist(), v.first_pair, v.reason, v.checks.tolist()) for v in results]
        print(f"{name:34s} CPU {1000 * best:8.1f} ms, {len(calls)} calls, "
              f"{sum(c[1].shape[0] for c in calls)} trajectories", flush=True)
    torch.save(out, args.out)


def compare(args) -> None:
    a, b = torch.load(args.a, weights_only=False), torch.load(args.b, weights_only=False)
    for name in a["res"]:
        ta, tb = a["times"][name], b["times"][name]
        print(f"{name:34s} {1000 * ta:8.1f} ms  {1000 * tb:8.1f} ms  ratio {ta / tb:5.2f}  "
              f"identical verdicts {a['res'][name] == b['res'][name]}")


def main(argv=None) -> None:
    ap, p = replay_parser(__doc__, record_out="/tmp/validate_replay")
    p.add_argument("files", nargs="+")
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    {"record": record, "replay": replay, "compare": compare}[args.cmd](args)


if __name__ == "__main__":
    main()
