"""QP benchmark: proxsuite dense vs sparse, cold vs warm, 1 vs 2 threads, on trajectory QPs.

Workload: the convex subproblem of one TrajOpt SCO iteration for T = 24 waypoints of a
7-joint arm. Variables: the 22 interior waypoints (154) plus one l1 slack per collision row.
Cost: velocity + acceleration smoothness ``sum_t |q_{t+1}-q_t|^2_W + |q_{t+1}-2q_t+q_{t-1}|^2_W``
(banded block-tridiagonal/pentadiagonal Hessian; endpoints fixed, so they enter g) plus
``mu * sum slacks`` (mu = 10). Rows: m linearized collision constraints, m uniform in
[50, 300] per problem, ``sd0 + n^T J (q_t - q_t^k) (split alpha / 1-alpha between waypoints
t, t+1) + s_r >= d_safe``: each row touches 7 or 14 joint variables and its slack.
Box: trust region ``|q - q^k| <= 0.1`` intersected with the Panda's joint limits; slacks
``[0, inf)``. The "warm" solve is the next SCO iteration's QP (iterate moved by the cold
solution's step, sd0 and Jacobians perturbed by 1 %), same dimensions, solved after the cold
one by the same `BatchQPSolver`, in both warm modes ("previous": update +
WARM_START_WITH_PREVIOUS_RESULT; "primal_dual": re-init + written previous x, y, z). "grown"
adds 5 rows to each problem (a changed dimension: re-init with the previous x as x0, new
slacks filled in).

Side by side in the interleaved A/B: Clarabel called directly (``backend="clarabel"``) and
through qpsolvers, and OSQP through qpsolvers, on the same QPs. Also measured: the cost of one element access of proxsuite's ``dense.VectorQP`` (a full QP
copy), which is why `torchtraj.optim.qp` uses ``BatchQP``; and OSQP / Clarabel via qpsolvers on the
same cold QPs (one at a time), if installed.

Usage: python benchmarks/qp.py [--batches 1 16 64] [--repeats 3] [--json benchmarks/results/qp.json]
       python benchmarks/qp.py --planner 3 --families box cage   # the planner's own QPs, replayed
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np

from torchtraj.optim.qp import BatchQPSolver, QPProblem, QPSettings, QPStatus, available_solvers, solve_qpsolvers
from torchtraj.optim.qp.qpsolvers_backend import settings_options

T, NJ = 24, 7
PANDA_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
MU, D_SAFE, TRUST = 10.0, 0.05, 0.1


def smoothness_hessian(weights: np.ndarray) -> np.ndarray:
    """(T*NJ, T*NJ) Hessian of velocity + acceleration cost over all waypoints."""
    d1 = np.diff(np.eye(T), axis=0)           # (T-1, T)
    d2 = np.diff(np.eye(T), n=2, axis=0)      # (T-2, T)
    return 2.0 * np.kron(d1.T @ d1 + d2.T @ d2, np.diag(weights))


class TrajectoryQPs:
    """Random SCO subproblems with a persistent iterate per problem (for warm-start chains)."""

    def __init__(self, batch: int, seed: int):
        self.rng = np.random.default_rng(seed)
        mid = 0.5 * (PANDA_LOWER + PANDA_UPPER)
        span = PANDA_UPPER - PANDA_LOWER
        self.hfull = smoothness_hessian(np.linspace(1.0, 0.5, NJ))
        self.state = []
        for _ in range(batch):
            q0 = mid + 0.3 * span * self.rng.uniform(-1, 1, NJ)
            q1 = mid + 0.3 * span * self.rng.uniform(-1, 1, NJ)
            line = np.linspace(q0, q1, T)                                  # (T, NJ)
            m = int(self.rng.integers(50, 301))
            rows = {
                "t": self.rng.integers(1, T - 2, m),                        # first waypoint of the row
                "alpha": np.where(self.rng.random(m) < 0.5, 1.0, self.rng.random(m)),
                "grad": 0.3 * self.rng.standard_normal((m, NJ)),           # n^T J (m/rad)
                "sd0": self.rng.uniform(-0.05, 0.15, m),
            }
            self.state.append({"traj": line + 0.05 * self.rng.standard_normal((T, NJ)), "rows": rows})
            self.state[-1]["traj"][[0, -1]] = line[[0, -1]]

    def problem(self, i: int, x0=None) -> QPProblem:
        st = self.state[i]
        traj, r = st["traj"], st["rows"]
        m, nv = len(r["t"]), (T - 2) * NJ
        n = nv + m
        inner = slice(NJ, (T - 1) * NJ)
        H = np.zeros((n, n))
        H[:nv, :nv] = self.hfull[inner, inner]
        ends = np.zeros(T * NJ)
        ends[:NJ], ends[-NJ:] = traj[0], traj[-1]
        g = np.concatenate([self.hfull[inner] @ ends, np.full(m, MU)])
        C = np.zeros((m, n))
        xk = traj[1:-1].reshape(-1)                                        # (nv,)
        for k in range(m):
            t0 = (r["t"][k] - 1) * NJ                                      # interior index of waypoint t
            C[k, t0:t0 + NJ] = r["alpha"][k] * r["grad"][k]
            if r["alpha"][k] < 1.0:
                C[k, t0 + NJ:t0 + 2 * NJ] = (1.0 - r["alpha"][k]) * r["grad"][k]
            C[k, nv + k] = 1.0
        lo = D_SAFE - r["sd0"] + C[:, :nv] @ xk
        lim_lo, lim_hi = np.tile(PANDA_LOWER, T - 2), np.tile(PANDA_UPPER, T - 2)
        lbox = np.concatenate([np.maximum(xk - TRUST, lim_lo), np.zeros(m)])
        ubox = np.concatenate([np.minimum(xk + TRUST, lim_hi), np.full(m, np.inf)])
        return QPProblem(H, g, lbox, ubox, C=C, l=lo, u=np.full(m, np.inf), x0=x0)

    def advance(self, i: int, x: np.ndarray) -> None:
        """Next SCO iterate: take the QP step, perturb the linearization by 1 %."""
        st, r = self.state[i], self.state[i]["rows"]
        st["traj"][1:-1] = x[:(T - 2) * NJ].reshape(T - 2, NJ)
        r["grad"] *= 1.0 + 0.01 * self.rng.standard_normal(r["grad"].shape)
        r["sd0"] += 0.01 * self.rng.standard_normal(r["sd0"].shape)

    def grow(self, i: int, extra: int = 5) -> None:
        r = self.state[i]["rows"]
        r["t"] = np.r_[r["t"], self.rng.integers(1, T - 2, extra)]
        r["alpha"] = np.r_[r["alpha"], np.ones(extra)]
        r["grad"] = np.vstack([r["grad"], 0.3 * self.rng.standard_normal((extra, NJ))])
        r["sd0"] = np.r_[r["sd0"], self.rng.uniform(-0.05, 0.15, extra)]


def grown_x0(problem: QPProblem, x_prev: np.ndarray) -> np.ndarray:
    """Previous x extended to new slack variables with slack = max(0, l - C x)."""
    n_old = len(x_prev)
    x = np.concatenate([x_prev, np.zeros(problem.dims[0] - n_old)])
    x[n_old:] = np.maximum(0.0, (problem.l - problem.C @ x)[n_old - (T - 2) * NJ:])
    return x


def summarize(results, wall: float) -> dict:
    ok = [r for r in results if r.status == QPStatus.SOLVED]
    return {
        "wall_ms": 1e3 * wall,
        "wall_ms_per_qp": 1e3 * wall / len(results),
        "proxsuite_solve_ms_mean": 1e3 * statistics.mean(r.solve_time for r in results),
        "setup_ms_mean": 1e3 * statistics.mean(r.setup_time for r in results),
        "iterations_mean": statistics.mean(r.iterations for r in results),
        "solved": len(ok),
        "statuses": sorted({r.status.name for r in results}),
        "backend": sorted({r.backend for r in results}),
        "starts": sorted({r.start for r in results}),
    }


def run_case(backend: str, threads: int, batch: int, seed: int, mode: str) -> dict:
    gen = TrajectoryQPs(batch, seed)
    solver = BatchQPSolver(QPSettings(backend=backend, num_threads=threads, eps_abs=1e-6, warm_start=mode))
    out = {}
    probs = [gen.problem(i) for i in range(batch)]
    t0 = time.perf_counter()
    res = solver.solve(probs)
    out["cold"] = summarize(res, time.perf_counter() - t0)
    for i, r in enumerate(res):
        gen.advance(i, r.x)
    probs = [gen.problem(i) for i in range(batch)]
    t0 = time.perf_counter()
    res2 = solver.solve(probs)
    out["warm"] = summarize(res2, time.perf_counter() - t0)
    for i in range(batch):
        gen.grow(i)
    probs = [gen.problem(i) for i in range(batch)]
    probs = [gen.problem(i, x0=grown_x0(p, r.x)) for i, (p, r) in enumerate(zip(probs, res2))]
    t0 = time.perf_counter()
    out["grown"] = summarize(solver.solve(probs), time.perf_counter() - t0)
    return out


# (backend, threads, warm mode, eps_abs)
INTERLEAVED = [("dense", 1, "previous", 1e-6), ("dense", 2, "previous", 1e-6), ("dense", 1, "primal_dual", 1e-6),
               ("dense", 2, "primal_dual", 1e-6), ("sparse", 1, "previous", 1e-6), ("clarabel", 1, "none", 1e-6),
               ("clarabel", 1, "none", 1e-9), ("qpsolvers:clarabel", 1, "none", 1e-6),
               ("qpsolvers:osqp", 1, "none", 1e-6)]


def interleaved(batch: int, rounds: int) -> list:
    """All configurations on the same QPs, one after another in each round (load drift hits all)."""
    have = available_solvers()
    configs = [c for c in INTERLEAVED if c[0].split(":", 1)[-1] in have + ["dense", "sparse"]]
    samples = {c: {"cold": [], "warm": [], "iters_cold": [], "iters_warm": []} for c in configs}
    for _ in range(rounds):
        for cfg in configs:
            backend, threads, mode, eps = cfg
            gen = TrajectoryQPs(batch, seed=7)
            solver = BatchQPSolver(QPSettings(backend=backend, num_threads=threads, eps_abs=eps,
                                              warm_start=mode))
            for phase in ("cold", "warm"):
                probs = [gen.problem(i) for i in range(batch)]
                t0 = time.perf_counter()
                res = solver.solve(probs)
                samples[cfg][phase].append(1e3 * (time.perf_counter() - t0) / batch)
                samples[cfg]["iters_" + phase].append(statistics.mean(r.iterations for r in res))
                samples[cfg]["solved_" + phase] = sum(r.solved for r in res)
                for i, r in enumerate(res):
                    if r.solved:
                        gen.advance(i, r.x)
    out = []
    for (backend, threads, mode, eps), smp in samples.items():
        out.append({"backend": backend, "threads": threads, "warm_mode": mode, "eps_abs": eps, "batch": batch,
                    "rounds": rounds,
                    "cold_ms_per_qp_median": statistics.median(smp["cold"]),
                    "warm_ms_per_qp_median": statistics.median(smp["warm"]),
                    "cold_ms_per_qp_all": smp["cold"], "warm_ms_per_qp_all": smp["warm"],
                    "iters_cold": smp["iters_cold"][0], "iters_warm": smp["iters_warm"][0],
                    "solved_cold": smp["solved_cold"], "solved_warm": smp["solved_warm"]})
    return out


def vectorqp_copy_ms(problem: QPProblem) -> float:
    from proxsuite import proxqp

    n, me, mi = problem.dims
    qp = proxqp.dense.QP(n, me, mi, True, dense_backend=proxqp.dense.DenseBackend.PrimalDualLDLT)
    qp.init(problem.H, problem.g, problem.A, problem.b, problem.C, np.maximum(problem.l, -1e20),
            np.minimum(problem.u, 1e20), l_box=problem.lbox, u_box=np.minimum(problem.ubox, 1e20))
    vq = proxqp.dense.VectorQP()
    vq.append(qp)
    t0 = time.perf_counter()
    for _ in range(5):
        vq[0]
    return 1e3 * (time.perf_counter() - t0) / 5


def planner_qps(families, per_family: int) -> list:
    """The QPs `Planner(robot, backward="none")` solves on MBM problems (one family per call), in order."""
    import torch

    import torchtraj
    import torchtraj.optim.sco as sco
    from torchtraj.data.mbm import load_mbm_problems, stack_problems

    seen, orig = [], sco._solve_qps

    def record(solver, qps, slots):
        seen.extend(qps)
        return orig(solver, qps, slots)

    sco._solve_qps = record
    try:
        planner = torchtraj.Planner(torchtraj.robots.panda().to(torch.float64), backward="none")
        for fam in families:
            world, start, goal = stack_problems(load_mbm_problems(fam)[:per_family])
            planner(start.double(), goal.double(), world)
    finally:
        sco._solve_qps = orig
    return seen


def replay_planner_qps(qps: list, rounds: int = 3) -> list:
    """Each recorded QP solved cold by each solver, interleaved, median of `rounds` (ms per QP),
    iterations, and verdicts (a "primal infeasible" verdict is false: the ℓ1 QPs are feasible)."""
    from torchtraj.optim.sco import SCOSettings

    base = SCOSettings().qp
    cases = {
        "proxsuite dense (SCO settings)": base,
        "proxsuite dense, eps_abs 1e-6": QPSettings(**{**base.__dict__, "eps_abs": 1e-6}),
        "proxsuite dense, no duality-gap test": QPSettings(**{**base.__dict__, "check_duality_gap": False}),
        "proxsuite sparse (SCO settings)": QPSettings(**{**base.__dict__, "backend": "sparse"}),
        "clarabel": QPSettings(**{**base.__dict__, "backend": "clarabel"}),
    }
    times = {k: [] for k in cases}
    out = {}
    for _ in range(rounds):
        for name, st in cases.items():
            solver = BatchQPSolver(st)
            t0 = time.perf_counter()
            res = [solver.solve([q])[0] for q in qps]  # one at a time, fresh slot: cold
            times[name].append(1e3 * (time.perf_counter() - t0) / len(qps))
            out[name] = res
    rows = []
    for name, res in out.items():
        its = [r.iterations for r in res if r.iterations >= 0]
        rows.append({"solver": name, "qps": len(qps), "ms_per_qp_median": statistics.median(times[name]),
                     "iterations_median": statistics.median(its) if its else None,
                     "solved": sum(r.solved for r in res),
                     "primal_infeasible": sum(r.status == QPStatus.PRIMAL_INFEASIBLE for r in res),
                     "max_iter": sum(r.status == QPStatus.MAX_ITER for r in res)})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planner", type=int, default=0,
                    help="only replay the planner's own QPs on this many MBM problems per family (0: skip)")
    ap.add_argument("--families", nargs="+", default=["box", "cage"])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64])
    ap.add_argument("--repeats", type=int, default=3, help="seeds per case (1 for B >= 64); the median is kept")
    ap.add_argument("--others", type=int, default=8, help="QPs for the qpsolvers comparison (0: skip)")
    ap.add_argument("--interleaved", type=int, default=16, help="batch of the interleaved A/B (0: skip)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds of the interleaved A/B")
    ap.add_argument("--grid", type=int, default=1, help="run the full grid (0: skip)")
    ap.add_argument("--json", default=os.path.join(os.path.dirname(__file__), "results", "qp.json"))
    args = ap.parse_args()
    if args.planner:
        qps = planner_qps(args.families, args.planner)
        dims = [q.dims for q in qps]
        print(f"{len(qps)} planner QPs, median (n, me, mi) = {tuple(int(np.median([d[k] for d in dims])) for k in range(3))}")
        rows = replay_planner_qps(qps, args.rounds)
        for r in rows:
            print(f"{r['solver']:32s} {r['ms_per_qp_median']:7.2f} ms/QP  iterations {r['iterations_median']}  "
                  f"solved {r['solved']}/{r['qps']}  primal infeasible {r['primal_infeasible']}  max_iter {r['max_iter']}")
        path = os.path.join(os.path.dirname(args.json), "qp_planner.json")
        with open(path, "w", encoding="utf-8") as f:
            json.dump({"families": args.families, "per_family": args.planner, "load_avg_at_end": os.getloadavg(),
                       "cpu_count": os.cpu_count(), "rows": rows}, f, indent=1)
        print(f"wrote {path}")
        return

    rows = []
    hdr = (f"{'backend':7s} {'thr':>3s} {'B':>3s} {'warm mode':11s} {'solve':6s} {'ms/QP':>8s} {'batch ms':>9s} "
           f"{'iters':>6s} {'solved':>7s}  backend used")
    print(hdr)
    for batch in (args.batches if args.grid else []):
        for backend in ("dense", "sparse"):
            for threads, mode in ((1, "previous"), (1, "primal_dual"), (2, "previous"), (2, "primal_dual")):
                reps = args.repeats if batch < 64 else 1
                runs = [run_case(backend, threads, batch, seed, mode) for seed in range(reps)]
                for start in ("cold", "warm", "grown"):
                    cases = [r[start] for r in runs]
                    med = sorted(cases, key=lambda c: c["wall_ms"])[len(cases) // 2]
                    row = {"backend": backend, "threads": threads, "batch": batch, "warm_mode": mode,
                           "solve": start, "repeats": reps, **med}
                    rows.append(row)
                    print(f"{backend:7s} {threads:3d} {batch:3d} {mode:11s} {start:6s} {med['wall_ms_per_qp']:8.2f} "
                          f"{med['wall_ms']:9.1f} {med['iterations_mean']:6.1f} "
                          f"{med['solved']:3d}/{batch:<3d}  {','.join(med['backend'])}", flush=True)
    inter = []
    if args.interleaved:
        inter = interleaved(args.interleaved, args.rounds)
        print(f"\ninterleaved A/B, B = {args.interleaved}, median of {args.rounds} rounds (ms per QP):")
        print(f"{'backend':20s} {'thr':>3s} {'warm mode':11s} {'eps_abs':>7s} {'cold':>8s} {'warm':>8s} {'it cold':>8s} "
              f"{'it warm':>8s} solved")
        for r in inter:
            print(f"{r['backend']:20s} {r['threads']:3d} {r['warm_mode']:11s} {r['eps_abs']:7.0e} "
                  f"{r['cold_ms_per_qp_median']:8.2f} "
                  f"{r['warm_ms_per_qp_median']:8.2f} {r['iters_cold']:8.1f} {r['iters_warm']:8.1f} "
                  f"{r['solved_cold']}/{r['solved_warm']}", flush=True)
    gen = TrajectoryQPs(max(args.others, 1), seed=123)
    probs = [gen.problem(i) for i in range(max(args.others, 1))]
    copy_ms = vectorqp_copy_ms(probs[0])
    print(f"dense.VectorQP element access (a full QP copy), n = {probs[0].dims[0]}: {copy_ms:.1f} ms")
    others = []
    if args.others:
        ref = BatchQPSolver(QPSettings(eps_abs=1e-6)).solve(probs)
        for name in available_solvers():
            res = [solve_qpsolvers(p, name, **settings_options(name, 1e-6, 0.0, 1000)) for p in probs]
            ok = [(r, q) for r, q in zip(res, ref) if r.solved]
            entry = {"solver": name, "qps": len(probs), "solved": len(ok),
                     "ms_per_qp": 1e3 * statistics.mean(r.solve_time for r in res),
                     "max_abs_dx_vs_proxsuite": max((float(np.abs(r.x - q.x).max()) for r, q in ok),
                                                    default=None)}
            others.append(entry)
            print(f"qpsolvers {name:9s}: {entry['ms_per_qp']:8.2f} ms/QP (one at a time, cold), "
                  f"solved {entry['solved']}/{len(probs)}, max |dx| vs proxsuite "
                  f"{entry['max_abs_dx_vs_proxsuite']}")
    os.makedirs(os.path.dirname(args.json), exist_ok=True)
    if not args.grid and os.path.exists(args.json):  # keep the grid of an earlier run
        with open(args.json, encoding="utf-8") as f:
            rows = json.load(f).get("proxsuite", [])
    meta = {"T": T, "joints": NJ, "rows": "uniform 50..300 per problem", "mu": MU, "trust": TRUST,
            "eps_abs": 1e-6, "cpu_count": os.cpu_count(), "load_avg_at_end": os.getloadavg()}
    with open(args.json, "w", encoding="utf-8") as f:
        json.dump({"meta": meta, "proxsuite": rows, "interleaved": inter, "vectorqp_copy_ms": copy_ms, "qpsolvers": others},
                  f, indent=1)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
