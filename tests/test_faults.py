"""Fault injection: proxsuite (and its fallbacks) forced to fail for one problem of a batch."""
from __future__ import annotations

import torch

import torchtraj.optim.sco as sco_module
from tests.helpers.problems import make_robot, sphere_obstacle_problem
from torchtraj import Planner, Status, World
from torchtraj.optim.qp import BatchQPSolver, QPStatus
from torchtraj.optim.qp.problem import unsolved

FAILING_SLOT = 1


def _batch(robot):
    start, goal, world = sphere_obstacle_problem(robot)
    start, goal = start.repeat(3, 1), goal.repeat(3, 1)
    goal[:, 0] = torch.tensor([1.2, 1.0, 0.8], dtype=start.dtype)
    return start, goal, World.stack([world] * 3)


def test_a_failing_qp_solver_fails_one_problem_and_leaves_the_others(monkeypatch):
    robot = make_robot("panda")
    start, goal, world = _batch(robot)
    planner = Planner(robot, n_steps=8, search="converge")
    with torch.no_grad():
        clean = planner(start, goal, world)

    real_solve = BatchQPSolver.solve
    calls = {"proxsuite": 0, "fallback": 0}

    def failing_solve(self, problems, slots=None):
        results = real_solve(self, problems, slots=slots)
        for i, slot in enumerate(slots if slots is not None else range(len(problems))):
            if slot == FAILING_SLOT:
                calls["proxsuite"] += 1
                results[i] = unsolved(problems[i], QPStatus.FAILED, "injected")
        return results

    def failing_fallback(problem, solver, **opts):
        calls["fallback"] += 1
        return unsolved(problem, QPStatus.FAILED, "injected")

    monkeypatch.setattr(BatchQPSolver, "solve", failing_solve)
    monkeypatch.setattr(sco_module, "solve_qpsolvers", failing_fallback)
    with torch.no_grad():
        faulty = planner(start, goal, world)  # no exception for the batch
    assert calls["proxsuite"] >= 2 and calls["fallback"] >= 1  # warm, cold retry, then the fallback
    assert faulty.status[FAILING_SLOT] == int(Status.QP_FAILED) and not faulty.success[FAILING_SLOT]
    assert torch.isfinite(faulty.traj).all()
    others = [i for i in range(3) if i != FAILING_SLOT]
    assert torch.equal(faulty.status[others], clean.status[others])
    assert torch.allclose(faulty.traj[others], clean.traj[others], atol=1e-5)
