"""The roadmap's yes/no state check (`collision.sphere_check.StateCheck`) against the sphere
model's rows (`roadmap.free_states`), and the roadmap's paths with either check."""
import pytest
import torch
from tests.helpers.problems import make_robot, random_q

from torchtraj import make_collision_model
from torchtraj.collision.sphere_check import StateCheck
from torchtraj.collision.world import World
from torchtraj.optim import roadmap as rm
from torchtraj.optim.problem import Problem

FAMILIES = ["box", "cage", "table_under_pick", "bookshelf_small"]


@pytest.fixture(scope="module")
def panda_spheres():
    robot = make_robot("panda")
    return robot, make_collision_model(robot, "spheres")


def _scenes(mbm_panda, families, per_family=2):
    probs = []
    for fam in families:
        probs += [p for p in mbm_panda if p.family == fam][:per_family]
    return probs, World.stack([p.world for p in probs])


def _states(robot, probs, count, seed):
    """Uniform configurations and configurations near each problem's start and goal (where
    the verdicts of a planner's queries are close), each of a random problem."""
    g = torch.Generator().manual_seed(seed)
    uni = random_q(robot, count, seed)
    owner = torch.randint(0, len(probs), (2 * count,), generator=g)
    ends = torch.stack([torch.stack([p.start, p.goal]) for p in probs])  # (P, 2, n)
    near = ends[owner[count:], torch.randint(0, 2, (count,), generator=g)]
    near = near + 0.15 * torch.randn(near.shape, generator=g, dtype=near.dtype) * (robot.upper - robot.lower)
    near = torch.maximum(torch.minimum(near, robot.upper), robot.lower)
    return torch.cat([uni, near]), owner


@pytest.mark.parametrize("d_obs, d_self", [(-0.01, -0.02), (0.0, -0.02), (0.03, 0.01)])
@pytest.mark.parametrize("family", FAMILIES)
def test_state_check_agrees_with_the_rows(mbm_panda, panda_spheres, family, d_obs, d_self):
    """Both verdicts on bundled scenes, with margins of either sign: the same as an obstacle row
    below d_obs or a self row below d_self of `SphereCollisionModel.rows`."""
    robot, model = panda_spheres
    probs, world = _scenes(mbm_panda, [family])
    q, owner = _states(robot, probs, 150, seed=len(family))
    fast = StateCheck(model, world, d_obs, d_self)(q, owner)
    slow = torch.zeros_like(fast)
    for b in range(len(probs)):  # each problem's states as one "trajectory" of its scene
        mine = (owner == b).nonzero().squeeze(1)
        slow[mine] = rm.free_states(model, world[b], q[mine][None], d_obs, d_self)[0]
    assert fast.dtype == torch.bool and fast.shape == (q.shape[0],)
    assert 0 < int(fast.sum()) < q.shape[0]  # both verdicts occur
    assert fast.equal(slow), int((fast != slow).sum())


@pytest.mark.parametrize("side", ["obstacle", "self"])
def test_state_check_verdict_flips_at_the_rows_own_bits(mbm_panda, panda_spheres, side):
    """At a margin equal to a configuration's smallest rows sd (obstacle or self) the state is free
    (``sd < d`` fails), one float step above it collides: the check measures each sphere with
    the very bits of `SphereCollisionModel.rows`."""
    robot, model = panda_spheres
    probs, world = _scenes(mbm_panda, ["box", "cage"], per_family=1)
    q, owner = _states(robot, probs, 60, seed=7)
    flips = 0
    for i in range(q.shape[0]):
        rows = model.rows(q[i][None, None], world[int(owner[i])], d_max=0.05, continuous=False, self_collision=True)
        mine = rows.other < 0 if side == "self" else rows.other >= 0
        if not bool(mine.any()):
            continue
        d = float(rows.sd[mine].min())
        for margin, free in ((d, True), (float(torch.nextafter(torch.tensor(d, dtype=torch.float64),
                                                                torch.tensor(1.0, dtype=torch.float64))), False)):
            d_obs, d_self = (margin, -1.0) if side == "obstacle" else (-1.0, margin)
            assert bool(StateCheck(model, world, d_obs, d_self)(q[i][None], owner[i][None])[0]) == free, (i, margin)
        flips += 1
    assert flips >= 10


def test_state_check_verdicts_do_not_depend_on_the_batch(mbm_panda, panda_spheres):
    """A configuration's verdict is the same alone, in a batch of one scene, or among states of
    other scenes; self collisions count in empty scenes."""
    robot, model = panda_spheres
    probs, world = _scenes(mbm_panda, FAMILIES, per_family=1)
    q, owner = _states(robot, probs, 100, seed=1)
    check = StateCheck(model, world, -0.01, -0.02)
    both = check(q, owner)
    for b in range(len(probs)):
        mine = (owner == b).nonzero().squeeze(1)
        alone = StateCheck(model, world[b], -0.01, -0.02)(q[mine], torch.zeros_like(mine))
        assert alone.equal(both[mine])
    empty = StateCheck(model, World.empty(1, dtype=robot.dtype), -0.01, -0.02)
    z = torch.zeros(q.shape[0], dtype=torch.long)
    assert empty(q, z).equal(rm.free_states(model, World.empty(1, dtype=robot.dtype), q[None], -0.01, -0.02)[0])
    assert check(q[:0], owner[:0]).shape == (0,)


def test_state_check_rejects_bad_input(mbm_panda, panda_spheres):
    robot, model = panda_spheres
    world = mbm_panda[0].world
    with pytest.raises(TypeError, match="model"):
        StateCheck(object(), world, 0.0, 0.0)
    with pytest.raises(TypeError, match="world"):
        StateCheck(model, None, 0.0, 0.0)
    with pytest.raises(ValueError, match="d_obs"):
        StateCheck(model, world, float("nan"), 0.0)
    check = StateCheck(model, world, 0.0, 0.0)
    with pytest.raises(ValueError, match="q"):
        check(torch.zeros(3, robot.n + 1, dtype=robot.dtype), torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match="owner"):
        check(torch.zeros(3, robot.n, dtype=robot.dtype), torch.zeros(2, dtype=torch.long))
    with pytest.raises(TypeError, match="q"):
        check(torch.zeros(3, robot.n, dtype=torch.float32), torch.zeros(3, dtype=torch.long))


def test_edges_known_to_collide_are_not_checked(mbm_panda, panda_spheres):
    """`_edges_free` with ``alive``: an edge marked dead comes back colliding with no point
    checked; the others get the verdicts and counts of a call without it."""
    robot, model = panda_spheres
    probs, world = _scenes(mbm_panda, ["cage"], per_family=2)
    cfg = rm.RoadmapSettings()
    check = rm._StateChecker(model, world, cfg.d_obs, cfg.d_self)
    a, owner = _states(robot, probs, 20, seed=3)
    b = torch.maximum(torch.minimum(a + 0.3 * torch.randn(a.shape, generator=torch.Generator().manual_seed(4),
                                                          dtype=a.dtype), robot.upper), robot.lower)
    ok, cnt = rm._edges_free(check, a, b, owner, cfg)
    alive = torch.arange(a.shape[0]) % 3 != 0
    ok2, cnt2 = rm._edges_free(check, a, b, owner, cfg, alive)
    assert 0 < int(ok.sum()) < a.shape[0]
    assert ok2.equal(ok & alive) and cnt2.equal(torch.where(alive, cnt, 0))


@pytest.mark.parametrize("family", ["cage"])
def test_roadmap_paths_are_those_of_the_rows_check(mbm_panda, panda_spheres, monkeypatch, family):
    """The roadmap (trees included) on the yes/no check finds the very paths it finds on the rows
    (`free_states`): the verdicts are the same, so every draw, edge and shortcut is."""
    robot, model = panda_spheres
    probs, world = _scenes(mbm_panda, [family], per_family=2)
    problem = Problem(robot, torch.stack([p.start for p in probs]), torch.stack([p.goal for p in probs]), None,
                      world, 12)
    cfg = rm.RoadmapSettings(samples=64, rounds=8, tree_rounds=4, tree_kids=8, d_self=-0.02)
    fast = rm.roadmap_paths(problem, model, seed=0, salt=2, settings=cfg)
    init = rm._StateChecker.__init__

    def rows_only(self, *a, **k):
        init(self, *a, **k)
        self.fast = None

    monkeypatch.setattr(rm._StateChecker, "__init__", rows_only)
    slow = rm.roadmap_paths(problem, model, seed=0, salt=2, settings=cfg)
    assert fast.traj.equal(slow.traj) and fast.found.equal(slow.found) and fast.checks.equal(slow.checks)
