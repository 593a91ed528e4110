"""Backward-pass benchmark: time of ``loss.backward()`` against the planner's forward, and the
memory the autograd graph holds for the adjoint and the unrolled backward as iterations grow.

Every planner is `Planner(robot)` at its defaults (n_steps, n_starts, continuous rows,
self-collision, collision coeff 20, spheres, TrajOpt's SCO settings), float64.

Table 1 (per batch size B), two problem sets: "sweep" (the Panda swings its base joint past a
sphere on the straight line's hand path, random start/goal/obstacle offsets per problem) and
"mbm" (the first B bundled MotionBenchMaker problems, families interleaved): forward seconds
with grad enabled, backward seconds, their ratio, the forward without grad (what the adjoint's
forward adds), gradient statuses after backward.
Table 2 (B = 1, max_iter = 2 ... 40): bytes of the tensors saved for backward during the forward
and during the backward itself, for ``backward="adjoint"`` and ``backward="unroll"``.

Table 3 (``--accuracy [FAMILY ...]``, alone): per family x input, the relative error of the
gradient a user's ``loss.backward()`` gets from ``Planner(robot, learn_weights=True)`` (TrajOpt's
default SCO settings, ``newton_polish="refine"``: the default; ``--newton-polish`` to compare) against
central differences of re-solves
(`check_gradients(tight=True)`: FD_SETTINGS, each re-solve Newton-polished, steps 1e-4 and 1e-5,
one random direction per input), the smoothness verdict and the gradient status.

Table 4 (``--status-counts N --half first|second``, alone): gradient statuses of one differentiated
default call on N problems of every family of that half (problem numbers 1.. / 51..), with
``newton_polish="refine"`` and True side by side (results in backward_status_<half>.json). A
default differentiated call races like a plain one, then continues from its valid point to a KKT
point (`Planner._forward`), so its successes are a plain call's.

Run: ``python -m benchmarks.backward`` (``--quick`` for B = 1, 4 only, ``--repeats``, ``--out``).
Writes benchmarks/results/backward.json (table 3: backward_accuracy.json) with the machine's
cores, load average and versions.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

import torch

import torchtraj
from torchtraj._backward.adjoint import AdjointSettings, GradientStatus
from torchtraj.kinematics.robots import panda
from torchtraj.optim.sco import SCOSettings

START = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
GOAL = [1.2, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
OBSTACLE = [0.42, 0.29, 0.38]


def make_batch(B: int, seed: int = 0):
    """start, goal (B, 7), world (B) with random offsets; float64."""
    g = torch.Generator().manual_seed(seed)
    start = torch.tensor([START] * B, dtype=torch.float64) + 0.05 * torch.randn(B, 7, generator=g, dtype=torch.float64)
    goal = torch.tensor([GOAL] * B, dtype=torch.float64) + 0.05 * torch.randn(B, 7, generator=g, dtype=torch.float64)
    worlds = []
    for b in range(B):
        pos = torch.tensor(OBSTACLE, dtype=torch.float64) + 0.02 * torch.randn(3, generator=g, dtype=torch.float64)
        worlds.append(torchtraj.World.from_obstacles([{"kind": "sphere", "size": [0.08], "position": pos.tolist()}],
                                                     dtype=torch.float64))
    return start, goal, torchtraj.World.stack(worlds)


def mbm_batch(B: int):
    """start, goal (B, 7), world (B): the first B bundled MotionBenchMaker problems, families interleaved."""
    from torchtraj.data.mbm import load_mbm_problems, mbm_families, stack_problems

    per = [load_mbm_problems(f) for f in mbm_families()]
    problems = [per[i % len(per)][i // len(per)] for i in range(B)]
    world, start, goal = stack_problems(problems)
    return start.double(), goal.double(), world.to(dtype=torch.float64)


class SavedBytes:
    """Bytes of the distinct storages saved for backward while the context is open."""

    def __init__(self):
        self.seen = {}

    def pack(self, t):
        try:
            s = t.untyped_storage()
            self.seen[s.data_ptr()] = s.nbytes()
        except (RuntimeError, NotImplementedError):
            pass
        return t

    @property
    def total(self) -> int:
        return int(sum(self.seen.values()))


def timing_row(robot, B: int, repeats: int, problems: str = "sweep", newton_polish=None) -> dict:
    planner = torchtraj.Planner(robot, **({} if newton_polish is None else {"newton_polish": newton_polish}))
    start, goal, world = make_batch(B) if problems == "sweep" else mbm_batch(B)
    fwd, bwd, nograd, statuses = [], [], [], None
    for _ in range(repeats):
        with torch.no_grad():
            t0 = time.perf_counter()
            planner(start, goal, world)
            nograd.append(time.perf_counter() - t0)
        s = start.clone().requires_grad_(True)
        pos = world.position.clone().requires_grad_(True)
        w = dataclasses.replace(world, position=pos)
        planner.zero_grad()
        t0 = time.perf_counter()
        res = planner(s, goal, w)
        t1 = time.perf_counter()
        ((res.traj - res.traj.detach().mean(1, keepdim=True)) ** 2).sum().backward()
        t2 = time.perf_counter()
        fwd.append(t1 - t0)
        bwd.append(t2 - t1)
        statuses = {GradientStatus(int(k)).name: int(v)
                    for k, v in zip(*torch.unique(res.backward_status, return_counts=True))}
        active = sum(int(((r.value.abs() < 1e-4) & (m > 1e-7)).sum()) for r, m in zip(res.sco.rows, res.sco.multipliers))
    f, b = statistics.median(fwd), statistics.median(bwd)
    return {"problems": problems, "B": B, "n_steps": planner.n_steps, "n_starts": planner.n_starts, "forward_s": f, "backward_s": b, "ratio": b / f,
            "forward_no_grad_s": statistics.median(nograd), "gradient_status": statuses, "active_rows": active,
            "iterations_mean": float(res.iterations.double().mean()), "polish_s": res.timings.get("polish", 0.0)}


def memory_row(robot, mode: str, max_iter: int, B: int = 1) -> dict:
    settings = dataclasses.replace(SCOSettings(), max_iter=max_iter, min_approx_improve=1e-12, min_trust_box_size=1e-9)
    planner = torchtraj.Planner(robot, settings=settings, backward=mode)
    planner.adjoint_settings = AdjointSettings(unconverged="adjoint")  # differentiate every iteration count
    start, goal, world = make_batch(B, seed=1)
    s = start.clone().requires_grad_(True)
    fw, bw = SavedBytes(), SavedBytes()
    t0 = time.perf_counter()
    with torch.autograd.graph.saved_tensors_hooks(fw.pack, lambda t: t):
        res = planner(s, goal, world)
    t1 = time.perf_counter()
    with torch.autograd.graph.saved_tensors_hooks(bw.pack, lambda t: t):
        (res.traj ** 2).sum().backward()
    t2 = time.perf_counter()
    return {"mode": mode, "max_iter": max_iter, "iterations_mean": float(res.iterations.double().mean()),
            "graph_bytes_forward": fw.total, "graph_bytes_backward": bw.total, "forward_s": t1 - t0,
            "backward_s": t2 - t1}


ACCURACY_INPUTS = ("start", "goal", "world.position", "world.quaternion", "world.size", "smoothness.0.log_weight")


def accuracy_rows(robot, families=None, index: int = 0, eps: float = 1e-4, inputs=ACCURACY_INPUTS,
                  newton_polish=None) -> list:
    """Table 3: per family x input, the relative error of the default call's gradient against
    central differences of re-solves (`check_gradients`: FD_SETTINGS for the re-solves, each
    Newton-polished, steps eps and eps/10, one random direction per input), its smoothness
    verdict and the gradient status. The checked gradient is ``Planner(robot,
    learn_weights=True)``'s own (TrajOpt's default SCO settings; learnable weights leave the
    solution unchanged), as a user's ``loss.backward()`` gets it."""
    from torchtraj._backward.gradcheck import check_gradients
    from torchtraj.data.mbm import load_mbm_problems, mbm_families

    rows = []
    for family in families or mbm_families():
        p = load_mbm_problems(family)[index]
        start, goal, world = p.start[None].double(), p.goal[None].double(), p.world.to(dtype=torch.float64)
        kw = {} if newton_polish is None else {"newton_polish": newton_polish}
        planner = torchtraj.Planner(robot, learn_weights=True, **kw)
        W = torch.randn(planner.n_steps, robot.n, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        t0 = time.perf_counter()
        rep = check_gradients(planner, start, goal, world, inputs=list(inputs), loss=lambda traj: (W * traj[0]).sum(),
                              eps=eps, directions=1, rtol=1e-6, tight=True)
        status = GradientStatus(int(rep.gradient[0])).name if rep.gradient is not None else None
        for name in rep.rel_error:
            rows.append({"family": family, "index": index, "input": name, "rel_error": rep.rel_error[name],
                         "analytic": rep.analytic[name].tolist(), "numeric": rep.numeric[name].tolist(),
                         "numeric_fine": rep.numeric_fine[name].tolist(), "nonsmooth": bool(rep.nonsmooth[name]),
                         "status": status, "kkt_residual": rep.residual})
            print(f"{family:17s} {name:24s} rel {rep.rel_error[name]:.1e} {'NOT SMOOTH ' if rep.nonsmooth[name] else ''}"
                  f"analytic {rep.analytic[name][0]:+.6f} fd {rep.numeric[name][0]:+.6f} fd/10 "
                  f"{rep.numeric_fine[name][0]:+.6f} status {status} residual {rep.residual}", flush=True)
        print(f"{family}: {time.perf_counter() - t0:.0f} s", flush=True)
    return rows


def status_counts(robot, half: str = "first", per: int = 3, modes=("refine", True)) -> dict:
    """Table 4: gradient statuses of one differentiated default call on a batch of ``per``
    problems of every family from one half of the bundled problems ("first": problem numbers
    1, 3, 5 ... of 1..49, "second": 51, 53 ... of 51..99), for each ``newton_polish`` mode side by
    side in one process (forward and backward seconds, status counts, successes)."""
    from torchtraj.data.mbm import load_mbm_problems, mbm_families, stack_problems

    idx = list(range(per)) if half == "first" else list(range(25, 25 + per))
    problems, names = [], []
    for f in mbm_families():
        ps = load_mbm_problems(f)
        for i in idx:
            problems.append(ps[i])
            names.append(f"{f}:{2 * i + 1}")
    world, start, goal = stack_problems(problems)
    start, goal, world = start.double(), goal.double(), world.to(dtype=torch.float64)
    out = {}
    for mode in modes:
        planner = torchtraj.Planner(robot, newton_polish=mode)
        s = start.clone().requires_grad_(True)
        t0 = time.perf_counter()
        res = planner(s, goal, world)
        t1 = time.perf_counter()
        ((res.traj - res.traj.detach().mean(1, keepdim=True)) ** 2).sum().backward()
        t2 = time.perf_counter()
        st = [GradientStatus(int(v)).name for v in res.backward_status]
        counts = {k: st.count(k) for k in sorted(set(st))}
        out[str(mode)] = {"forward_s": t1 - t0, "backward_s": t2 - t1, "counts": counts,
                          "per_problem": dict(zip(names, st)), "success": int(res.success.sum()),
                          "sco": [torchtraj.Status(int(v)).name for v in res.status], "kkt": res.kkt_residual.tolist()}
        print(f"{half} newton_polish={mode} B={len(names)} forward {t1 - t0:.1f}s backward {t2 - t1:.2f}s {counts} "
              f"success {int(res.success.sum())}", flush=True)
    return out


def machine() -> dict:
    import numpy

    return {"processor": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "load_average": os.getloadavg(), "python": platform.python_version(), "torch": torch.__version__,
            "numpy": numpy.__version__, "threads": torch.get_num_threads()}


def main(batches=(1, 16, 64), iters=(2, 5, 10, 20, 40), repeats: int = 2, out: str | None = None,
         problem_sets=("sweep", "mbm"), newton_polish=None) -> dict:
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    robot = panda().to(torch.float64)
    timing = []
    for problems in problem_sets:
        for B in batches:
            row = timing_row(robot, B, repeats, problems, newton_polish)
            row["newton_polish"] = newton_polish
            timing.append(row)
            print(f"{problems:5s} B={B:3d} forward {row['forward_s']:.3f}s backward {row['backward_s']:.3f}s "
                  f"ratio {row['ratio']:.3f} (no-grad forward {row['forward_no_grad_s']:.3f}s) "
                  f"status {row['gradient_status']} active rows {row['active_rows']}", flush=True)
    memory = []
    for it in iters:
        for mode in ("adjoint", "unroll"):
            row = memory_row(robot, mode, it)
            memory.append(row)
            print(f"max_iter={it:3d} {mode:8s} iterations {row['iterations_mean']:.1f} graph kept after forward "
                  f"{row['graph_bytes_forward'] / 1e6:.2f} MB, saved in backward {row['graph_bytes_backward'] / 1e6:.2f} MB, "
                  f"backward {row['backward_s']:.3f}s", flush=True)
    result = {"machine": machine(), "timing": timing, "memory": memory}
    out = out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "backward.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="B = 1, 4 and max_iter = 2, 10 only, one repeat")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default=None)
    ap.add_argument("--batches", type=int, nargs="*", default=[1, 16, 64])
    ap.add_argument("--iters", type=int, nargs="*", default=[2, 5, 10, 20, 40])
    ap.add_argument("--problems", nargs="*", default=["sweep", "mbm"], choices=["sweep", "mbm"])
    ap.add_argument("--accuracy", nargs="*", default=None, metavar="FAMILY",
                    help="only table 3 (gradient accuracy at the defaults), for these families (none: all)")
    ap.add_argument("--index", type=int, default=0, help="problem index of each family (table 3)")
    ap.add_argument("--status-counts", type=int, default=None, metavar="PER_FAMILY",
                    help="only table 4: gradient statuses of PER_FAMILY problems per family, refine vs True")
    ap.add_argument("--half", default="first", choices=["first", "second"], help="table 4: which half of the problems")
    ap.add_argument("--newton-polish", default=None, choices=["True", "False", "refine"],
                    help="Planner(newton_polish=...) of the timing and accuracy tables (default: the Planner's)")
    a = ap.parse_args()
    polish = {"True": True, "False": False, "refine": "refine", None: None}[a.newton_polish]
    if a.status_counts is not None:
        torch.set_num_threads(1)
        counts = status_counts(panda().to(torch.float64), a.half, a.status_counts)
        out = a.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                    f"backward_status_{a.half}.json")
        with open(out, "w") as f:
            json.dump({"machine": machine(), "status_counts": counts}, f, indent=2)
    elif a.accuracy is not None:
        torch.set_num_threads(1)
        rows = accuracy_rows(panda().to(torch.float64), a.accuracy or None, a.index, newton_polish=polish)
        out = a.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "backward_accuracy.json")
        os.makedirs(os.path.dirname(out), exist_ok=True)
        with open(out, "w") as f:
            json.dump({"machine": machine(), "accuracy": rows}, f, indent=2)
    elif a.quick:
        main(batches=(1, 4), iters=(2, 10), repeats=1, out=a.out, problem_sets=a.problems, newton_polish=polish)
    else:
        main(batches=a.batches, iters=a.iters, repeats=a.repeats, out=a.out, problem_sets=a.problems,
             newton_polish=polish)
