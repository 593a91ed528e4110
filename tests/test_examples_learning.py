"""Shortened runs of the two learning examples (examples/learn_cost_weights.py, learn_goal_network.py)."""
from __future__ import annotations

import importlib.util
import math
import os

import pytest

EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples")


def _load(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(EXAMPLES, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


pytest.importorskip("matplotlib")


def test_learn_cost_weights_short(tmp_path):
    out = tmp_path / "weights.png"
    r = _load("learn_cost_weights").main(steps=10, batch=8, n_steps=10, out=str(out))
    assert out.exists() and all(math.isfinite(v) for v in r["losses"])
    # measured: 4.57e-3 -> 2.63e-3 in 10 steps (the full run: 6e-10 after 150)
    assert r["losses"][-1] < 0.7 * r["losses"][0]  # gradient descent through the planner makes progress
    assert 0.025 < r["margin"] < 0.06  # the safety distance moves from 2 cm toward the hidden 6 cm


def test_learn_goal_network_gradient_is_a_descent_direction(tmp_path):
    """One small step along the planner's gradient lowers the task loss of the same batch (the
    end-to-end gradient through the planner points downhill), and the example runs."""
    torch = pytest.importorskip("torch")
    ex = _load("learn_goal_network")
    robot = ex.torchtraj.robots.panda().to(torch.float64)
    planner = ex.make_planner(robot, n_steps=8)
    world = ex.torchtraj.World.from_obstacles([{"kind": "sphere", "size": [0.08], "position": ex.OBSTACLE}],
                                              dtype=torch.float64)
    center = robot.link_poses(torch.tensor(ex.NOMINAL_GOAL, dtype=torch.float64))[robot.link_index("panda_hand"), :3, 3]
    net = ex.GoalNet(center)
    targets = ex.sample_targets(robot, 4, torch.Generator().manual_seed(3))
    start = torch.tensor([ex.START] * 4, dtype=torch.float64)

    def batch_loss():
        res = planner(start, net(targets), world)
        return ex.task_loss(robot, res.traj, targets)[0].mean(), res

    loss, res = batch_loss()
    net.zero_grad()
    loss.backward()
    # computed for every problem: the example differentiates at TrajOpt's stopping point
    # (newton_polish=False, its module doc), APPROXIMATE where that is not a KKT point to KKT_TOL
    computed = [int(c) for c in ex.COMPUTED]
    assert all(int(g) in computed for g in res.backward_status), res.backward_status
    grads = [p.grad.clone() for p in net.parameters()]
    g2 = sum(float((g * g).sum()) for g in grads)
    assert g2 > 0 and all(torch.isfinite(g).all() for g in grads)
    lr = 1e-3 / g2 ** 0.5  # a step of 1e-3 in parameter norm
    with torch.no_grad():
        for p, g in zip(net.parameters(), grads):
            p -= lr * g
        after, _ = batch_loss()
    # first order: the loss drops by about lr * |g|^2
    assert float(after) < float(loss) - 0.5 * lr * g2, (float(loss), float(after), lr * g2)
    r = ex.main(steps=2, batch=4, n_steps=8, n_test=4, out=str(tmp_path / "goal.png"))
    assert (tmp_path / "goal.png").exists() and all(math.isfinite(v) for v in r["losses"])
