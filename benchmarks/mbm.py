"""MotionBenchMaker Panda benchmark: torchtraj side by side with OMPL RRTConnect and Tesseract TrajOpt.

On the bundled development split (7 families x 50 problems; `torchtraj/data/mbm_panda`):

- problems whose start or goal is invalid under the project's robot model (exact validator) are
  counted and reported, and left out of the success rates (never dropped silently);
- torchtraj with the `Planner(robot)` defaults (options override them), batched (one family =
  one batch, one `Planner` call) and solo (B = 1), each claimed success re-checked here by the
  exact validator and the goal test (a claim that fails is counted as "refuted"); the roadmap
  seed's use (problems that reached it, paths found, successes from it, its inclusive time);
- a per-component time table (kinematics, collision, QP build, QP solve, validation, seeds,
  Python), measured by wrapping the functions that do each job (exclusive times);
- OMPL RRTConnect (PyPI `ompl`) with the exact validator as its state checker, same time budget;
- Tesseract's TrajOpt (PyPI `tesseract-robotics`), if installed.

Every success is decided by `torchtraj.validate` (exact meshes, 5 mm between checks, joint goal
reached exactly). Reported per family and overall: success on valid problems, median and 95th
percentile wall time per problem, median joint-space path length of the successes.

    python -m benchmarks.mbm --quick                       # 5 per family, while developing
    python -m benchmarks.mbm --per-family 50 --solo-per-family 3   # all 350
    python -m benchmarks.mbm --baselines ompl tesseract     # with the optional baselines
    python -m benchmarks.mbm --without-roadmap              # also the defaults without the roadmap seed,
                                                            # family by family in the same run

Writes benchmarks/results/mbm.json and mbm.png, and prints a markdown table.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch
from tqdm import tqdm

import torchtraj
import torchtraj.planner as plan_mod
from torchtraj.collision.validate import StateValidator, validate
from torchtraj.data.mbm import load_mbm_problems, mbm_families, stack_problems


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
        "refuted_claims": sum(1 for r in rows if r.get("refuted", False)),
        "median_time_s": float(np.median(times)) if times.size else float("nan"),
        "p95_time_s": float(np.percentile(times, 95)) if times.size else float("nan"),
        "median_path_length": float(np.median([r["path_length"] for r in ok])) if ok else float("nan"),
        # mean over the problems of their call's global SCO steps (one call per family when batched)
        "sco_steps_per_call": float(np.mean([r["sco_steps_call"] for r in rows])) if rows and "sco_steps_call" in rows[0]
        else float("nan"),
    }


class _Components:
    """Exclusive wall time per component, by wrapping the functions that do each job.

    Nested regions are subtracted from their parent (kinematics inside a collision call counts
    as kinematics, not collision); "python" is the rest of the planner call.
    """

    def __init__(self):
        self.total = {}
        self._stack = []

    def wrap(self, owner, name: str, category: str) -> None:
        fn = getattr(owner, name)

        def timed(*args, **kwargs):
            self._stack.append(0.0)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                child = self._stack.pop()
                self.total[category] = self.total.get(category, 0.0) + dt - child
                if self._stack:
                    self._stack[-1] += dt

        if isinstance(owner, type) and isinstance(owner.__dict__.get(name), staticmethod):
            setattr(owner, name, staticmethod(timed))
        else:
            setattr(owner, name, timed)

    def take(self) -> dict:
        out, self.total = self.total, {}
        return out


def _instrument(planner) -> _Components:
    import torchtraj.optim.sco as sco
    import torchtraj.optim.seeds as seeds
    import torchtraj.planner as plan

    comp = _Components()
    robot = planner.robot
    for name in ("link_poses", "joint_frames", "point_jacobians"):
        if hasattr(robot, name):
            comp.wrap(robot, name, "kinematics")
    model = planner.collision.model
    for name in ("rows", "distance"):
        comp.wrap(model, name, "collision")
    comp.wrap(sco.SCOSolver, "_qp", "qp_build")
    comp.wrap(sco, "_solve_qps", "qp_solve")
    comp.wrap(plan, "validate", "validation")
    # the start and goal check (`Planner._endpoints`): one StateValidator, built and called
    for name in ("__init__", "__call__"):
        comp.wrap(plan.StateValidator, name, "validation")
    comp.wrap(seeds, "via_point_seeds", "seeds")
    comp.wrap(plan, "via_point_seeds", "seeds")
    comp.wrap(plan, "roadmap_paths", "roadmap")  # exclusive: its collision checks count as collision
    return comp


class _RoadmapCount:
    """Counts the roadmap's calls and found paths (wraps `torchtraj.planner.roadmap_paths`)."""

    def __init__(self):
        import torchtraj.planner as plan

        self.calls = self.found = 0
        fn = plan.roadmap_paths

        def counted(*args, **kwargs):
            r = fn(*args, **kwargs)
            self.calls += int(r.found.numel())
            self.found += int(r.found.sum())
            return r

        plan.roadmap_paths = counted

    def take(self) -> dict:
        out = {"problems": self.calls, "found": self.found}
        self.calls = self.found = 0
        return out


def _planner_kwargs(args) -> dict:
    kw = {"collision": args.collision}  # Planner(robot) defaults: plain tensor inputs make racing calls
    for name in ("n_steps", "n_starts", "max_starts"):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    if getattr(args, "sco", None):
        import dataclasses

        over = {}
        for item in args.sco:
            key, _, value = item.partition("=")
            cast = int if key in ("max_iter", "max_merit_increases", "polish_iters", "abandon_after", "stall_after",
                                                 "refill_stall_after", "polish_rejects", "abandon_raises", "race_grace") else float
            over[key] = None if value == "None" else cast(value)
        kw["settings"] = dataclasses.replace(torchtraj.SCOSettings(), **over)
    return kw


def run_torchtraj(robot, problems, args, solo: bool, planner=None, comp=None) -> list:
    planner = planner or torchtraj.Planner(robot, **_planner_kwargs(args))
    out = []
    groups = [[p] for p in problems] if solo else [[p for p in problems if p.family == f] for f in args.families]
    for group in tqdm(groups, desc=f"torchtraj {'solo' if solo else 'batched'}", leave=False):
        if not group:
            continue
        world, start, goal = stack_problems(group)
        if comp is not None:
            comp.take()
        t0 = time.perf_counter()
        res = planner(start.double(), goal.double(), world)
        wall = time.perf_counter() - t0
        parts = comp.take() if comp is not None else {}
        if comp is not None:
            parts["python"] = wall - sum(parts.values())
        # every claimed success re-checked here, apart from the planner: exact validator, goal reached
        recheck = validate(robot, world.to(torch.float64), res.traj.double()).valid
        at_goal = (res.traj[:, -1].double() - goal.double()).abs().amax(-1) <= 1e-3
        for i, p in enumerate(group):
            ok = bool(res.success[i])
            out.append({
                "problem": p.name, "family": p.family,
                "valid_problem": bool(res.valid_start[i] and res.valid_goal[i]),
                "success": ok and bool(recheck[i]) and bool(at_goal[i]),
                "refuted": ok and not (bool(recheck[i]) and bool(at_goal[i])),
                "status": torchtraj.Status(int(res.status[i])).name,
                "iterations": int(res.iterations[i]), "qp_solves": int(res.qp_solves[i]),
                "qp_solves_all": int(res.qp_solves_all[i]), "start_index": int(res.start_index[i]),
                "time_s": wall / len(group),
                "path_length": _path_length(res.traj[i].numpy()),
                "breakdown_s": {k: v / len(group) for k, v in res.timings.items()},
                "components_s": {k: v / len(group) for k, v in parts.items()},
                "work": {k: int(v[i]) for k, v in (res.sco.work or {}).items()},
                # global SCO steps of the whole call (each linearizes the call's running starts):
                # the batch's chain, set by its slowest problem
                "sco_steps_call": int(res.timings.get("sco_steps", 0)),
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
            # the same number of waypoints as torchtraj's planner (its default when not overridden)
            res = planner.plan(world, p.start.double().numpy(), p.goal.double().numpy(), n_steps=args.waypoints,
                               time_budget_s=args.budget)
            path = torch.as_tensor(np.asarray(res.path, dtype=np.float64))
            ok = bool(res.success) and path.shape[0] >= 2 and bool(validate(robot, world, path[None]).valid[0])
            ok = ok and bool(torch.allclose(path[-1], p.goal.double(), atol=1e-3))
            out.append({"problem": p.name, "family": p.family, "valid_problem": True, "success": ok,
                        "status": res.status, "time_s": res.time_s,
                        "path_length": _path_length(path.numpy()) if ok else float("nan")})
    return out


def _machine() -> dict:
    import platform

    import proxsuite

    return {"cpus": os.cpu_count(), "load_average": os.getloadavg(), "python": platform.python_version(),
            "torch": torch.__version__, "numpy": np.__version__, "proxsuite": proxsuite.__version__,
            "torch_threads": torch.get_num_threads()}


def _components_table(rows: list) -> dict:
    """Mean over all batched problems of each component's share (ms per problem); a component a
    call did not use (e.g. the roadmap of a family whose seeds never ask for it) counts 0 there, so
    the components add up to the mean total."""
    keys = list(dict.fromkeys(k for r in rows for k in r.get("components_s", {})))
    return {k: float(np.mean([1000 * r.get("components_s", {}).get(k, 0.0) for r in rows])) for k in keys}


def _work_table(rows: list) -> dict:
    """Mean per problem of each work count (`SCOResult.work`: QPs, convexifications, exact checks
    of the search to the first valid point, of the polish after it, and of the failed attempts),
    over all valid problems and over the problems that ended valid / not valid."""
    out = {}
    for name, sel in (("all", lambda r: True), ("solved", lambda r: r["success"]), ("unsolved", lambda r: not r["success"])):
        group = [r for r in rows if r["valid_problem"] and r.get("work") and sel(r)]
        if group:
            out[name] = {"problems": len(group), **{k: float(np.mean([r["work"][k] for r in group])) for k in group[0]["work"]}}
    return out


def _work_lines(planners: dict) -> list:
    lines = ["", "| planner | problems | QPs search / polish / failed | convexifications search / polish / failed "
                 "| exact checks search / polish / failed |", "|---|---|---|---|---|"]
    for name, rows in planners.items():
        if isinstance(rows, dict):
            continue
        for which, w in _work_table(rows).items():
            cell = lambda k: " / ".join(f"{w[f'{k}_{p}']:.1f}" for p in ("search", "polish", "failed"))  # noqa: E731
            lines.append(f"| {name} ({which}) | {w['problems']} | {cell('qps')} | {cell('lins')} | {cell('checks')} |")
    return lines


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-family", type=int, default=50)
    ap.add_argument("--quick", action="store_true", help="5 problems per family, 1 solo per family")
    ap.add_argument("--half", choices=["all", "first", "second"], default="all",
                    help="problems numbered 1..49 (first: the half to tune on) or 51..99 (second: the half to "
                         "confirm a change on); --per-family then counts within the half")
    ap.add_argument("--robot", default="panda", choices=["panda", "ur5", "fetch"])
    ap.add_argument("--families", nargs="+", default=mbm_families())
    ap.add_argument("--n-steps", type=int, default=None, help="override Planner's default n_steps")
    ap.add_argument("--n-starts", type=int, default=None, help="override Planner's default n_starts")
    ap.add_argument("--max-starts", type=int, default=None, help="override Planner's default max_starts")
    ap.add_argument("--collision", default="spheres", choices=["spheres", "fcl"])
    ap.add_argument("--search-before", action="store_true",
                    help="the search of c5b3be4 (no check of nearly feasible points, no polish_tol, no roadmap "
                         "retry), to count its work with this branch's counters")
    ap.add_argument("--sco", nargs="*", default=[], metavar="KEY=VALUE",
                    help="override SCOSettings fields of the planner (e.g. polish_iters=5 check_violation=0.01)")
    ap.add_argument("--solo-per-family", type=int, default=3, help="problems per family also planned alone (B = 1)")
    ap.add_argument("--baselines", nargs="*", default=[], choices=["ompl", "tesseract"])
    ap.add_argument("--reference", action="store_true",
                    help="also run TrajOpt's plain loop (1 start, to convergence, no abandonment), batched")
    ap.add_argument("--without-roadmap", action="store_true",
                    help="also run the same defaults without the roadmap seed (the search before it), batched")
    ap.add_argument("--budget", type=float, default=10.0, help="time budget per problem of the baselines (s)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "mbm"))
    args = ap.parse_args(argv)
    if args.quick:
        args.per_family, args.solo_per_family = 5, 1

    robot = getattr(torchtraj.robots, args.robot)().to(torch.float64)
    if args.search_before:
        plan_mod.POLISH_TOL, plan_mod.ROADMAP_RETRY = 0.0, (-1, {})
        args.sco = list(args.sco) + ["check_violation=0.0"]
    def in_half(p) -> bool:
        return args.half == "all" or (p.index < 50) == (args.half == "first")

    problems = [p for f in args.families
                for p in [q for q in load_mbm_problems(f, joint_names=robot.joint_names, robot=args.robot)
                          if in_half(q)][: args.per_family]]
    results = {"settings": vars(args), "machine_before": _machine(), "planners": {}}
    planner = torchtraj.Planner(robot, **_planner_kwargs(args))
    results["planner"] = {"n_steps": planner.n_steps, "n_starts": planner.n_starts, "max_starts": planner.max_starts,
                          "sco": repr(planner.settings)}
    args.waypoints = planner.n_steps  # what the baselines that take a waypoint count use
    comp = _instrument(planner)
    count = _RoadmapCount()
    name = f"torchtraj Planner({args.robot}) T={planner.n_steps} starts={planner.n_starts}/{planner.max_starts}"
    old_planner = torchtraj.Planner(robot, **_planner_kwargs(args)) if args.without_roadmap else None
    batched, old = [], []
    for f in args.families:
        fam = [p for p in problems if p.family == f]
        batched += run_torchtraj(robot, fam, args, solo=False, planner=planner, comp=comp)
        if old_planner is not None:
            # the same defaults on the same family right after (the machine's load drifts), with
            # the roadmap seed switched off: that seed index gets a via-point seed, as before it
            keep, plan_mod.ROADMAP_SEED = plan_mod.ROADMAP_SEED, -1
            try:
                old += run_torchtraj(robot, fam, args, solo=False, planner=old_planner)
            finally:
                plan_mod.ROADMAP_SEED = keep
    results["planners"][name + ", batched"] = batched
    results["roadmap"] = dict(count.take(), seed_index=plan_mod.ROADMAP_SEED,
                              inclusive_s_per_problem=float(np.mean([r["breakdown_s"].get("roadmap", 0.0) for r in batched])),
                              retry_index=plan_mod.ROADMAP_RETRY[0],
                              successes_from_it=sum(1 for r in batched if r["success"] and r["start_index"] == plan_mod.ROADMAP_SEED),
                              successes_from_retry=sum(1 for r in batched if r["success"]
                                                       and r["start_index"] == plan_mod.ROADMAP_RETRY[0]))
    if old_planner is not None:
        results["planners"][name + ", batched, without roadmap"] = old
    solo_set = [p for f in args.families for p in [q for q in problems if q.family == f][: args.solo_per_family]]
    if solo_set:
        results["planners"][name + ", solo"] = run_torchtraj(robot, solo_set, args, solo=True, planner=planner)
    results["components_ms_per_problem"] = _components_table(batched)
    if args.reference:
        ref = torchtraj.Planner(robot, collision=args.collision, backward="none", n_steps=planner.n_steps, n_starts=1,
                                max_starts=1, settings=torchtraj.SCOSettings(polish_iters=None, abandon_after=0))
        results["planners"][f"TrajOpt loop T={planner.n_steps}, 1 start, to convergence, batched"] = run_torchtraj(
            robot, problems, args, solo=False, planner=ref)
    results["seed_library"] = "not built: the defaults use no library (seeds from the problem's own scene only)"
    valid_problem = {r["problem"]: r["valid_problem"] for r in batched}
    for bname in args.baselines:
        try:
            fn = run_ompl if bname == "ompl" else run_tesseract
            results["planners"][{"ompl": "OMPL RRTConnect", "tesseract": "Tesseract TrajOpt"}[bname]] = fn(
                robot, problems, valid_problem, args)
        except ImportError as exc:
            results["planners"][bname] = {"unavailable": str(exc)}
    results["machine_after"] = _machine()

    # tables
    table = {}
    for planner_name, rows in results["planners"].items():
        if isinstance(rows, dict):
            continue
        table[planner_name] = {"overall": _summary(rows)}
        for f in args.families:
            fam = [r for r in rows if r["family"] == f]
            if fam:
                table[planner_name][f] = _summary(fam)
    results["summary"] = table
    results["work_per_problem"] = {name: _work_table(rows) for name, rows in results["planners"].items()
                                   if not isinstance(rows, dict)}
    lines = ["| planner | family | problems | invalid | success (valid) | refuted | median s | p95 s | median path (rad) "
             "| SCO steps per call |", "|---|---|---|---|---|---|---|---|---|---|"]
    for planner_name, fams in table.items():
        for fam, s in fams.items():
            lines.append(f"| {planner_name} | {fam} | {s['problems']} | {s['invalid_problems']} | "
                         f"{100 * s['success_rate']:.1f}% | {s['refuted_claims']} | {s['median_time_s']:.3f} "
                         f"| {s['p95_time_s']:.3f} | {s['median_path_length']:.2f} | {s['sco_steps_per_call']:.1f} |")
    lines += ["", "| component (batched) | ms per problem |", "|---|---|"]
    comps = results["components_ms_per_problem"]
    for k in ("kinematics", "collision", "qp_build", "qp_solve", "validation", "seeds", "roadmap", "python"):
        if k in comps:
            lines.append(f"| {k} | {comps[k]:.1f} |")
    lines.append(f"| total | {sum(comps.values()):.1f} |")
    lines += _work_lines(results["planners"])
    rm = results["roadmap"]
    lines.append(f"\nroadmap seeds (seeds {rm['seed_index']} and {rm['retry_index']}): {rm['found']} paths found in "
                 f"{rm['problems']} attempts, {rm['successes_from_it']} + {rm['successes_from_retry']} successes from them, "
                 f"{1000 * rm['inclusive_s_per_problem']:.1f} ms per problem (their collision checks included)")
    lines.append(f"\nload average before {results['machine_before']['load_average']}, "
                 f"after {results['machine_after']['load_average']} ({results['machine_before']['cpus']} cores)")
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
