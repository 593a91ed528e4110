"""Todorov's numerical comparison on the pendulum swing-up: steepest descent, CG, DDP.

The lecture (Todorov, "Trajectory-based optimization", AMATH/CSE 579) compares the three
on its pendulum (``ẋ1 = x2``, ``ẋ2 = k sin(x1) + u``) and reports 5.9 s, 1.25 s and
0.61 s. Here: the same dynamics (k = 1, RK4, dt = 0.05 s, 4 s horizon), from hanging
down ``x0 = (π, 0)`` to upright at rest; cost ``Σ ½ r u² + ½ (x_T)ᵀ Q_T x_T``.
All methods start from ``U = 0.01``. DDP here is :class:`ILQR` with
``hessian="newton"`` (second-order dynamics terms), iLQR the Gauss-Newton variant.

Output: ``benchmarks/results/pendulum.json`` and ``pendulum.png`` (log cost vs
iteration, cost vs wall time). Run: ``python benchmarks/pendulum.py`` (about 1-2 min).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time

import torch
from tqdm import tqdm

from torchtraj.control import (
    ILQR,
    FirstOrderSettings,
    ILQRSettings,
    Pendulum,
    QuadraticCost,
    conjugate_gradient,
    steepest_descent,
)

HERE = os.path.dirname(os.path.abspath(__file__))


def problem(dtype=torch.float64):
    dyn = Pendulum(k=1.0, dt=0.05, method="rk4")
    cost = QuadraticCost(None, 0.01 * torch.eye(1, dtype=dtype), Q_T=100.0 * torch.eye(2, dtype=dtype))
    x0 = torch.tensor([[math.pi, 0.0]], dtype=dtype)
    return dyn, cost, x0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=int, default=80)
    ap.add_argument("--sd-iters", type=int, default=600)
    ap.add_argument("--cg-iters", type=int, default=300)
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--plot-only", action="store_true", help="redraw the plot from the saved JSON")
    args = ap.parse_args()
    if args.plot_only:
        with open(os.path.join(args.out, "pendulum.json")) as f:
            data = json.load(f)
        return plot(data["methods"], data["meta"]["targets"], args.out)
    torch.set_num_threads(1)
    dyn, cost, x0 = problem()
    U0 = torch.full((1, args.horizon, 1), 0.01, dtype=torch.float64)
    runs = {
        "steepest descent": lambda: steepest_descent(dyn, cost, x0, U0, settings=FirstOrderSettings(
            max_iter=args.sd_iters, tol_grad=1e-8)),
        "conjugate gradient": lambda: conjugate_gradient(dyn, cost, x0, U0, settings=FirstOrderSettings(
            max_iter=args.cg_iters, tol_grad=1e-8)),
        "iLQR (Gauss-Newton)": lambda: ILQR(dyn, cost, settings=ILQRSettings(max_iter=200, tol_grad=1e-8)).solve(
            x0, U_init=U0),
        "DDP (Newton)": lambda: ILQR(dyn, cost, settings=ILQRSettings(max_iter=200, tol_grad=1e-8,
                                                                     hessian="newton")).solve(x0, U_init=U0),
    }
    out = {}
    for name, fn in tqdm(runs.items(), desc="methods"):
        t0 = time.perf_counter()
        res = fn()
        wall = time.perf_counter() - t0
        out[name] = {"cost": res.history[:, 0].tolist(), "time": res.times.tolist(), "wall_s": wall,
                     "iterations": int(res.iterations[0]), "status": int(res.status[0]),
                     "final_cost": float(res.cost[0]), "final_angle": None}
        if hasattr(res, "X"):
            out[name]["final_angle"] = float(res.X[0, -1, 0])
    best = min(v["final_cost"] for v in out.values())
    worst = max(v["final_cost"] for v in out.values())
    targets = {"within 1% of best": best * 1.01, "common (worst final)": worst}
    for v in out.values():
        v["time_to"] = {}
        for tname, target in targets.items():
            hit = [t for c, t in zip(v["cost"], v["time"]) if c <= target]
            its = [i for i, c in enumerate(v["cost"]) if c <= target]
            v["time_to"][tname] = {"seconds": hit[0] if hit else None, "iteration": its[0] if its else None}
    meta = {"problem": "pendulum swing-up, k=1, RK4 dt=0.05, T=%d, r=0.01, Q_T=100 I, x0=(pi,0), U0=0.01"
            % args.horizon, "torch": torch.__version__, "threads": 1, "best_cost": best,
            "targets": targets, "lecture_seconds": {"steepest descent": 5.9, "conjugate gradient": 1.25,
                                                     "DDP": 0.61}}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "pendulum.json"), "w") as f:
        json.dump({"meta": meta, "methods": out}, f, indent=1)
    plot(out, targets, args.out)
    for name, v in out.items():
        t = v["time_to"]["within 1% of best"]
        print(f"{name:22s} final {v['final_cost']:.6f} iters {v['iterations']:4d} wall {v['wall_s']:6.2f} s  "
              f"to 1% of best: {t['seconds'] if t['seconds'] is None else round(t['seconds'], 3)} s "
              f"(it {t['iteration']})")


def plot(out, targets, folder):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for name, v in out.items():
        ax[0].plot(range(1, len(v["cost"]) + 1), [math.log10(c) for c in v["cost"]], label=name)
        ax[1].plot(v["time"], [math.log10(c) for c in v["cost"]], label=name)
    for a, xl in zip(ax, ["iteration + 1", "wall time [s]"]):
        a.axhline(math.log10(targets["within 1% of best"]), color="k", ls=":", lw=0.8)
        a.set_xlabel(xl), a.set_ylabel("log10 cost"), a.set_xscale("log" if xl.startswith("iteration") else "linear")
    ax[0].legend()
    ax[0].set_title("pendulum swing-up: log cost vs iteration")
    ax[1].set_title("log cost vs wall time (1 thread)")
    fig.tight_layout()
    fig.savefig(os.path.join(folder, "pendulum.png"), dpi=110)


if __name__ == "__main__":
    main()
