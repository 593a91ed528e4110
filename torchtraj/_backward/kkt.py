"""Batched solvers of the symmetric KKT system of the backward pass.

The system, per problem of the batch (P problems, N = F·n primal unknowns, M multipliers)::

    [ H    Jᵀ ] [w]   [r]        H (N, N) symmetric, possibly indefinite,
    [ J    0  ] [y] = [0]        J (M, N) Jacobian of the active constraints.

Two solvers, both returning ``(w, y, flag)``:

- `solve_dense`: the whole (N + M) matrix, LU with partial pivoting, O((N + M)³) per problem.
- `solve_banded`: the costate (Riccati) sweep. With the unknowns ordered by waypoint and
  every constraint assigned to the last waypoint it depends on, the matrix is block
  tridiagonal in blocks of ``b`` waypoints (``b`` = the coupling bandwidth in waypoints:
  1 for velocity costs and continuous collision rows, 2 with acceleration costs). A backward
  sweep forms the Schur complements ``S_k = D_k - E_{k+1}ᵀ S_{k+1}⁻¹ E_{k+1}`` (the value
  function's Hessians in the optimal-control reading, the costates being the multipliers of
  ``q_{t+1} = q_t + u_t``), a forward sweep recovers the unknowns: O(F/b · (b·n + m)³), linear
  in the horizon.

Degenerate systems (dependent active constraints, a singular reduced Hessian) get the
minimum-norm least-squares solution and ``flag = True``; the primal part ``w`` is still the
sensitivity when the system is consistent (duplicated constraints), the split of ``y`` among
dependent rows is the minimum-norm one.

Legend: P problems, F free waypoints, n joints, N = F·n, M multipliers (padded per problem),
b bandwidth in waypoints, C = 2b + 1 colors, nb = ceil(F / b) blocks, m multipliers per block.
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["solve_dense", "solve_banded", "dense_from_band", "band_from_dense", "band_matvec", "colored_seeds",
           "band_from_colored"]

_RESIDUAL_TOL = 1e-8  # relative residual above which a solve is called degenerate
_PIVOT_TOL = 1e-12  # smallest / largest |pivot| of the LU factors below which a matrix is called singular


def _singular(LU: Tensor, info: Tensor) -> Tensor:
    """``(P,)`` bool: exactly (info) or numerically (pivot ratio) singular LU factorizations."""
    d = LU.diagonal(dim1=-2, dim2=-1).abs()  # (P, D)
    if d.shape[-1] == 0:
        return info != 0
    ratio = d.amin(-1) / d.amax(-1).clamp_min(1e-300)
    return (info != 0) | ~(ratio > _PIVOT_TOL)


def _kkt_matrix(H: Tensor, J: Tensor, row_mask: Tensor) -> Tensor:
    """``(P, N + M, N + M)``; padded multiplier slots get a unit diagonal (their y is 0)."""
    P, N, _ = H.shape
    M = J.shape[1]
    K = H.new_zeros(P, N + M, N + M)
    K[:, :N, :N] = H
    Jm = J * row_mask[..., None]  # (P, M, N)
    K[:, N:, :N] = Jm
    K[:, :N, N:] = Jm.transpose(1, 2)
    K[:, N:, N:] = torch.diag_embed((~row_mask).to(H.dtype))  # (P, M, M)
    return K


def _lstsq_fallback(K: Tensor, rhs: Tensor) -> Tensor:
    """Minimum-norm solutions of symmetric systems ``K (P, D, D)`` (pseudo-inverse, relative cutoff)."""
    pinv = torch.linalg.pinv(K, rtol=1e-10, hermitian=True)  # (P, D, D)
    return (pinv @ rhs[..., None])[..., 0]


def _bad(K: Tensor, z: Tensor, rhs: Tensor) -> Tensor:
    """``(P,)`` bool: non-finite solutions or relative residual above tolerance."""
    res = (K @ z[..., None])[..., 0] - rhs  # (P, D)
    scale = rhs.abs().amax(-1) + K.abs().amax((-1, -2)) * z.abs().amax(-1)  # (P,)
    finite = torch.isfinite(z).all(-1)
    return ~finite | (res.abs().amax(-1) > _RESIDUAL_TOL * scale.clamp_min(1e-300))


def solve_dense(H: Tensor, J: Tensor, row_mask: Tensor, r: Tensor,
                r_y: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Dense KKT solve for every problem of the batch (differentiable with autograd).

    Args:
        H: (P, N, N) Hessians of the Lagrangian.
        J: (P, M, N) active-constraint Jacobians (padded rows anything, masked out).
        row_mask: (P, M) bool, real rows.
        r: (P, N) right-hand sides of the primal block.
        r_y: optional (P, M) right-hand sides of the constraint block (default 0).

    Returns:
        w (P, N), y (P, M) (0 in padded slots), flag (P,) bool: degenerate (least squares used).
    """
    P, N, _ = H.shape
    M = J.shape[1]
    K = _kkt_matrix(H, J, row_mask)  # (P, D, D)
    r_y = r.new_zeros(P, M) if r_y is None else r_y * row_mask
    rhs = torch.cat([r, r_y], 1)  # (P, D)
    LU, piv, info = torch.linalg.lu_factor_ex(K)
    z = torch.linalg.lu_solve(LU, piv, rhs[..., None])[..., 0]  # (P, D)
    with torch.no_grad():
        flag = _singular(LU, info) | _bad(K, z, rhs)
    if flag.any():
        z = z.clone()
        z[flag] = _lstsq_fallback(K[flag], rhs[flag])
    z = torch.nan_to_num(z, nan=0.0, posinf=0.0, neginf=0.0)
    return z[:, :N], z[:, N:] * row_mask, flag


# ---------------------------------------------------------------------------- band storage
def band_from_dense(H: Tensor, F: int, n: int, b: int) -> Tensor:
    """``(P, F, 2b+1, n, n)`` band storage, ``band[p, s, d] = H[p, s, s + d - b]`` (n×n blocks)."""
    P = H.shape[0]
    Hb = H.reshape(P, F, n, F, n).permute(0, 1, 3, 2, 4)  # (P, F, F, n, n)
    out = H.new_zeros(P, F, 2 * b + 1, n, n)
    for d in range(-b, b + 1):
        s = torch.arange(max(0, -d), min(F, F - d))
        out[:, s, d + b] = Hb[:, s, s + d]
    return out


def dense_from_band(band: Tensor) -> Tensor:
    """``(P, N, N)`` from band storage ``(P, F, 2b+1, n, n)``."""
    P, F, C, n, _ = band.shape
    b = (C - 1) // 2
    H = band.new_zeros(P, F, F, n, n)
    for d in range(-b, b + 1):
        s = torch.arange(max(0, -d), min(F, F - d))
        H[:, s, s + d] = band[:, s, d + b]
    return H.permute(0, 1, 3, 2, 4).reshape(P, F * n, F * n)


def solve_banded(band: Tensor, J: Tensor, row_mask: Tensor, row_time: Tensor,
                 r: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Block-tridiagonal (costate sweep) KKT solve, linear in the number of waypoints.

    Args:
        band: (P, F, 2b+1, n, n) the Hessian in band storage (`band_from_dense`).
        J: (P, M, N) active-constraint Jacobians (N = F·n); row i must only depend on the
            waypoints ``row_time[i] - b .. row_time[i]``.
        row_mask: (P, M) bool, real rows.
        row_time: (P, M) long, the last free waypoint each row depends on.
        r: (P, N) right-hand sides of the primal block.

    Returns:
        w (P, N), y (P, M), flag (P,) bool: the sweep met a singular block or left a residual
        (those problems are solved again densely, with the least-squares fallback).
    """
    P, F, C, n, _ = band.shape
    b = (C - 1) // 2
    M = J.shape[1]
    N = F * n
    dt, dev = band.dtype, band.device
    nb = -(-F // b)  # blocks of b waypoints
    Fp = nb * b
    bn = b * n
    # multipliers per block: slot of each row inside its block
    blk = torch.where(row_mask, row_time // b, torch.full_like(row_time, nb))  # (P, M), nb = padding
    onehot = torch.nn.functional.one_hot(blk, nb + 1)[..., :nb]  # (P, M, nb)
    slot = (onehot.cumsum(1) - 1).gather(2, blk.clamp(max=nb - 1)[..., None])[..., 0]  # (P, M)
    m = int(onehot.sum(1).max()) if M else 0
    D = bn + m
    # dense blocks of H: diagonal Hd[k] (bn, bn), sub-diagonal Hs[k] = H[block k, block k-1]
    Hfull = band.new_zeros(P, Fp, C, n, n)
    Hfull[:, :F] = band
    Hd = band.new_zeros(P, nb, bn, bn)
    Hs = band.new_zeros(P, nb, bn, bn)
    for i in range(b):  # waypoint inside the block (row)
        for d in range(-b, b + 1):
            j = i + d  # column waypoint relative to the block start
            blockd = Hfull[:, i::b, d + b]  # (P, nb, n, n): rows at k*b + i, columns at k*b + j
            if 0 <= j < b:
                Hd[:, :, i * n:(i + 1) * n, j * n:(j + 1) * n] = blockd
            elif -b <= j < 0:
                Hs[:, :, i * n:(i + 1) * n, (j + b) * n:(j + b + 1) * n] = blockd
    # pad the waypoints past F with a unit diagonal
    pad = torch.arange(F, Fp, device=dev)
    for t in pad.tolist():
        k, i = divmod(t, b)
        Hd[:, k, i * n:(i + 1) * n, i * n:(i + 1) * n] = torch.eye(n, dtype=dt, device=dev)
    # constraint rows into their blocks: Jd (rows of block k vs x of block k), Js (vs x of block k-1)
    Jp = torch.cat([J, J.new_zeros(P, M, (Fp - F) * n)], 2).reshape(P, M, nb, bn)  # (P, M, nb, bn)
    Dk = band.new_zeros(P, nb, D, D)
    Ek = band.new_zeros(P, nb, D, D)  # Ek[k] = block (k, k-1)
    Dk[:, :, :bn, :bn] = Hd
    Ek[:, :, :bn, :bn] = Hs
    Dk[:, :, bn:, bn:] = torch.eye(m, dtype=dt, device=dev)  # padded multiplier slots
    pb, pm = torch.nonzero(row_mask, as_tuple=True)
    if pb.numel():
        k, s = blk[pb, pm], slot[pb, pm]
        own = Jp[pb, pm, k]  # (R, bn)
        prev = torch.where((k > 0)[:, None], Jp[pb, pm, (k - 1).clamp_min(0)], torch.zeros_like(own))  # (R, bn)
        Dk[pb, k, bn + s, :bn] = own
        Dk[pb, k, :bn, bn + s] = own
        Dk[pb, k, bn + s, bn + s] = 0.0
        Ek[pb, k, bn + s, :bn] = prev
    rk = torch.cat([r, r.new_zeros(P, (Fp - F) * n)], 1).reshape(P, nb, bn)
    rk = torch.cat([rk, rk.new_zeros(P, nb, m)], 2)  # (P, nb, D)
    # backward sweep: Schur complements S_k and reduced right-hand sides
    S = [None] * nb
    rt = [None] * nb
    fail = torch.zeros(P, dtype=torch.bool, device=dev)
    S_next, r_next = Dk[:, nb - 1], rk[:, nb - 1]
    for k in range(nb - 1, -1, -1):
        if k < nb - 1:
            E = Ek[:, k + 1]  # (P, D, D) block (k+1, k)
            LU, piv = S[k + 1]
            X = torch.linalg.lu_solve(LU, piv, torch.cat([E, rt[k + 1][..., None]], 2))  # (P, D, D+1)
            S_cur = Dk[:, k] - E.transpose(1, 2) @ X[..., :D]
            r_cur = rk[:, k] - (E.transpose(1, 2) @ X[..., D:])[..., 0]
        else:
            S_cur, r_cur = S_next, r_next
        LU, piv, info = torch.linalg.lu_factor_ex(S_cur)
        fail |= _singular(LU, info)
        S[k], rt[k] = (LU, piv), r_cur
    # forward sweep
    z = []
    z_prev = None
    for k in range(nb):
        rhs = rt[k] if k == 0 else rt[k] - (Ek[:, k] @ z_prev[..., None])[..., 0]
        z_prev = torch.linalg.lu_solve(*S[k], rhs[..., None])[..., 0]  # (P, D)
        z.append(z_prev)
    Z = torch.stack(z, 1)  # (P, nb, D)
    w = Z[..., :bn].reshape(P, Fp * n)[:, :N]  # (P, N)
    yb = Z[..., bn:]  # (P, nb, m)
    y = torch.zeros(P, M, dtype=dt, device=dev)
    if pb.numel():
        y[pb, pm] = yb[pb, blk[pb, pm], slot[pb, pm]]
    # residual check against the dense product (cheap: banded products)
    Hw = band_matvec(band, w.reshape(P, F, n)).reshape(P, N)
    Jm = J * row_mask[..., None]
    res_x = Hw + (Jm.transpose(1, 2) @ y[..., None])[..., 0] - r
    res_y = (Jm @ w[..., None])[..., 0]
    scale = r.abs().amax(-1) + band.abs().amax((1, 2, 3, 4)) * w.abs().amax(-1)  # (P,)
    resid = res_x.abs().amax(-1)  # (P,)
    if M:
        scale = scale + Jm.abs().amax((1, 2)) * (w.abs().amax(-1) + y.abs().amax(-1))
        resid = torch.maximum(resid, res_y.abs().amax(-1))
    fail |= ~torch.isfinite(w).all(-1) | ~torch.isfinite(y).all(-1) | (resid > _RESIDUAL_TOL * scale.clamp_min(1e-300))
    flag = torch.zeros(P, dtype=torch.bool, device=dev)
    if fail.any():
        w, y = w.clone(), y.clone()
        wf, yf, ff = solve_dense(dense_from_band(band[fail]), J[fail], row_mask[fail], r[fail])
        w[fail], y[fail], flag[fail] = wf, yf, ff
    return w, y, flag


def band_matvec(band: Tensor, v: Tensor) -> Tensor:
    """``(P, F, n)`` product of band storage ``(P, F, 2b+1, n, n)`` with ``v (P, F, n)``."""
    P, F, C, n, _ = band.shape
    b = (C - 1) // 2
    out = torch.zeros_like(v)
    for d in range(-b, b + 1):
        s = torch.arange(max(0, -d), min(F, F - d), device=v.device)
        out[:, s] += (band[:, s, d + b] @ v[:, s + d, :, None])[..., 0]
    return out


def colored_seeds(C: int, F: int, n: int, P: int, x: Tensor) -> Tensor:
    """``(C*n, P, F, n)``: seed (c, j) is joint j of every waypoint t with t mod C = c."""
    t = torch.arange(F, device=x.device)
    col = (t[None, :] % C == torch.arange(C, device=x.device)[:, None]).to(x.dtype)  # (C, F)
    eye = torch.eye(n, dtype=x.dtype, device=x.device)  # (n, n)
    seeds = col[:, None, :, None] * eye[None, :, None, :]  # (C, n, F, n)
    return seeds.reshape(C * n, 1, F, n).expand(C * n, P, F, n)


def band_from_colored(Hv: Tensor, C: int, F: int, n: int) -> Tensor:
    """Band storage ``(P, F, C, n, n)`` from colored products ``Hv (C*n, P, F, n)``.

    ``(H v_{c,j})[s] = H[s, t] e_j`` for the one t ≡ c (mod C) with |t - s| <= b.
    """
    b = (C - 1) // 2
    P = Hv.shape[1]
    Hv = Hv.reshape(C, n, P, F, n)  # (c, j, p, s, i)
    band = Hv.new_zeros(P, F, C, n, n)
    s = torch.arange(F, device=Hv.device)
    for d in range(-b, b + 1):
        t = s + d
        ok = (t >= 0) & (t < F)
        c = t[ok] % C
        band[:, s[ok], d + b] = Hv[c, :, :, s[ok], :].permute(2, 0, 3, 1)  # (P, S', i, j)
    return band
