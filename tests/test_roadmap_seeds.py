"""The roadmap's tool point and approach chains (`torchtraj.optim.roadmap`): a tool point between
the fingers on every bundled robot, its Jacobian, the goal chain backing the hand out along its
approach axis, the start chain reaching the goal chain's far end, and a narrow-passage problem
(MBM Fetch bookshelf_small) whose path the roadmap finds only with the chains."""
import warnings

import pytest
import torch

import torchtraj
from torchtraj import World, make_collision_model
from torchtraj.optim import roadmap as rm
from torchtraj.optim.problem import Problem


def _robot(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return getattr(torchtraj.robots, name)().to(torch.float64)


def _mbm_problem(robot, family, keep):
    """A float64 MBM problem batch of ``robot`` (a bundled name's Robot) for the family's problems
    ``keep`` picks (a predicate of the problem list), as the roadmap gets it: (problem, model)."""
    from torchtraj.data.mbm import load_mbm_problems, stack_problems

    probs = keep(load_mbm_problems(family, joint_names=robot.joint_names, robot=robot.name,
                                   dtype=torch.float64))
    world, s, g = stack_problems(probs)
    return Problem(robot, s, g, None, world, 12), make_collision_model(robot, "spheres")


@pytest.mark.parametrize("name, link, between", [
    ("panda", "panda_grasptarget", None),
    ("ur5", "wrist_3_link", ("robotiq_85_left_finger_tip_link", "robotiq_85_right_finger_tip_link")),
    ("fetch", "wrist_roll_link", ("l_gripper_finger_link", "r_gripper_finger_link")),
])
def test_tool_point_is_the_hands_far_end_between_its_fingers(name, link, between):
    """One farthest leaf of the end group (the Panda's TCP frame) is the tool point itself; two
    mirror-image fingers give the point halfway between them (the last link, `tip_link`, was a
    finger on the UR5 and the Fetch)."""
    robot = _robot(name)
    li, p = rm.tool_point(robot)
    assert robot.link_names[li] == link
    q = robot.random_configurations(4, torch.Generator().manual_seed(1))
    tip = rm._tool_positions(robot, q, (li, p))  # (4, 3)
    if between is None:
        assert p is None
        return
    poses = robot.link_poses(q)
    f0, f1 = (poses[:, robot.link_index(k), :3, 3] for k in between)
    torch.testing.assert_close(tip, (f0 + f1) / 2, atol=1e-3, rtol=0)
    assert robot.link_names[rm.tip_link(robot)] in between  # the old rule: one finger, off the centre


@pytest.mark.parametrize("name", ["ur5", "fetch"])
def test_tool_frame_jacobian_matches_finite_differences(name):
    robot = _robot(name)
    tool = rm.tool_point(robot)
    q = robot.random_configurations(3, torch.Generator().manual_seed(2))
    p, R, J = rm._tool_frame(robot, q, tool)
    torch.testing.assert_close(p, rm._tool_positions(robot, q, tool))
    eps = 1e-6
    for k in range(robot.n):
        dq = torch.zeros(robot.n, dtype=q.dtype)
        dq[k] = eps
        fd = (rm._tool_positions(robot, q + dq, tool) - rm._tool_positions(robot, q - dq, tool)) / (2 * eps)
        torch.testing.assert_close(J[:, :3, k], fd, atol=1e-7, rtol=0)
        Rp, Rm = rm._tool_frame(robot, q + dq, tool)[1], rm._tool_frame(robot, q - dq, tool)[1]
        W = (Rp - Rm) / (2 * eps) @ R.transpose(-1, -2)  # skew(omega)
        torch.testing.assert_close(J[:, 3:, k], torch.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1), atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", ["panda", "fetch"])
def test_goal_chain_backs_the_hand_out_along_its_approach_axis(name):
    """In free space: step t of the goal chain has the tool point at p_goal - (t + 1) h a (a: the
    goal's approach axis) and the hand's orientation held about the axes normal to a; the start
    chain ends at the goal chain's far end."""
    robot = _robot(name)
    tool = rm.tool_point(robot)
    lo, hi = robot.lower, robot.upper
    g = torch.Generator().manual_seed(3)
    start = lo + (hi - lo) * (0.35 + 0.3 * torch.rand(2, robot.n, generator=g, dtype=torch.float64))
    goal = lo + (hi - lo) * (0.35 + 0.3 * torch.rand(2, robot.n, generator=g, dtype=torch.float64))
    world = World.empty(2, dtype=robot.dtype)
    check = rm._StateChecker(make_collision_model(robot, "spheres"), world, -0.01, -1.0)  # no pairs: no repair moves
    S, h = 8, 0.02
    chain = rm.approach_nodes(robot, start, goal, S, h, 0.3, tool, check)
    assert chain.shape == (2, 2 * S, robot.n)
    a = rm._approach_axis(robot, goal, tool)  # (2, 3)
    p_goal, R_goal, _ = rm._tool_frame(robot, goal, tool)
    p, R, _ = rm._tool_frame(robot, chain[:, S:], tool)  # (2, S, 3), (2, S, 3, 3)
    d = p - p_goal[:, None]  # (2, S, 3)
    along = -(d * a[:, None]).sum(-1)  # (2, S) the way backwards along a
    perp = (d + along[..., None] * a[:, None]).norm(dim=-1)
    # a damped least-squares step lags near poorly conditioned poses (each step corrects the lag)
    assert (along.diff(dim=1) > 0).all() and (along[:, -1] > 0.85 * S * h).all(), along
    assert (perp < 0.15 * S * h).all(), perp
    axis_now = R @ (R_goal.transpose(-1, -2) @ a[..., None])[:, None]  # the goal's approach axis carried along
    assert (axis_now[..., 0] - a[:, None]).norm(dim=-1).max() < 2e-2
    torch.testing.assert_close(chain[:, S - 1], chain[:, -1])  # the start chain reaches the far end
    assert (chain >= lo - 1e-12).all() and (chain <= hi + 1e-12).all()


def test_approach_chains_find_a_path_into_a_narrow_shelf():
    """MBM Fetch bookshelf_small/0001: the goal grasps an object inside a shelf. The roadmap with
    its defaults finds a path on the sphere model only with the approach chains (without them:
    none, the pocket of the goal is not reached)."""
    problem, model = _mbm_problem(_robot("fetch"), "bookshelf_small", lambda ps: [p for p in ps if p.index == 1])
    with_chains = rm.roadmap_paths(problem, model, seed=0, salt=2)
    without = rm.roadmap_paths(problem, model, seed=0, salt=2, settings=rm.RoadmapSettings(approach_steps=0))
    assert bool(with_chains.found[0]) and not bool(without.found[0])
    free = rm.free_states(model, problem.world, with_chains.traj, -0.01, -0.02)
    assert free.all()  # the waypoints of the path are free on the model


def test_approach_settings_are_checked():
    with pytest.raises(ValueError, match="approach_steps"):
        rm.RoadmapSettings(approach_steps=-1)
    with pytest.raises(ValueError, match="approach_step"):
        rm.RoadmapSettings(approach_step=0.0)
    with pytest.raises(ValueError, match="approach_margin"):
        rm.RoadmapSettings(approach_margin=float("nan"))
    with pytest.raises(ValueError, match="approach_repairs"):
        rm.RoadmapSettings(approach_repairs=1.5)


def test_approach_chains_only_for_the_problems_the_trees_miss():
    """The chains are the roadmap's last pass: a path the trees without them find (MBM Panda cage
    1..49, the first three; the trees find paths for two of them) is the very same with them
    (with the chains in the trees' pass, the Panda lost a valid problem and paid 1.8x the time)."""
    problem, model = _mbm_problem(_robot("panda"), "cage", lambda ps: [p for p in ps if p.index < 50][1:3])
    plain = rm.roadmap_paths(problem, model, seed=0, salt=2, settings=rm.RoadmapSettings(approach_steps=0))
    chains = rm.roadmap_paths(problem, model, seed=0, salt=2)
    assert plain.found.all()
    assert chains.found.equal(plain.found) and chains.traj.equal(plain.traj) and chains.checks.equal(plain.checks)


def test_approach_gate_skips_the_chains_where_the_hand_cannot_back_out(monkeypatch):
    """MBM Panda cage/0001: the trees miss it and its goal chain collides for its first 7 steps
    (the chains found no path there): with the gate (`approach_gate`, default 3) the chains' pass
    does not run; without it (0) it runs, and finds the same nothing."""
    problem, model = _mbm_problem(_robot("panda"), "cage", lambda ps: [p for p in ps if p.index == 1])
    passes, inner = [], rm._roadmap

    def spy(problem, model, seed, salt, cfg, *rest):
        passes.append(cfg.approach_steps)
        return inner(problem, model, seed, salt, cfg, *rest)

    monkeypatch.setattr(rm, "_roadmap", spy)
    gated = rm.roadmap_paths(problem, model, seed=0, salt=2)
    assert passes == [0, 0] and not bool(gated.found[0])  # the plain roadmap, the trees: no chains
    passes.clear()
    always = rm.roadmap_paths(problem, model, seed=0, salt=2, settings=rm.RoadmapSettings(approach_gate=0))
    assert passes == [0, 0, 12]
    assert always.found.equal(gated.found) and always.traj.equal(gated.traj)
    with pytest.raises(ValueError, match="approach_gate"):
        rm.RoadmapSettings(approach_gate=-1)


def test_later_passes_reuse_the_verdicts_of_the_samples(monkeypatch):
    """The trees' pass runs on the problems the plain pass missed (MBM Panda cage 1..49, the second
    and third) with the same samples: their node and edge verdicts come from the plain pass
    (`_Known`) instead of new checks. The paths are the very same as with every verdict checked
    anew, with fewer configurations checked."""
    problem, model = _mbm_problem(_robot("panda"), "cage", lambda ps: [p for p in ps if p.index < 50][1:3])
    cfg = rm.RoadmapSettings(approach_steps=0)
    reused = rm.roadmap_paths(problem, model, seed=0, salt=2, settings=cfg)
    inner = rm._roadmap

    def anew(problem, model, seed, salt, cfg, chains=None, known=None):  # every pass checks all again
        return inner(problem, model, seed, salt, cfg, chains)

    monkeypatch.setattr(rm, "_roadmap", anew)
    checked = rm.roadmap_paths(problem, model, seed=0, salt=2, settings=cfg)
    assert reused.found.all() and reused.found.equal(checked.found) and reused.traj.equal(checked.traj)
    assert (reused.checks < checked.checks).all()


def test_candidate_edges_are_the_k_nn_graph_and_the_trees_edges_in_first_appearance_order():
    """`_candidate_edges` (numpy) gives the edges, states and order of the per-edge dict it replaced:
    k-NN pairs (i < j) as they come, start -> goal, then each kept tree slot's edge to its parent
    (none where it is its own parent) and to its join node (a root, or a kept slot), marked free."""
    import numpy as np

    rng = np.random.default_rng(0)
    C, N = 40, 60
    V = 2 + C + N
    tree_ok = rng.random(C) < 0.5
    parent = rng.integers(0, 2 + C, C)
    parent[:5] = np.arange(2, 7)  # slots 0..4 are their own parents (a chain's node past a collision)
    join = np.where(rng.random(C) < 0.3, rng.integers(0, 2 + C, C), -1)
    free = np.concatenate([[0, 1], 2 + np.flatnonzero(tree_ok), 2 + C + np.flatnonzero(rng.random(N) < 0.6)])
    nn = np.stack([rng.choice(np.delete(np.arange(len(free)), i), 5, replace=False) for i in range(len(free))])
    ref = {}
    for i, c in zip(np.repeat(free, 5).tolist(), free[nn].reshape(-1).tolist()):
        ref[(min(i, c), max(i, c))] = 0
    ref[(0, 1)] = 0
    for c in np.nonzero(tree_ok)[0]:
        a, p = int(c) + 2, int(parent[c])
        if p != a:
            ref[(min(a, p), max(a, p))] = 1
        j = int(join[c])
        if j >= 0 and (j < 2 or tree_ok[j - 2]):
            ref[(min(a, j), max(a, j))] = 1
    ij, state = rm._candidate_edges(free, nn, tree_ok, parent, join, V)
    assert [tuple(e) for e in ij.tolist()] == list(ref) and state.tolist() == list(ref.values())
    assert state.sum() > 0 and (state == 0).sum() > 0
