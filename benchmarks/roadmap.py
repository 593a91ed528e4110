"""The planner's roadmap calls: record them through `benchmarks.mbm`, then time two roadmaps on them.

`record` runs `benchmarks.mbm` (its arguments after ``--``) and saves every `roadmap_paths` call
the planner makes (start, goal, world, T, seed, salt, settings). `ab` replays those calls with two
versions of `torchtraj/optim/roadmap.py` in one process, alternating which runs first on each
repetition: the current directory's and the file ``--base`` names (e.g. the base worktree's). It
prints, per call, the best CPU time (``time.process_time``) of each over ``--reps`` repetitions and
whether their paths and found flags are bitwise the same. On a loaded machine this is steadier than
two mbm runs: both versions meet the same load, call by call. Both must accept the recorded
settings' fields (a field the base lacks is dropped). For example

    python -m benchmarks.roadmap record /tmp/rm/p1.pkl -- --half first --families box cage \\
        table_under_pick bookshelf_small --per-family 10 --solo-per-family 0 --out /tmp/rm/mbm_p1
    python -m benchmarks.roadmap ab /tmp/rm/p1.pkl --base ../base/torchtraj/optim/roadmap.py --reps 2

Measured, 00ff7be -> the verdicts reused across passes (`_Known`) and the numpy candidate edges,
best of 2, load 9: the 5 calls of the first example (18 problems) 12.82 -> 12.12 s CPU (0.945x);
the 3 calls of ``--robot ur5 --per-family 3`` (6 problems, cage and table_under_pick) 16.02 ->
16.06 s (1.00x); every path bitwise the same. The recording is a pickle of this tree's objects (`World`,
`RoadmapSettings`): replay it with a checkout whose classes load it.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import pickle
import sys
import time
import warnings


def record(out: str, mbm_args: list) -> None:
    """Run `benchmarks.mbm` with ``mbm_args`` and pickle the planner's `roadmap_paths` calls to ``out``."""
    import torchtraj.planner as plan

    calls, inner = [], plan.roadmap_paths

    def captured(problem, model, seed=0, salt=1_000_003, settings=None):
        calls.append(dict(start=problem.start.detach().clone(), goal=problem.goal.detach().clone(),
                          world=problem.world, n_steps=problem.n_steps, seed=seed, salt=salt, settings=settings))
        return inner(problem, model, seed=seed, salt=salt, settings=settings)

    plan.roadmap_paths = captured  # before mbm wraps it for its own counts
    import benchmarks.mbm as mbm

    mbm.main(mbm_args)
    with open(out, "wb") as f:
        pickle.dump(calls, f)
    print(f"{len(calls)} roadmap calls recorded to {out}")


def _load(name: str, path: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def ab(recording: str, base: str, robot_name: str, reps: int) -> dict:
    """Replay the calls of ``recording`` with the roadmap file ``base`` and with this checkout's;
    returns the total best CPU seconds of each and whether every path was bitwise the same."""
    import torch

    import torchtraj
    import torchtraj.optim.roadmap as new
    from torchtraj.optim.problem import Problem

    old = _load("_roadmap_base", base)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        robot = getattr(torchtraj.robots, robot_name)().to(torch.float64)
    model = torchtraj.Planner(robot).collision.model
    with open(recording, "rb") as f:
        calls = pickle.load(f)
    total, same = {"base": 0.0, "new": 0.0}, True
    for c in calls:
        problem = Problem(robot=robot, start=c["start"], goal=c["goal"], pose_goal=None, world=c["world"],
                          n_steps=c["n_steps"])
        best, outs = {}, {}
        for r in range(reps):
            order = (("base", old), ("new", new)) if r % 2 == 0 else (("new", new), ("base", old))
            for name, m in order:
                s = c["settings"] or m.RoadmapSettings()
                s = m.RoadmapSettings(**{f.name: getattr(s, f.name) for f in dataclasses.fields(s)
                                         if f.name in m.RoadmapSettings.__dataclass_fields__})
                t0 = time.process_time()
                outs[name] = m.roadmap_paths(problem, model, seed=c["seed"], salt=c["salt"], settings=s)
                best[name] = min(best.get(name, float("inf")), time.process_time() - t0)
        eq = outs["base"].traj.equal(outs["new"].traj) and outs["base"].found.equal(outs["new"].found)
        same &= eq
        for k in total:
            total[k] += best[k]
        print(f"salt {c['salt']} B {problem.batch_size} found {int(outs['new'].found.sum())}: base {best['base']:.2f} s, "
              f"new {best['new']:.2f} s ({best['new'] / best['base']:.2f}x), {'bitwise' if eq else 'DIFFERENT'}", flush=True)
    print(f"total base {total['base']:.2f} s, new {total['new']:.2f} s ({total['new'] / total['base']:.3f}x), "
          f"{'every path bitwise the same' if same else 'some paths differ'}")
    return dict(total, same=same)


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    mbm_args = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("record", help="run benchmarks.mbm (its arguments after --) and record the roadmap calls")
    rec.add_argument("out")
    cmp_ = sub.add_parser("ab", help="time the recorded calls with --base's roadmap.py and this checkout's")
    cmp_.add_argument("recording")
    cmp_.add_argument("--base", required=True, help="path of the other torchtraj/optim/roadmap.py")
    cmp_.add_argument("--robot", default="panda", choices=["panda", "ur5", "fetch"])
    cmp_.add_argument("--reps", type=int, default=2)
    args = ap.parse_args(argv)
    if args.cmd == "record":
        record(args.out, mbm_args)
    else:
        ab(args.recording, args.base, args.robot, args.reps)


if __name__ == "__main__":
    main()
