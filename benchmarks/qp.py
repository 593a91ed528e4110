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

Planner mode (``--planner K``): the QP sequences of real `Planner(robot)` runs (K MBM problems per
family, one batch per family) recorded with their slots, then replayed side by side, interleaved,
through the former driver (box as rows, no presolve, infeasibility detection on), the current one
(and ablations: warm-start multipliers unfiltered, ``warm_dual_tol=0``, bitwise the driver before
that filter; presolve off; sparse backend) and Clarabel: CPU ms per QP median / p95, build ms,
iterations, false "primal infeasible" verdicts, agreement with Clarabel. Writes qp_planner.json.

Usage: python benchmarks/qp.py [--batches 1 16 64] [--repeats 3] [--json benchmarks/results/qp.json]
       OMP_NUM_THREADS=1 python -m benchmarks.qp --planner 3 --rounds 3 --families bookshelf_small bookshelf_tall \
           bookshelf_thin box cage table_pick table_under_pick   # the planner's own QP sequences, replayed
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
    """The QP sequences `Planner(robot, backward="none")` solves on MBM problems (one family per call).

    Returns ``[(solver id, slots, [(build_l1qp args, kwargs), ...]), ...]``: each `_solve_qps`
    call of the SCO with the builder inputs of its QPs, in order (so that a replay can
    warm-start each slot from its previous QP as the SCO does)."""
    import torch

    import torchtraj
    import torchtraj.optim.sco as sco
    from torchtraj.data.mbm import load_mbm_problems, stack_problems

    builds, calls = [], []
    orig_build, orig_solve = sco.build_l1qp, sco._solve_qps

    def build(*a, **k):
        builds.append((a, k))
        return orig_build(*a, **k)

    def solve(solver, qps, slots):
        calls.append((len(builds), list(slots), id(solver)))
        return orig_solve(solver, qps, slots)

    sco.build_l1qp, sco._solve_qps = build, solve
    try:
        planner = torchtraj.Planner(torchtraj.robots.panda().to(torch.float64), backward="none")
        for fam in families:
            world, start, goal = stack_problems(load_mbm_problems(fam)[:per_family])
            planner(start.double(), goal.double(), world)
    finally:
        sco.build_l1qp, sco._solve_qps = orig_build, orig_solve
    seq, first = [], 0
    for end, slots, sid in calls:
        seq.append((sid, slots, builds[first:end]))
        first = end
    return seq


def _old_problem(args, kw) -> QPProblem:
    """The QP as the SCO gave it before the presolve (torch build, checked `QPProblem`, no
    `feasible` mark); solved by `_old_solve` with the box as rows (the former ``BatchQP`` path)."""
    import torch

    from torchtraj.optim.l1qp import build_l1qp

    q = build_l1qp(*[torch.from_numpy(np.asarray(v, dtype=np.float64)) if isinstance(v, np.ndarray) else v
                     for v in args], **kw)
    f = lambda t: t.numpy()  # noqa: E731
    ri, re = q.C.shape[0], q.A.shape[0]
    return QPProblem(H=f(q.H), g=f(q.q), lbox=f(q.lbox), ubox=f(q.ubox), A=f(q.A) if re else None,
                     b=f(q.b) if re else None, C=f(q.C) if ri else None, l=np.full(ri, -np.inf) if ri else None,
                     u=f(q.u) if ri else None)


def _old_solve(p: QPProblem, warm, st: QPSettings):
    """The former driver on one QP: proxsuite dense, the box as n identity rows, the SCO's settings,
    infeasibility detection on, warm start (x, y, z) written into ``results`` (primal_dual)."""
    from proxsuite import proxqp

    from torchtraj.optim.qp.problem import QPResult
    from torchtraj.optim.qp.proxsuite_batch import _STATUS_BY_NAME

    n, me, mi = p.dims
    C, lo, hi = p.stacked()
    qp = proxqp.dense.QP(n, me, mi + n, False, dense_backend=proxqp.dense.DenseBackend.PrimalDualLDLT)
    s = qp.settings
    s.eps_abs, s.eps_rel, s.max_iter = st.eps_abs, st.eps_rel, st.max_iter
    s.eps_primal_inf, s.eps_dual_inf = st.eps_primal_inf, st.eps_dual_inf
    s.check_duality_gap, s.eps_duality_gap_abs, s.eps_duality_gap_rel = st.check_duality_gap, st.eps_abs, st.eps_rel
    s.initial_guess = (proxqp.InitialGuess.WARM_START if warm is not None
                       else proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS)
    qp.init(p.H, p.g, p.A, p.b, C, lo, hi)
    if warm is not None:
        qp.results.x[:], qp.results.y[:], qp.results.z[:] = warm
    qp.solve()
    r = qp.results
    z = np.array(r.z)
    status = _STATUS_BY_NAME.get(r.info.status.name, QPStatus.FAILED)
    return QPResult(np.array(r.x), np.array(r.y), z[:mi], z[mi:], status, int(r.info.iter), 0.0), \
        (np.array(r.x), np.array(r.y), z)


def _replay(seq, case: str, settings: QPSettings) -> list:
    """One pass over the recorded sequence; per QP ``(problem, result, build s, solve s)`` (CPU time).

    case "old": `_old_problem` + `_old_solve`; "new": the SCO's path (numpy `build_l1qp`,
    `BatchQPSolver` with slots as the SCO calls it); "clarabel": the new build, Clarabel cold."""
    from torchtraj.optim.l1qp import build_l1qp
    from torchtraj.optim.qp import solve_clarabel

    clock = time.process_time
    solvers, memory, out = {}, {}, []
    for sid, slots, builds in seq:
        t0 = clock()
        if case == "old":
            qps = [_old_problem(a, k) for a, k in builds]
        else:
            qps = [build_l1qp(*a, **k).to_problem() for a, k in builds]
        t1 = clock()
        if case == "new":
            res = solvers.setdefault(sid, BatchQPSolver(settings)).solve(qps, slots=slots)
        elif case == "clarabel":
            res = [solve_clarabel(q, settings.eps_abs, settings.eps_rel, settings.max_iter) for q in qps]
        else:
            res = []
            for slot, q in zip(slots, qps):
                warm = memory.get((sid, slot))
                r, mem = _old_solve(q, warm if warm is not None and len(warm[0]) == q.dims[0] else None, settings)
                memory[(sid, slot)] = mem if np.isfinite(r.x).all() else None
                res.append(r)
        t2 = clock()
        out.extend((q, r, (t1 - t0) / len(qps), (t2 - t1) / len(qps)) for q, r in zip(qps, res))
    return out


def replay_planner_qps(seq, rounds: int = 3) -> list:
    """The recorded QP sequences through the former formulation and driver, the current one (and
    ablations), and Clarabel, interleaved, `rounds` times: ms per QP (CPU time of this process,
    robust to the shared machine's load) median / p95 of the round with the median total, build
    ms per QP, iterations, verdicts (every "primal infeasible" is false: the ℓ1 QPs are feasible),
    and agreement with Clarabel (relative objective difference, largest |dx| difference)."""
    import dataclasses

    from torchtraj.optim.sco import SCOSettings

    base = SCOSettings().qp
    cases = {
        "old: box as rows, no presolve, detection on": ("old", base),
        "new (SCO settings)": ("new", base),
        "new, warm duals unfiltered": ("new", dataclasses.replace(base, warm_dual_tol=0.0)),
        "new, presolve off": ("new", dataclasses.replace(base, presolve=False)),
        "new, sparse backend": ("new", dataclasses.replace(base, backend="sparse")),
        "clarabel (cold)": ("clarabel", base),
    }
    runs = {k: [] for k in cases}
    for _ in range(rounds):
        for name, (case, st) in cases.items():
            runs[name].append(_replay(seq, case, st))
    ref = min(runs["clarabel (cold)"], key=lambda o: sum(x[3] for x in o))
    rows = []
    for name, outs in runs.items():
        out = sorted(outs, key=lambda o: sum(x[3] for x in o))[len(outs) // 2]  # the median round
        solve = np.array([1e3 * x[3] for x in out])
        build = np.array([1e3 * x[2] for x in out])
        its = [x[1].iterations for x in out]
        dobj, ddx = [], []
        for (q, r, _, _), (qc, rc, _, _) in zip(out, ref):
            if r.solved and rc.solved and len(r.x) == len(rc.x):
                f = lambda v: 0.5 * v @ qc.H @ v + qc.g @ v  # noqa: E731
                dobj.append(abs(f(r.x) - f(rc.x)) / max(1.0, abs(f(rc.x))))
                ddx.append(float(np.abs(r.x - rc.x).max()))
        rows.append({"solver": name, "qps": len(out),
                     "solve_ms_per_qp_median": float(np.median(solve)), "solve_ms_per_qp_p95": float(np.percentile(solve, 95)),
                     "solve_ms_per_qp_mean": float(solve.mean()), "build_ms_per_qp_median": float(np.median(build)),
                     "iterations_median": float(np.median(its)), "iterations_p95": float(np.percentile(its, 95)),
                     "solved": sum(x[1].solved for x in out),
                     "primal_infeasible": sum(x[1].status == QPStatus.PRIMAL_INFEASIBLE for x in out),
                     "max_iter": sum(x[1].status == QPStatus.MAX_ITER for x in out),
                     "objective_rel_diff_vs_clarabel_max": float(max(dobj)) if dobj else None,
                     "objective_rel_diff_vs_clarabel_median": float(np.median(dobj)) if dobj else None,
                     "dx_diff_vs_clarabel_max": float(max(ddx)) if ddx else None,
                     "rounds_solve_ms_per_qp_mean": [float(np.mean([1e3 * x[3] for x in o])) for o in outs]})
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
        seq = planner_qps(args.families, args.planner)
        qps = [b for _, _, bl in seq for b in bl]
        print(f"{len(qps)} planner QPs in {len(seq)} batched calls")
        rows = replay_planner_qps(seq, args.rounds)
        print(f"{'solver':46s} {'solve ms/QP med':>15s} {'p95':>6s} {'build ms':>8s} {'iters med':>9s} {'p95':>4s} "
              f"{'solved':>9s} {'false inf':>9s} {'max_iter':>8s} {'obj diff':>8s} {'|dx| diff':>9s}")
        for r in rows:
            print(f"{r['solver']:46s} {r['solve_ms_per_qp_median']:15.3f} {r['solve_ms_per_qp_p95']:6.2f} "
                  f"{r['build_ms_per_qp_median']:8.3f} {r['iterations_median']:9.1f} {r['iterations_p95']:4.0f} "
                  f"{r['solved']:4d}/{r['qps']:<4d} {r['primal_infeasible']:9d} {r['max_iter']:8d} "
                  f"{r['objective_rel_diff_vs_clarabel_max']:8.1e} {r['dx_diff_vs_clarabel_max']:9.1e}")
        path = os.path.join(os.path.dirname(args.json), "qp_planner.json")
        with open(path, "w", encoding="utf-8") as f:
            json.dump({"families": args.families, "per_family": args.planner, "clock": "process CPU time",
                       "load_avg_at_end": os.getloadavg(), "cpu_count": os.cpu_count(),
                       "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "rows": rows}, f, indent=1)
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
