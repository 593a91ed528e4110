"""Batched box-constrained QP by projected Newton (Bertsekas 1982; Tassa et al. 2014).

``min_x ½ xᵀ H x + gᵀ x  s.t.  lower <= x <= upper`` for a batch of small dense problems.
``H`` may be indefinite: the solver returns a local minimizer whose free block of ``H`` is
positive definite (what a DDP backward pass needs), from any start.
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["box_qp", "cholesky_or_flag"]


def cholesky_or_flag(M: Tensor) -> tuple[Tensor, Tensor]:
    """Batched Cholesky ``M (N, m, m)`` -> ``(L, ok (N,))``; failed problems get ``L = I``.

    ``torch.linalg.cholesky`` first (``cholesky_ex`` is 10-500x slower on tiny CPU batches),
    ``cholesky_ex`` only when some matrix is not positive definite.
    """
    eye = torch.eye(M.shape[-1], dtype=M.dtype, device=M.device)
    if M.shape[0] == 0:
        return M.clone(), torch.ones(0, dtype=torch.bool, device=M.device)
    try:
        L = torch.linalg.cholesky(M)
        ok = torch.isfinite(L).flatten(1).all(-1)
    except torch.linalg.LinAlgError:
        L, info = torch.linalg.cholesky_ex(M)
        ok = (info == 0) & torch.isfinite(L).flatten(1).all(-1)
    return torch.where(ok[:, None, None], L, eye), ok


def _masked(H: Tensor, free: Tensor) -> Tensor:
    """``H`` restricted to the free set: identity on clamped rows/cols ``(N, m, m)``."""
    ff = free.unsqueeze(-1) & free.unsqueeze(-2)  # (N, m, m)
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
    return torch.where(ff, H, eye * (~free).unsqueeze(-1).to(H.dtype))


def _clamped(x: Tensor, grad: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """At a bound with the gradient pushing outwards (the active set of projected Newton)."""
    return ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0)) | (lower == upper)


def _mv(H: Tensor, x: Tensor) -> Tensor:
    return (H @ x.unsqueeze(-1)).squeeze(-1)


def _check(H, g, lower, upper, x0):
    for name, t in (("H", H), ("g", g), ("lower", lower), ("upper", upper)):
        if not isinstance(t, Tensor):
            raise TypeError(f"{name}: expected a torch.Tensor, received {type(t).__name__}")
    if g.dim() != 2:
        raise ValueError(f"g: expected shape (N, m), received {tuple(g.shape)}")
    N, m = g.shape
    if tuple(H.shape) != (N, m, m):
        raise ValueError(f"H: expected shape ({N}, {m}, {m}), received {tuple(H.shape)}")
    for name, t in (("lower", lower), ("upper", upper)) + ((("x0", x0),) if x0 is not None else ()):
        if tuple(t.shape) != (N, m):
            raise ValueError(f"{name}: expected shape ({N}, {m}), received {tuple(t.shape)}")
    if bool((lower.isnan() | upper.isnan()).any()):
        raise ValueError("lower, upper: expected numbers or ±inf, received NaN")
    if bool((lower > upper).any()):
        raise ValueError("lower, upper: expected lower <= upper everywhere")


def box_qp(H: Tensor, g: Tensor, lower: Tensor, upper: Tensor, x0: Tensor | None = None,
           max_iter: int = 50, tol: float = 1e-12) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Solve a batch of box QPs from a cold (``x = 0`` projected) or warm start.

    Each iteration, per problem: the free set (not at a bound with the gradient pushing
    out), then on the free block of ``H``

    * positive definite: the Newton step ``-H_ff⁻¹ g_f`` with a projected Armijo search;
    * not positive definite: a direction of negative (or zero) curvature ``d`` (eigenvector
      of the smallest eigenvalue, signed so ``gᵀd <= 0``), followed to the first bound it
      meets. Along ``d``, ``q(x + s d) = q(x) + s gᵀd + ½ s² dᵀHd`` decreases for all
      ``s > 0``, so the step to the bound is the best one on that ray and at least one more
      variable becomes clamped. If no bound stops it, the QP is unbounded below: not ok.

    Args:
        H: ``(N, m, m)`` symmetric (may be indefinite).
        g: ``(N, m)``.
        lower, upper: ``(N, m)`` bounds (``±inf`` allowed), ``lower <= upper``.
        x0: optional warm start ``(N, m)`` (projected on the box).
        max_iter: iterations at most.
        tol: stop when the free gradient norm is below it.

    Returns:
        ``x (N, m)``, ``free (N, m)`` bool (not clamped at the solution),
        ``L (N, m, m)`` Cholesky factor of ``H`` on the free set, ``ok (N,)`` bool: a
        stationary point whose free block of ``H`` is positive definite (a strict local
        minimizer); where not ok, ``x`` is the best point found and ``L`` the identity.
    """
    _check(H, g, lower, upper, x0)
    x = torch.zeros_like(g) if x0 is None else x0.clone()
    x = torch.maximum(torch.minimum(x, upper), lower)  # (N, m)
    qf = lambda z: 0.5 * (z * _mv(H, z)).sum(-1) + (g * z).sum(-1)  # noqa: E731
    N = g.shape[0]
    done = torch.zeros(N, dtype=torch.bool, device=g.device)
    unbounded = torch.zeros_like(done)
    for _ in range(max_iter):
        grad = _mv(H, x) + g  # (N, m)
        free = ~_clamped(x, grad, lower, upper)
        gf = torch.where(free, grad, torch.zeros_like(grad))
        L, okc = cholesky_or_flag(_masked(H, free))
        done = done | (okc & (gf.norm(dim=-1) <= tol))
        if bool(done.all()):
            break
        x_new = x.clone()
        # positive definite free block: projected Newton with Armijo backtracking
        newton = okc & ~done
        if bool(newton.any()):
            dx = -torch.cholesky_solve(gf.unsqueeze(-1), L).squeeze(-1)  # (N, m)
            f0, step = qf(x), torch.ones_like(g[:, 0])
            accepted = ~newton
            for _ in range(30):
                cand = torch.maximum(torch.minimum(x + step[:, None] * dx, upper), lower)
                good = (qf(cand) <= f0 + 0.01 * (grad * (cand - x)).sum(-1)) & ~accepted
                x_new = torch.where(good[:, None], cand, x_new)
                accepted = accepted | good
                if bool(accepted.all()):
                    break
                step = torch.where(accepted, step, 0.5 * step)
            done = done | ~accepted  # no decrease possible (roundoff): stop there
        # not positive definite: a negative-curvature step (both signs of the eigenvector tried)
        curv = ~okc & ~done
        if bool(curv.any()):
            idx = curv.nonzero().flatten()
            x_new[idx], stuck, unb = _curvature_step(H[idx], grad[idx], x[idx], free[idx], lower[idx], upper[idx])
            unbounded[idx] = unbounded[idx] | unb
            stop = torch.zeros_like(done)
            stop[idx] = stuck | unb
            done = done | stop
        x = x_new
    grad = _mv(H, x) + g
    free = ~_clamped(x, grad, lower, upper)
    L, okc = cholesky_or_flag(_masked(H, free))
    gf = torch.where(free, grad, torch.zeros_like(grad))
    # stationary on the free set (to the roundoff of the Newton step), positive definite there
    stationary = gf.norm(dim=-1) <= torch.maximum(torch.full_like(g[:, 0], tol),
                                                   1e-8 * (g.norm(dim=-1) + (H.flatten(1).norm(dim=-1) * x.norm(dim=-1))))
    ok = okc & stationary & ~unbounded & torch.isfinite(x).all(-1)
    if x0 is not None and not bool(ok.all()):  # a warm start that failed: try the cold start there
        bad = (~ok).nonzero().flatten()
        xc, fc, Lc, okc2 = box_qp(H[bad], g[bad], lower[bad], upper[bad], None, max_iter, tol)
        use = okc2
        b = bad[use]
        x[b], free[b], L[b], ok[b] = xc[use], fc[use], Lc[use], True
    return x, free, L, ok


def _curvature_step(H, grad, x, free, lower, upper):
    """One step along a direction of non-positive curvature of the free block.

    ``d = ±v`` (``v``: eigenvector of the smallest eigenvalue of ``H_ff``); components that
    point out of the box at a variable already on its bound are zeroed (``d'``). Along
    ``d'``: ``q(x + s d') - q(x) = s·gᵀd' + ½ s²·d'ᵀHd'``, minimized over ``0 < s <= s_bound``
    at ``s = min(s_bound, -gᵀd'/d'ᵀHd')`` (``s_bound`` when the curvature is <= 0). The sign
    with the larger decrease is taken. Returns ``(x_new, stuck, unbounded)``: stuck where
    neither sign decreases ``q``; unbounded where ``q`` decreases without bound along ``d'``.
    """
    Hf = _masked(H, free)
    Hf = 0.5 * (Hf + Hf.transpose(-1, -2))
    _, V = torch.linalg.eigh(Hf)  # ascending eigenvalues
    v = V[..., 0] * free.to(H.dtype)  # (k, m) on the free set
    best_x, best_dq = x.clone(), torch.zeros_like(x[:, 0])
    unbounded = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
    for d in (v, -v):
        blocked = ((x <= lower) & (d < 0)) | ((x >= upper) & (d > 0))
        d = torch.where(blocked, torch.zeros_like(d), d)
        slope, curv = (grad * d).sum(-1), (d * _mv(H, d)).sum(-1)  # (k,)
        room = torch.where(d > 0, (upper - x) / d, torch.where(d < 0, (lower - x) / d, torch.full_like(d, torch.inf)))
        s_bound = room.amin(-1)  # (k,) first bound along d'
        s_min = torch.where(curv > 0, -slope / curv.clamp_min(1e-300), torch.full_like(slope, torch.inf))
        s = torch.minimum(s_bound, s_min).clamp_min(0)
        descends = (slope < 0) | ((slope <= 0) & (curv < 0))
        unb = descends & ~torch.isfinite(s)
        unbounded = unbounded | unb
        s = torch.where(torch.isfinite(s) & descends, s, torch.zeros_like(s))
        cand = torch.maximum(torch.minimum(x + s[:, None] * d, upper), lower)
        hit = (room <= s[:, None]) & (d != 0) & (s == s_bound)[:, None]  # snap onto the bound met
        cand = torch.where(hit & (d > 0), upper, torch.where(hit & (d < 0), lower, cand))
        dq = (grad * (cand - x)).sum(-1) + 0.5 * ((cand - x) * _mv(H, cand - x)).sum(-1)
        better = dq < best_dq
        best_x = torch.where(better[:, None], cand, best_x)
        best_dq = torch.where(better, dq, best_dq)
    return best_x, best_dq >= 0, unbounded
