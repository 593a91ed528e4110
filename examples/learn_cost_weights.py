"""Inverse optimal control through the planner: recover hidden cost weights and a safety distance.

    python examples/learn_cost_weights.py [--steps 150] [--batch 8]

Demonstrations come from a planner with hidden per-joint smoothness weights and a hidden safety
distance (the margin of a clearance constraint between three points of the arm and a spherical
obstacle, written as a `UserTerm` with a learnable margin). A second planner, started from equal
weights and a 2 cm margin, fits the demonstrations by gradient descent on the mean squared
trajectory error, with gradients from ``backward="adjoint"`` (one KKT solve at each solution).

The optimum of a constrained problem does not change when all cost weights are scaled together,
so the weights are recovered up to scale: both the hidden and the learned log-weights are kept at
mean 0. Prints the loss and the recovered values; writes examples/results/learn_cost_weights.png.
"""
from __future__ import annotations

import argparse
import math
import os
import time

import torch
from torch import nn

import torchtraj
from torchtraj._backward.adjoint import GradientStatus
from torchtraj.optim.qp import QPSettings
from torchtraj.optim.sco import SCOSettings

START = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
GOAL = [1.2, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
OBSTACLE = [0.42, 0.29, 0.38]
RADIUS = 0.08
HIDDEN_WEIGHTS = [3.0, 1.0, 0.5, 2.0, 1.0, 0.3, 1.0]
HIDDEN_MARGIN = 0.06


class Clearance(nn.Module):
    """Clearance of arm points from one sphere obstacle per problem: ``R + d - |p_k(q_t) - o| <= 0``.

    The margin ``d`` is learnable (kept as a log); the world is read from the problem.
    """

    def __init__(self, robot, margin: float, links=("panda_link5", "panda_link7", "panda_hand")):
        super().__init__()
        self.log_margin = nn.Parameter(torch.tensor(math.log(margin), dtype=torch.float64))
        self.links = [robot.link_index(name) for name in links]

    @property
    def margin(self) -> torch.Tensor:
        return self.log_margin.exp()

    def forward(self, traj: torch.Tensor, problem) -> torch.Tensor:
        p = problem.robot.link_poses(traj[:, 1:-1])[:, :, self.links, :3, 3]  # (B, T-2, K, 3)
        o = problem.world.position[:, 0][:, None, None, :]  # (B, 1, 1, 3)
        r = problem.world.size[:, 0, 0][:, None, None]  # (B, 1, 1)
        return (r + self.margin - (p - o).norm(dim=-1)).reshape(traj.shape[0], -1)  # (B, (T-2)K)


def make_planner(robot, weights, margin: float, n_steps: int) -> torchtraj.Planner:
    clearance = Clearance(robot, margin)
    term = torchtraj.UserTerm(clearance, kind="ineq", modules={"clearance": clearance})
    settings = SCOSettings(min_approx_improve=1e-7, cnt_tolerance=1e-6, initial_merit_coeff=1.0,
                           qp=QPSettings(backend="dense", eps_abs=1e-10, num_threads=1))
    planner = torchtraj.Planner(robot, n_steps=n_steps, collision=None, velocity_weight=weights, terms=[term],
                                settings=settings, learn_weights=True, search="converge")
    # search="converge": demonstrations are optima of the hidden cost (also under no_grad)
    planner.clearance = clearance
    return planner


def make_problems(batch: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    start = torch.tensor([START] * batch, dtype=torch.float64) + 0.1 * torch.randn(batch, 7, generator=g, dtype=torch.float64)
    goal = torch.tensor([GOAL] * batch, dtype=torch.float64) + 0.1 * torch.randn(batch, 7, generator=g, dtype=torch.float64)
    worlds = []
    for _ in range(batch):
        pos = torch.tensor(OBSTACLE, dtype=torch.float64) + 0.03 * torch.randn(3, generator=g, dtype=torch.float64)
        worlds.append(torchtraj.World.from_obstacles([{"kind": "sphere", "size": [RADIUS], "position": pos.tolist()}],
                                                     dtype=torch.float64))
    return start, goal, torchtraj.World.stack(worlds)


def normalized(log_w: torch.Tensor) -> torch.Tensor:
    return (log_w - log_w.mean()).exp()


def main(steps: int = 150, batch: int = 8, n_steps: int = 10, lr: float = 0.05, out: str | None = None) -> dict:
    robot = torchtraj.robots.panda().to(torch.float64)
    hidden = normalized(torch.tensor(HIDDEN_WEIGHTS, dtype=torch.float64).log())
    start, goal, world = make_problems(batch)
    with torch.no_grad():
        demo = make_planner(robot, hidden, HIDDEN_MARGIN, n_steps)(start, goal, world)
    print(f"demonstrations: {batch} problems, {int((demo.status == 0).sum())} converged")
    learner = make_planner(robot, 1.0, 0.02, n_steps)
    log_w = learner.smoothness[0].log_weight
    opt = torch.optim.Adam([log_w, learner.clearance.log_margin], lr=lr)
    losses, margins, t0 = [], [], time.perf_counter()
    for step in range(steps):
        opt.zero_grad()
        res = learner(start, goal, world)
        ok = res.gradient == int(GradientStatus.OK)
        loss = ((res.traj - demo.traj) ** 2).sum((1, 2)).mean()
        loss.backward()
        opt.step()
        with torch.no_grad():
            log_w -= log_w.mean()  # the gauge: weights only matter up to scale
        losses.append(float(loss.detach()))
        margins.append(float(learner.clearance.margin.detach()))
        if step % 5 == 0 or step == steps - 1:
            print(f"step {step:3d} loss {losses[-1]:.3e} margin {margins[-1] * 100:.2f} cm "
                  f"(hidden {HIDDEN_MARGIN * 100:.1f}) weights {[round(v, 2) for v in normalized(log_w.detach()).tolist()]} "
                  f"gradient ok {int(ok.sum())}/{batch}", flush=True)
    wall = time.perf_counter() - t0
    learned = normalized(log_w.detach())
    print(f"hidden weights  {[round(v, 3) for v in hidden.tolist()]}")
    print(f"learned weights {[round(v, 3) for v in learned.tolist()]}")
    print(f"margin: hidden {HIDDEN_MARGIN:.4f} m, learned {margins[-1]:.4f} m; {wall:.0f} s for {steps} steps")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    axes[0].semilogy(losses)
    axes[0].set(title="trajectory error (mean over problems)", xlabel="gradient step", ylabel="loss")
    x = torch.arange(robot.n)
    axes[1].bar(x - 0.2, hidden.numpy(), 0.4, label="hidden")
    axes[1].bar(x + 0.2, learned.numpy(), 0.4, label="learned")
    axes[1].set(title="per-joint velocity weights (geometric mean 1)", xlabel="joint", xticks=x.tolist())
    axes[1].legend()
    axes[2].plot([m * 100 for m in margins], label="learned")
    axes[2].axhline(HIDDEN_MARGIN * 100, color="k", ls="--", label="hidden")
    axes[2].set(title="safety distance", xlabel="gradient step", ylabel="cm")
    axes[2].legend()
    fig.tight_layout()
    out = out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "learn_cost_weights.png")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    print(f"wrote {out}")
    return {"losses": losses, "hidden": hidden, "learned": learned, "margin": margins[-1], "plot": out, "wall": wall}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--n-steps", type=int, default=10)
    a = ap.parse_args()
    main(steps=a.steps, batch=a.batch, n_steps=a.n_steps)
