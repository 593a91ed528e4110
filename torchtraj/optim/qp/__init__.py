"""Batched convex QP layer of the SCO loop (proxsuite, warm-started; qpsolvers to compare).

Data types and sign conventions: `torchtraj.optim.qp.problem`; the exact presolve every proxsuite
solve goes through (`presolve`, `Reduction`): `torchtraj.optim.qp.presolve`; the proxsuite
driver: `torchtraj.optim.qp.proxsuite_batch`; Clarabel direct: `torchtraj.optim.qp.clarabel_backend`;
other solvers through qpsolvers: `torchtraj.optim.qp.qpsolvers_backend`.
"""
from torchtraj.optim.qp.clarabel_backend import solve_clarabel
from torchtraj.optim.qp.problem import PROXSUITE_INF, QPProblem, QPResult, QPSettings, QPStatus, kkt_residual
from torchtraj.optim.qp.proxsuite_batch import BatchQPSolver
from torchtraj.optim.qp.qpsolvers_backend import available_solvers, settings_options, solve_qpsolvers

__all__ = [
    # problem and result types
    "QPProblem",
    "QPResult",
    "QPSettings",
    "QPStatus",
    "PROXSUITE_INF",
    "kkt_residual",
    # solvers
    "BatchQPSolver",
    "solve_qpsolvers",
    "solve_clarabel",
    "available_solvers",
    "settings_options",
]
