"""PandaReach mechanics as pure batched functions, shared by `PandaReachEnv` and its vector twin.

Everything here works on a batch of B sub-environments at once (batch first): the single env
calls it with B = 1, the vector env with B = num_envs, so both run the same code and plan in one
`torchtraj.Planner` call. Randomness comes only from the numpy generators passed in (the envs'
``np_random``); nothing here holds state between calls.

Notation: B sub-environments, n joints, T plan waypoints, K obstacle slots, E encoded obstacles.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation
import torch
from torch import Tensor

from envs._checks import Timing, check_bool, check_int, check_number
from torchtraj import Planner, Status, World, validate_states
from torchtraj.data import MBMProblem

__all__ = ["ReachConfig", "ReachState", "sample_scene", "encode_obstacles", "observe", "reach_step",
           "warm_start", "valid_target", "obs_bounds", "PLANNER_ERROR", "OBSTACLE_FEATURES"]

PLANNER_ERROR = -1  # info["planner_status"] when the planner raised (the robot holds still)
OBSTACLE_FEATURES = 7  # per encoded obstacle: center (3), axis-aligned half extents (3), present (1)
EE_LINK = "panda_grasptarget"


@dataclass(frozen=True)
class ReachConfig:
    """Constants of PandaReach (see the env docstring for their meaning)."""

    n_steps: int = 8
    n_exec: int = 3
    max_delta: float = 1.0
    target_margin: float = 0.01
    goal_tolerance: float = 0.05
    clearance_cap: float = 0.10
    clearance_safe: float = 0.05
    w_clearance: float = 0.5
    w_smooth: float = 0.1
    blocked_penalty: float = 1.0
    success_bonus: float = 5.0
    max_obstacles: int = 24
    scene_shift: float = 0.03
    scene_yaw: float = 0.05
    object_shift: float = 0.02
    object_radius: float = 0.08
    max_scene_tries: int = 10
    warm_start: bool = True

    def __post_init__(self):
        check_int("n_steps", self.n_steps, 3)
        check_int("n_exec", self.n_exec, 1, self.n_steps - 1, what=f" (n_steps - 1 = {self.n_steps - 1})")
        if not self.max_delta > 0:  # NaN fails here too
            raise ValueError(f"max_delta: expected > 0 (rad), got {self.max_delta!r}")
        check_number("max_delta", self.max_delta)
        check_int("max_obstacles", self.max_obstacles, 0)
        check_bool("warm_start", self.warm_start)


@dataclass
class ReachState:
    """Per-sub-environment state, batch first (float64).

    Attributes:
        q: (B, n) joint positions. goal: (B, n) joint goal. ee_goal: (B, 3) goal position of the hand.
        obstacles: (B, E, 7) fixed-size obstacle encoding (constant during an episode).
        plan: (B, T, n) the last plan (meaningful where has_plan). has_plan: (B,) bool.
        last_dq: (B, n) the last executed joint motion.
    """

    q: Tensor
    goal: Tensor
    ee_goal: Tensor
    obstacles: Tensor
    plan: Tensor
    has_plan: Tensor
    last_dq: Tensor

    def select(self, index) -> "ReachState":
        return ReachState(**{k: getattr(self, k)[index] for k in self.__dataclass_fields__})

    @staticmethod
    def cat(states: list["ReachState"]) -> "ReachState":
        return ReachState(**{k: torch.cat([getattr(s, k) for s in states]) for k in ReachState.__dataclass_fields__})


def _ee(robot, q: Tensor) -> Tensor:
    return robot.link_poses(q)[:, robot.link_index(EE_LINK), :3, 3]  # (B, 3)


def perturb_world(world: World, rng: np.random.Generator, config: ReachConfig) -> World:
    """MotionBenchMaker's idea on a nominal scene (B = 1): the whole scene moves rigidly (a shift in
    x, y and a yaw about the scene's centroid), and each small object (bounding radius below
    ``object_radius``) moves on its own in x, y."""
    pos = world.position[0].detach().cpu().numpy().astype(np.float64)  # (K, 3)
    quat = world.quaternion[0].detach().cpu().numpy().astype(np.float64)  # (K, 4)
    small = (world.bounding_radius()[0].detach().cpu().numpy() < config.object_radius)  # (K,)
    yaw = rng.uniform(-config.scene_yaw, config.scene_yaw)
    shift = np.concatenate([rng.uniform(-config.scene_shift, config.scene_shift, 2), [0.0]])
    obj = np.concatenate([rng.uniform(-config.object_shift, config.object_shift, (len(pos), 2)),
                          np.zeros((len(pos), 1))], 1) * small[:, None]  # (K, 3)
    turn = Rotation.from_euler("z", yaw)
    center = pos.mean(0, keepdims=True) if len(pos) else np.zeros((1, 3))
    new_pos = turn.apply(pos - center) + center + shift + obj if len(pos) else pos
    # World quaternions are (w, x, y, z), scipy's (x, y, z, w)
    new_quat = np.roll((turn * Rotation.from_quat(np.roll(quat, -1, axis=1))).as_quat(), 1, axis=1) if len(pos) else quat
    like = world.position
    return world.replace(position=torch.as_tensor(new_pos, dtype=like.dtype, device=like.device)[None],
                         quaternion=torch.as_tensor(new_quat, dtype=like.dtype, device=like.device)[None])


def encode_obstacles(world: World, reference: Tensor, count: int) -> Tensor:
    """(B, E, 7): for the E slots nearest ``reference (B, 3)``, center (3), axis-aligned half extents (3)
    and 1 (present); zero rows pad. Boxes use their rotated half extents, other shapes their bounding
    sphere."""
    B, K = world.kind.shape
    R = world.rotations()  # (B, K, 3, 3)
    box = (R.abs() @ world.size.unsqueeze(-1)).squeeze(-1)  # (B, K, 3)
    half = torch.where((world.kind == 0)[..., None], box, world.bounding_radius()[..., None].expand(B, K, 3))
    feat = torch.cat([world.position, half, torch.ones_like(half[..., :1])], -1)  # (B, K, 7)
    dist = (world.position - reference[:, None]).norm(dim=-1).masked_fill(~world.mask, math.inf)  # (B, K)
    order = dist.argsort(dim=1, stable=True)[:, :count]  # (B, min(K, E))
    picked = feat.gather(1, order[..., None].expand(-1, -1, OBSTACLE_FEATURES))  # (B, min(K, E), 7)
    picked = picked * world.mask.gather(1, order)[..., None]  # zero padding slots
    out = feat.new_zeros(B, count, OBSTACLE_FEATURES)
    out[:, : picked.shape[1]] = picked
    return out


def sample_scene(problems: list[MBMProblem], rng: np.random.Generator, robot, config: ReachConfig):
    """One episode's scene: a problem drawn from ``problems``, perturbed until its start and goal are
    valid (collision-free, within limits; the nominal scene after ``max_scene_tries``).

    Returns:
        (ReachState of batch 1, World of batch 1, problem name).
    """
    dtype = robot.dtype
    prob = problems[int(rng.integers(len(problems)))]
    nominal = prob.world.to(dtype=dtype)
    start, goal = prob.start.to(dtype)[None], prob.goal.to(dtype)[None]  # (1, n)
    world = nominal
    for _ in range(config.max_scene_tries):
        cand = perturb_world(nominal, rng, config)
        if bool(validate_states(robot, cand.expand(2), torch.cat([start, goal])).all()):
            world = cand
            break
    ee_goal = _ee(robot, goal)  # (1, 3)
    T, n = config.n_steps, robot.n
    state = ReachState(q=start, goal=goal, ee_goal=ee_goal,
                       obstacles=encode_obstacles(world, ee_goal, config.max_obstacles),
                       plan=start[:, None].expand(1, T, n).clone(), has_plan=torch.zeros(1, dtype=torch.bool),
                       last_dq=torch.zeros_like(start))
    return state, world, prob.name


def obs_bounds(robot, config: ReachConfig) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of the observation: [-1, 1] for scaled joints, +-(upper - lower) for joint
    differences, +-2 m for the hand, +-10 m (centers), [0, 10] m (half extents), [0, 1] (present)."""
    span = (robot.upper - robot.lower).detach().cpu().numpy()
    one = np.ones(robot.n)
    obst = np.tile(np.array([10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 1.0]), config.max_obstacles)
    obst_lo = np.tile(np.array([-10.0, -10.0, -10.0, 0.0, 0.0, 0.0, 0.0]), config.max_obstacles)
    high = np.concatenate([one, one, span, span, np.full(6, 2.0), obst])
    low = np.concatenate([-one, -one, -span, -span, np.full(6, -2.0), obst_lo])
    return low.astype(np.float32), high.astype(np.float32)


def observe(state: ReachState, robot, config: ReachConfig) -> np.ndarray:
    """(B, 34 + 7 E) float32: q and goal scaled to [-1, 1] by the joint limits, goal - q (rad), the
    last executed motion (rad), hand position and its goal (m), the obstacle encoding; clipped to
    `obs_bounds`."""
    lo, hi = robot.lower.to(state.q), robot.upper.to(state.q)
    scale = lambda q: 2 * (q - lo) / (hi - lo) - 1  # noqa: E731
    parts = [scale(state.q), scale(state.goal), state.goal - state.q, state.last_dq, _ee(robot, state.q),
             state.ee_goal, state.obstacles.flatten(1)]
    obs = torch.cat(parts, 1).detach().cpu().numpy().astype(np.float32)  # (B, obs_dim)
    return np.clip(obs, *obs_bounds(robot, config))


def warm_start(state: ReachState, target: Tensor, config: ReachConfig) -> tuple[Tensor, Tensor]:
    """(B, T, n) initial trajectories and (B,) bool warm: where a previous plan exists, its unexecuted
    part (it starts at the current q) re-timed over T waypoints, bent linearly so it ends at the new
    target; elsewhere the straight line (what the planner would use)."""
    T = config.n_steps
    s = torch.linspace(0, 1, T, dtype=state.q.dtype)[None, :, None]  # (1, T, 1)
    straight = state.q[:, None] + s * (target - state.q)[:, None]  # (B, T, n)
    if not config.warm_start:
        return straight, torch.zeros_like(state.has_plan)
    rest = state.plan[:, config.n_exec:]  # (B, T - n_exec, n)
    u = s[0, :, 0] * (rest.shape[1] - 1)  # (T,) positions along the remainder
    i0 = u.floor().long().clamp(max=rest.shape[1] - 2) if rest.shape[1] > 1 else torch.zeros(T, dtype=torch.long)
    frac = (u - i0)[None, :, None]  # (1, T, 1)
    i1 = (i0 + 1).clamp(max=rest.shape[1] - 1)
    shifted = rest[:, i0] * (1 - frac) + rest[:, i1] * frac  # (B, T, n)
    shifted = shifted + s * (target - shifted[:, -1])[:, None] + (1 - s) * (state.q - shifted[:, 0])[:, None]
    warm = state.has_plan
    return torch.where(warm[:, None, None], shifted, straight), warm


def _clearance(collision, q: Tensor, world: World, cap: float) -> Tensor:
    """(B,) smallest signed distance (m) robot-obstacle at q (B, n), capped at ``cap``."""
    rows = collision.rows(q[:, None], world, d_max=cap, continuous=False, self_collision=False)
    out = q.new_full((q.shape[0],), cap)
    if rows.num_rows:
        out = out.scatter_reduce(0, rows.batch, rows.sd.to(q), reduce="amin")
    return out


def valid_target(collision, q: Tensor, target: Tensor, world: World, margin: float) -> tuple[Tensor, Tensor]:
    """The target pulled towards q until collision-free: ``q + a (target - q)`` for the largest
    ``a`` in (1, 3/4, 1/2, 1/4) whose configuration keeps ``margin`` (m) from obstacles and itself
    (one batched collision query), else ``a = 0``. Returns (targets (B, n), a (B,))."""
    alphas = q.new_tensor([1.0, 0.75, 0.5, 0.25])  # (A,)
    cand = q[:, None] + alphas[None, :, None] * (target - q)[:, None]  # (B, A, n)
    rows = collision.rows(cand, world, d_max=margin, continuous=False, self_collision=True)
    bad = torch.zeros(cand.shape[:2], dtype=torch.bool, device=q.device)  # (B, A)
    bad[rows.batch, rows.time] = True
    free = torch.cat([~bad, torch.ones_like(bad[:, :1])], 1)  # (B, A + 1): a = 0 (q itself) always taken
    first = free.long().argmax(1)  # (B,) first free candidate
    a = torch.cat([alphas, alphas.new_zeros(1)])[first]  # (B,)
    return q + a[:, None] * (target - q), a


def reach_step(state: ReachState, world: World, action: Tensor, planner: Planner, collision, config: ReachConfig):
    """One step of B sub-environments: aim, plan (one batched planner call), execute, reward.

    Args:
        state: the `ReachState` (B). world: a World of batch B.
        action: (B, n) in [-1, 1]: the target is ``q + max_delta * action``, clipped to the joint limits.
        planner: a `torchtraj.Planner` (backward="none"). collision: its `CollisionModel` (clearance).
        config: `ReachConfig`.

    Returns:
        (new state, reward (B,) float64 numpy, terminated (B,) bool numpy, info: dict of (B,) numpy arrays).
    """
    robot = planner.robot
    B, n = state.q.shape
    target = torch.minimum(torch.maximum(state.q + config.max_delta * action, robot.lower.to(state.q)),
                           robot.upper.to(state.q))  # (B, n)
    target, scale = valid_target(collision, state.q, target, world, config.target_margin)
    init, warm = warm_start(state, target, config)
    t0 = time.perf_counter()
    try:
        with torch.no_grad():
            res = planner(state.q, target, world, init=init)
        traj, status = res.traj.detach(), res.status.cpu()
        iters, qps, success = res.iterations.cpu(), res.qp_solves.cpu(), res.success.cpu()
        v = res.validation
        first = v.first_time.cpu()
        ok = v.in_limits.cpu() & ((first < 0) | (first >= config.n_exec))  # executed segments valid
        error = ""
    except Exception as err:  # a planner failure is reported in info, never raised from step
        traj, status = init, torch.full((B,), PLANNER_ERROR)
        iters = qps = torch.zeros(B, dtype=torch.long)
        success = ok = torch.zeros(B, dtype=torch.bool)
        error = f"{type(err).__name__}: {err}"
    plan_time = time.perf_counter() - t0
    ok_t = ok.to(state.q.device)
    q_new = torch.where(ok_t[:, None], traj[:, config.n_exec], state.q)  # (B, n)
    dq = q_new - state.q  # (B, n)
    d_old = (state.goal - state.q).norm(dim=-1)  # (B,)
    d_new = (state.goal - q_new).norm(dim=-1)
    clear = _clearance(collision, q_new, world, config.clearance_cap)  # (B,)
    reached = d_new <= config.goal_tolerance
    reward = ((d_old - d_new)
              - config.w_clearance * (config.clearance_safe - clear).clamp(min=0) / config.clearance_safe
              - config.w_smooth * (dq - state.last_dq).square().sum(-1)
              - config.blocked_penalty * (~ok_t).double()
              + config.success_bonus * reached.double())
    new = ReachState(q=q_new, goal=state.goal, ee_goal=state.ee_goal, obstacles=state.obstacles,
                     plan=torch.where(ok_t[:, None, None], traj, state.plan), has_plan=ok_t.clone(), last_dq=dq)
    info = {
        "planner_status": status.numpy().astype(np.int64),
        "planner_iterations": iters.numpy().astype(np.int64),
        "qp_solves": qps.numpy().astype(np.int64),
        "plan_success": success.numpy().astype(bool),
        "warm_start": warm.cpu().numpy().astype(bool),
        "plan_time": np.array([Timing(plan_time)] * B, dtype=object),
        "blocked": (~ok).numpy().astype(bool),
        "clearance": clear.cpu().numpy(),
        "distance": d_new.cpu().numpy(),
        "target_scale": scale.cpu().numpy(),
    }
    if error:
        info["planner_error"] = np.array([error] * B, dtype=object)
    return new, reward.cpu().numpy().astype(np.float64), reached.cpu().numpy().astype(bool), info


def status_name(code: int) -> str:
    """The `torchtraj.Status` name of a planner status code (or "PLANNER_ERROR")."""
    return "PLANNER_ERROR" if code == PLANNER_ERROR else Status(int(code)).name
