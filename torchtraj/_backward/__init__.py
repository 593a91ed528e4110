"""Stage 4 (private), the backward pass: active set at the solution, KKT / costate solves, the
autograd Function of the planner, the unrolled alternative and the gradient checker.

Public through `torchtraj` only: `AdjointSettings`, `GradientStatus`, `check_gradients`,
`GradCheckResult`. Imports the stages below (kinematics, collision, optim).
"""
