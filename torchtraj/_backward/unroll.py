"""``backward="unroll"``: plain autograd through the accepted SCO iterations (the escape hatch).

The accepted steps of every problem are replayed from its initial trajectory with the trust box
and penalty ``(s, mu)`` recorded by the solver (`SCOResult.steps`). Each replayed step
convexifies the terms at the current iterate with a graph (row values from `Term.row_values`,
their Jacobians by autograd with ``create_graph``), builds the same QP as `torchtraj.optim.sco`
(variables ``[dx, t, s+, s-]``, the trust box and the joint limits as bounds), solves it with
proxsuite, and makes the step differentiable by the QP's active-set KKT system
(`torchtraj._backward.kkt.solve_dense`, exact at a non-degenerate QP solution): the step's value is the
solver's, its derivative that of the equality-constrained QP on the active set. The replayed
final point equals the solver's to the QP tolerance; its value is replaced by the solver's.

Memory and time grow with the number of iterations (the graph of every step is kept): this
mode is for comparison with the adjoint and as a fallback, not for training at scale.

Legend: Pu problems replayed, F free waypoints, n joints, N = F·n, R rows of a term.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from torchtraj._backward.active_set import row_slots
from torchtraj._backward.kkt import solve_dense
from torchtraj.optim.l1qp import build_l1qp
from torchtraj.optim.qp import BatchQPSolver

__all__ = ["unrolled_traj"]



def _row_jacobian(v: Tensor, batch: Tensor, x: Tensor) -> Tensor:
    """``(R, F·n)`` Jacobian of rows ``v (R,)`` (row i belongs to problem ``batch[i]``) w.r.t. ``x (P, F, n)``,
    with a graph (one reverse pass per row slot, batched over the independent problems)."""
    P = x.shape[0]
    R = v.shape[0]
    if R == 0 or not v.requires_grad:
        return x.new_zeros(R, x[0].numel())
    slot, S = row_slots(batch, P)  # (R,), rows per problem
    seeds = (slot[None, :] == torch.arange(S, device=x.device)[:, None]).to(v.dtype)  # (S, R)
    # one reverse pass per slot (as `active_set.vjp`; `is_grads_batched` vmaps the double-backward
    # graph and fails on some ops, so it is not used)
    parts = [torch.autograd.grad(v, x, s, retain_graph=True, create_graph=True, allow_unused=True)[0] for s in seeds]
    if parts[0] is None:
        return x.new_zeros(R, x[0].numel())
    g = torch.stack(parts)  # (S, P, F, n)
    return g[slot, batch].reshape(R, -1)  # (R, F*n)


def _convexify(problem, terms, x: Tensor):
    """Per kind, lists of (batch, value, jac, coeff, constraint) at ``x (P, F, n)``, with a graph."""
    traj = problem.assemble(x)  # (P, T, n)
    out = {"cost": [], "eq": [], "ineq": []}
    for term in terms:
        rows = term.linearize(traj.detach(), problem)
        if len(rows) == 0:
            continue
        v = term.row_values(traj, problem, rows)  # (R,)
        jac = _row_jacobian(v, rows.batch, x)  # (R, N)
        out[term.kind].append((rows.batch, v, jac, term.coeff, term.constraint))
    return out


def _gather(parts, b: int, x: Tensor, mu: float):
    """Rows of problem ``b``: values (r,), jac (r, N), weights (r,) (coeff, times mu for constraints)."""
    vals, jacs, ws = [], [], []
    for batch, v, jac, coeff, cons in parts:
        sel = batch == b
        vals.append(v[sel])
        jacs.append(jac[sel])
        ws.append(torch.full((int(sel.sum()),), coeff * (mu if cons else 1.0), dtype=x.dtype, device=x.device))
    N = x[0].numel()
    if not vals:
        return x.new_zeros(0), x.new_zeros(0, N), x.new_zeros(0)
    return torch.cat(vals), torch.cat(jacs), torch.cat(ws)


def _step(lin, b: int, x: Tensor, lo: Tensor, hi: Tensor, s: float, mu: float):
    """The torch QP of problem ``b`` (the SCO's own builder, `torchtraj.optim.l1qp`) and its numpy
    `QPProblem`. The SCO pads inequality rows (never active, weight 1), which leaves the solution
    and the objective scale unchanged, so the unrolled QP needs no padding."""
    r, Jc, _ = _gather(lin["cost"], b, x, mu)
    h, A, we = _gather(lin["eq"], b, x, mu)
    g, G, wi = _gather(lin["ineq"], b, x, mu)
    q = build_l1qp(Jc, r, A, h, we, G, g, wi, x[b].reshape(-1), lo, hi, s)
    return (q.H, q.q, q.A, q.b, q.C, q.u, q.lbox, q.ubox), q.to_problem()


def _differentiable_solution(data, z_num: np.ndarray, tol: float) -> Tensor:
    """The QP solution ``(nv,)``: the solver's value, the derivative of its active-set KKT system."""
    H, q, Aq, beq, C, u, lbox, ubox = data
    nv = q.shape[0]
    z = torch.as_tensor(z_num, dtype=q.dtype, device=q.device)
    eye = torch.eye(nv, dtype=q.dtype, device=q.device)
    act_c = (u - C @ z).detach() <= tol  # (ri,)
    act_lo = (z - lbox).detach() <= tol
    act_hi = ((ubox - z).detach() <= tol) & ~act_lo
    rows = torch.cat([Aq, C[act_c], eye[act_lo], eye[act_hi]])  # (M, nv)
    rhs_y = torch.cat([beq, u[act_c], lbox[act_lo], ubox[act_hi]])  # (M,)
    mask = torch.ones(1, rows.shape[0], dtype=torch.bool, device=q.device)
    w, _, _ = solve_dense(H[None], rows[None], mask, -q[None], rhs_y[None])
    return z + (w[0] - w[0].detach())


def _clipped(dx: Tensor, step: tuple, x: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """The step ``dx (N,)`` as the solver took it: a step ``(s, mu, c)`` is the solution of the QP in box
    s clipped to box c and the joint limits at ``x (N,)`` (`SCOSettings.retry_clipped`); ``(s, mu)`` as is."""
    if len(step) < 3:
        return dx
    ub = torch.minimum(hi - x, torch.full_like(x, step[2]))  # (N,), the bounds of `build_l1qp`
    lb = torch.minimum(torch.maximum(lo - x, torch.full_like(x, -step[2])), ub)
    return torch.minimum(torch.maximum(dx, lb), ub)


def unrolled_traj(theta, terms, res, pick: Tensor, settings, use: Tensor) -> Tensor:
    """``(B, T, n)`` the kept trajectories, differentiated through the replayed iterations.

    Args:
        theta: the `Problem` of all P solved problems (built from the input tensors).
        terms, res, settings: the terms, `SCOResult` and `SCOSettings` of the solve.
        pick: (B,) long, the kept problem of each output.
        use: (P,) bool, the problems to differentiate (others get a zero gradient).
    """
    out = res.traj[pick]  # (B, T, n), detached
    # keep the output on the graph even when no problem is differentiated (zero gradient)
    out = out + 0.0 * theta.start[pick].sum()
    idx = torch.nonzero(use).flatten()
    if idx.numel() == 0:
        return out
    sub = theta.select(idx)
    robot = theta.robot
    x = sub.free_part(res.init[idx].to(theta.start)).detach().requires_grad_(True)  # (Pu, F, n), a leaf for the Jacobians
    Pu, F, n = x.shape
    lo = robot.lower.to(x).repeat(F)  # (N,)
    hi = robot.upper.to(x).repeat(F)
    steps = [res.steps[int(i)] for i in idx]
    solver = BatchQPSolver(settings.qp)
    tol = max(100.0 * settings.qp.eps_abs, 1e-9)
    for k in range(max(len(s) for s in steps)):
        alive = [j for j in range(Pu) if len(steps[j]) > k]
        a = torch.tensor(alive, device=x.device)
        xa = x[a]  # (Pa, F, n)
        lin = _convexify(sub.select(a), terms, xa)
        built = [_step(lin, j, xa, lo, hi, steps[alive[j]][k][0], steps[alive[j]][k][1]) for j in range(len(alive))]
        results = solver.solve([qp for _, qp in built], slots=alive)
        new = []
        for j, ((data, _), rq) in enumerate(zip(built, results)):
            z = _differentiable_solution(data, rq.x, tol)
            new.append(xa[j] + _clipped(z[: F * n], steps[alive[j]][k], xa[j].reshape(-1), lo, hi).reshape(F, n))
        x = torch.index_put(x, (a,), torch.stack(new))
    traj = sub.assemble(x)  # (Pu, T, n)
    traj = traj + (res.traj[idx].to(traj) - traj).detach()  # the solver's values, the replay's derivative
    where = torch.full((theta.batch_size,), -1, dtype=torch.long, device=pick.device)
    where[idx] = torch.arange(idx.numel(), device=pick.device)
    rows = where[pick]  # (B,)
    keep = rows >= 0
    if keep.any():
        out = torch.index_put(out, (torch.nonzero(keep).flatten(),), traj[rows[keep]])
    return out
