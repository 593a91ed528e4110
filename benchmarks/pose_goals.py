"""Pose goals against joint goals on the bundled MotionBenchMaker problems, side by side in one run.

For each problem the pose target is the hand pose (position and orientation) of its own joint
goal: `PoseTarget(hand, FK(goal))` with the default tolerances (5 mm, 0.05 rad). Both goal kinds
are planned by the same `Planner(robot)` at its defaults (plain tensors: racing calls), one
batch per family and goal kind. Every claimed success is re-checked here apart from the planner:
the exact validator on the returned trajectory, plus the joint goal within 1e-3 rad or the hand
pose within the target's tolerances (a claim that fails counts as refuted).

    python -m benchmarks.pose_goals --robot panda --per-family 5
    python -m benchmarks.pose_goals --robot ur5 --per-family 3 --half second

Writes benchmarks/results/pose_goals_<robot>.json (``--out`` to change) and prints a table.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch
from tqdm import tqdm

import torchtraj
from benchmarks._common import machine_info
from torchtraj.collision.validate import validate
from torchtraj.data.mbm import load_mbm_problems, mbm_families, stack_problems
from torchtraj.optim.problem import PoseTarget

HAND = {"panda": "panda_hand", "ur5": "ee_link", "fetch": "gripper_link"}


def hand_target(robot, goal: torch.Tensor, link: str) -> PoseTarget:
    """The PoseTarget of ``link`` at the joint goals ``goal (B, n)`` (position and orientation)."""
    from pytorch_kinematics.transforms import matrix_to_quaternion

    T = robot.link_poses(goal)[:, robot.link_index(link)]  # (B, 4, 4)
    return PoseTarget(link, T[:, :3, 3].clone(), matrix_to_quaternion(T[:, :3, :3]).clone())


def in_half(index: int, half: str) -> bool:
    """Problem number ``index`` belongs to ``half``: "first" 1..49 (tune), "second" 51..99 (confirm), or "all"."""
    return half == "all" or (index < 50) == (half == "first")


def run(robot, planner, problems, families, link, kind: str) -> list:
    out = []
    for f in tqdm(families, desc=kind, leave=False):
        group = [p for p in problems if p.family == f]
        if not group:
            continue
        world, start, goal = stack_problems(group)
        start, goal = start.double(), goal.double()
        target = hand_target(robot, goal, link) if kind == "pose" else goal
        t0 = time.perf_counter()
        res = planner(start, target, world)
        wall = time.perf_counter() - t0
        recheck = validate(robot, world.to(torch.float64), res.traj.double()).valid
        if kind == "pose":
            pos, rot = target.errors(robot, res.traj[:, -1])
            at_goal = (pos <= target.position_tolerance) & (rot <= target.orientation_tolerance)
        else:
            at_goal = (res.traj[:, -1] - goal).abs().amax(-1) <= 1e-3
        for i, p in enumerate(group):
            ok = bool(res.success[i])
            true = bool(recheck[i]) and bool(at_goal[i])
            out.append({"problem": p.name, "family": f, "valid_problem": bool(res.valid_start[i] and res.valid_goal[i]),
                        "success": ok and true, "refuted": ok and not true,
                        "status": torchtraj.Status(int(res.status[i])).name, "start_index": int(res.start_index[i]),
                        "time_s": wall / len(group)})
    return out


def summary(rows: list) -> dict:
    valid = [r for r in rows if r["valid_problem"]]
    return {"problems": len(rows), "invalid_problems": len(rows) - len(valid),
            "success": sum(r["success"] for r in valid), "valid": len(valid),
            "refuted": sum(r["refuted"] for r in rows),
            "median_time_s": statistics.median([r["time_s"] for r in rows]) if rows else float("nan")}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="panda", choices=sorted(HAND))
    ap.add_argument("--per-family", type=int, default=5)
    ap.add_argument("--offset", type=int, default=0, help="skip the first problems of each family (within the half)")
    ap.add_argument("--half", choices=["all", "first", "second"], default="all",
                    help="problems numbered 1..49 (first: the half to tune on) or 51..99 (second: the half to "
                         "confirm a change on); --offset and --per-family then count within the half")
    ap.add_argument("--families", nargs="+", default=None)
    ap.add_argument("--kinds", nargs="+", default=["joint", "pose"], choices=["joint", "pose"])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    robot = getattr(torchtraj.robots, args.robot)().to(torch.float64)
    families = args.families or mbm_families(args.robot)
    problems = [p for f in families for p in [q for q in load_mbm_problems(f, joint_names=robot.joint_names, robot=args.robot)
                                              if in_half(q.index, args.half)][args.offset: args.offset + args.per_family]]
    planner = torchtraj.Planner(robot)
    results = {"settings": vars(args), "machine_before": machine_info(), "rows": {}}
    for kind in args.kinds:
        results["rows"][kind] = run(robot, planner, problems, families, HAND[args.robot], kind)
    results["machine_after"] = machine_info()
    table = {k: {f: summary([r for r in rows if r["family"] == f]) for f in families} | {"overall": summary(rows)}
             for k, rows in results["rows"].items()}
    results["summary"] = table
    lines = [f"| {args.robot} family | " + " | ".join(f"{k}: success (valid) | {k}: median s" for k in table) + " |",
             "|---|" + "---|---|" * len(table)]
    for f in families + ["overall"]:
        cells = []
        for k in table:
            s = table[k][f]
            cells += [f"{s['success']}/{s['valid']}" + (f" ({s['refuted']} refuted)" if s["refuted"] else ""),
                      f"{s['median_time_s']:.2f}"]
        lines.append(f"| {f} | " + " | ".join(cells) + " |")
    lines.append(f"\nload average before {results['machine_before']['load_average']}, "
                 f"after {results['machine_after']['load_average']}")
    print("\n".join(lines))
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", f"pose_goals_{args.robot}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as fh:
        json.dump(results, fh, indent=1)
    print(f"wrote {out}")
    return results


if __name__ == "__main__":
    main()
