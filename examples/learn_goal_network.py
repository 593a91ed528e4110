"""Train a goal network end to end through the planner.

    python examples/learn_goal_network.py [--steps 30] [--batch 8] [--lr 3e-3]

A small MLP maps an observation (a target position for the hand, plus 1 cm of noise) to the
planner's joint goal. The planner (spheres collision, a sphere obstacle between the start and the
targets) plans from a fixed start to that goal, and the task loss is computed on the planned
trajectory: the hand's distance to the target at the end, plus the joint-space path energy
``Σ_t |q_{t+1} - q_t|²`` of the collision-free path. The gradient of the path term with respect to
the goal goes through the planner by ``backward="adjoint"`` (the path bends around the obstacle
differently for each goal); the reach term through the goal waypoint.

Prints the training loss and the test loss (fixed targets) of the untrained and trained network;
writes examples/results/learn_goal_network.png.

Two settings make it train in a few minutes (`make_planner`, ``lr``):

- the gradient is taken where TrajOpt's own loop stops (``newton_polish=False``). On this scene the
  default polish cannot make the solutions KKT points to round-off. TrajOpt's loop stops far from
  stationary (|∇ₓLag| 0.1, although the merit falls along -∇ₓLag for steps up to 1e-2: its QP
  holds the curved collision rows linearized, and the ℓ1 weight coeff·mu = 200 rejects the steps
  that slide along them); Newton from there reaches a KKT point of the SCO's active set (residual
  4e-14) centimetres away, through the ball (29 rows violated, some by 7 mm that were 1.7 cm
  clear), and the corrected active sets keep changing (adjacent sub-segment rows of the hand
  converge onto one shared point). The
  tight continuation (``newton_polish="refine"``) runs 133 more iterations and ends at the same
  residual. That cost 98% of a differentiated call (measured: 150 s forward for 8 solves against
  1.9 s; 35 s for one; every gradient status APPROXIMATE either way). Continued from a penalty
  of 3 max |λ| / coeff first (the default since, `torchtraj._backward.continuation`), two targets
  of the scene (``sample_targets`` from seed 0) still end APPROXIMATE (residuals 0.097 and 0.059;
  64 s forward for the two under load 7). The gradient
  at the SCO's point (also APPROXIMATE: KKT residual 0.06 to 0.1) agrees with central differences
  of warm-started re-solves (eps 1e-4) along the gradient to 1e-4 to 2e-3 relative: enough for
  gradient descent.
- Adam at ``lr`` 3e-3. Adam's first steps move every parameter by about ``lr`` whatever its
  gradient; at 1e-2 the first step took the training loss from 0.16 to 1.69 (the test loss rose
  from 0.26 to 0.52 over the first 4 steps), although the gradient was right (above).
"""
from __future__ import annotations

import argparse
import os
import time

import torch
from torch import nn

import torchtraj
from torchtraj._backward.adjoint import COMPUTED

START = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
NOMINAL_GOAL = [1.2, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
OBSTACLE = [0.40, 0.30, 0.40]
PATH_WEIGHT = 0.1


class GoalNet(nn.Module):
    """observation (B, 3) -> joint goal (B, 7) = nominal + 0.5 tanh(MLP(observation))."""

    def __init__(self, center: torch.Tensor, hidden: int = 32, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.mlp = nn.Sequential(nn.Linear(3, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                 nn.Linear(hidden, 7)).double()
        with torch.no_grad():
            for i, p in enumerate(self.mlp.parameters()):
                scale = 0.01 if i >= 4 else 0.5  # the untrained network: close to the nominal goal
                p.copy_(scale * torch.randn(p.shape, generator=g, dtype=torch.float64))
        self.register_buffer("center", center)
        self.register_buffer("nominal", torch.tensor(NOMINAL_GOAL, dtype=torch.float64))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.nominal + 0.5 * torch.tanh(self.mlp((obs - self.center) / 0.1))


def sample_targets(robot, batch: int, g: torch.Generator) -> torch.Tensor:
    """(B, 3) hand targets in a 10 cm box around the hand at the nominal goal."""
    hand = robot.link_poses(torch.tensor(NOMINAL_GOAL, dtype=torch.float64))[robot.link_index("panda_hand"), :3, 3]
    return hand + 0.1 * (torch.rand(batch, 3, generator=g, dtype=torch.float64) - 0.5)


def task_loss(robot, traj: torch.Tensor, target: torch.Tensor):
    """(B,) reach error² (m², scaled by 100) + PATH_WEIGHT · path energy; and the reach error (B,) in m."""
    hand = robot.link_poses(traj[:, -1])[:, robot.link_index("panda_hand"), :3, 3]  # (B, 3)
    reach = (hand - target).norm(dim=-1)
    energy = ((traj[:, 1:] - traj[:, :-1]) ** 2).sum((1, 2))
    return 100 * reach ** 2 + PATH_WEIGHT * energy, reach


def evaluate(robot, planner, net, targets, obs, start, world):
    with torch.no_grad():
        res = planner(start, net(obs), world)
        loss, reach = task_loss(robot, res.traj, targets)
    return float(loss.mean()), float(reach.mean()), float(res.success.double().mean())


def make_planner(robot, n_steps: int) -> torchtraj.Planner:
    """The example's planner: spheres collision, 2 cm safety distance; ``search="converge"``
    (evaluation under no_grad solves the same way as training: one start to TrajOpt's
    convergence) and the gradient at the SCO's point (``newton_polish=False``: module doc)."""
    return torchtraj.Planner(robot, n_steps=n_steps, collision="spheres", d_safe=0.02, search="converge",
                             newton_polish=False)


def main(steps: int = 30, batch: int = 8, n_steps: int = 10, lr: float = 3e-3, out: str | None = None,
         n_test: int = 32) -> dict:
    robot = torchtraj.robots.panda().to(torch.float64)
    planner = make_planner(robot, n_steps)
    world1 = torchtraj.World.from_obstacles([{"kind": "sphere", "size": [0.08], "position": OBSTACLE}], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    center = robot.link_poses(torch.tensor(NOMINAL_GOAL, dtype=torch.float64))[robot.link_index("panda_hand"), :3, 3]
    net = GoalNet(center)
    # a fixed test set
    test_targets = sample_targets(robot, n_test, torch.Generator().manual_seed(1))
    test_obs = test_targets + 0.01 * torch.randn(test_targets.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    start_test = torch.tensor([START] * n_test, dtype=torch.float64)
    before = evaluate(robot, planner, net, test_targets, test_obs, start_test, world1)
    print(f"untrained: test loss {before[0]:.4f}, mean reach error {before[1] * 100:.1f} cm, success {before[2]:.2f}")
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    start = torch.tensor([START] * batch, dtype=torch.float64)
    losses, t0 = [], time.perf_counter()
    for step in range(steps):
        targets = sample_targets(robot, batch, g)
        obs = targets + 0.01 * torch.randn(targets.shape, generator=g, dtype=torch.float64)
        res = planner(start, net(obs), world1)
        loss, reach = task_loss(robot, res.traj, targets)
        loss = loss.mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if step % 10 == 0 or step == steps - 1:
            ok = int(torch.isin(res.backward_status, torch.tensor([int(c) for c in COMPUTED])).sum())
            print(f"step {step:3d} loss {losses[-1]:.4f} reach {float(reach.detach().mean()) * 100:.1f} cm "
                  f"gradient computed for {ok}/{batch}", flush=True)
    wall = time.perf_counter() - t0
    after = evaluate(robot, planner, net, test_targets, test_obs, start_test, world1)
    print(f"trained:   test loss {after[0]:.4f}, mean reach error {after[1] * 100:.1f} cm, success {after[2]:.2f} "
          f"({wall:.0f} s for {steps} steps)")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 4))
    ax0.semilogy(losses)
    ax0.set(title="training loss (reach² + path energy)", xlabel="gradient step", ylabel="loss")
    labels = ["test loss", "reach error (cm)"]
    ax1.bar([0 - 0.2, 1 - 0.2], [before[0], before[1] * 100], 0.4, label="untrained")
    ax1.bar([0 + 0.2, 1 + 0.2], [after[0], after[1] * 100], 0.4, label="trained")
    ax1.set(xticks=[0, 1], xticklabels=labels, title=f"{n_test} fixed test targets")
    ax1.legend()
    fig.tight_layout()
    out = out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "learn_goal_network.png")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    print(f"wrote {out}")
    return {"losses": losses, "before": before, "after": after, "plot": out, "wall": wall}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--n-steps", type=int, default=10)
    ap.add_argument("--lr", type=float, default=3e-3)
    a = ap.parse_args()
    main(steps=a.steps, batch=a.batch, n_steps=a.n_steps, lr=a.lr)
