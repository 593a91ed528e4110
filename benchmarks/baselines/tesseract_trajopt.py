"""Tesseract's TrajOpt (PyPI ``tesseract-robotics==0.5.1``, SWIG bindings) as a baseline.

Install: ``pip install tesseract-robotics==0.5.1`` (CPython 3.11 x86-64 wheel, which bundles
its own Bullet, FCL, OSQP, KDL and OMPL 1.5 libraries; per DESIGN.md the newer nanobind
releases have no 3.11 wheel or need a newer libstdc++ than Debian 12's). The
package ships no robot files: the bundled torchtraj Panda is loaded as follows, all in
memory or in a temporary folder of the worker process:

- URDF: ``torchtraj/kinematics/robots/panda/panda.urdf`` with its ``<visual>`` elements removed (their
  meshes are not bundled) and ``package://meshes/`` replaced by the absolute mesh folder; a
  Python `ResourceLocator` resolves absolute paths.
- SRDF: generated from ``panda.srdf``, keeping the ``panda_arm`` chain group, its group
  states and every ``disable_collisions`` pair. Tesseract 0.5 rejects the original file
  ("SRDF: Error parsing srdf groups ... Group: 'hand' is empty or multiple types were
  provided!": the hand group mixes links, joints and a passive joint, and a group of groups
  follows). Two plugin configs are added, without which the environment has no kinematics
  and no contact checker: KDL chain kinematics for ``panda_arm`` (panda_link0 -> panda_link8)
  and Bullet contact managers. The wheel renames its plugin libraries with a hash
  (``libtesseract_collision_bullet_factories-1d716ea3.so``), so the configs name those files
  and the wheel's ``tesseract_robotics.libs`` folder. The ``discrete_plugins`` entries need the
  nested ``default:`` / ``plugins:`` form ("PluginInfoContainer, missing 'plugins' entry").
- Obstacles: each primitive of the PlanningScene becomes a link with one collision geometry
  (Box: full side lengths; Cylinder: radius, length; Sphere) on a fixed joint to
  ``panda_link0`` (the scenes are in the robot base frame).

Planning: `TrajOptMotionPlanner` with Tesseract's default profiles
(`TrajOptDefaultCompositeProfile`: velocity, acceleration and jerk smoothing; collision cost
margin 0.025 m coeff 20 and collision constraint margin 0.01 m coeff 20, both evaluated
DISCRETE_CONTINUOUS, contact test ALL; `TrajOptDefaultPlanProfile`: joint waypoints as
constraints; Tesseract's default SQP settings and OSQP), seeded with
the straight joint-space line of `n_steps` states (`generateInterpolatedProgram`). Success is
Tesseract's own verdict (`PlannerResponse.successful`).

Time budget. TrajOpt's own time limit (``BasicTrustRegionSQPParameters.max_time``) cannot be
reached from these bindings: `TrajOptSolverProfile` is abstract and no concrete solver profile
is bound, and the low-level `ConstructProblem`/`OptimizeProblem` path ignores
``ProblemConstructionInfo.opt_info`` (measured: max_iter=1 and 100 give the same result and
time). A failing problem ran 17 s (box 0001). So every solve runs in a worker process
(`TesseractTrajOpt`), which is killed when the budget is over (status "timeout") and started
again, outside the timed call, for the next problem. Other traps met: `ConstructProblem`
segfaults unless ``pci.kin`` is set; the Python `OptimizeProblem` wrapper passes a plotter
argument no overload accepts.
"""
from __future__ import annotations

import glob
import math
import os
import re
import subprocess
import sys
import tempfile
import time
import traceback
import xml.etree.ElementTree as ET
from multiprocessing import Pipe
from multiprocessing.connection import Connection

import numpy as np

__all__ = ["TesseractTrajOpt", "plan_tesseract_trajopt", "scene_primitives"]

_INSTALL = "pip install tesseract-robotics==0.5.1"
_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_PANDA_DIR = os.path.join(_ROOT, "torchtraj", "kinematics", "robots", "panda")
_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
_NAMESPACE = "TrajOptMotionPlannerTask"


# ---------------------------------------------------------------------------- scene parsing
def scene_primitives(scene_mapping) -> list:
    """The primitives of a MoveIt ``moveit_msgs/PlanningScene`` mapping (e.g. `yaml.safe_load`),
    or of a `torchtraj.World` of batch size 1 (its BOX, CYLINDER and SPHERE slots).

    Returns:
        list of dicts ``{"name", "type" ("box" | "cylinder" | "sphere"), "dimensions"
        (box: full side lengths (3,); cylinder: [height, radius]; sphere: [radius]),
        "position" (3,), "quaternion_xyzw" (4,)}`` in the scene's (robot base) frame. An
        object-level ``pose``, when present, is composed with each primitive pose.
    """
    if all(hasattr(scene_mapping, a) for a in ("kind", "size", "position", "quaternion", "mask")):
        return _world_primitives(scene_mapping)
    if not isinstance(scene_mapping, dict):
        raise TypeError(f"scene_mapping: expected a dict (a parsed PlanningScene) or a World, received "
                        f"{type(scene_mapping).__name__}")
    world = scene_mapping.get("world") or {}
    out = []
    for k, obj in enumerate(world.get("collision_objects") or []):
        name = str(obj.get("id", f"object{k}"))
        if obj.get("meshes"):
            raise ValueError(f"scene_mapping: object {name!r} has meshes; only primitives are supported")
        prims, poses = obj.get("primitives") or [], obj.get("primitive_poses") or []
        if len(prims) != len(poses):
            raise ValueError(f"scene_mapping: object {name!r} has {len(prims)} primitives but {len(poses)} poses")
        base = obj.get("pose")
        for j, (prim, pose) in enumerate(zip(prims, poses)):
            kind = str(prim.get("type", "")).lower()
            dims = [float(v) for v in prim.get("dimensions", [])]
            need = {"box": 3, "cylinder": 2, "sphere": 1}
            if kind not in need:
                raise ValueError(f"scene_mapping: object {name!r}: primitive type {kind!r} not in {sorted(need)}")
            if len(dims) != need[kind]:
                raise ValueError(f"scene_mapping: object {name!r}: {kind} needs {need[kind]} dimensions, "
                                 f"received {dims}")
            p = np.asarray(pose["position"], dtype=np.float64)
            q = np.asarray(pose["orientation"], dtype=np.float64)
            if base is not None:
                p, q = _compose(np.asarray(base["position"], float), np.asarray(base["orientation"], float), p, q)
            out.append({"name": name if len(prims) == 1 else f"{name}/{j}", "type": kind, "dimensions": dims,
                        "position": p.tolist(), "quaternion_xyzw": (q / np.linalg.norm(q)).tolist()})
    return out


def _world_primitives(world) -> list:
    """Primitives of a World (B = 1): BOX half extents -> full sides, CYLINDER (r, half length)
    -> [height, radius], SPHERE (r,); quaternion (w, x, y, z) -> (x, y, z, w)."""
    if world.kind.shape[0] != 1:
        raise ValueError(f"scene_mapping: expected a World of batch size 1, received {world.kind.shape[0]}")
    kinds = world.kind[0].tolist()
    size = world.size[0].detach().cpu().double().numpy()
    pos = world.position[0].detach().cpu().double().numpy()
    quat = world.quaternion[0].detach().cpu().double().numpy()
    mask = world.mask[0].tolist()
    names = world.names[0] if getattr(world, "names", None) else [f"obstacle{k}" for k in range(len(kinds))]
    out = []
    for k, kind in enumerate(kinds):
        if not mask[k]:
            continue
        if kind == 0:
            prim = ("box", (2.0 * size[k]).tolist())
        elif kind == 1:
            prim = ("sphere", [float(size[k, 0])])
        elif kind == 2:
            prim = ("cylinder", [2.0 * float(size[k, 1]), float(size[k, 0])])
        else:
            raise ValueError(f"scene_mapping: World slot {k} ({names[k]!r}) has kind {kind}; only BOX, SPHERE "
                             f"and CYLINDER are supported")
        w, x, y, z = quat[k] / np.linalg.norm(quat[k])
        out.append({"name": names[k], "type": prim[0], "dimensions": prim[1], "position": pos[k].tolist(),
                    "quaternion_xyzw": [x, y, z, w]})
    return out


def _quat_mul(a, b):  # (x, y, z, w) Hamilton product
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def _compose(p0, q0, p1, q1):
    v = np.array([p1[0], p1[1], p1[2], 0.0])
    qc = np.array([-q0[0], -q0[1], -q0[2], q0[3]])
    rotated = _quat_mul(_quat_mul(q0, v), qc)[:3]
    return p0 + rotated, _quat_mul(q0, q1)


# ---------------------------------------------------------------------------- the worker
def _lib(libs: str, stem: str) -> str:
    found = sorted(glob.glob(os.path.join(libs, f"lib{stem}-*.so"))) or sorted(glob.glob(os.path.join(libs, f"lib{stem}.so")))
    if not found:
        raise RuntimeError(f"tesseract-robotics: no lib{stem}*.so in {libs}")
    return os.path.basename(found[0])[3:-3]


def _robot_strings(cfg_dir: str, libs: str):
    """(urdf, srdf) strings of the bundled Panda for Tesseract (module doc), configs in cfg_dir."""
    contact = os.path.join(cfg_dir, "contact_managers.yaml")
    kin = os.path.join(cfg_dir, "kinematics.yaml")
    with open(contact, "w") as f:
        f.write(f"contact_manager_plugins:\n  search_paths:\n    - {libs}\n  search_libraries:\n"
                f"    - {_lib(libs, 'tesseract_collision_bullet_factories')}\n"
                "  discrete_plugins:\n    default: BulletDiscreteBVHManager\n    plugins:\n"
                "      BulletDiscreteBVHManager:\n        class: BulletDiscreteBVHManagerFactory\n"
                "  continuous_plugins:\n    default: BulletCastBVHManager\n    plugins:\n"
                "      BulletCastBVHManager:\n        class: BulletCastBVHManagerFactory\n")
    chain = "          config:\n            base_link: panda_link0\n            tip_link: panda_link8\n"
    with open(kin, "w") as f:
        f.write(f"kinematic_plugins:\n  search_paths:\n    - {libs}\n  search_libraries:\n"
                f"    - {_lib(libs, 'tesseract_kinematics_kdl_factories')}\n"
                "  fwd_kin_plugins:\n    panda_arm:\n      default: KDLFwdKinChain\n      plugins:\n"
                "        KDLFwdKinChain:\n          class: KDLFwdKinChainFactory\n" + chain +
                "  inv_kin_plugins:\n    panda_arm:\n      default: KDLInvKinChainLMA\n      plugins:\n"
                "        KDLInvKinChainLMA:\n          class: KDLInvKinChainLMAFactory\n" + chain)
    with open(os.path.join(_PANDA_DIR, "panda.urdf")) as f:
        urdf = f.read()
    urdf = re.sub(r"<visual>.*?</visual>", "", urdf, flags=re.S)
    urdf = urdf.replace("package://meshes/", os.path.join(_PANDA_DIR, "meshes") + "/")
    root = ET.parse(os.path.join(_PANDA_DIR, "panda.srdf")).getroot()
    keep = [e for e in root if (e.tag == "group" and e.get("name") == "panda_arm")
            or (e.tag == "group_state" and e.get("group") == "panda_arm") or e.tag == "disable_collisions"]
    srdf = ('<?xml version="1.0"?>\n<robot name="panda">\n'
            + "".join(ET.tostring(e, encoding="unicode") for e in keep)
            + f'<kinematics_plugin_config filename="{kin}"/>\n'
            + f'<contact_managers_plugin_config filename="{contact}"/>\n</robot>\n')
    return urdf, srdf


class _Session:
    """Worker side: one Tesseract environment of the Panda; each problem's obstacles are added
    before its solve and removed after it (`Environment.clone` returns a unique_ptr that the
    planner bindings do not accept)."""

    def __init__(self, cfg_dir: str):
        import tesseract_robotics
        from tesseract_robotics.tesseract_common import ResourceLocator, SimpleLocatedResource
        from tesseract_robotics.tesseract_environment import Environment

        class Locator(ResourceLocator):
            def __init__(self):
                super().__init__()

            def locateResource(self, url):  # noqa: N802 - Tesseract's name
                path = url[len("file://"):] if url.startswith("file://") else url
                return SimpleLocatedResource(url, path, self) if os.path.exists(path) else None

        libs = os.path.join(os.path.dirname(os.path.dirname(tesseract_robotics.__file__)), "tesseract_robotics.libs")
        urdf, srdf = _robot_strings(cfg_dir, libs)
        self.locator = Locator()  # must outlive the environment
        self.env = Environment()
        if not self.env.init(urdf, srdf, self.locator):
            raise RuntimeError("tesseract Environment.init failed on the generated Panda URDF/SRDF")
        self.joint_group = self.env.getJointGroup("panda_arm")
        self.joint_names = list(self.joint_group.getJointNames())
        if self.joint_names != _JOINTS:
            raise RuntimeError(f"unexpected joint group {self.joint_names}")
        self.added = []

    def clear(self) -> None:
        """Remove the obstacles of the last problem."""
        from tesseract_robotics.tesseract_environment import RemoveLinkCommand

        for name in self.added:
            command = RemoveLinkCommand(name)
            if not self.env.applyCommand(command):
                raise RuntimeError(f"could not remove obstacle link {name!r}")
        self.added = []

    def plan(self, primitives, start, goal, n_steps: int, profile: dict) -> dict:
        from tesseract_robotics.tesseract_command_language import (
            CompositeInstruction,
            InstructionPoly_as_MoveInstructionPoly,
            JointWaypoint,
            JointWaypointPoly_wrap_JointWaypoint,
            MoveInstruction,
            MoveInstructionPoly_wrap_MoveInstruction,
            MoveInstructionType_FREESPACE,
            ProfileDictionary,
            WaypointPoly_as_StateWaypointPoly,
        )
        from tesseract_robotics.tesseract_common import Isometry3d, ManipulatorInfo, Quaterniond, Translation3d
        from tesseract_robotics.tesseract_environment import AddLinkCommand
        from tesseract_robotics.tesseract_geometry import Box, Cylinder, Sphere
        from tesseract_robotics.tesseract_motion_planners import PlannerRequest
        from tesseract_robotics.tesseract_motion_planners_simple import generateInterpolatedProgram
        from tesseract_robotics.tesseract_motion_planners_trajopt import (
            TrajOptDefaultCompositeProfile,
            TrajOptDefaultPlanProfile,
            TrajOptMotionPlanner,
        )
        from tesseract_robotics.tesseract_scene_graph import Collision, Joint, JointType_FIXED, Link

        t0 = time.perf_counter()
        env = self.env  # obstacles are added, and removed again by `clear` after the solve
        keep = []  # every binding object stays referenced until the solve is over
        self.added = []
        for k, prim in enumerate(primitives):
            d = prim["dimensions"]
            if prim["type"] == "box":
                geom = Box(d[0], d[1], d[2])
            elif prim["type"] == "cylinder":
                geom = Cylinder(d[1], d[0])
            else:
                geom = Sphere(d[0])
            x, y, z, w = prim["quaternion_xyzw"]
            identity = Isometry3d.Identity()
            translation = Translation3d(*prim["position"])
            rotation = Quaterniond(w, x, y, z)
            moved = identity * translation
            pose = moved * rotation
            collision = Collision()
            collision.origin = pose
            collision.geometry = geom
            link = Link(f"obstacle_{k}")
            link.collision.append(collision)
            joint = Joint(f"obstacle_{k}_joint")
            joint.parent_link_name = "panda_link0"
            joint.child_link_name = link.getName()
            joint.type = JointType_FIXED
            command = AddLinkCommand(link, joint)
            if not env.applyCommand(command):
                raise RuntimeError(f"could not add obstacle {prim['name']!r}")
            self.added.append(link.getName())
            keep += [geom, identity, translation, rotation, moved, pose, collision, link, joint, command]
        env.setState(self.joint_names, np.asarray(start, dtype=np.float64))
        manip = ManipulatorInfo()
        manip.manipulator = "panda_arm"
        manip.tcp_frame = "panda_link8"
        manip.working_frame = "panda_link0"
        wp_start = JointWaypoint(self.joint_names, np.asarray(start, dtype=np.float64))
        wp_goal = JointWaypoint(self.joint_names, np.asarray(goal, dtype=np.float64))
        poly_start = JointWaypointPoly_wrap_JointWaypoint(wp_start)
        poly_goal = JointWaypointPoly_wrap_JointWaypoint(wp_goal)
        move_start = MoveInstruction(poly_start, MoveInstructionType_FREESPACE, "DEFAULT")
        move_goal = MoveInstruction(poly_goal, MoveInstructionType_FREESPACE, "DEFAULT")
        mpoly_start = MoveInstructionPoly_wrap_MoveInstruction(move_start)
        mpoly_goal = MoveInstructionPoly_wrap_MoveInstruction(move_goal)
        program = CompositeInstruction("DEFAULT")
        program.setManipulatorInfo(manip)
        program.appendMoveInstruction(mpoly_start)
        program.appendMoveInstruction(mpoly_goal)
        seed = generateInterpolatedProgram(program, env, 3.14, 1.0, 3.14, int(n_steps) - 1)
        plan_profile = TrajOptDefaultPlanProfile()
        composite = TrajOptDefaultCompositeProfile()
        cost_cfg = composite.collision_cost_config
        cnt_cfg = composite.collision_constraint_config
        for key, value in profile.items():  # validated by the parent
            target, attr = {"cost_margin": (cost_cfg, "safety_margin"), "cost_coeff": (cost_cfg, "coeff"),
                            "constraint_margin": (cnt_cfg, "safety_margin"), "constraint_coeff": (cnt_cfg, "coeff"),
                            "longest_valid_segment_length": (composite, "longest_valid_segment_length")}[key]
            setattr(target, attr, float(value))
        composite.collision_cost_config = cost_cfg
        composite.collision_constraint_config = cnt_cfg
        profiles = ProfileDictionary()
        profiles.addProfile(_NAMESPACE, "DEFAULT", plan_profile)
        profiles.addProfile(_NAMESPACE, "DEFAULT", composite)
        planner = TrajOptMotionPlanner(_NAMESPACE)
        request = PlannerRequest()
        request.instructions = seed
        request.env = env
        request.profiles = profiles
        keep += [manip, wp_start, wp_goal, poly_start, poly_goal, move_start, move_goal, mpoly_start, mpoly_goal,
                 program, seed, plan_profile, composite, cost_cfg, cnt_cfg, profiles, planner, request]
        t1 = time.perf_counter()
        response = planner.solve(request)
        t2 = time.perf_counter()
        results = response.results
        flat = results.flatten()
        traj = []
        for instruction in flat:
            move = InstructionPoly_as_MoveInstructionPoly(instruction)
            waypoint = move.getWaypoint()
            state = WaypointPoly_as_StateWaypointPoly(waypoint)
            traj.append(np.asarray(state.getPosition(), dtype=np.float64).ravel())
            keep += [instruction, move, waypoint, state]
        return {"success": bool(response.successful), "message": str(response.message),
                "traj": np.asarray(traj).reshape(-1, 7), "time_s": time.perf_counter() - t0,
                "setup_s": t1 - t0, "solve_s": t2 - t1}


def _serve(fd: int) -> None:
    """Worker process entry point: answer plan requests on the connection `fd`."""
    conn = Connection(fd)
    os.environ.setdefault("TRAJOPT_LOG_THRESH", "ERROR")
    with tempfile.TemporaryDirectory(prefix="torchtraj_tesseract_") as cfg_dir:
        try:
            session = _Session(cfg_dir)
        except Exception:  # noqa: BLE001 - reported to the parent
            conn.send({"ready": False, "error": traceback.format_exc()})
            return
        conn.send({"ready": True})
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                return
            if msg.get("cmd") == "close":
                return
            try:
                reply = session.plan(msg["primitives"], msg["start"], msg["goal"], msg["n_steps"], msg["profile"])
            except Exception:  # noqa: BLE001 - reported to the parent
                reply = {"error": traceback.format_exc()}
            conn.send(reply)
            try:
                session.clear()
            except Exception:  # noqa: BLE001 - a broken environment: exit, the parent restarts us
                return


# ---------------------------------------------------------------------------- the parent side
_PROFILE_KEYS = ("cost_margin", "cost_coeff", "constraint_margin", "constraint_coeff", "longest_valid_segment_length")


class TesseractTrajOpt:
    """Tesseract's TrajOpt on the bundled Panda, in a worker process that a budget can stop.

    Start it once and plan many problems (the robot is loaded once, outside the timed calls);
    use it as a context manager or call `close()`.

    Args:
        startup_timeout_s: how long the worker may take to load Tesseract and the robot.
        log_path: file for the worker's stdout/stderr (Tesseract is noisy); None discards it.
    """

    def __init__(self, startup_timeout_s: float = 120.0, log_path: str | None = None):
        try:
            import tesseract_robotics  # noqa: F401 - fail early, in the caller's process
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError(f"plan_tesseract_trajopt needs Tesseract's Python bindings: {_INSTALL}") from exc
        self.startup_timeout_s = float(startup_timeout_s)
        self.log_path = log_path
        self._proc = None
        self._conn = None
        self.restarts = 0

    # -- process management
    def _start(self) -> None:
        parent, child = Pipe(duplex=True)
        fd = child.fileno()
        code = (f"import sys; sys.path.insert(0, {_ROOT!r}); "
                f"from benchmarks.baselines.tesseract_trajopt import _serve; _serve({fd})")
        out = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL
        try:
            self._proc = subprocess.Popen([sys.executable, "-c", code], pass_fds=[fd], stdin=subprocess.DEVNULL,
                                          stdout=out, stderr=subprocess.STDOUT if self.log_path else out)
        finally:
            if self.log_path:
                out.close()
        child.close()
        self._conn = parent
        if not parent.poll(self.startup_timeout_s):
            self._kill()
            raise RuntimeError(f"the Tesseract worker did not start within {self.startup_timeout_s} s")
        try:
            hello = parent.recv()
        except EOFError:
            code = self._proc.wait()
            self._kill()
            raise RuntimeError(f"the Tesseract worker died while starting (exit code {code})") from None
        if not hello.get("ready"):
            self._kill()
            raise RuntimeError(f"the Tesseract worker could not load the Panda:\n{hello.get('error')}")

    def _kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()
        if self._conn is not None:
            self._conn.close()
        self._proc = self._conn = None

    def start(self) -> "TesseractTrajOpt":
        """Start the worker now (else the first `plan` does, before its timer)."""
        if self._proc is None or self._proc.poll() is not None:
            self._kill()
            self._start()
        return self

    def close(self) -> None:
        """Stop the worker."""
        if self._conn is not None and self._proc is not None and self._proc.poll() is None:
            try:
                self._conn.send({"cmd": "close"})
                self._proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                pass
        self._kill()

    def __enter__(self) -> "TesseractTrajOpt":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # -- planning
    def plan(self, scene_mapping, start, goal, n_steps: int = 32, time_budget_s: float = 10.0,
             profile: dict | None = None):
        """Plan one joint-goal problem among a PlanningScene's primitives.

        Args:
            scene_mapping: a parsed ``moveit_msgs/PlanningScene`` (dict) or a World (B = 1),
                in the robot base frame.
            start, goal: (7,) Panda joint configurations (panda_joint1..7).
            n_steps: waypoints of the trajectory, start and goal included (>= 3).
            time_budget_s: wall-time budget; past it the worker is killed (status "timeout").
            profile: optional overrides of Tesseract's defaults: "cost_margin" (0.025),
                "cost_coeff" (20), "constraint_margin" (0.01), "constraint_coeff" (20),
                "longest_valid_segment_length" (0.1).

        Returns:
            `BaselineResult` with `path` (n_steps, 7) (also on failure: TrajOpt's last
            iterate, for inspection; success False), status "converged", "failed",
            "timeout" or "error"; `info`: Tesseract's message, setup and solve seconds.
        """
        from benchmarks.baselines import BaselineResult, path_length

        prims = scene_primitives(scene_mapping)
        q0 = _config(start, "start")
        q1 = _config(goal, "goal")
        if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 3):
            raise ValueError(f"n_steps: expected an int >= 3, received {n_steps!r}")
        if not (isinstance(time_budget_s, (int, float)) and time_budget_s > 0 and math.isfinite(time_budget_s)):
            raise ValueError(f"time_budget_s: expected a positive number of seconds, received {time_budget_s!r}")
        profile = dict(profile or {})
        unknown = sorted(set(profile) - set(_PROFILE_KEYS))
        if unknown:
            raise ValueError(f"profile: unknown keys {unknown}; valid keys: {list(_PROFILE_KEYS)}")
        self.start()
        empty = np.zeros((0, 7))
        t0 = time.perf_counter()
        self._conn.send({"cmd": "plan", "primitives": prims, "start": q0, "goal": q1, "n_steps": int(n_steps),
                         "profile": profile})
        if not self._conn.poll(time_budget_s):
            elapsed = time.perf_counter() - t0
            self._kill()
            self.restarts += 1
            return BaselineResult(False, elapsed, empty, 0.0, "timeout", {"message": "killed at the time budget"})
        try:
            reply = self._conn.recv()
        except EOFError:
            elapsed = time.perf_counter() - t0
            code = self._proc.wait() if self._proc is not None else None
            self._kill()
            self.restarts += 1
            return BaselineResult(False, elapsed, empty, 0.0, "error", {"message": f"worker died (exit code {code})"})
        elapsed = time.perf_counter() - t0
        if "error" in reply:
            return BaselineResult(False, elapsed, empty, 0.0, "error", {"message": reply["error"]})
        traj = reply["traj"]
        info = {"message": reply["message"], "setup_s": reply["setup_s"], "solve_s": reply["solve_s"],
                "worker_time_s": reply["time_s"]}
        return BaselineResult(reply["success"], elapsed, traj, path_length(traj) if len(traj) > 1 else 0.0,
                              "converged" if reply["success"] else "failed", info)


def _config(x, name: str) -> np.ndarray:
    a = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, dtype=np.float64)
    if a.shape != (7,):
        raise ValueError(f"{name}: expected shape (7,) (panda_joint1..7), received {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values, received {a.tolist()}")
    return a


def plan_tesseract_trajopt(scene_mapping, start, goal, n_steps: int = 32, time_budget_s: float = 10.0,
                           planner: TesseractTrajOpt | None = None, profile: dict | None = None):
    """Plan one problem with Tesseract's TrajOpt (see `TesseractTrajOpt.plan` for the arguments).

    Without `planner`, a worker is started for this call and stopped after it (about 1 s, not
    counted in `time_s`); pass a started `TesseractTrajOpt` to plan many problems.
    """
    if planner is not None:
        return planner.plan(scene_mapping, start, goal, n_steps, time_budget_s, profile)
    with TesseractTrajOpt() as own:
        return own.plan(scene_mapping, start, goal, n_steps, time_budget_s, profile)
