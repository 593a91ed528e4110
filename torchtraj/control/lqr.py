"""Batched time-varying LQR: one backward Riccati sweep, O(T n³) per problem.

Problem (per batch entry, all terms time-varying, cross and affine terms included)::

    min  Σ_{t<T} [½ x_tᵀQ_t x_t + ½ u_tᵀR_t u_t + u_tᵀS_t x_t + q_tᵀx_t + r_tᵀu_t]
         + ½ x_TᵀQ_T x_T + q_Tᵀx_T
    s.t. x_{t+1} = A_t x_t + B_t u_t + c_t,   x_0 given,   (optionally) lo_t <= u_t <= hi_t

Costates (the dynamics multipliers of the Lagrangian
``J + Σ λ_{t+1}ᵀ(A_t x_t + B_t u_t + c_t - x_{t+1}) + λ_0ᵀ(x̄_0 - x_0)``)::

    λ_T = Q_T x_T + q_T,   λ_t = Q_t x_t + S_tᵀu_t + q_t + A_tᵀλ_{t+1},   λ_0 = ∂J*/∂x̄_0.

This is the KKT system of any optimal-control-shaped equality-constrained QP, so
:func:`lqr_solve` is also a structured KKT solver (the planner's adjoint reuses it).
Legend: ``B`` problems, ``T`` steps, ``n`` states, ``m`` controls.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchtraj.control.boxqp import box_qp, cholesky_or_flag

__all__ = ["LQRGains", "LQRSolution", "lqr_backward", "lqr_rollout", "lqr_costates", "lqr_solve"]


@dataclass
class LQRGains:
    """Result of the backward sweep.

    Attributes:
        K: feedback gains ``(B, T, m, n)``; k: feedforward ``(B, T, m)``.
        V, v: value function ``½xᵀV_t x + v_tᵀx`` ``(B, T+1, n, n)``, ``(B, T+1, n)``.
        dV: expected change of the model for a step ``α``: ``α dV[:,0] + α² dV[:,1]`` ``(B, 2)``.
        ok: ``(B,)`` False where some step had no solution: ``Q_uu`` not positive definite
            (without bounds), or no box-QP local minimizer with ``Q_uu`` positive definite on
            its free set (with bounds).
        free: ``(B, T, m)`` bool, controls not at a bound (all True without bounds).
        convex: ``(B,)`` True where every ``Q_uu + reg·I`` was positive definite (the model
            is convex; with bounds, ``ok`` may hold without it: negative curvature only along
            clamped controls).
    """

    K: Tensor
    k: Tensor
    V: Tensor
    v: Tensor
    dV: Tensor
    ok: Tensor
    free: Tensor
    convex: Tensor = None


@dataclass
class LQRSolution:
    """States ``X (B,T+1,n)``, controls ``U (B,T,m)``, costates ``lam (B,T+1,n)`` and the gains."""

    X: Tensor
    U: Tensor
    lam: Tensor
    gains: LQRGains


def _mv(M: Tensor, v: Tensor) -> Tensor:
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def lqr_backward(Q: Tensor, R: Tensor, S: Tensor, q: Tensor, r: Tensor, A: Tensor, Bm: Tensor,
                 Q_T: Tensor, q_T: Tensor, c: Tensor | None = None, reg: Tensor | float = 0.0,
                 lower: Tensor | None = None, upper: Tensor | None = None) -> LQRGains:
    """Backward Riccati sweep (shapes as in :func:`lqr_solve`).

    Args:
        reg: ``Q_uu + reg·I`` regularization, float or ``(B,)``.
        lower, upper: bounds ``(B, T, m)`` on the control *of this LQR* (for iLQR: on the
            step ``δu``); then each step solves a box QP and clamped rows get zero gain.
    """
    Bn, T, n = q.shape
    m = r.shape[-1]
    eye_m = torch.eye(m, dtype=q.dtype, device=q.device)
    reg = torch.as_tensor(reg, dtype=q.dtype, device=q.device).reshape(-1, 1, 1) * eye_m  # (B|1, m, m)
    V, v = 0.5 * (Q_T + Q_T.transpose(-1, -2)), q_T  # (B, n, n), (B, n)
    Vs, vs, Ks, ks = [V], [v], [], []
    free_all = torch.ones(Bn, T, m, dtype=torch.bool, device=q.device)
    oks, convs, dVs = [], [], []
    # stacked per step, computed once for all t: F = [A B], H = [[Q Sᵀ] [S R]], h = [q; r]
    F = torch.cat([A, Bm], -1)  # (B, T, n, n+m)
    Ft = F.transpose(-1, -2)  # (B, T, n+m, n)
    H = torch.cat([torch.cat([Q, S.transpose(-1, -2)], -1), torch.cat([S, R], -1)], -2)  # (B, T, n+m, n+m)
    hz = torch.cat([q, r], -1)  # (B, T, n+m)
    for t in reversed(range(T)):
        vc = v if c is None else v + _mv(V, c[:, t])  # (B, n)
        Qzz = H[:, t] + Ft[:, t] @ (V @ F[:, t])  # (B, n+m, n+m)
        qz = hz[:, t] + _mv(Ft[:, t], vc)  # (B, n+m)
        Qxx, Quu, Qux = Qzz[:, :n, :n], Qzz[:, n:, n:], Qzz[:, n:, :n]
        qx, qu = qz[:, :n], qz[:, n:]
        Quu = 0.5 * (Quu + Quu.transpose(-1, -2))
        Quu_r = Quu + reg
        if m == 1:  # scalar fast path: no factorization
            h = Quu_r[:, 0, 0]  # (B,)
            convex = h > 0
            hs = torch.where(convex, h, torch.ones_like(h))
            k = -qu / hs[:, None]  # (B, 1)
            okt = convex
            if lower is not None or upper is not None:
                lo = lower[:, t] if lower is not None else torch.full_like(qu, -torch.inf)
                hi = upper[:, t] if upper is not None else torch.full_like(qu, torch.inf)
                k = torch.minimum(torch.maximum(k, lo), hi)
                # h <= 0: the model k·q_u + ½h·k² is concave, its minimum over [lo, hi] is at
                # the bound with the lower value (none if that bound is infinite: unbounded)
                f_lo, f_hi = lo * qu + 0.5 * h[:, None] * lo * lo, hi * qu + 0.5 * h[:, None] * hi * hi
                kc = torch.where(f_lo <= f_hi, lo, hi)  # (B, 1)
                k = torch.where(convex[:, None], k, kc)
                okt = convex | torch.isfinite(kc[:, 0])
                k = torch.where(okt[:, None], k, torch.zeros_like(k))
                free = (k > lo) & (k < hi) & convex[:, None]
                free_all[:, t] = free
                K = -Qux / hs[:, None, None] * free.unsqueeze(-1).to(q.dtype)  # (B, 1, n)
            else:
                K = -Qux / hs[:, None, None]  # (B, 1, n)
        elif lower is None and upper is None:
            L, okt = cholesky_or_flag(Quu_r)
            convex = okt
            k = -torch.cholesky_solve(qu.unsqueeze(-1), L).squeeze(-1)  # (B, m)
            K = -torch.cholesky_solve(Qux, L)  # (B, m, n)
        else:
            lo = lower[:, t] if lower is not None else torch.full_like(qu, -torch.inf)
            hi = upper[:, t] if upper is not None else torch.full_like(qu, torch.inf)
            k0 = ks[-1] if ks else None  # warm start from the next step's feedforward
            k, free, L, okt = box_qp(Quu_r, qu, lo, hi, x0=k0)
            convex = cholesky_or_flag(Quu_r)[1]
            K = -torch.cholesky_solve(Qux, L) * free.unsqueeze(-1).to(q.dtype)  # (B, m, n)
            free_all[:, t] = free
        oks.append(okt), convs.append(convex)
        Kt = K.transpose(-1, -2)  # (B, n, m)
        QuuK, Quuk = Quu @ K, _mv(Quu, k)  # (B, m, n), (B, m)
        W = Kt @ (QuuK + Qux)  # (B, n, n)
        V = Qxx + W + Qux.transpose(-1, -2) @ K  # (B, n, n): Qxx + KᵀQuuK + KᵀQux + QuxᵀK
        V = 0.5 * (V + V.transpose(-1, -2))
        v = qx + _mv(Kt, Quuk + qu) + _mv(Qux.transpose(-1, -2), k)  # (B, n)
        dVs.append(torch.stack([(k * qu).sum(-1), 0.5 * (k * Quuk).sum(-1)], -1))  # (B, 2)
        Vs.append(V), vs.append(v), Ks.append(K), ks.append(k)
    return LQRGains(K=torch.stack(Ks[::-1], 1), k=torch.stack(ks[::-1], 1), V=torch.stack(Vs[::-1], 1),
                    v=torch.stack(vs[::-1], 1), dV=torch.stack(dVs).sum(0), ok=torch.stack(oks).all(0),
                    free=free_all, convex=torch.stack(convs).all(0))


def lqr_rollout(A: Tensor, Bm: Tensor, c: Tensor | None, K: Tensor, k: Tensor, x0: Tensor) -> tuple[Tensor, Tensor]:
    """Closed-loop rollout ``u_t = K_t x_t + k_t``: returns ``X (B,T+1,n)``, ``U (B,T,m)``."""
    xs, us, x = [x0], [], x0
    for t in range(k.shape[1]):
        u = _mv(K[:, t], x) + k[:, t]  # (B, m)
        x = _mv(A[:, t], x) + _mv(Bm[:, t], u) + (0 if c is None else c[:, t])  # (B, n)
        xs.append(x), us.append(u)
    return torch.stack(xs, 1), torch.stack(us, 1)


def lqr_costates(Q: Tensor, S: Tensor, q: Tensor, A: Tensor, Q_T: Tensor, q_T: Tensor,
                 X: Tensor, U: Tensor) -> Tensor:
    """Costates ``λ (B, T+1, n)`` of a trajectory (see the module docstring)."""
    lam = _mv(Q_T, X[:, -1]) + q_T  # (B, n)
    lams = [lam]
    for t in reversed(range(U.shape[1])):
        lam = _mv(Q[:, t], X[:, t]) + _mv(S[:, t].transpose(-1, -2), U[:, t]) + q[:, t] \
            + _mv(A[:, t].transpose(-1, -2), lam)  # (B, n)
        lams.append(lam)
    return torch.stack(lams[::-1], 1)


def _check(name: str, t: Tensor, shape: tuple[int, ...]) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, received {type(t).__name__}")
    if tuple(t.shape) != shape:
        raise ValueError(f"{name}: expected shape {shape}, received {tuple(t.shape)}")


def lqr_solve(Q: Tensor, R: Tensor, S: Tensor | None, q: Tensor | None, r: Tensor | None, A: Tensor,
              Bm: Tensor, x0: Tensor, Q_T: Tensor, q_T: Tensor | None = None, c: Tensor | None = None,
              reg: Tensor | float = 0.0) -> LQRSolution:
    """Solve a batch of time-varying LQR problems (module docstring) by one Riccati sweep.

    Args:
        Q: ``(B, T, n, n)``; R: ``(B, T, m, m)``; S: ``(B, T, m, n)`` or None.
        q: ``(B, T, n)`` or None; r: ``(B, T, m)`` or None.
        A: ``(B, T, n, n)``; Bm: ``(B, T, n, m)``; c: ``(B, T, n)`` or None.
        x0: ``(B, n)``; Q_T: ``(B, n, n)``; q_T: ``(B, n)`` or None.
        reg: added to ``Q_uu`` (float or ``(B,)``).

    Returns:
        :class:`LQRSolution`; ``gains.ok`` is False for problems whose ``Q_uu`` was not
        positive definite (their numbers are then meaningless, the others are unaffected).
    """
    if not isinstance(x0, Tensor) or x0.dim() != 2:
        raise ValueError(f"x0: expected shape (B, n), received {tuple(x0.shape)}")
    Bn, n = x0.shape
    if A.dim() != 4 or Bm.dim() != 4:
        raise ValueError(f"A, Bm: expected (B, T, n, n), (B, T, n, m), received {tuple(A.shape)}, {tuple(Bm.shape)}")
    T, m = A.shape[1], Bm.shape[-1]
    if T < 1:
        raise ValueError(f"A: expected horizon T >= 1, received T = {T}")
    z = x0.new_zeros
    S = z(Bn, T, m, n) if S is None else S
    q = z(Bn, T, n) if q is None else q
    r = z(Bn, T, m) if r is None else r
    q_T = z(Bn, n) if q_T is None else q_T
    for name, t, shape in (("Q", Q, (Bn, T, n, n)), ("R", R, (Bn, T, m, m)), ("S", S, (Bn, T, m, n)),
                           ("q", q, (Bn, T, n)), ("r", r, (Bn, T, m)), ("A", A, (Bn, T, n, n)),
                           ("Bm", Bm, (Bn, T, n, m)), ("Q_T", Q_T, (Bn, n, n)), ("q_T", q_T, (Bn, n))):
        _check(name, t, shape)
    if c is not None:
        _check("c", c, (Bn, T, n))
    gains = lqr_backward(Q, R, S, q, r, A, Bm, Q_T, q_T, c=c, reg=reg)
    X, U = lqr_rollout(A, Bm, c, gains.K, gains.k, x0)
    if isinstance(reg, (int, float)) and reg == 0:  # exact problem: λ_t = ∂J*_t/∂x_t = V_t x_t + v_t
        lam = _mv(gains.V, X) + gains.v  # (B, T+1, n)
    else:
        lam = lqr_costates(Q, S, q, A, Q_T, q_T, X, U)
    return LQRSolution(X=X, U=U, lam=lam, gains=gains)
