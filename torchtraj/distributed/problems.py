"""Problem sets as data: an in-memory `ProblemSet`, its loaders and its compact tensor shard format.

A `ProblemSet` is N joint-goal planning problems: ``ids`` (N unique strings), ``start (N, n)``,
``goal (N, n)`` and a `World` of batch N (or 1, shared by all). Three sources load into it:

- the bundled MotionBenchMaker Panda archive (`ProblemSet.from_mbm`, through
  `torchtraj.data.load_mbm_problems`);
- a folder of MotionBenchMaker YAML files (`ProblemSet.from_yaml_folder`): every
  ``sceneNNNN.yaml`` (``moveit_msgs/PlanningScene``) beside its ``requestNNNN.yaml``
  (``moveit_msgs/MotionPlanRequest`` with a joint goal), in any depth of sub-folders; the
  scene goes through `World.from_planning_scene`;
- a tensor shard (`ProblemSet.load` / `ProblemSet.save`), the format for generated problems: one
  ``.npz`` file (numpy's zip of arrays, no pickle) with the keys

  ============================ ================ =========================================
  key                          shape, dtype      meaning
  ============================ ================ =========================================
  ``start``, ``goal``          (N, n) float      joint configurations
  ``ids``                      (N,) str          optional (default ``"0"``, ``"1"``, ...)
  ``joint_names``              (n,) str          optional: the order of start and goal
  ``world_kind``               (W, K) int        `ObstacleKind` values, W = N or 1
  ``world_size``               (W, K, 3) float   World conventions (see `torchtraj.World`)
  ``world_position``           (W, K, 3) float
  ``world_quaternion``         (W, K, 4) float   (w, x, y, z)
  ``world_mask``               (W, K) bool       real obstacle slots
  ``world_names``              (W, K) str        optional
  ``world_mesh_slot``          (M, 2) int        optional: (world, slot) of each MESH slot
  ``world_mesh_count``         (M,) int          its number of vertices
  ``world_mesh_vertices``      (sum, 3) float    all their object-frame vertices, in order
  ============================ ================ =========================================

  Without the ``world_*`` keys the problems are in free space.
"""
from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import yaml
from torch import Tensor

from torchtraj.collision.world import ObstacleKind, World
from torchtraj.data import load_mbm_problems

__all__ = ["ProblemSet", "load_problems"]

_Loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_SCENE = re.compile(r"^scene(\d+)\.ya?ml$")


@dataclass
class ProblemSet:
    """N joint-goal problems (see the module doc).

    Attributes:
        ids: N unique problem names (they key the output shards).
        start: (N, n) float64 start configurations.
        goal: (N, n) float64 joint goals.
        world: a `World` of batch N, or 1 (shared by every problem), or None (free space).
        joint_names: the order of the n joints, or None (the robot's order is assumed).
        source: a short description of where the set came from (kept in the run's manifest).
    """

    ids: list
    start: Tensor
    goal: Tensor
    world: World | None = None
    joint_names: list | None = None
    source: str = "memory"

    def __post_init__(self):
        if not isinstance(self.start, Tensor) or self.start.dim() != 2 or not self.start.is_floating_point():
            raise ValueError(f"start: expected a float tensor (N, n), received "
                             f"{tuple(self.start.shape) if isinstance(self.start, Tensor) else type(self.start).__name__}")
        N, n = self.start.shape
        if not isinstance(self.goal, Tensor) or tuple(self.goal.shape) != (N, n):
            raise ValueError(f"goal: expected a tensor of shape ({N}, {n}) like start, received "
                             f"{tuple(self.goal.shape) if isinstance(self.goal, Tensor) else type(self.goal).__name__}")
        self.start = self.start.detach().to(torch.float64)
        self.goal = self.goal.detach().to(torch.float64)
        self.ids = [str(i) for i in self.ids]
        if len(self.ids) != N:
            raise ValueError(f"ids: expected {N} names (one per problem), received {len(self.ids)}")
        if len(set(self.ids)) != N:
            dup = sorted({i for i in self.ids if self.ids.count(i) > 1})[:5]
            raise ValueError(f"ids: expected unique names, received duplicates {dup}")
        if self.world is not None:
            if not isinstance(self.world, World):
                raise TypeError(f"world: expected a torchtraj.World or None, received {type(self.world).__name__}")
            if self.world.batch_size not in (1, N):
                raise ValueError(f"world: expected batch_size 1 or N = {N}, received {self.world.batch_size}")
            self.world = self.world.to(dtype=torch.float64, device="cpu")
        if self.joint_names is not None:
            self.joint_names = [str(j) for j in self.joint_names]
            if len(self.joint_names) != n:
                raise ValueError(f"joint_names: expected {n} names, received {len(self.joint_names)}")

    def __len__(self) -> int:
        return len(self.ids)

    def select(self, index: Sequence[int]) -> "ProblemSet":
        """The sub-set at these positions (the world shared when it is a single one)."""
        idx = [int(i) for i in index]
        sel = torch.tensor(idx, dtype=torch.long)
        world = self.world if self.world is None or self.world.batch_size == 1 else self.world[idx]
        return ProblemSet([self.ids[i] for i in idx], self.start[sel], self.goal[sel], world,
                          self.joint_names, self.source)

    # ------------------------------------------------------------------ sources
    @classmethod
    def from_mbm(cls, families: Sequence[str] | str | None = None,
                 joint_names: Sequence[str] | None = None) -> "ProblemSet":
        """The bundled MotionBenchMaker Panda problems (`torchtraj.data.load_mbm_problems`), ids ``family/NNNN``."""
        probs = load_mbm_problems(families, joint_names=joint_names, dtype=torch.float64)
        fams = "all" if families is None else (families if isinstance(families, str) else ",".join(families))
        return cls([p.name for p in probs], torch.stack([p.start for p in probs]), torch.stack([p.goal for p in probs]),
                   World.stack([p.world for p in probs]), list(joint_names) if joint_names else None,
                   f"mbm:{fams}")

    @classmethod
    def from_yaml_folder(cls, folder: str | os.PathLike, joint_names: Sequence[str]) -> "ProblemSet":
        """MotionBenchMaker YAML problems under ``folder`` (``sceneNNNN.yaml`` + ``requestNNNN.yaml``).

        Args:
            folder: searched recursively; ids are ``<sub-folder>/NNNN`` relative to it.
            joint_names: the robot's joint order (start and goal are read by name).
        """
        folder = os.fspath(folder)
        if not os.path.isdir(folder):
            raise ValueError(f"folder: expected a directory of MotionBenchMaker YAML files, received {folder!r}")
        names = [str(j) for j in joint_names]
        ids, starts, goals, worlds = [], [], [], []
        for root, dirs, files in os.walk(folder):
            dirs.sort()
            for f in sorted(files):
                m = _SCENE.match(f)
                if not m:
                    continue
                req = os.path.join(root, f"request{m.group(1)}.yaml")
                if not os.path.exists(req):
                    raise ValueError(f"{os.path.join(root, f)}: no request file {req!r} beside the scene")
                start, goal = _read_request(req, names)
                worlds.append(World.from_planning_scene(os.path.join(root, f), dtype=torch.float64))
                rel = os.path.relpath(root, folder)
                ids.append(m.group(1) if rel == "." else f"{rel.replace(os.sep, '/')}/{m.group(1)}")
                starts.append(start)
                goals.append(goal)
        if not ids:
            raise ValueError(f"folder: no sceneNNNN.yaml files under {folder!r}")
        return cls(ids, torch.tensor(np.stack(starts)), torch.tensor(np.stack(goals)), World.stack(worlds), names,
                   f"yaml:{os.path.abspath(folder)}")

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ProblemSet":
        """A tensor shard written by `save` (or by any program following the module doc's keys)."""
        path = os.fspath(path)
        try:
            data = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise ValueError(f"path: could not read a problem shard (.npz) at {path!r}: {err}") from None
        with data:
            for key in ("start", "goal"):
                if key not in data:
                    raise ValueError(f"{path}: expected key {key!r} in the problem shard, found {sorted(data.files)}")
            start, goal = torch.from_numpy(data["start"]).double(), torch.from_numpy(data["goal"]).double()
            ids = data["ids"].tolist() if "ids" in data else [str(i) for i in range(len(start))]
            joints = data["joint_names"].tolist() if "joint_names" in data else None
            world = _world_from_arrays(data, path) if "world_kind" in data else None
        return cls(ids, start, goal, world, joints, f"shard:{os.path.abspath(path)}")

    def save(self, path: str | os.PathLike) -> None:
        """Write the set as a tensor shard (module doc; zip-compressed), atomically (temporary file, then rename)."""
        arrays = {"start": self.start.numpy(), "goal": self.goal.numpy(), "ids": np.array(self.ids, dtype=str)}
        if self.joint_names is not None:
            arrays["joint_names"] = np.array(self.joint_names, dtype=str)
        if self.world is not None:
            arrays.update(_world_arrays(self.world))
        atomic_savez(os.fspath(path), arrays, compress=True)

    # ------------------------------------------------------------------ identity
    def fingerprint(self) -> str:
        """sha256 of ids, start, goal and world: two sets with the same fingerprint plan the same."""
        h = hashlib.sha256()
        h.update("\n".join(self.ids).encode())
        arrays = {"start": self.start.numpy(), "goal": self.goal.numpy()}
        if self.world is not None:
            arrays.update(_world_arrays(self.world))
            arrays.pop("world_names")
        for key in sorted(arrays):
            a = np.ascontiguousarray(arrays[key])
            h.update(f"{key}{a.shape}{a.dtype}".encode())
            h.update(a.tobytes())
        return h.hexdigest()


def load_problems(problems, joint_names: Sequence[str] | None = None) -> ProblemSet:
    """A `ProblemSet` from any accepted source.

    Args:
        problems: a `ProblemSet`; a list of `torchtraj.data.MBMProblem`; ``"mbm"`` or
            ``"mbm:box,cage"`` (the bundled archive, all or some families); a path to a
            ``.npz`` tensor shard; or a folder of MotionBenchMaker YAML files.
        joint_names: the robot's joint order (needed by the YAML folder and MBM sources).
    """
    if isinstance(problems, ProblemSet):
        return problems
    if isinstance(problems, (list, tuple)) and problems and all(hasattr(p, "world") and hasattr(p, "name")
                                                                for p in problems):
        return ProblemSet([p.name for p in problems], torch.stack([p.start for p in problems]),
                          torch.stack([p.goal for p in problems]), World.stack([p.world for p in problems]),
                          list(joint_names) if joint_names else None, "mbm:list")
    if isinstance(problems, (str, os.PathLike)):
        spec = os.fspath(problems)
        if spec == "mbm" or spec.startswith("mbm:"):
            fams = spec[4:].split(",") if spec.startswith("mbm:") and spec[4:] else None
            return ProblemSet.from_mbm(fams, joint_names)
        if os.path.isdir(spec):
            if joint_names is None:
                raise ValueError("joint_names: expected the robot's joint names to read a YAML folder, received None")
            return ProblemSet.from_yaml_folder(spec, joint_names)
        if spec.endswith(".npz"):
            return ProblemSet.load(spec)
        raise ValueError(f"problems: expected 'mbm', 'mbm:<families>', a .npz problem shard or a folder of "
                         f"MotionBenchMaker YAML files, received {spec!r}")
    raise TypeError(f"problems: expected a ProblemSet, a list of MBMProblem or a path, received {type(problems).__name__}")


# ---------------------------------------------------------------------- helpers
def atomic_savez(path: str, arrays: Mapping[str, np.ndarray], compress: bool = False) -> None:
    """``np.savez`` (``np.savez_compressed`` with ``compress``) to ``path`` through a temporary file in the same folder and ``os.replace``.

    A reader sees either no file or the complete one: ``os.replace`` is atomic on POSIX within
    one file system, and the data is flushed to disk before it. A crash leaves at most a
    ``.tmp`` file, which nothing reads.
    """
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}.{os.urandom(4).hex()}.tmp")
    try:
        with open(tmp, "wb") as f:
            (np.savez_compressed if compress else np.savez)(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _read_request(path: str, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    try:
        with open(path, encoding="utf-8") as f:
            req = yaml.load(f, Loader=_Loader)
        js = req["start_state"]["joint_state"]
        start_map = dict(zip(js["name"], js["position"]))
        goal_map = {c["joint_name"]: c["position"] for c in req["goal_constraints"][0]["joint_constraints"]}
    except (yaml.YAMLError, KeyError, IndexError, TypeError) as err:
        raise ValueError(f"{path}: expected a MotionPlanRequest with start_state.joint_state and joint "
                         f"goal_constraints: {type(err).__name__} {err}") from None
    out = []
    for what, values in (("start_state", start_map), ("goal_constraints", goal_map)):
        missing = [j for j in names if j not in values]
        if missing:
            raise ValueError(f"{path} {what}: no value for joints {missing}")
        out.append(np.array([values[j] for j in names], dtype=np.float64))
    return out[0], out[1]


def _world_arrays(world: World) -> dict[str, np.ndarray]:
    out = {"world_kind": world.kind.numpy(), "world_size": world.size.detach().numpy(),
           "world_position": world.position.detach().numpy(), "world_quaternion": world.quaternion.detach().numpy(),
           "world_mask": world.mask.numpy(), "world_names": np.array(world.names, dtype=str).reshape(world.kind.shape)}
    slots, counts, verts = [], [], []
    for b, row in enumerate(world.mesh_vertices):
        for k, v in enumerate(row):
            if v is not None and int(world.kind[b, k]) == int(ObstacleKind.MESH):
                v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
                slots.append((b, k))
                counts.append(len(v))
                verts.append(v)
    if slots:
        out["world_mesh_slot"] = np.array(slots, dtype=np.int64)
        out["world_mesh_count"] = np.array(counts, dtype=np.int64)
        out["world_mesh_vertices"] = np.concatenate(verts, 0)
    return out


def _world_from_arrays(data, path: str) -> World:
    kind = torch.from_numpy(data["world_kind"].astype(np.int64))
    W, K = kind.shape
    names = data["world_names"].tolist() if "world_names" in data else None
    verts = [[None] * K for _ in range(W)]
    if "world_mesh_slot" in data:
        ends = np.cumsum(data["world_mesh_count"])
        allv = data["world_mesh_vertices"]
        for (b, k), e, c in zip(data["world_mesh_slot"].tolist(), ends.tolist(), data["world_mesh_count"].tolist()):
            verts[b][k] = allv[e - c: e]
    try:
        return World(kind, torch.from_numpy(data["world_size"]).double(), torch.from_numpy(data["world_position"]).double(),
                     torch.from_numpy(data["world_quaternion"]).double(), torch.from_numpy(data["world_mask"].astype(bool)),
                     names, verts)
    except KeyError as err:
        raise ValueError(f"{path}: world_kind given but {err} missing (see torchtraj.distributed.problems)") from None
