"""Tests of torchtraj.optim.qp: proxsuite batch solver, warm starts, statuses, qpsolvers path."""
from __future__ import annotations

import numpy as np
import pytest
import dataclasses

import torch
from tests.helpers.qp import infeasible_qp, l1_qp_inputs, perturbed, random_qp, with_extra_row

from torchtraj.optim.qp import (
    BatchQPSolver,
    QPProblem,
    QPSettings,
    QPStatus,
    available_solvers,
    kkt_residual,
    solve_qpsolvers,
)
from torchtraj.optim.l1qp import build_l1qp
from torchtraj.optim.qp.presolve import presolve

BACKENDS = ["dense", "sparse"]
try:
    import clarabel  # noqa: F401
    ALL_BACKENDS = BACKENDS + ["clarabel"]
except ImportError:
    ALL_BACKENDS = BACKENDS
DIMS = [(6, 0, 0), (6, 2, 0), (7, 0, 5), (8, 3, 6), (12, 2, 20)]
TOL = 1e-9
CLARABEL_TIGHT = dict(tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11, tol_ktratio=1e-10)


def _settings(backend, **kw):
    return QPSettings(backend=backend, eps_abs=TOL, **kw)


def _check_kkt(p: QPProblem, r, tol=1e-6):
    """Independent optimality check: stationarity, feasibility, multiplier signs, complementarity."""
    assert r.status == QPStatus.SOLVED
    assert kkt_residual(p, r) < tol
    x, cx = r.x, p.C @ r.x
    assert np.abs(p.A @ x - p.b).max(initial=0) < tol
    assert (cx >= p.l - tol).all() and (cx <= p.u + tol).all()
    assert (x >= p.lbox - tol).all() and (x <= p.ubox + tol).all()
    for z, v, lo, hi in ((r.z, cx, p.l, p.u), (r.z_box, x, p.lbox, p.ubox)):
        # z > 0 only where the upper bound is active, z < 0 only where the lower one is
        assert np.all((z <= tol) | (np.abs(v - hi) < 1e-6))
        assert np.all((z >= -tol) | (np.abs(v - lo) < 1e-6))


@pytest.mark.parametrize("backend", ALL_BACKENDS)
@pytest.mark.parametrize("dims", DIMS)
def test_solution_satisfies_kkt(backend, dims):
    problems = [random_qp(*dims, seed=s) for s in range(3)]
    results = BatchQPSolver(_settings(backend)).solve(problems)
    for p, r in zip(problems, results):
        _check_kkt(p, r)
    active = sum(np.count_nonzero(np.abs(np.r_[r.z, r.z_box]) > 1e-6) for r in results)
    assert active > 0  # some bound binds, so the multipliers are really tested


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dims", DIMS)
def test_matches_clarabel(backend, dims):
    pytest.importorskip("clarabel")
    p = random_qp(*dims, seed=11)
    r = BatchQPSolver(_settings(backend)).solve([p])[0]
    ref = solve_qpsolvers(p, "clarabel", **CLARABEL_TIGHT)
    assert ref.status == QPStatus.SOLVED
    np.testing.assert_allclose(r.x, ref.x, atol=1e-6)
    np.testing.assert_allclose(r.y, ref.y, atol=1e-5)
    np.testing.assert_allclose(r.z, ref.z, atol=1e-5)
    np.testing.assert_allclose(r.z_box, ref.z_box, atol=1e-5)


@pytest.mark.parametrize("backend", ALL_BACKENDS)
@pytest.mark.parametrize("where, expected", [("row_upper", (1.0, 1.0)), ("box_lower", (-1.0, -1.0)),
                                             ("equality", (0.5, 1.5))])
def test_sign_convention_known_answer(backend, where, expected):
    """1-D problems with known x and multiplier: H x + g + A^T y + C^T z + z_box = 0."""
    inf = np.array([np.inf])
    one = np.ones((1, 1))
    if where == "row_upper":  # min x^2/2 - 2x, x <= 1 (row): x = 1, z = +1
        p = QPProblem(one, [-2.0], -inf, inf, C=one, l=-inf, u=[1.0])
    elif where == "box_lower":  # min x^2/2 + 2x, x >= -1 (box): x = -1, z_box = -1
        p = QPProblem(one, [2.0], [-1.0], inf)
    else:  # min x^2/2 + x, x = 0.5: y = -(x + g) = -1.5 ... sign checked through value
        p = QPProblem(one, [1.0], -inf, inf, A=one, b=[0.5])
    r = BatchQPSolver(_settings(backend)).solve([p])[0]
    x_exp, mult = expected
    assert r.x[0] == pytest.approx(x_exp, abs=1e-7)
    got = {"row_upper": r.z, "box_lower": r.z_box, "equality": -r.y}[where][0]
    assert got == pytest.approx(mult, abs=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("mode", ["previous", "primal_dual"])
def test_warm_start_same_dims(backend, mode):
    problems = [random_qp(10, 2, 8, seed=s) for s in range(3)]
    solver = BatchQPSolver(_settings(backend, warm_start=mode))
    first = solver.solve(problems)
    nxt = [perturbed(p, seed=100 + i) for i, p in enumerate(problems)]
    warm = solver.solve(nxt)
    cold = BatchQPSolver(_settings(backend, warm_start="none")).solve(nxt)
    for p, w, c, f in zip(nxt, warm, cold, first):
        assert f.start == "cold" and w.start == mode and c.start == "cold"
        _check_kkt(p, w)
        np.testing.assert_allclose(w.x, c.x, atol=1e-6)
    assert sum(w.iterations for w in warm) < sum(c.iterations for c in cold)


def test_written_warm_start_drops_residue_duals(monkeypatch):
    """A written warm start passes multipliers at residue level (|z| <= warm_dual_tol * eps_abs) as
    zeros, so proxsuite does not add their rows to its active set; the solution is unchanged."""
    import torchtraj.optim.qp.proxsuite_batch as pb

    seen = []
    orig = pb._warm_duals
    monkeypatch.setattr(pb, "_warm_duals", lambda z, tol: seen.append((z.copy(), tol, orig(z, tol))) or seen[-1][2])
    probs = [build_l1qp(*a, **k).to_problem() for a, k in (l1_qp_inputs(s, trust=0.05) for s in range(4))]
    nxt = [perturbed(p, seed=10 + i) for i, p in enumerate(probs)]
    out = {}
    for tol in (1e-3, 0.0):
        seen.clear()
        solver = BatchQPSolver(QPSettings(eps_abs=1e-7, warm_start="primal_dual", warm_dual_tol=tol))
        solver.solve(probs)
        out[tol] = solver.solve(nxt)
        assert len(seen) == len(nxt) and all(t == tol * 1e-7 for _, t, _ in seen)
        for z, t, written in seen:
            np.testing.assert_array_equal(written, np.where(np.abs(z) > t, z, 0.0))
        if tol:  # the previous solves leave residues on inactive rows: some were dropped
            assert sum(int(((z != 0) & (w == 0)).sum()) for z, _, w in seen) > 0
    for p, a, b in zip(nxt, out[1e-3], out[0.0]):
        assert a.start == b.start == "primal_dual"
        _check_kkt(p, a)
        np.testing.assert_allclose(a.x, b.x, atol=1e-5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_warm_start_changed_dims(backend):
    """Slot 0 gains a row (re-init: x0 or cold); slot 1 is unchanged: its own QP is updated in place
    ("previous"), whatever the other slot does."""
    p0, p1 = random_qp(9, 1, 5, seed=1), random_qp(8, 0, 4, seed=2)
    solver = BatchQPSolver(_settings(backend))
    first = solver.solve([p0, p1])
    grown = with_extra_row(p0, seed=3)
    with_x0 = QPProblem(grown.H, grown.g, grown.lbox, grown.ubox, grown.A, grown.b, grown.C,
                        grown.l, grown.u, x0=first[0].x)
    for q0, start0 in ((grown, "cold"), (with_x0, "primal")):
        solver.reset()
        solver.solve([p0, p1])
        r0, r1 = solver.solve([q0, perturbed(p1, seed=4)])
        assert (r0.start, r1.start) == (start0, "previous")
        _check_kkt(q0, r0)
        _check_kkt(perturbed(p1, seed=4), r1)
    # the same slot names a different problem size next: must re-init, not reuse
    r = solver.solve([p1, p0], slots=[0, 1])
    assert [x.start for x in r] == ["cold", "cold"]


@pytest.mark.parametrize("backend", BACKENDS)
def test_parallel_equals_sequential(backend):
    problems = [random_qp(n, me, mi, seed=s) for s, (n, me, mi) in enumerate(DIMS * 2)]
    par = BatchQPSolver(_settings(backend, num_threads=2)).solve(problems)
    one = BatchQPSolver(_settings(backend, num_threads=1)).solve(problems)
    alone = [BatchQPSolver(_settings(backend)).solve([p])[0] for p in problems]
    for a, b, c in zip(par, one, alone):
        for field in ("x", "y", "z", "z_box"):
            np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=0, atol=1e-12)
            np.testing.assert_allclose(getattr(a, field), getattr(c, field), rtol=0, atol=1e-12)
        assert a.status == b.status == c.status == QPStatus.SOLVED


@pytest.mark.parametrize("backend", ALL_BACKENDS)
@pytest.mark.parametrize("bad", ["rows", "box"])
def test_infeasible_problem_isolated(backend, bad):
    if bad == "rows":
        bad_p = infeasible_qp()
    else:  # trust region and joint limits do not intersect: lbox > ubox
        good = random_qp(5, 0, 2, seed=7)
        bad_p = QPProblem(good.H, good.g, good.ubox + 0.1, good.ubox, C=good.C, l=good.l, u=good.u)
    problems = [random_qp(8, 2, 5, seed=0), bad_p, random_qp(6, 0, 3, seed=1)]
    solver = BatchQPSolver(_settings(backend))
    for _ in range(2):  # the second call exercises the warm path next to a failed slot
        res = solver.solve(problems)
        assert res[1].status == QPStatus.PRIMAL_INFEASIBLE
        for i in (0, 2):
            alone = BatchQPSolver(_settings(backend)).solve([problems[i]])[0]
            _check_kkt(problems[i], res[i])
            np.testing.assert_allclose(res[i].x, alone.x, atol=1e-7)


@pytest.mark.parametrize("backend", ALL_BACKENDS)
def test_iteration_limit_gives_status(backend):
    res = BatchQPSolver(QPSettings(backend=backend, max_iter=1, eps_abs=1e-12)).solve(
        [random_qp(12, 2, 20, seed=3)])
    assert res[0].status == QPStatus.MAX_ITER


@pytest.mark.parametrize("backend", BACKENDS)
def test_sparse_pattern_change_rebuilds(backend):
    p = random_qp(8, 1, 4, seed=5)
    solver = BatchQPSolver(_settings(backend))
    solver.solve([p])
    C = p.C.copy()
    C[0, :4] = 0.0  # new zeros: a different sparsity pattern with the same dimensions
    q = QPProblem(p.H, p.g, p.lbox, p.ubox, p.A, p.b, C, p.l, p.u)
    r = solver.solve([q])[0]
    assert r.start == ("primal_dual" if backend == "sparse" else "previous")
    _check_kkt(q, r)


@pytest.mark.parametrize("solver_name", ["osqp", "clarabel", "proxqp"])
def test_qpsolvers_backend_in_batch(solver_name):
    if solver_name not in available_solvers():
        pytest.skip(f"{solver_name} not installed")
    problems = [random_qp(8, 2, 6, seed=9), infeasible_qp(), random_qp(6, 0, 3, seed=1)]
    res = BatchQPSolver(QPSettings(backend="qpsolvers:" + solver_name, eps_abs=1e-9)).solve(problems)
    ref = BatchQPSolver(_settings("dense")).solve(problems)
    assert res[1].status != QPStatus.SOLVED
    for i in (0, 2):
        assert res[i].status == QPStatus.SOLVED
        np.testing.assert_allclose(res[i].x, ref[i].x, atol=1e-5)
        assert kkt_residual(problems[i], res[i]) < 1e-4


@pytest.mark.parametrize("solver_name", ["osqp", "clarabel", "proxqp"])
def test_qpsolvers_path(solver_name):
    if solver_name not in available_solvers():
        pytest.skip(f"{solver_name} not installed")
    p = random_qp(8, 2, 6, seed=9)
    ref = BatchQPSolver(_settings("dense")).solve([p])[0]
    opts = {"osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "max_iter": 100000},
            "clarabel": CLARABEL_TIGHT, "proxqp": {"eps_abs": 1e-9}}[solver_name]
    r = solve_qpsolvers(p, solver_name, **opts)
    assert r.status == QPStatus.SOLVED
    np.testing.assert_allclose(r.x, ref.x, atol=1e-5)
    np.testing.assert_allclose(r.z_box, ref.z_box, atol=1e-4)
    assert solve_qpsolvers(infeasible_qp(), solver_name).status != QPStatus.SOLVED


def _qp_kwargs(**over):
    n = 3
    kw = dict(H=np.eye(n), g=np.zeros(n), lbox=-np.ones(n), ubox=np.ones(n))
    kw.update(over)
    return kw


@pytest.mark.parametrize("over, exc, match", [
    (dict(H=np.eye(4)), ValueError, "QPProblem.H"),
    (dict(H=np.array([[1.0, 2, 0], [0, 1, 0], [0, 0, 1]])), ValueError, "symmetric"),
    (dict(g=np.array([0.0, np.nan, 0])), ValueError, "QPProblem.g"),
    (dict(g=np.zeros((3, 1))), ValueError, "QPProblem.g"),
    (dict(lbox=np.array([np.nan, 0, 0])), ValueError, "QPProblem.lbox"),
    (dict(A=np.ones((2, 3))), ValueError, "A/b"),
    (dict(A=np.ones((2, 3)), b=np.ones(3)), ValueError, "QPProblem.b"),
    (dict(C=np.ones((2, 4))), ValueError, "QPProblem.C"),
    (dict(C=np.ones((2, 3)), l=np.zeros(1)), ValueError, "QPProblem.l"),
    (dict(H="eye"), TypeError, "QPProblem.H"),
])
def test_bad_problem_input(over, exc, match):
    with pytest.raises(exc, match=match):
        QPProblem(**_qp_kwargs(**over))


@pytest.mark.parametrize("kw, exc, match", [
    (dict(backend="qpoases"), ValueError, "backend"),
    (dict(num_threads=0), ValueError, "num_threads"),
    (dict(max_iter=2.5), ValueError, "max_iter"),
    (dict(eps_abs=-1.0), ValueError, "eps_abs"),
    (dict(warm_start=True), ValueError, "warm_start"),
    (dict(warm_dual_tol=-1.0), ValueError, "warm_dual_tol"),
])
def test_bad_settings(kw, exc, match):
    with pytest.raises(exc, match=match):
        QPSettings(**kw)


def test_bad_solve_arguments():
    p = QPProblem(**_qp_kwargs())
    solver = BatchQPSolver()
    with pytest.raises(TypeError, match="problems"):
        solver.solve(p)
    with pytest.raises(TypeError, match=r"problems\[1\]"):
        solver.solve([p, "not a qp"])
    with pytest.raises(ValueError, match="slots"):
        solver.solve([p, p], slots=[0, 0])
    with pytest.raises(TypeError, match="settings"):
        BatchQPSolver(settings={"backend": "dense"})
    with pytest.raises(ValueError, match="solver"):
        solve_qpsolvers(p, "no_such_solver")


# ------------------------------------------------------------------ the ℓ1 QPs of the SCO
L1_CASES = [(seed, trust, eq) for seed, trust in enumerate((0.3, 0.05, 1e-3, 1e-4)) for eq in (0, 2)]


@pytest.mark.parametrize("equalities", [0, 2])
def test_l1qp_numpy_builder_matches_torch(equalities):
    """The SCO's numpy path of build_l1qp gives the same QP as the torch path (unroll's)."""
    args, kw = l1_qp_inputs(3, equalities=equalities)
    pn = build_l1qp(*args, **kw).to_problem()
    pt = build_l1qp(*[torch.from_numpy(a) if isinstance(a, np.ndarray) else a for a in args], **kw).to_problem()
    for f in ("H", "g", "A", "b", "C", "l", "u", "lbox", "ubox"):
        np.testing.assert_allclose(getattr(pn, f), getattr(pt, f), rtol=1e-13, atol=1e-15, err_msg=f)  # BLAS rounding
    assert pn.feasible and pt.feasible


@pytest.mark.parametrize("seed, trust, equalities", L1_CASES)
def test_presolve_is_exact_on_l1_qps(seed, trust, equalities):
    """Presolve on == presolve off == Clarabel (x and all multipliers), and every rule fired."""
    pytest.importorskip("clarabel")
    args, kw = l1_qp_inputs(seed, trust=trust, equalities=equalities)
    p = build_l1qp(*args, **kw).to_problem()
    red = presolve(p)
    n, me, mi = p.dims
    # rows 0, 3, ... can never be violated in the box, 1, 4, ... everywhere: rules 1-3 all apply
    assert red.fixed.sum() >= 5 and red.sub_row.size >= 4 and red.reduced.dims[2] < mi - 8
    on = BatchQPSolver(_settings("dense")).solve([p])[0]
    off = BatchQPSolver(_settings("dense", presolve=False)).solve([p])[0]
    ref = solve_qpsolvers(p, "clarabel", **CLARABEL_TIGHT)
    _check_kkt(p, on)
    _check_kkt(p, off)
    for r in (off, ref):
        np.testing.assert_allclose(on.x, r.x, atol=1e-6)
        for f in ("y", "z", "z_box"):
            np.testing.assert_allclose(getattr(on, f), getattr(r, f), atol=1e-5, err_msg=f)


def test_presolve_leaves_a_problem_without_slacks_alone():
    """No redundant row, no linear column: the problem is solved as given."""
    p = random_qp(8, 2, 6, seed=4)
    assert presolve(p).trivial


def test_l1_qps_never_declared_infeasible():
    """The ℓ1 QPs are feasible by construction: with the SCO's settings none comes back infeasible.

    (Without ``QPProblem.feasible``, proxsuite 0.8 declared 91 of 400 of these QPs "primal
    infeasible" at eps_primal_inf = 1e-8 without presolve, measured.)"""
    from torchtraj.optim.sco import SCOSettings

    problems = [build_l1qp(*a, **k).to_problem() for a, k in
                (l1_qp_inputs(s, trust=(0.3, 0.05, 1e-3, 1e-4)[s % 4], equalities=2 * (s % 2)) for s in range(40))]
    for st in (SCOSettings().qp, dataclasses.replace(SCOSettings().qp, presolve=False)):
        res = BatchQPSolver(st).solve(problems)
        assert [r.status for r in res] == [QPStatus.SOLVED] * len(problems)


def test_presolve_solves_a_problem_it_eliminates_entirely():
    """min x0 - x1 over the box [0, 1]^2 (no quadratic term, no rows): x = (0, 1), z_box = (-1, 1)."""
    p = QPProblem(np.zeros((2, 2)), [1.0, -1.0], np.zeros(2), np.ones(2))
    assert presolve(p).reduced.dims == (0, 0, 0)
    r = BatchQPSolver(_settings("dense")).solve([p])[0]
    _check_kkt(p, r)
    np.testing.assert_allclose(r.x, [0.0, 1.0])
    np.testing.assert_allclose(r.z_box, [-1.0, 1.0])
