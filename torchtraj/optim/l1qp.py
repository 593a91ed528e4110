"""TrajOpt's ℓ1 QP of one problem, built in one place for the SCO loop and the unrolled backward.

A problem convexified at its current free waypoints ``x (N,)`` (N = F·n) is a `Convexification`:
quadratic-cost residuals ``r + J dx``, equality rows ``h + A dx`` and inequality rows
``g + G dx``, each row with a coefficient and a flag (constraint row, weighted by the penalty
``mu``, or exact-penalty cost row). Its QP (Schulman et al. 2014, §III, eq. 5) in the variables
``z = [dx (N), t (ri), s+ (re), s- (re)]``::

    min  dxᵀ (JᵀJ) dx + 2 rᵀJ dx + Σ wi·t + Σ we·(s+ + s-)          (the constant rᵀr dropped)
    s.t. g + G dx <= t,   h + A dx = s+ - s-,
         max(lo - x, -s) <= dx <= min(hi - x, s),   0 <= t, s+, s- <= SLACK_MAX

with ``w = coeff·mu`` for constraint rows and ``w = coeff`` for cost rows. In the package's QP
form (``1/2 zᵀ H z + qᵀ z``, ``A z = b``, ``C z <= u``, box) that is ``H = 2 JᵀJ / scale``,
``q = [2 Jᵀr, wi, we, we] / scale``; see `build_l1qp` for ``scale``.

`build_l1qp` takes torch tensors (with or without an autograd graph: every operation is a torch
operation, so ``backward="unroll"`` differentiates through it) or numpy arrays (the SCO's path:
built in numpy, then wrapped as tensors without a copy); `L1QP.to_problem` gives the numpy
`QPProblem` the solvers take, marked ``feasible`` (so proxsuite's infeasibility detection, which
gave false verdicts on these QPs, is off). `BatchQPSolver`'s exact presolve
(`torchtraj.optim.qp.presolve`) then removes the rows that cannot change sign in the trust box
and their slacks, so padding rows and never-active rows cost the solver nothing.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from torchtraj.optim.qp import QPProblem

__all__ = ["SLACK_MAX", "Convexification", "L1QP", "build_l1qp", "objective_scale"]

# Finite upper bound of the ℓ1 slacks t, s+, s-. With an infinite bound proxsuite 0.8 declared
# some of these (feasible by construction) QPs primal infeasible (measured); 1e4 is far above any
# residual of a joint-space trajectory (signed distances in m, joint errors in rad).
SLACK_MAX = 1e4


def objective_scale(weights: Tensor) -> float:
    """The factor the QP objective is divided by: its largest ℓ1 weight, at least 1.

    With weights up to ``coeff · mu`` = 2e4 (collision coeff 20, mu after three increases),
    proxsuite's stopping and infeasibility tests (absolute tolerances) misjudged the QPs
    (measured: false "primal infeasible" verdicts). Dividing the objective by a positive
    constant leaves the minimizer unchanged; the QP's multipliers come back divided by it, so
    the true multipliers are ``scale ·`` the solver's (`SCOSolver` multiplies them back).
    """
    if weights.numel() == 0:
        return 1.0
    return max(1.0, float(weights.detach().max()))


@dataclass
class Convexification:
    """One problem linearized at its current free waypoints (numpy float64, row order of the terms).

    Attributes:
        cost_jac: (rc, N) Jacobian of the quadratic-cost residuals; cost_res: (rc,) residuals.
        eq_jac: (re, N), eq_val: (re,): equality rows ``h + A dx``.
        eq_coeff: (re,) row coefficients; eq_is_constraint: (re,) bool (weighted by mu).
        ineq_jac: (ri, N), ineq_val: (ri,): inequality rows ``g + G dx <= 0``.
        ineq_coeff: (ri,); ineq_is_constraint: (ri,) bool.
        eq_source, ineq_source: where the rows come from, ``[(term index, row indices into that
            term's Rows)]`` in row order (to scatter the QP multipliers back to the terms).
    """

    cost_jac: np.ndarray
    cost_res: np.ndarray
    eq_jac: np.ndarray
    eq_val: np.ndarray
    eq_coeff: np.ndarray
    eq_is_constraint: np.ndarray
    ineq_jac: np.ndarray
    ineq_val: np.ndarray
    ineq_coeff: np.ndarray
    ineq_is_constraint: np.ndarray
    eq_source: list
    ineq_source: list

    def weights(self, mu: float) -> tuple[np.ndarray, np.ndarray]:
        """ℓ1 weights (we (re,), wi (ri,)): coeff, times mu on constraint rows."""
        return (self.eq_coeff * np.where(self.eq_is_constraint, mu, 1.0),
                self.ineq_coeff * np.where(self.ineq_is_constraint, mu, 1.0))

    def merit(self, mu: float) -> float:
        """``rᵀr + Σ we|h| + Σ wi max(g, 0)`` at the linearization point."""
        we, wi = self.weights(mu)
        return float(self.cost_res @ self.cost_res + we @ np.abs(self.eq_val) + wi @ np.maximum(self.ineq_val, 0.0))

    def model(self, dx: np.ndarray, mu: float) -> float:
        """The convex model of the merit after the step ``dx (N,)``."""
        we, wi = self.weights(mu)
        r = self.cost_res + self.cost_jac @ dx
        return float(r @ r + we @ np.abs(self.eq_val + self.eq_jac @ dx)
                     + wi @ np.maximum(self.ineq_val + self.ineq_jac @ dx, 0.0))

    def violation(self) -> float:
        """Largest violation of the constraint rows (0 when there are none)."""
        v = np.concatenate([np.abs(self.eq_val[self.eq_is_constraint]),
                            np.maximum(self.ineq_val[self.ineq_is_constraint], 0.0), [0.0]])
        return float(v.max())

    def objective_scale(self, mu: float) -> float:
        """`objective_scale` of this problem's QP at penalty mu (padding rows have weight 1)."""
        we, wi = self.weights(mu)
        return objective_scale(torch.from_numpy(np.concatenate([we, wi])))


@dataclass
class L1QP:
    """The ℓ1 QP of `build_l1qp` as torch tensors (the graph kept when the inputs have one).

    Attributes:
        H: (nv, nv); q: (nv,); A: (re, nv), b: (re,): ``A z = b``; C: (ri, nv), u: (ri,):
        ``C z <= u``; lbox, ubox: (nv,); scale: the objective scale (float); n_dx: N.
    """

    H: Tensor
    q: Tensor
    A: Tensor
    b: Tensor
    C: Tensor
    u: Tensor
    lbox: Tensor
    ubox: Tensor
    scale: float
    n_dx: int

    def to_problem(self) -> QPProblem:
        """The numpy float64 `QPProblem` (detached copy), marked ``feasible`` (by construction:
        any step in the box with large enough slacks satisfies every row).

        H is symmetric by construction, so of `QPProblem`'s checks only finiteness is done
        (the symmetry test cost ~0.3 ms per QP, half the build, measured); a non-finite entry
        raises ValueError naming the field, as `QPProblem` does.
        """
        out = {}
        for name, t in (("H", self.H), ("g", self.q), ("A", self.A), ("b", self.b), ("C", self.C),
                        ("u", self.u), ("lbox", self.lbox), ("ubox", self.ubox)):
            a = np.array(t.detach().to("cpu", torch.float64).numpy(), order="C")
            bad = np.isnan(a) if name in ("lbox", "ubox") else ~np.isfinite(a)
            if bad.any():
                raise ValueError(f"QPProblem.{name}: expected {'no NaN' if name in ('lbox', 'ubox') else 'finite values'}"
                                 f", got {int(bad.sum())} bad entries")
            out[name] = a
        return QPProblem.trusted(l=np.full(self.C.shape[0], -np.inf), feasible=True, **out)


def _t(a, like: Tensor | None = None) -> Tensor:
    if isinstance(a, Tensor):
        return a
    t = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))
    return t if like is None else t.to(like)


def build_l1qp(cost_jac, cost_res, eq_jac, eq_val, eq_weight, ineq_jac, ineq_val, ineq_weight,
               x, lower, upper, trust: float, pad_to: int = 0) -> L1QP:
    """The ℓ1 QP of one problem (module docstring), from torch tensors or numpy arrays.

    Args:
        cost_jac (rc, N), cost_res (rc,): quadratic-cost residuals ``r + J dx``.
        eq_jac (re, N), eq_val (re,), eq_weight (re,): equality rows and their ℓ1 weights.
        ineq_jac (ri, N), ineq_val (ri,), ineq_weight (ri,): inequality rows and weights.
        x (N,): the current free waypoints; lower, upper (N,): joint limits (may be ±inf).
        trust: the trust-box half width s.
        pad_to: inequality rows padded with never-active rows ``0·dx - t <= 1`` up to this
            count (so that a warm-started solver slot keeps its dimensions); 0: no padding.

    Returns:
        `L1QP` in the dtype and device of ``x`` (float64 numpy inputs give float64 CPU tensors).
    """
    if not any(isinstance(a, Tensor) for a in (cost_jac, cost_res, eq_jac, eq_val, eq_weight, ineq_jac,
                                               ineq_val, ineq_weight, x, lower, upper)):
        return _build_numpy(cost_jac, cost_res, eq_jac, eq_val, eq_weight, ineq_jac, ineq_val, ineq_weight,
                            x, lower, upper, trust, pad_to)
    x = _t(x)
    dt, dev = x.dtype, x.device
    Jc, r = _t(cost_jac, x), _t(cost_res, x)
    A, h, we = _t(eq_jac, x), _t(eq_val, x), _t(eq_weight, x)
    G, g, wi = _t(ineq_jac, x), _t(ineq_val, x), _t(ineq_weight, x)
    lo, hi = _t(lower, x), _t(upper, x)
    N = x.shape[0]
    if G.shape[0] < pad_to:
        pad = pad_to - G.shape[0]
        G = torch.cat([G, x.new_zeros(pad, N)])
        g = torch.cat([g, x.new_full((pad,), -1.0)])
        wi = torch.cat([wi, x.new_ones(pad)])
    ri, re = G.shape[0], A.shape[0]
    scale = objective_scale(torch.cat([wi, we]))
    H = x.new_zeros(N + ri + 2 * re, N + ri + 2 * re)
    H[:N, :N] = (2.0 / scale) * (Jc.T @ Jc)
    q = torch.cat([2.0 * (Jc.T @ r), wi, we, we]) / scale  # (nv,)
    eye_i, eye_e = torch.eye(ri, dtype=dt, device=dev), torch.eye(re, dtype=dt, device=dev)
    C = torch.cat([G, -eye_i, x.new_zeros(ri, 2 * re)], 1)  # (ri, nv): G dx - t <= -g
    Aq = torch.cat([A, x.new_zeros(re, ri), -eye_e, eye_e], 1)  # (re, nv): A dx - s+ + s- = -h
    ub_dx = torch.minimum(hi - x, x.new_full((N,), trust))
    # a start outside the limits must not make the QP infeasible: lbox clipped to ubox
    lb_dx = torch.minimum(torch.maximum(lo - x, x.new_full((N,), -trust)), ub_dx)
    lbox = torch.cat([lb_dx, x.new_zeros(ri + 2 * re)])
    ubox = torch.cat([ub_dx, x.new_full((ri + 2 * re,), SLACK_MAX)])
    return L1QP(H=H, q=q, A=Aq, b=-h, C=C, u=-g, lbox=lbox, ubox=ubox, scale=scale, n_dx=N)


def _build_numpy(cost_jac, cost_res, eq_jac, eq_val, eq_weight, ineq_jac, ineq_val, ineq_weight,
                 x, lower, upper, trust: float, pad_to: int) -> L1QP:
    """`build_l1qp` for numpy inputs (the SCO's path): the same QP in numpy, then wrapped as
    tensors without a copy (one pass of whole-array writes instead of ~40 small torch
    operations: 0.6 -> 0.1 ms per QP measured on the planner's QPs)."""
    f = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
    x, Jc, r = f(x), f(cost_jac), f(cost_res)
    A, h, we = f(eq_jac), f(eq_val), f(eq_weight)
    G, g, wi = f(ineq_jac), f(ineq_val), f(ineq_weight)
    lo, hi = f(lower), f(upper)
    N = x.shape[0]
    ri0 = G.shape[0]
    ri, re = max(ri0, pad_to), A.shape[0]
    nv = N + ri + 2 * re
    w = np.concatenate([wi, np.ones(ri - ri0), we])  # padding rows have weight 1
    scale = max(1.0, float(w.max())) if w.size else 1.0
    H = np.zeros((nv, nv))
    H[:N, :N] = (2.0 / scale) * (Jc.T @ Jc)
    q = np.concatenate([2.0 * (Jc.T @ r), w[:ri], we, we]) / scale  # (nv,): [dx, t, s+, s-]
    C = np.zeros((ri, nv))  # G dx - t <= -g (padding: 0 dx - t <= 1)
    C[:ri0, :N] = G
    C[np.arange(ri), N + np.arange(ri)] = -1.0
    u = -np.concatenate([g, np.full(ri - ri0, -1.0)])
    Aq = np.zeros((re, nv))  # A dx - s+ + s- = -h
    Aq[:, :N] = A
    Aq[np.arange(re), N + ri + np.arange(re)] = -1.0
    Aq[np.arange(re), N + ri + re + np.arange(re)] = 1.0
    ub_dx = np.minimum(hi - x, trust)
    lb_dx = np.minimum(np.maximum(lo - x, -trust), ub_dx)  # a start outside the limits: lbox clipped to ubox
    lbox = np.concatenate([lb_dx, np.zeros(ri + 2 * re)])
    ubox = np.concatenate([ub_dx, np.full(ri + 2 * re, SLACK_MAX)])
    t = torch.from_numpy
    return L1QP(H=t(H), q=t(q), A=t(Aq), b=t(-h), C=t(C), u=t(u), lbox=t(lbox), ubox=t(ubox), scale=scale, n_dx=N)
