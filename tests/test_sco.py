"""SCO loop: first-feasible stop, polishing, racing, abandonment, refill, determinism; the ℓ1 QP builder."""
import numpy as np
import pytest
import torch
from tests.helpers.problems import free_space_problem, make_robot, sphere_obstacle_problem

from torchtraj import Planner, SCOSettings, SCOSolver, Status, UserTerm
from torchtraj.optim.l1qp import SLACK_MAX, build_l1qp, objective_scale
from torchtraj.optim.problem import Problem
from torchtraj.optim.terms import Collision, JointVelocity


def _problem(robot, batch=2, seed=0, n_steps=8):
    start, goal = free_space_problem(robot, batch=batch, seed=seed)
    return Problem(robot, start, goal, None, None, n_steps)


def _detour(problem):
    """Straight lines pushed 0.3 rad off in joint 0 at the middle: feasible, far from optimal."""
    init = problem.straight_line().clone()
    init[:, 1:-1, 0] += 0.3
    return init


def _floor(robot, height):
    """An inequality: the hand z of every free waypoint >= height (a constraint the solver must meet)."""
    hand = robot.link_index("panda_hand")

    def fn(traj, problem):
        return height - problem.robot.link_poses(traj[:, 1:-1])[..., hand, 2, 3]  # (B, T-2) <= 0

    return UserTerm(fn, kind="ineq")


class _Recorder:
    """A check that passes the points listed in `verdicts` (per call) and records its calls."""

    def __init__(self, verdict):
        self.verdict, self.calls = verdict, []

    def __call__(self, idx, traj):
        self.calls.append((idx.tolist(), traj.clone()))
        return torch.tensor([bool(self.verdict(len(self.calls), int(i))) for i in idx])


def test_valid_start_stops_at_first_check():
    robot = make_robot("panda")
    problem = _problem(robot)
    terms = [JointVelocity(1.0, n=robot.n)]
    init = _detour(problem)
    full = SCOSolver(SCOSettings(abandon_after=0)).solve(problem, terms, init)
    assert (full.status == Status.CONVERGED).all() and (full.iterations > 2).all()
    rec = _Recorder(lambda call, i: True)
    res = SCOSolver(SCOSettings(polish_iters=0)).solve(problem, terms, init, check=rec)
    # the detour is feasible (no constraints): checked once at the start, kept, stopped there
    assert res.valid.all() and (res.status == Status.FEASIBLE).all()
    assert (res.iterations == 0).all() and (res.qp_solves == 0).all()
    torch.testing.assert_close(res.traj, init, atol=0, rtol=0)
    assert len(rec.calls) == 1 and rec.calls[0][0] == [0, 1]


def test_polish_budget_and_revert_to_kept_point():
    robot = make_robot("panda")
    problem = _problem(robot, batch=1)
    terms = [JointVelocity(1.0, n=robot.n)]
    init = _detour(problem)
    # passes the first point, refuses the polished one: back to the kept point, steps truncated
    rec = _Recorder(lambda call, i: call == 1)
    res = SCOSolver(SCOSettings(polish_iters=2)).solve(problem, terms, init, check=rec)
    assert res.valid[0] and res.status[0] == Status.FEASIBLE
    assert len(rec.calls) == 2 and res.iterations[0] == 0 and res.steps[0] == [] and len(res.history[0]) == 1
    torch.testing.assert_close(res.traj, init, atol=0, rtol=0)
    # a polished point that passes is kept, after exactly polish_iters accepted steps
    rec = _Recorder(lambda call, i: True)
    res = SCOSolver(SCOSettings(polish_iters=2)).solve(problem, terms, init, check=rec)
    assert res.valid[0] and res.status[0] == Status.FEASIBLE and res.iterations[0] == 2
    assert res.traj[0].equal(rec.calls[-1][1][0])
    # with a budget larger than needed the polish converges: a KKT point again
    res = SCOSolver(SCOSettings(polish_iters=50)).solve(problem, terms, init, check=_Recorder(lambda c, i: True))
    assert res.status[0] == Status.CONVERGED and res.valid[0]


def _obstacle_problem(robot):
    """The shared sphere-obstacle problem (10 waypoints) and its terms: joint velocity and sphere
    collision rows at d_safe 0.02."""
    start, goal, world = sphere_obstacle_problem(robot)
    problem = Problem(robot, start, goal, None, world, 10)
    coll = Collision(__import__("torchtraj").make_collision_model(robot, "spheres"), d_safe=0.02)
    return problem, [JointVelocity(1.0, n=robot.n), coll]


def test_only_model_feasible_candidates_are_checked():
    robot = make_robot("panda")
    problem, terms = _obstacle_problem(robot)
    rec = _Recorder(lambda call, i: True)
    res = SCOSolver().solve(problem, terms, problem.straight_line(), check=rec)
    assert res.valid[0] and res.status[0] in (Status.FEASIBLE, Status.CONVERGED)
    # the straight line collides: the first check comes after some QPs, at a model-feasible point
    assert len(rec.calls) >= 1 and res.qp_solves[0] > 0
    first = rec.calls[0][1]
    coll = terms[1]
    rows = coll.model.rows(first, problem.world, 0.0, continuous=True, self_collision=False)
    assert len(rows) == 0 or rows.sd.min() >= -1e-3


def test_racing_cancels_the_other_starts():
    robot = make_robot("panda")
    problem = _problem(robot, batch=1).select(torch.tensor([0, 0, 0]))
    terms = [JointVelocity(1.0, n=robot.n), _floor(robot, 0.0)]
    init = _detour(problem)
    rec = _Recorder(lambda call, i: i == 1)  # only start 1 passes
    res = SCOSolver(SCOSettings(polish_iters=0)).solve(problem, terms, init, group=torch.tensor([0, 0, 0]), check=rec)
    assert res.valid.tolist() == [False, True, False]
    assert res.status.tolist() == [Status.CANCELLED, Status.FEASIBLE, Status.CANCELLED]
    # without groups, every problem is its own group: nobody is cancelled
    res = SCOSolver(SCOSettings(polish_iters=0)).solve(problem, terms, init, check=_Recorder(lambda c, i: i == 1))
    assert Status.CANCELLED not in res.status.tolist()


@pytest.mark.parametrize("grace", [0, None, 4])
def test_race_grace_lets_the_other_cheaper_starts_pass_within_it(grace):
    robot = make_robot("panda")
    problem = _problem(robot, batch=1).select(torch.tensor([0, 0, 0, 0]))
    terms = [JointVelocity(1.0, n=robot.n)]
    init = problem.straight_line().clone()
    # detours the trust region takes more than `grace` steps to undo; start 3's costs more than
    # start 1's, starts 0 and 2 less
    init[:, 1:-1, 0] += torch.tensor([1.0, 1.5, 1.0, 2.0])[:, None]
    # start 1 passes at the first check (the start), start 0 at its third check (two accepted
    # steps later), starts 2 and 3 never
    rec = _Recorder(lambda call, i: i == 1 or (i == 0 and call >= 3))
    res = SCOSolver(SCOSettings(polish_iters=0, race_grace=grace)).solve(problem, terms, init,
                                                                         group=torch.zeros(4, dtype=torch.long), check=rec)
    C, F = Status.CANCELLED, Status.FEASIBLE
    if not grace:  # 0 and None: the others stop at once, before any QP
        assert res.valid.tolist() == [False, True, False, False]
        assert res.status.tolist() == [C, F, C, C] and res.qp_solves.tolist() == [0, 0, 0, 0]
    else:
        assert res.valid.tolist() == [True, True, False, False]
        assert res.status.tolist() == [F, F, C, C]
        assert res.qp_solves[2] == grace and 0 < res.qp_solves[0] < grace and res.qp_solves[3] == 0
        assert res.work["qps_failed"][2] == grace and res.work["qps_search"][0] == res.qp_solves[0]


def _impossible(robot):
    """An equality no trajectory meets: joint 0 of waypoint 1 squared equals -1."""
    return UserTerm(lambda traj, problem: traj[:, 1, :1] ** 2 + 1.0, kind="eq")


@pytest.mark.parametrize("retry", [False, True])
def test_hopeless_start_is_abandoned(retry):
    """abandon_after counts iterations: QPs and (retry_clipped) the clipped retries of rejected steps."""
    robot = make_robot("panda")
    problem = _problem(robot, batch=1)
    terms = [JointVelocity(1.0, n=robot.n), _impossible(robot)]
    never = _Recorder(lambda call, i: False)
    # stuck_after=0: the halving rule alone (this start's violation stays within 1% of 1.0066: also stuck)
    res = SCOSolver(SCOSettings(abandon_after=5, retry_clipped=retry, stuck_after=0)).solve(
        problem, terms, problem.straight_line(), check=never)
    assert res.status[0] == Status.ABANDONED and not res.valid[0]
    iterations = int(res.qp_solves[0] + res.retries[0])
    assert 5 < iterations <= 12 and len(never.calls) == 0  # never model-feasible: never checked
    assert (int(res.retries[0]) > 0) == retry
    # TrajOpt's loop without abandonment runs to its penalty limit, with many more QPs
    full = SCOSolver(SCOSettings(abandon_after=0, retry_clipped=retry)).solve(problem, terms, problem.straight_line())
    assert full.status[0] == Status.PENALTY_LIMIT and full.qp_solves[0] > res.qp_solves[0]


def test_stalled_start_is_abandoned_before_the_halving_rule():
    """stall_after: a start whose violation makes no progress at all (the impossible equality's
    violation stalls at its floor 1) stops after stall_after QPs without a new lowest value, long
    before the halving rule (abandon_after=20) would stop it; stall_after=0 leaves that rule alone."""
    robot = make_robot("panda")
    problem = _problem(robot, batch=1)
    terms = [JointVelocity(1.0, n=robot.n), _impossible(robot)]
    init = problem.straight_line().clone()
    init[:, 1, 0] = 1.0  # violation 2 at the start: it falls toward 1, never halves again
    never = _Recorder(lambda call, i: False)
    # QPs compared: TrajOpt's loop (no clipped retries, which count as iterations too)
    res = SCOSolver(SCOSettings(abandon_after=20, stall_after=3, retry_clipped=False)).solve(problem, terms, init,
                                                                                             check=never)
    old = SCOSolver(SCOSettings(abandon_after=20, stall_after=0, retry_clipped=False)).solve(problem, terms, init,
                                                                                             check=never)
    assert res.status[0] == Status.ABANDONED and old.status[0] == Status.ABANDONED
    assert int(old.qp_solves[0]) > 20 and 3 < int(res.qp_solves[0]) < int(old.qp_solves[0])
    # off with abandonment (a converging call): TrajOpt's loop runs to its own limit
    off = SCOSolver(SCOSettings(abandon_after=0, stall_after=3)).solve(problem, terms, init)
    assert off.status[0] == Status.PENALTY_LIMIT


@pytest.mark.parametrize("violations, hopeless", [
    ([1.0] * 6, True),  # flat for 5 QPs: no progress at all
    ([1.0, 0.999, 0.998, 0.997, 0.996, 0.995], True),  # less than STALL_GAIN in all: noise
    ([0.9 ** i for i in range(10)], False),  # 10% per QP: progress, though not halving within 5
    ([1.0, 1.0, 1.0, 1.0, 1.0, 0.98], False),  # a new lowest value in the last 5
    ([1.0] * 5, False),  # not yet stall_after + 1 QPs
])
def test_stall_rule(violations, hopeless):
    from torchtraj.optim.sco import _Start

    p = _Start(status=Status.RUNNING, s=0.1, mu=10.0, violations=list(violations))
    # stuck_after=0: the stall rule alone (flat traces from the first iteration are also stuck)
    assert SCOSolver(SCOSettings(abandon_after=10, stall_after=5, stuck_after=0))._hopeless(p) is hopeless
    assert SCOSolver(SCOSettings(abandon_after=10, stall_after=0, stuck_after=0))._hopeless(p) is False


@pytest.mark.parametrize("weights, retry_weight, hopeless", [
    ([1.0] * 5, 0.5, True),  # 4 QPs without halving: abandoned (abandon_after=4)
    ([1.0, 0.5, 0.5, 1.0, 1.0], 0.5, False),  # two of them refused retries: 3 QPs' worth, not yet
    ([1.0, 0.5, 0.5, 1.0, 1.0, 1.0], 0.5, True),  # one QP more: 4
    ([1.0, 1.0, 1.0, 1.0, 1.0], 1.0, True),  # retry_weight 1: every iteration counts 1
])
def test_refused_retries_count_retry_weight_in_the_abandonment_window(weights, retry_weight, hopeless):
    """abandon_after counts iterations, a refused clipped retry as retry_weight of one (the weights
    a solve records; entries without one count 1)."""
    from torchtraj.optim.sco import _Start

    v = [1.0] + [0.9] * (len(weights) - 1)  # never halved after the first iteration
    p = _Start(status=Status.RUNNING, s=0.1, mu=10.0, violations=v, weights=list(weights))
    st = SCOSettings(abandon_after=4, retry_weight=retry_weight)
    assert SCOSolver(st)._hopeless(p) is hopeless
    assert SCOSolver(st)._hopeless(_Start(status=Status.RUNNING, s=0.1, mu=10.0, violations=v)) is True
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="retry_weight"):
            SCOSettings(retry_weight=bad)


def _impossible_runs(q0: float, key: str, values: tuple) -> dict:
    """The impossible equality (`_impossible`) from joint 0 of waypoint 1 at q0, one start never
    valid, solved with abandon_after=20 and each value of the SCOSettings field `key`."""
    robot = make_robot("panda")
    problem = _problem(robot, batch=1)
    terms = [JointVelocity(1.0, n=robot.n), _impossible(robot)]
    init = problem.straight_line().clone()
    init[:, 1, 0] = q0
    return {v: SCOSolver(SCOSettings(abandon_after=20, **{key: v})).solve(
        problem, terms, init, check=_Recorder(lambda call, i: False)) for v in values}


def test_a_refused_retry_extends_the_abandonment_window():
    """The stalled impossible equality with abandon_after=20 and the clipped retries: its window
    holds one refused retry, which counts half (retry_weight 0.5, the default), so the start runs
    one iteration longer than with retry_weight 1 (every iteration counting 1, the rule before)."""
    res = _impossible_runs(1.0, "retry_weight", (0.5, 1.0))
    assert all(r.status[0] == Status.ABANDONED and r.retries[0] > 0 for r in res.values())
    iterations = {w: int(r.qp_solves[0] + r.retries[0]) for w, r in res.items()}
    assert iterations[0.5] == iterations[1.0] + 1
    assert SCOSettings().retry_weight == 0.5


@pytest.mark.parametrize("violations, weights, patient, stuck_after, hopeless", [
    ([0.1, 0.1, 0.1, 0.1], None, False, 4, True),  # 4 iterations at its first violation: stuck
    ([0.1, 0.1005, 0.0995, 0.1], None, False, 4, True),  # within STALL_GAIN (1%), up or down
    ([0.1, 0.1, 0.1], None, False, 4, False),  # not yet 4 iterations
    ([0.1, 0.1, 0.1, 0.1], [1.0, 0.5, 0.5, 1.0], False, 4, False),  # two refused retries: 3 iterations' worth
    ([0.1, 0.1, 0.102, 0.1], None, False, 4, False),  # moved (2% up): not stuck
    ([0.1, 0.09, 0.1, 0.1], None, False, 4, False),  # moved (10% down) once
    ([0.1, 0.1, 0.1, 0.1], None, True, 4, False),  # a patient start (the roadmap's): exempt
    ([0.0, 0.0, 0.0, 0.0], None, False, 4, False),  # model-feasible (refused by the check): not this rule
    ([0.1, 0.1, 0.1, 0.1], None, False, 0, False),  # off
])
def test_stuck_rule(violations, weights, patient, stuck_after, hopeless):
    """stuck_after: a start whose violation has not changed at all in its first stuck_after
    iterations stops (the halving rule, abandon_after=10, would not yet)."""
    from torchtraj.optim.sco import _Start

    p = _Start(status=Status.RUNNING, s=0.1, mu=10.0, violations=list(violations), weights=list(weights or []),
               patient=patient)
    assert SCOSolver(SCOSettings(abandon_after=10, stuck_after=stuck_after))._hopeless(p) is hopeless
    assert SCOSolver(SCOSettings(abandon_after=0, stuck_after=stuck_after))._hopeless(p) is False
    with pytest.raises(ValueError, match="stuck_after"):
        SCOSettings(stuck_after=-1)


def test_a_start_that_never_moves_is_abandoned_after_stuck_after_iterations():
    """The impossible equality h = q² + 1 from q = 0.05: its violation stays within 1% of 1.0025
    whatever the steps; with stuck_after=4 (the default) the start stops after 4 iterations, where
    the halving rule alone (abandon_after=20) runs it for 20 more."""
    res = _impossible_runs(0.05, "stuck_after", (0, 4))
    assert all(r.status[0] == Status.ABANDONED for r in res.values())
    iterations = {m: int(r.qp_solves[0] + r.retries[0]) for m, r in res.items()}
    assert iterations[4] == 4 and iterations[0] > 20
    assert SCOSettings().stuck_after == 4


@pytest.mark.parametrize("refilled, stall_after, refill_stall_after, hopeless", [
    (True, 0, 5, True),  # a refilled start: the stall rule of refills
    (False, 0, 5, False),  # a first start: only the halving rule (not met within 6 QPs)
    (True, 0, None, False),  # None (off outside the planner) and 0: off
    (True, 0, 0, False),
    (True, 8, 5, True),  # both set: the smaller one counts for a refilled start
    (False, 8, 5, False),
])
def test_refill_stall_rule(refilled, stall_after, refill_stall_after, hopeless):
    from torchtraj.optim.sco import _Start

    p = _Start(status=Status.RUNNING, s=0.1, mu=10.0, violations=[1.0] * 6, refilled=refilled)
    # stuck_after=0: the stall rules alone (a flat trace from the first iteration is also stuck)
    st = SCOSettings(abandon_after=10, stall_after=stall_after, refill_stall_after=refill_stall_after, stuck_after=0)
    assert SCOSolver(st)._hopeless(p) is hopeless


@pytest.mark.parametrize("patient", [False, True])
def test_refill_stall_after_stops_only_refilled_starts(patient):
    """refill_stall_after: the first start of an impossible problem runs to the halving rule
    (abandon_after=20), the start a refill gave stops after a stall of refill_stall_after QPs,
    unless the refill gave it as ``(traj, False)`` (then it runs as long as the first)."""
    robot = make_robot("panda")
    problem = _problem(robot, batch=1)
    terms = [JointVelocity(1.0, n=robot.n), _impossible(robot)]
    init = problem.straight_line().clone()
    init[:, 1, 0] = 1.0  # violation 2 at the start: it falls toward 1, never halves again
    given = []

    def refill(rows):
        given.append(list(rows))
        return {r: (init[r], False) if patient else init[r] for r in rows} if len(given) == 1 else {}

    never = _Recorder(lambda call, i: False)
    # QPs compared: TrajOpt's loop (no clipped retries, which count as iterations too)
    res = SCOSolver(SCOSettings(abandon_after=20, refill_stall_after=3, retry_clipped=False)).solve(
        problem, terms, init, check=never, refill=refill)
    first = int(res.qp_solves_all[0] - res.qp_solves[0])
    assert res.attempts.tolist() == [2] and res.status[0] == Status.ABANDONED
    if patient:
        assert first > 20 and int(res.qp_solves[0]) == first
    else:
        assert first > 20 and 3 < int(res.qp_solves[0]) < first
    with pytest.raises(ValueError, match="refill_stall_after"):
        SCOSettings(refill_stall_after=-1)


def _abandoned_and_refilled_once(robot):
    """Two starts of an impossible problem (abandoned after 5 QPs), refilled once with the
    straight line: (SCOResult, the rows each refill call was offered)."""
    problem = _problem(robot, batch=2)
    terms = [JointVelocity(1.0, n=robot.n), _impossible(robot)]
    given = []

    def refill(rows):
        given.append(list(rows))
        return {r: problem.straight_line()[r] for r in rows} if len(given) == 1 else {}

    res = SCOSolver(SCOSettings(abandon_after=5)).solve(problem, terms, problem.straight_line(),
                                                        check=_Recorder(lambda c, i: False), refill=refill)
    return res, given


def test_refill_restarts_an_abandoned_start():
    robot = make_robot("panda")
    res, given = _abandoned_and_refilled_once(robot)
    assert given[0] == [0, 1] and res.attempts.tolist() == [2, 2]
    assert (res.qp_solves_all > res.qp_solves).all() and (res.status == Status.ABANDONED).all()


def test_waiting_rows_run_only_once_refilled():
    """Status.WAITING: a spare row is offered to refill, never checked nor run before; one no
    refill fills stays WAITING with 0 attempts and 0 QPs."""
    robot = make_robot("panda")
    problem = _problem(robot, batch=3)
    terms = [JointVelocity(1.0, n=robot.n), _impossible(robot)]
    status = torch.tensor([int(Status.RUNNING), int(Status.WAITING), int(Status.WAITING)])
    offered = []

    def refill(rows):  # fills row 1 when row 0 stopped, never row 2
        offered.append(list(rows))
        first = len([r for r in offered if 0 in r]) == 1
        return {1: problem.straight_line()[1]} if first and 1 in rows else {}

    rec = _Recorder(lambda c, i: False)
    res = SCOSolver(SCOSettings(abandon_after=5)).solve(problem, terms, problem.straight_line(), status=status,
                                                         group=torch.zeros(3, dtype=torch.long), check=rec, refill=refill)
    assert all(1 in rows and 2 in rows for rows in offered[:1])
    assert res.attempts.tolist() == [1, 1, 0] and res.status[2] == Status.WAITING and res.qp_solves[2] == 0
    assert res.qp_solves[1] > 0 and all(2 not in idx for idx, _ in rec.calls)


def _solve_mbm_like(robot, batch_idx):
    start, goal, world = sphere_obstacle_problem(robot)
    starts = torch.cat([start, start + 0.05, start - 0.05])[batch_idx]
    goals = torch.cat([goal, goal, goal + 0.05])[batch_idx]
    planner = Planner(robot, n_steps=10, backward="none", collision="spheres", d_safe=0.02)
    return planner(starts, goals, world)


def test_deterministic_and_independent_of_batch_mates():
    robot = make_robot("panda")
    a = _solve_mbm_like(robot, [0, 1, 2])
    b = _solve_mbm_like(robot, [0, 1, 2])
    # the same call twice: the same decisions, trajectories equal to the QP solver's accuracy
    # (proxsuite's QP solutions vary by up to 7e-12 between runs: Eigen's alignment-dependent
    # vector paths, see torchtraj/optim/qp/proxsuite_batch.py; a start stopped before convergence
    # does not contract that: returned points differed by up to 2.8e-6 rad, measured)
    assert a.status.equal(b.status) and a.qp_solves_all.equal(b.qp_solves_all) and a.success.equal(b.success)
    assert a.start_index.equal(b.start_index) and a.iterations.equal(b.iterations)
    torch.testing.assert_close(a.traj, b.traj, atol=1e-5, rtol=0)
    # problem 2 alone and in another position: the same decisions (statuses, QP counts, seeds) and
    # the same trajectory up to that accuracy
    alone = _solve_mbm_like(robot, [2])
    moved = _solve_mbm_like(robot, [2, 0])
    for other, i in ((alone, 0), (moved, 0)):
        assert other.status[i] == a.status[2] and other.start_index[i] == a.start_index[2]
        assert other.qp_solves_all[i] == a.qp_solves_all[2] and other.success[i] == a.success[2]
        torch.testing.assert_close(other.traj[i], a.traj[2], atol=1e-5, rtol=0)


@pytest.mark.parametrize("pad", [0, 5])
def test_l1qp_numpy_and_torch_agree_and_differentiate(pad):
    g = np.random.default_rng(0)
    N, rc, re, ri = 6, 4, 2, 3
    args = dict(cost_jac=g.normal(size=(rc, N)), cost_res=g.normal(size=rc), eq_jac=g.normal(size=(re, N)),
                eq_val=g.normal(size=re), eq_weight=np.full(re, 200.0), ineq_jac=g.normal(size=(ri, N)),
                ineq_val=g.normal(size=ri), ineq_weight=np.full(ri, 20.0), x=g.normal(size=N),
                lower=np.full(N, -1.0), upper=np.full(N, 1.0))
    qn = build_l1qp(**args, trust=0.1, pad_to=pad)
    targs = {k: torch.tensor(v, requires_grad=k == "cost_res") for k, v in args.items()}
    qt = build_l1qp(**targs, trust=0.1, pad_to=pad)
    for name in ("H", "q", "A", "b", "C", "u", "lbox", "ubox"):
        torch.testing.assert_close(getattr(qt, name).detach(), getattr(qn, name), atol=1e-14, rtol=0)
    assert qn.scale == 200.0 == objective_scale(torch.tensor([20.0, 200.0]))
    assert qn.C.shape[0] == max(ri, pad) and float(qn.ubox.max()) == SLACK_MAX
    qt.q.sum().backward()  # the torch path keeps the graph (for backward="unroll")
    torch.testing.assert_close(targs["cost_res"].grad, torch.tensor(2.0 * args["cost_jac"].sum(1) / 200.0))
    p = qn.to_problem()
    assert p.dims == (N + max(ri, pad) + 2 * re, re, max(ri, pad))


def test_a_stopped_start_is_checked_once_with_check_stopped():
    """check_stopped: the last point of a start abandoned without a model-feasible point is given
    to the check once; an accepting check keeps it (FEASIBLE), a refusing one leaves it abandoned."""
    robot = make_robot("panda")
    problem = _problem(robot, batch=1)
    terms = [JointVelocity(1.0, n=robot.n), _impossible(robot)]
    never = _Recorder(lambda call, i: False)
    res = SCOSolver(SCOSettings(abandon_after=5)).solve(problem, terms, problem.straight_line(), check=never,
                                                        check_stopped=True)
    assert res.status[0] == Status.ABANDONED and not res.valid[0] and len(never.calls) == 1
    always = _Recorder(lambda call, i: True)
    res2 = SCOSolver(SCOSettings(abandon_after=5)).solve(problem, terms, problem.straight_line(), check=always,
                                                         check_stopped=True)
    assert res2.status[0] == Status.FEASIBLE and res2.valid[0] and len(always.calls) == 1
    assert res2.traj.equal(res.traj)  # the same abandoned point, now accepted


def _stalled(robot, floor):
    """An equality whose violation falls to ``floor`` and no further: joint 0 of waypoint 1 squared
    plus floor equals 0 (the model of a conservative cover that never calls a point free)."""
    return UserTerm(lambda traj, problem: traj[:, 1, :1] ** 2 + floor, kind="eq")


def test_check_violation_checks_points_the_model_calls_nearly_feasible():
    """check_violation: a start whose model violation stalls within it is checked (and kept by an
    accepting check) long before it would be abandoned; with the default (None) it is never
    checked. A refused point is re-checked only after its violation halved."""
    robot = make_robot("panda")
    problem = _problem(robot, batch=1)
    terms = [JointVelocity(1.0, n=robot.n), _stalled(robot, 0.004)]
    init = _detour(problem)
    never = _Recorder(lambda call, i: True)
    old = SCOSolver(SCOSettings(abandon_after=5, polish_iters=0)).solve(problem, terms, init, check=never)
    assert len(never.calls) == 0 and not old.valid[0] and old.status[0] == Status.ABANDONED
    rec = _Recorder(lambda call, i: True)
    res = SCOSolver(SCOSettings(abandon_after=5, polish_iters=0, check_violation=0.01)).solve(problem, terms, init,
                                                                                              check=rec)
    assert res.valid[0] and res.status[0] == Status.FEASIBLE and len(rec.calls) == 1
    assert res.qp_solves[0] < old.qp_solves[0]
    assert int(res.work["qps_search"][0]) == int(res.qp_solves[0]) and int(res.work["checks_search"][0]) == 1
    # a check that refuses: re-checked only at points with at most half the last refused violation
    terms2 = [JointVelocity(1.0, n=robot.n), _stalled(robot, 1e-3)]
    init2 = problem.straight_line().clone()
    init2[:, 1, 0] += 0.3  # violation 0.3² + 1e-3 at the start, down to 1e-3
    refuse = _Recorder(lambda call, i: False)
    res3 = SCOSolver(SCOSettings(abandon_after=5, check_violation=0.5)).solve(problem, terms2, init2, check=refuse)
    viol = [float(traj[0, 1, 0] ** 2 + 1e-3) for _, traj in refuse.calls]
    assert len(viol) >= 2 and all(b <= 0.5 * a + 1e-12 for a, b in zip(viol, viol[1:]))
    assert len(viol) < int(res3.iterations[0]) + 1  # not every accepted point
    with pytest.raises(ValueError, match="check_violation"):
        SCOSettings(check_violation=-1.0)


def test_polish_tol_stops_the_polish_at_diminishing_returns():
    robot = make_robot("panda")
    problem = _problem(robot, batch=1)
    terms = [JointVelocity(1.0, n=robot.n)]
    init = _detour(problem)
    full = SCOSolver(SCOSettings(polish_iters=50)).solve(problem, terms, init, check=_Recorder(lambda c, i: True))
    gains = [(a - b) / a for a, b in zip(full.history[0], full.history[0][1:])]
    assert full.status[0] == Status.CONVERGED and len(gains) >= 2 and gains[0] < 0.6 < max(gains)
    # the first polish step gains less than 60%: the polish stops after it
    tol = SCOSolver(SCOSettings(polish_iters=50, polish_tol=0.6)).solve(problem, terms, init,
                                                                        check=_Recorder(lambda c, i: True))
    assert tol.status[0] == Status.FEASIBLE and tol.valid[0] and int(tol.iterations[0]) == 1
    assert tol.history[0] == pytest.approx(full.history[0][:2])
    with pytest.raises(ValueError, match="polish_tol"):
        SCOSettings(polish_tol=-0.1)


def test_work_counts_add_up():
    """SCOResult.work splits every QP, convexification and check of a problem's starts into the
    search to its first valid point, the polish after it, and the attempts that failed."""
    robot = make_robot("panda")
    res, given = _abandoned_and_refilled_once(robot)
    problem = _problem(robot, batch=2)
    w = res.work
    assert w["qps_failed"].equal(res.qp_solves_all) and (w["qps_search"] == 0).all() and (w["qps_polish"] == 0).all()
    assert (w["lins_failed"] >= res.qp_solves_all).all()  # one per initial point and per candidate step
    ok = SCOSolver(SCOSettings(polish_iters=3)).solve(problem, [JointVelocity(1.0, n=robot.n)], _detour(problem),
                                                      check=_Recorder(lambda c, i: True))
    assert (ok.work["qps_search"] + ok.work["qps_polish"]).equal(ok.qp_solves_all)
    assert ok.work["steps_polish"].equal(ok.iterations) and (ok.work["checks_search"] == 1).all()


@pytest.mark.parametrize("ratio", [None, 0.5])
def test_polish_shrink_ratio_applies_to_polishing_starts_only(ratio):
    """A rejected step shrinks the trust box by trust_shrink_ratio while searching and by
    polish_shrink_ratio (None: the same) once the start has a point that passed `check`."""
    from torchtraj.optim.sco import _Start

    solver = SCOSolver(SCOSettings(polish_shrink_ratio=ratio))
    searching = _Start(status=Status.RUNNING, s=0.1, mu=10.0)
    polishing = _Start(status=Status.RUNNING, s=0.1, mu=10.0, kept=(None, 0.0, 0, None))
    solver._shrink(searching)
    solver._shrink(polishing)
    assert searching.s == pytest.approx(0.1 * 0.1) and searching.running
    assert polishing.s == pytest.approx(0.1 * (0.1 if ratio is None else ratio)) and polishing.running
    with pytest.raises(ValueError, match="polish_shrink_ratio"):
        SCOSettings(polish_shrink_ratio=1.0)


@pytest.mark.parametrize("limit", [None, 1, 2])
def test_polish_rejects_ends_the_polish_at_a_rejected_step(limit):
    """With polish_rejects = k a polishing start stops (FEASIBLE) at its k-th rejected step, at its
    last accepted point; a searching start's rejections never count."""
    from torchtraj.optim.sco import _Start

    solver = SCOSolver(SCOSettings(polish_rejects=limit))
    searching = _Start(status=Status.RUNNING, s=0.1, mu=10.0)
    polishing = _Start(status=Status.RUNNING, s=0.1, mu=10.0, kept=(None, 0.0, 0, None))
    for k in range(1, 4):
        solver._shrink(searching)
        solver._shrink(polishing)
        assert searching.running and searching.rejects == 0
        assert polishing.running == (limit is None or k < limit)
        if not polishing.running:
            assert polishing.status == Status.FEASIBLE and polishing.s == pytest.approx(0.1 * 0.1 ** (k - 1))
            break
    with pytest.raises(ValueError, match="polish_rejects"):
        SCOSettings(polish_rejects=0)


def test_polish_rejects_on_an_obstacle_problem():
    """On a problem whose polish has rejected steps: with polish_rejects=1 the polish runs no more
    QPs, each start keeps a valid point (the stopped polish is checked) and takes at most one
    rejected step after it passed."""
    robot = make_robot("panda")
    problem, terms = _obstacle_problem(robot)
    init = problem.straight_line()
    full = SCOSolver(SCOSettings(polish_iters=30)).solve(problem, terms, init, check=_Recorder(lambda c, i: True))
    assert full.valid.all()
    rejected = int(full.work["qps_polish"][0] - full.work["steps_polish"][0])
    cut = SCOSolver(SCOSettings(polish_iters=30, polish_rejects=1)).solve(problem, terms, init,
                                                                         check=_Recorder(lambda c, i: True))
    assert rejected >= 2  # the polish has rejected steps (and the QP that found it converged)
    assert cut.valid.all() and int(cut.work["qps_polish"][0]) < int(full.work["qps_polish"][0])
    # a rejected step ends it: its QPs are its accepted steps and that one
    assert int(cut.work["qps_polish"][0] - cut.work["steps_polish"][0]) == 1 and cut.status[0] == Status.FEASIBLE
    assert cut.work["qps_search"].equal(full.work["qps_search"])


@pytest.mark.parametrize("limit, patient, abandon_after, stops", [
    (2, False, 10, True), (3, False, 10, False), (None, False, 10, False), (0, False, 10, False),
    (2, True, 10, False), (2, False, 0, False)])
def test_abandon_raises_stops_a_start_whose_trust_box_keeps_collapsing(limit, patient, abandon_after, stops):
    """A searching start whose trust box collapses at an infeasible point raises its penalty; with
    abandon_raises = k it is ABANDONED where it would raise it for the k-th time. Exempt: patient
    starts (refills given with stall False), starts that passed `check`, abandonment off."""
    from torchtraj.optim.sco import _Start

    solver = SCOSolver(SCOSettings(abandon_raises=limit, abandon_after=abandon_after))
    lin = type("Lin", (), {"violation": lambda self: 1.0, "merit": lambda self, mu: mu})()
    p = _Start(status=Status.RUNNING, s=1e-5, mu=10.0, lin=lin, patient=patient)
    solver._inner_converged(p)  # the first collapse: a penalty increase, whatever the limit
    assert p.running and p.increases == 1
    solver._inner_converged(p)  # the second
    assert (p.status == Status.ABANDONED) == stops and p.increases == (1 if stops else 2)
    kept = _Start(status=Status.RUNNING, s=1e-5, mu=10.0, lin=lin, kept=(None, 0.0, 0, None), increases=1)
    solver._inner_converged(kept)
    assert kept.running and kept.increases == 2  # a polishing start is never abandoned
    with pytest.raises(ValueError, match="abandon_raises"):
        SCOSettings(abandon_raises=-1)


def test_a_rejected_step_is_retried_clipped_to_the_shrunken_box():
    """`SCOSettings.retry_clipped`: after a rejected step the start first tries that step clipped to the
    shrunken trust box (and the joint limits), without a QP, if the model predicts an improvement."""
    from torchtraj.optim.sco import _Start

    robot = make_robot("panda")
    problem = _problem(robot, batch=1)
    lin = SCOSolver._linearize(problem, [JointVelocity(1.0, n=robot.n)], problem.free_part(_detour(problem)))[0][0]
    N = lin.cost_jac.shape[1]
    x = np.zeros(N)
    lo, hi = np.full(N, -1.0), np.full(N, 1.0)
    lo[:N // 2] = -0.005  # a lower joint limit 0.005 rad below x (inside the box) on half the variables
    p = _Start(status=Status.RUNNING, s=0.1 * 0.1, mu=10.0, lin=lin, merit=lin.merit(10.0))
    dx = -np.linalg.lstsq(lin.cost_jac, lin.cost_res, rcond=None)[0]  # the model's minimizer
    dx = 0.1 * dx / np.abs(dx).max()  # on the 0.1 box
    SCOSolver(SCOSettings())._offer_retry(p, dx, 0.1, x, lo, hi)
    clipped, improve, box = p.retry
    np.testing.assert_array_equal(clipped, np.clip(dx, np.maximum(lo, -p.s), p.s))
    assert (dx[:N // 2] < -0.005).any() and (dx[N // 2:] < -p.s).any()  # the limit and the box both bind
    assert box == 0.1 and improve == pytest.approx(p.merit - lin.model(clipped, 10.0)) and improve > 0
    p.retry = None
    SCOSolver(SCOSettings())._offer_retry(p, -dx, 0.1, x, lo, hi)  # uphill: no predicted improvement
    assert p.retry is None


@pytest.mark.parametrize("retry", [False, True])
def test_retried_clipped_steps_save_qps_and_replay_in_unroll(retry):
    """On an obstacle problem whose search rejects steps: with retry_clipped the start accepts clipped
    steps (recorded as `(s, mu, c)`, c = s · trust_shrink_ratio), TrajOpt's loop none; both converge,
    and the unrolled replay of the accepted steps ends at the solver's point."""
    from torchtraj._backward.unroll import unrolled_traj

    robot = make_robot("panda")
    problem, terms = _obstacle_problem(robot)
    init = problem.straight_line()
    res = {r: SCOSolver(SCOSettings(retry_clipped=r, abandon_after=0)).solve(problem, terms, init) for r in (False, True)}
    clipped = [s for s in res[True].steps[0] if len(s) == 3]
    assert all(len(s) == 2 for s in res[False].steps[0])
    assert clipped and all(c == pytest.approx(s * 0.1) for s, _, c in clipped)
    for r in (False, True):
        assert (res[r].status == Status.CONVERGED).all() and float(res[r].violation[0]) <= 1e-4
    out = res[retry]
    st = SCOSettings(retry_clipped=retry, abandon_after=0)
    x = problem.free_part(out.init).detach()
    replay = unrolled_traj(problem, terms, out, torch.zeros(1, dtype=torch.long), st, torch.ones(1, dtype=torch.bool))
    # the replay's value is the solver's; check the replayed point itself (before that substitution)
    from torchtraj._backward import unroll as U
    seen = {}
    orig = U.torch.index_put

    def spy(t, idx, v):
        if v.shape[1:] == x.shape[1:]:  # a replayed step's free waypoints (not the final (B, T, n) output)
            seen["x"] = v.detach().clone()
        return orig(t, idx, v)

    U.torch.index_put = spy
    try:
        unrolled_traj(problem, terms, out, torch.zeros(1, dtype=torch.long), st, torch.ones(1, dtype=torch.bool))
    finally:
        U.torch.index_put = orig
    torch.testing.assert_close(seen["x"][0], problem.free_part(out.traj)[0], atol=1e-5, rtol=0)
    assert replay.shape == out.traj.shape and x.shape[0] == 1


def test_mu0_sets_each_problems_initial_penalty():
    robot = make_robot("panda")
    problem, terms = _obstacle_problem(robot)
    init = problem.straight_line()
    B = init.shape[0]
    st = SCOSettings(abandon_after=0, max_iter=3)
    plain = SCOSolver(st).solve(problem, terms, init)
    same = SCOSolver(st).solve(problem, terms, init, mu0=torch.full((B,), st.initial_merit_coeff))
    assert plain.status.equal(same.status) and plain.qp_solves.equal(same.qp_solves)
    torch.testing.assert_close(plain.traj, same.traj, atol=0, rtol=0)
    # problem 0 resumes at a 100x penalty, problem 1 at the default: only problem 0 changes
    mu0 = torch.tensor([100.0 * st.initial_merit_coeff] + [st.initial_merit_coeff] * (B - 1))
    high = SCOSolver(st).solve(problem, terms, init, mu0=mu0)
    assert float(high.mu[0]) >= 100.0 * st.initial_merit_coeff
    assert float(plain.mu[0]) < 100.0 * st.initial_merit_coeff
    torch.testing.assert_close(high.traj[1:], plain.traj[1:], atol=0, rtol=0)
    for bad in (torch.zeros(B), torch.full((B,), float("nan")), torch.ones(B + 1)):
        with pytest.raises(ValueError, match="mu0"):
            SCOSolver(st).solve(problem, terms, init, mu0=bad)


def test_a_violated_row_at_a_stationary_point_of_its_constraint_is_not_dropped():
    """h = q² + 1 = 0 from q = 0, where ∂h/∂q = 0: the row is violated (h = 1) with a zero Jacobian
    on a free waypoint. Dropped as a constant, the loop called the point CONVERGED at violation 0;
    kept, the violation is seen and the start never converges."""
    robot = make_robot("panda")
    problem = _problem(robot, batch=1)
    init = problem.straight_line().clone()
    init[:, 1, 0] = 0.0
    res = SCOSolver(SCOSettings(abandon_after=20)).solve(problem, [JointVelocity(1.0, n=robot.n), _impossible(robot)],
                                                         init)
    assert res.status[0] != Status.CONVERGED
    assert float(res.violation[0]) >= 1.0 - 1e-9
