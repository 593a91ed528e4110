"""Factories of small QPs for tests/test_qp.py (feasible by construction, or infeasible)."""
from __future__ import annotations

import numpy as np

from torchtraj.optim.qp import QPProblem


def random_qp(n: int, me: int, mi: int, seed: int, box: float = 0.3, one_sided: bool = True) -> QPProblem:
    """A strictly convex QP whose constraints hold at a random point inside the box.

    Costs are large enough that box, inequality rows and equalities are active at the optimum.
    """
    rng = np.random.default_rng(seed)
    m = rng.standard_normal((n, n))
    H = m @ m.T + 0.5 * np.eye(n)
    g = 5.0 * rng.standard_normal(n)
    xf = 0.3 * box * rng.uniform(-1, 1, n)
    A = rng.standard_normal((me, n))
    C = rng.standard_normal((mi, n))
    l, u = C @ xf - 0.1, C @ xf + 0.1
    if one_sided and mi:
        u[0] = np.inf
        if mi > 1:
            l[1] = -np.inf
    lbox, ubox = -box * np.ones(n), box * np.ones(n)
    if n > 2:
        ubox[-1] = np.inf
    return QPProblem(H, g, lbox, ubox, A if me else None, A @ xf if me else None,
                     C if mi else None, l if mi else None, u if mi else None)


def perturbed(p: QPProblem, seed: int, scale: float = 1e-2) -> QPProblem:
    """The same QP with g and C moved a little (an SCO iteration's next subproblem)."""
    rng = np.random.default_rng(seed)
    n, me, mi = p.dims
    return QPProblem(p.H, p.g + scale * rng.standard_normal(n), p.lbox, p.ubox,
                     p.A if me else None, p.b if me else None,
                     (p.C + scale * rng.standard_normal(p.C.shape)) if mi else None,
                     p.l if mi else None, p.u if mi else None)


def with_extra_row(p: QPProblem, seed: int) -> QPProblem:
    """The same QP with one more inequality row (a new collision row): changed dimensions."""
    rng = np.random.default_rng(seed)
    n = p.dims[0]
    row = rng.standard_normal((1, n))
    C = np.vstack([p.C, row])
    return QPProblem(p.H, p.g, p.lbox, p.ubox, p.A if p.dims[1] else None,
                     p.b if p.dims[1] else None, C, np.r_[p.l, -0.05], np.r_[p.u, np.inf])


def infeasible_qp(n: int = 4) -> QPProblem:
    """x_0 >= 0.2 and x_0 + x_1 <= -0.5 inside the box |x| <= 0.3: no feasible point."""
    C = np.zeros((2, n))
    C[0, 0] = 1.0
    C[1, :2] = 1.0
    return QPProblem(np.eye(n), np.ones(n), -0.3 * np.ones(n), 0.3 * np.ones(n), None, None,
                     C, np.array([0.2, -np.inf]), np.array([np.inf, -0.5]))


def l1_qp_inputs(seed: int, trust: float = 0.05, waypoints: int = 6, joints: int = 3, rows: int = 14,
                 pad_to: int = 16, mu: float = 10.0, equalities: int = 0):
    """`torchtraj.optim.l1qp.build_l1qp` arguments of a small SCO subproblem (numpy).

    Velocity and acceleration residuals of a free path (fixed ends folded into the residuals),
    ``rows`` collision-like inequality rows of three kinds (never violated in the trust box,
    violated in all of it, undecided), optional equality rows; joint limits close to x on one
    side so that some limit binds.
    """
    rng = np.random.default_rng(seed)
    N = waypoints * joints
    eye = np.eye(waypoints)
    d1 = np.diff(np.vstack([np.zeros(waypoints), eye, np.zeros(waypoints)]), axis=0)
    d2 = np.diff(np.vstack([np.zeros(waypoints), eye, np.zeros(waypoints)]), n=2, axis=0)
    Jc = np.kron(np.vstack([d1, 0.5 * d2]), np.eye(joints))  # (rc, N)
    r = rng.normal(0.0, 0.2, Jc.shape[0])
    G = np.zeros((rows, N))
    for i in range(rows):
        t = rng.integers(0, waypoints)
        G[i, t * joints:(t + 1) * joints] = rng.normal(0.0, 0.5, joints)
    reach = np.abs(G).sum(1) * trust  # how far a row can move in the box
    kind = np.arange(rows) % 3
    g = np.where(kind == 0, -reach - rng.uniform(0.01, 0.05, rows),  # never violated
                 np.where(kind == 1, reach + rng.uniform(0.01, 0.05, rows),  # violated everywhere
                          rng.uniform(-0.5, 0.5, rows) * reach))  # undecided
    wi = np.full(rows, 20.0 * mu)
    A = rng.normal(0.0, 0.3, (equalities, N))
    h = rng.normal(0.0, 0.05, equalities)
    we = np.full(equalities, 10.0 * mu)
    x = rng.uniform(-1.0, 1.0, N)
    lower, upper = x - 2.0, x + 2.0
    upper[::5] = x[::5] + 0.3 * trust  # some joint limits inside the trust box
    return (Jc, r, A, h, we, G, g, wi, x, lower, upper, trust), {"pad_to": pad_to}
