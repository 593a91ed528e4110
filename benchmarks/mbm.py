"""MotionBenchMaker Panda benchmark: torchtraj side by side with OMPL RRTConnect and Tesseract TrajOpt.

On the bundled development split (7 families x 50 problems; `torchtraj/data/mbm_panda`):

- problems whose start or goal is invalid under the project's robot model (exact validator) are
  counted and reported, and left out of the success rates (never dropped silently);
- torchtraj batched (one family = one batch, one `Planner` call) and solo (B = 1);
- OMPL RRTConnect (PyPI `ompl`) with the exact validator as its state checker, same time budget;
- Tesseract's TrajOpt (PyPI `tesseract-robotics`), if installed.

Every success is decided by `torchtraj.validate` (exact meshes, 5 mm between checks, joint goal
reached exactly). Reported per family and overall: success on valid problems, median and 95th
percentile wall time per problem, median joint-space path length of the successes.

    python benchmarks/mbm.py --per-family 10 --solo-per-family 3 --baselines ompl tesseract

Writes benchmarks/results/mbm.json and mbm.png, and prints a markdown table.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # for `benchmarks.baselines`

import torchtraj  # noqa: E402
from torchtraj.collision.validate import StateValidator, validate  # noqa: E402
from torchtraj.data.mbm import load_mbm_problems, mbm_families, stack_problems  # noqa: E402


def _path_length(traj: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(traj, axis=0), axis=1).sum())


def _summary(rows: list) -> dict:
    valid = [r for r in rows if r["valid_problem"]]
    ok = [r for r in valid if r["success"]]
    times = np.array([r["time_s"] for r in valid]) if valid else np.zeros(0)
    return {
        "problems": len(rows),
        "invalid_problems": len(rows) - len(valid),
        "success_rate": len(ok) / len(valid) if valid else float("nan"),
        "median_time_s": float(np.median(times)) if times.size else float("nan"),
        "p95_time_s": float(np.percentile(times, 95)) if times.size else float("nan"),
        "median_path_length": float(np.median([r["path_length"] for r in ok])) if ok else float("nan"),
    }


def run_torchtraj(robot, problems, args, solo: bool, n_starts: int) -> list:
    planner = torchtraj.Planner(robot, n_steps=args.n_steps, collision=args.collision, n_starts=n_starts,
                                backward="none")
    out = []
    groups = [[p] for p in problems] if solo else [[p for p in problems if p.family == f] for f in args.families]
    for group in tqdm(groups, desc=f"torchtraj {'solo' if solo else 'batched'}", leave=False):
        if not group:
            continue
        world, start, goal = stack_problems(group)
        t0 = time.perf_counter()
        res = planner(start.double(), goal.double(), world)
        wall = time.perf_counter() - t0
        for i, p in enumerate(group):
            out.append({
                "problem": p.name, "family": p.family,
                "valid_problem": bool(res.valid_start[i] and res.valid_goal[i]),
                "success": bool(res.success[i]), "status": torchtraj.Status(int(res.status[i])).name,
                "iterations": int(res.iterations[i]), "time_s": wall / len(group),
                "path_length": _path_length(res.traj[i].numpy()),
                "breakdown_s": {k: v / len(group) for k, v in res.timings.items()},
            })
    return out


def run_ompl(robot, problems, valid_problem, args) -> list:
    from benchmarks.baselines import link_point_lipschitz, plan_rrtconnect

    lip = link_point_lipschitz(robot)
    out = []
    for p in tqdm(problems, desc="ompl rrtconnect", leave=False):
        if not valid_problem[p.name]:
            out.append({"problem": p.name, "family": p.family, "valid_problem": False, "success": False,
                        "time_s": float("nan"), "path_length": float("nan")})
            continue
        world = p.world.to(torch.float64)
        checker = StateValidator(robot, world)
        res = plan_rrtconnect(robot, world, p.start.double(), p.goal.double(),
                              lambda q: bool(checker(torch.as_tensor(q)[None])[0]), args.budget, seed=0,
                              lipschitz=lip, is_valid_batch=lambda qs: checker(torch.as_tensor(qs)).numpy())
        ok = bool(res.success) and bool(validate(robot, world, torch.as_tensor(res.path)[None]).valid[0])
        out.append({"problem": p.name, "family": p.family, "valid_problem": True, "success": ok,
                    "status": res.status, "time_s": res.time_s, "path_length": res.path_length if ok else float("nan")})
    return out


def run_tesseract(robot, problems, valid_problem, args) -> list:
    from benchmarks.baselines import TesseractTrajOpt

    out = []
    with TesseractTrajOpt() as planner:
        for p in tqdm(problems, desc="tesseract trajopt", leave=False):
            if not valid_problem[p.name]:
                out.append({"problem": p.name, "family": p.family, "valid_problem": False, "success": False,
                            "time_s": float("nan"), "path_length": float("nan")})
                continue
            world = p.world.to(torch.float64)
            res = planner.plan(world, p.start.double().numpy(), p.goal.double().numpy(), n_steps=args.n_steps,
                               time_budget_s=args.budget)
            path = torch.as_tensor(np.asarray(res.path, dtype=np.float64))
            ok = bool(res.success) and path.shape[0] >= 2 and bool(validate(robot, world, path[None]).valid[0])
            ok = ok and bool(torch.allclose(path[-1], p.goal.double(), atol=1e-3))
            out.append({"problem": p.name, "family": p.family, "valid_problem": True, "success": ok,
                        "status": res.status, "time_s": res.time_s,
                        "path_length": _path_length(path.numpy()) if ok else float("nan")})
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-family", type=int, default=50)
    ap.add_argument("--families", nargs="+", default=mbm_families())
    ap.add_argument("--n-steps", type=int, default=12)
    ap.add_argument("--n-starts", type=int, nargs="+", default=[1, 4], help="multi-start settings to run")
    ap.add_argument("--collision", default="spheres", choices=["spheres", "fcl"])
    ap.add_argument("--solo-per-family", type=int, default=3, help="problems per family also planned alone (B = 1)")
    ap.add_argument("--baselines", nargs="*", default=["ompl", "tesseract"], choices=["ompl", "tesseract"])
    ap.add_argument("--budget", type=float, default=10.0, help="time budget per problem of the baselines (s)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "mbm"))
    args = ap.parse_args(argv)

    torch.set_num_threads(max(1, torch.get_num_threads()))
    robot = torchtraj.robots.panda().to(torch.float64)
    problems = [p for f in args.families for p in load_mbm_problems(f)[: args.per_family]]
    results = {"settings": vars(args), "planners": {}}

    solo_set = [p for f in args.families for p in [q for q in problems if q.family == f][: args.solo_per_family]]
    for K in args.n_starts:
        batched = run_torchtraj(robot, problems, args, solo=False, n_starts=K)
        results["planners"][f"torchtraj batched, {K} start{'s' if K > 1 else ''}"] = batched
        if solo_set:
            results["planners"][f"torchtraj solo, {K} start{'s' if K > 1 else ''}"] = run_torchtraj(
                robot, solo_set, args, solo=True, n_starts=K)
    valid_problem = {r["problem"]: r["valid_problem"] for r in batched}
    for name in args.baselines:
        try:
            fn = run_ompl if name == "ompl" else run_tesseract
            results["planners"][{"ompl": "OMPL RRTConnect", "tesseract": "Tesseract TrajOpt"}[name]] = fn(
                robot, problems, valid_problem, args)
        except ImportError as exc:
            results["planners"][name] = {"unavailable": str(exc)}

    # tables
    table = {}
    for planner, rows in results["planners"].items():
        if isinstance(rows, dict):
            continue
        table[planner] = {"overall": _summary(rows)}
        for f in args.families:
            fam = [r for r in rows if r["family"] == f]
            if fam:
                table[planner][f] = _summary(fam)
    results["summary"] = table
    lines = ["| planner | family | problems | invalid | success (valid) | median s | p95 s | median path (rad) |",
             "|---|---|---|---|---|---|---|---|"]
    for planner, fams in table.items():
        for fam, s in fams.items():
            lines.append(f"| {planner} | {fam} | {s['problems']} | {s['invalid_problems']} | {100 * s['success_rate']:.1f}% "
                         f"| {s['median_time_s']:.3f} | {s['p95_time_s']:.3f} | {s['median_path_length']:.2f} |")
    print("\n".join(lines))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump(results, f, indent=1)
    _plot(table, args.families, args.out + ".png")
    print(f"wrote {args.out}.json and {args.out}.png")
    return results


def _plot(table: dict, families: list, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(table)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 4))
    width = 0.8 / max(1, len(names))
    x = np.arange(len(families) + 1)
    for k, name in enumerate(names):
        keys = families + ["overall"]
        ax0.bar(x + k * width, [100 * table[name].get(f, {}).get("success_rate", np.nan) for f in keys], width, label=name)
        ax1.bar(x + k * width, [table[name].get(f, {}).get("median_time_s", np.nan) for f in keys], width, label=name)
    for ax, title in ((ax0, "success on valid problems (%)"), (ax1, "median wall time per problem (s)")):
        ax.set_xticks(x + 0.4 - width / 2, families + ["overall"], rotation=30, ha="right", fontsize=8)
        ax.set_title(title)
    ax1.set_yscale("log")
    ax0.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
