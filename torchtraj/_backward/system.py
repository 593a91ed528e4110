"""The KKT system at an SCO solution, built from the terms' own torch code (step 1 of the backward).

`build_kkt` assembles, for every used problem of the batch at once, the pieces of

    [ H   J_Aᵀ ] [w]   [r  ]        H = ∇²ₓₓ Lag(x*, λ*; θ),  J_A = ∂c_A/∂x (+ held joint limits)
    [ J_A  0   ] [y] = [r_y]

(`torchtraj._backward.active_set` for Lag, c_A and the row classes), keeping the autograd graph
of ∇ₓLag and c_A to θ so that the vector-Jacobian product of step 3 (`adjoint.theta_vjp`) is one
more reverse pass. `solve_kkt` is step 2. The Newton polish (`torchtraj._backward.polish`) uses
the same two functions with ``r_y = -c_A``.

H by reverse-over-reverse autograd: (2b+1)·n colored Hessian-vector products when the rows couple
waypoints at most b apart (checked with one random probe), else N identity ones; each product
covers all problems at once (they are independent), so the count does not grow with B or T.

Legend: P problems, F free waypoints, n joints, N = F·n, M active rows per problem (padded),
R_A active rows in all, b the coupling bandwidth in waypoints, C = 2b + 1 colors.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchtraj._backward.active_set import (
    RowClasses,
    active_jacobian,
    lagrangian,
    row_slots,
    row_supports,
    rows_within,
    vjp,
    with_bounds,
)
from torchtraj._backward.kkt import band_from_colored, band_matvec, colored_seeds, dense_from_band, solve_banded, solve_dense

__all__ = ["KKTSystem", "build_kkt", "solve_kkt"]


@dataclass(frozen=True)
class KKTSystem:
    """The KKT system of P problems at their solutions (see the module doc).

    Attributes:
        x: (P, F, n) the free waypoints, a leaf of the graph of `grad_lag` and `c_active`.
        grad_lag: (P, F, n) ∇ₓLag, with a graph (to x and θ).
        c_active: (R_A,) values of the active rows, with a graph; prob (R_A,) their problem,
            slot (R_A,) their row inside it.
        J: (P, M, F, n) active rows then held joint limits; row_mask (P, M) real rows;
            row_time (P, M) the last free waypoint of each row.
        H: (P, N, N) dense Hessian, or None when only the band is kept.
        band: (P, F, C, n, n) band storage of H, or None when the coupling is not banded.
        sweep: solve by the costate sweep (band) instead of densely.
        ok: (P,) bool, the problem's ∇ₓLag, H and J_A are finite (else left out: NONFINITE).
    """

    x: Tensor
    grad_lag: Tensor
    c_active: Tensor
    prob: Tensor
    slot: Tensor
    J: Tensor
    row_mask: Tensor
    row_time: Tensor
    H: Tensor | None
    band: Tensor | None
    sweep: bool
    ok: Tensor


def build_kkt(problem, terms, rows, classes: RowClasses, use: Tensor, x_star: Tensor, bounds: Tensor,
              solver: str = "auto", dense_max: int = 256) -> KKTSystem:
    """Step 1: ∇ₓLag, H, J_A of the used problems at ``x_star``; call under ``torch.enable_grad()``.

    Args:
        problem: the `Problem` built from the tensors gradients are wanted for (P problems).
        terms, rows, classes: the terms, their final `Rows` and `classify_rows` output.
        use: (P,) bool, the problems to build (others' rows are left out, their blocks zero).
        x_star: (P, T, n) the solutions.
        bounds: (P, F, n) bool, the joint limits held at the solution.
        solver: "dense", "banded" or "auto" (`AdjointSettings.solver`); dense_max as there.
    """
    times = problem.free_times
    F = len(times)
    P, _, n = x_star.shape
    N = F * n
    x = problem.free_part(x_star).detach().requires_grad_(True)  # (P, F, n)
    traj = problem.assemble(x)  # (P, T, n)
    L, cA, prob = lagrangian(traj, problem, terms, rows, classes, use)
    gL = torch.autograd.grad(L, x, create_graph=True, allow_unused=True)[0] if L.requires_grad else None
    gL = torch.zeros_like(x) if gL is None else gL  # (P, F, n): ∇ₓLag
    slot, M_c = row_slots(prob, P)
    b = row_supports(terms, rows, classes, use, times)
    J = active_jacobian(cA, prob, slot, M_c, x)  # (P, M_c, F, n)
    J, row_mask, row_time = with_bounds(J, prob, slot, M_c, bounds & use[:, None, None], P)
    colored = F > 2 * b + 1 and solver != "dense" and rows_within(J, row_mask, row_time, b)
    band = H = None
    if colored:
        C = 2 * b + 1
        seeds = colored_seeds(C, F, n, P, x)  # (C*n, P, F, n)
        probe = torch.randn(P, F, n, dtype=x.dtype, device=x.device, generator=torch.Generator(x.device).manual_seed(0))
        Hv = vjp(gL, x, torch.cat([seeds, probe[None]]))  # (C*n + 1, P, F, n)
        band = band_from_colored(Hv[:-1], C, F, n)  # (P, F, C, n, n)
        err = (band_matvec(band, probe) - Hv[-1]).abs().amax()
        if not bool(err <= 1e-9 * (1.0 + Hv[-1].abs().amax())):
            band = None  # the coupling is wider than the rows said: dense
    if band is None:
        eye = torch.eye(N, dtype=x.dtype, device=x.device).reshape(N, 1, F, n).expand(N, P, F, n)
        H = vjp(gL, x, eye).reshape(N, P, N).transpose(0, 1)  # (P, N, N)
        H = 0.5 * (H + H.transpose(1, 2))
    sweep = band is not None and (solver == "banded" or N > dense_max)
    if band is not None and not sweep:
        H = dense_from_band(band)  # (P, N, N)
    with torch.no_grad():
        mat = band.reshape(P, -1) if sweep else H.reshape(P, -1)
        ok = (torch.isfinite(gL).reshape(P, -1).all(1) & torch.isfinite(mat).all(1)
              & torch.isfinite(J).reshape(P, -1).all(1))
    return KKTSystem(x, gL, cA, prob, slot, J, row_mask, row_time, H, band, sweep, ok)


def solve_kkt(kkt: KKTSystem, rhs: Tensor, r_y: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Step 2: ``[H J_Aᵀ; J_A 0] [w; y] = [rhs; r_y]`` for every problem (no graph).

    Args:
        kkt: `build_kkt` output.
        rhs: (P, N) primal right-hand sides.
        r_y: optional (P, M) constraint right-hand sides (default 0; needs the dense solver).

    Returns:
        w (P, F, n), y (P, M), degenerate (P,) bool (least squares used); problems with
        ``kkt.ok`` False get zeros.
    """
    P, F, n = kkt.x.shape
    ok = kkt.ok
    with torch.no_grad():
        Jf = kkt.J.reshape(P, kkt.J.shape[1], F * n).nan_to_num()
        if kkt.sweep and r_y is None:
            band = torch.where(ok[:, None, None, None, None], kkt.band, 0.0)
            w, y, degenerate = solve_banded(band, Jf, kkt.row_mask, kkt.row_time, rhs)
        else:
            H = kkt.H if kkt.H is not None else dense_from_band(kkt.band)
            w, y, degenerate = solve_dense(torch.where(ok[:, None, None], H.detach(), 0.0), Jf, kkt.row_mask, rhs, r_y)
        w, y = w.clone(), y.clone()
        w[~ok], y[~ok] = 0.0, 0.0
    return w.reshape(P, F, n), y, degenerate
