"""The planner's search over starts: rows of starts per problem, the race, refills, the kept start.

A call of `torchtraj.Planner` plans each of its B problems from several initial trajectories
(starts) at once. This module holds the mechanism, with the planner's choices passed in:

- `StartRows`: the layout. R rows per problem (batch first: row ``b * R + k`` is the k-th row of
  problem b); its K first starts run at once, its R - K spare rows wait (`Status.WAITING`) for
  the problem's first refill; which seed of its problem each row runs, and how many seeds each
  problem used (at most ``max_starts``).
- `StartRows.refill`: new seeds for the stopped starts of unsolved problems (the SCO calls it).
- `run_search`: the SCO over all rows (`SCOSolver.solve`: a racing call stops a problem's other
  starts once one passes the exact check), then per problem its best start, and one exact check
  of an unsolved problem's best start that was never checked (the sphere model is conservative).

Which seed a row gets (straight line, via points, the roadmap's path) is the caller's
`seed_paths`; the acceptance test is the caller's `check`.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from torchtraj.optim.problem import Problem
from torchtraj.optim.sco import SCOResult, SCOSolver, Status

__all__ = ["StartRows", "SearchOutcome", "run_search"]


@dataclass
class StartRows:
    """The start rows of a search: R per problem, of B problems (row ``b * R + k``).

    Attributes:
        B: problems.
        K: first starts per problem (rows 0..K-1 of each problem, run from the start).
        R: rows per problem (R - K spare rows, filled at the problem's first refill).
        max_starts: seeds a problem may use in all.
        seed_of: (B*R,) which seed of its problem each row runs (-1: a spare row never filled).
        attempt: (B*R,) how many times each row was refilled (a row's verdicts are cached per attempt).
        used: (B,) seeds used per problem.
        patient: seed indices whose starts keep the halving rule only (no stall stop).
        hold: seed indices a problem is given only once none of its other rows runs (a costly
            seed, e.g. the roadmap's path, is not paid for while a start may still pass).
    """

    B: int
    K: int
    R: int
    max_starts: int
    seed_of: list
    attempt: list
    used: list
    patient: frozenset = frozenset()
    hold: frozenset = frozenset()

    @classmethod
    def layout(cls, B: int, K: int, max_starts: int, width: int, racing: bool, patient=(), hold=()) -> StartRows:
        """R = min(max(K, width), max_starts) rows per problem for a racing call, else K: a
        problem's width is its own, whatever its batch-mates do."""
        R = min(max(K, width), max_starts) if racing else K
        return cls(B=B, K=K, R=R, max_starts=max_starts, seed_of=[k if k < K else -1 for k in range(R)] * B,
                   attempt=[0] * (B * R), used=[K] * B, patient=frozenset(patient), hold=frozenset(hold))

    def problem_of(self, device=None) -> Tensor:
        """(B*R,) long: the problem of each row."""
        return torch.arange(self.B, device=device).repeat_interleave(self.R)

    def inits(self, first: Tensor) -> Tensor:
        """(B*R, T, n) initial trajectories of the rows from ``first (B, K, T, n)``: the spare rows
        hold a copy of the first start until a refill replaces it (never run before)."""
        B, K, T, n = first.shape
        return torch.cat([first, first[:, :1].expand(B, self.R - K, -1, -1)], 1).reshape(B * self.R, T, n)

    def statuses(self, status0: Tensor) -> Tensor:
        """(B*R,) initial statuses of the rows from the problems' ``status0 (B,)``: spare rows of
        RUNNING problems wait (`Status.WAITING`)."""
        status_rows = status0[self.problem_of()]
        spare = torch.tensor([k >= self.K for k in range(self.R)] * self.B) & (status_rows == int(Status.RUNNING))
        status_rows[spare] = int(Status.WAITING)
        return status_rows

    def refill(self, rows: list, seed_paths: Callable[[list, list], Tensor], timings: dict) -> dict:
        """New seeds for the stopped starts of unsolved problems, within max_starts. A problem's
        spare rows are filled at its first refill (the first time one of its starts stopped
        without a valid point), all at once.

        Args:
            rows: the stopped rows offered by the SCO.
            seed_paths: ``(rows, js) -> (P, T, n)``, seed js[i] for row rows[i].
            timings: ``timings["seeds"]`` gets the time of the seeds.

        Returns:
            {row: (trajectory (T, n), stall_stop)} for the refilled rows (`SCOSolver.solve`'s refill).
        """
        R, seed_of, used = self.R, self.seed_of, self.used
        need = {i // R for i in rows if seed_of[i] >= 0}  # problems with a stopped start
        if self.hold:  # a held seed waits while another row of its problem runs (a row not offered)
            offered = set(rows)
            busy = {b for b in need if any(r not in offered and seed_of[r] >= 0 for r in range(b * R, (b + 1) * R))}
        give = []
        for i in rows:  # the j-th seed of a problem is drawn with salt j: independent of the batch
            if self.hold and used[i // R] in self.hold and i // R in busy:
                continue
            if (seed_of[i] >= 0 or i // R in need) and used[i // R] < self.max_starts:
                used[i // R] += 1
                seed_of[i] = used[i // R] - 1
                self.attempt[i] += 1
                give.append(i)
        if not give:
            return {}
        t0 = time.perf_counter()
        trajs = seed_paths(give, [seed_of[i] for i in give])  # (P, T, n)
        timings["seeds"] += time.perf_counter() - t0
        return {i: (trajs[j], seed_of[i] not in self.patient) for j, i in enumerate(give)}

    def best(self, res: SCOResult) -> list:
        """(B,) the kept row of each problem: valid first, then converged, then lowest merit (a
        spare row no refill used holds no start of its own)."""
        valid, status, merit = res.valid.cpu(), res.status.cpu(), res.merit.cpu()
        keys = [(self.seed_of[i] < 0, not bool(valid[i]), int(status[i]) != int(Status.CONVERGED), float(merit[i]))
                for i in range(self.B * self.R)]
        return [min(range(b * self.R, (b + 1) * self.R), key=keys.__getitem__) for b in range(self.B)]


@dataclass
class SearchOutcome:
    """What `run_search` returns.

    Attributes:
        res: the SCO's result over all B*R rows.
        best: (B,) the kept row of each problem.
        t_sco: seconds in the SCO.
        t_late: seconds in the late exact checks.
    """

    res: SCOResult
    best: list
    t_sco: float
    t_late: float


def run_search(solver: SCOSolver, rows_problem: Problem, terms: list, inits: Tensor, status_rows: Tensor,
               layout: StartRows, check: Callable[[Tensor, Tensor], Tensor], cache: dict, racing: bool,
               seed_paths: Callable[[list, list], Tensor], timings: dict, plannable: list) -> SearchOutcome:
    """Run the SCO over the rows of starts and pick each problem's start.

    Args:
        solver: the SCO (its settings are the call's).
        rows_problem: the B*R rows' problems (`Problem.select` of the problem of each row).
        terms: cost and constraint terms.
        inits: (B*R, T, n) initial trajectories (`StartRows.inits`).
        status_rows: (B*R,) initial statuses (`StartRows.statuses`).
        layout: the rows (refilled in place).
        check: the exact acceptance test ``(rows, traj) -> (P,) bool``; it fills `cache`.
        cache: {(row, attempt): verdict} of every check.
        racing: a racing call (first valid point stops a problem's starts) or a converging one.
        seed_paths: ``(rows, js) -> (P, T, n)``, the refills' seeds.
        timings: the call's timings (terms, qp_build, qp, check, seeds, sco_steps are added to).
        plannable: (B,) bool per problem, start and goal valid: only those get the late check.

    Returns:
        a `SearchOutcome`.
    """
    B, R, K = layout.B, layout.R, layout.K
    t0 = time.perf_counter()
    res = solver.solve(rows_problem, terms, inits, status=status_rows, group=layout.problem_of(inits.device),
                       check=check if racing else None, final=False,
                       refill=(lambda rows: layout.refill(rows, seed_paths, timings)) if layout.max_starts > K else None,
                       check_stopped=racing)
    t_sco = time.perf_counter() - t0
    for key in ("terms", "qp_build", "qp", "check"):
        timings[key] += res.timings[key]
    timings["sco_steps"] = res.timings["steps"]
    best = layout.best(res)
    # an unsolved problem's best start may still be valid exactly although the sphere model
    # says otherwise (the model is conservative): one exact check of it
    valid = res.valid.cpu()
    late = [b for b in range(B) if not bool(valid[best[b]]) and (best[b], layout.attempt[best[b]]) not in cache
            and plannable[b]]
    t_late = 0.0
    if late:
        t0 = time.perf_counter()
        rows_l = torch.tensor([best[b] for b in late], device=inits.device)
        check(rows_l, res.traj[rows_l])
        t_late = time.perf_counter() - t0
    return SearchOutcome(res=res, best=best, t_sco=t_sco, t_late=t_late)
