"""The collision interface: rows of signed distance and their linearization (TrajOpt §IV-V).

A `CollisionModel` turns a batch of trajectories ``(B, T, n)`` and a batched `World` into
`CollisionRows`, one row per (waypoint or segment, robot link, obstacle or other link) pair
whose signed distance is below ``d_max`` (the caller passes ``d_safe + d_check``). Each row
carries the linearization of TrajOpt, ``sd(q) ~ sd(q0) + n^T J_pA(q0) (q - q0)``, as a row
over the joints of waypoints ``t`` and ``t + 1``.

Backends (chosen by name with `make_collision_model`):

- ``"spheres"``: `torchtraj.collision.spheres.SphereCollisionModel`, the robot as fitted
  spheres, the world as primitives, plain batched torch (CPU or CUDA).
- ``"fcl"``: ``torchtraj.collision.fcl_backend.FCLCollisionModel``, python-fcl with the
  links as convex hulls (imported lazily).
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, fields
from typing import Callable

import torch
from torch import Tensor, nn

from torchtraj.collision.world import World

__all__ = ["CollisionRows", "CollisionModel", "make_collision_model", "COLLISION_BACKENDS"]


@dataclass
class CollisionRows:
    """Collision rows, flat over the whole batch (R rows).

    Attributes:
        batch: ``(R,)`` long, problem index b.
        time: ``(R,)`` long, waypoint t (a continuous row couples t and t + 1).
        link: ``(R,)`` long, robot link index (``robot.link_names`` order).
        other: ``(R,)`` long, obstacle slot k >= 0, or ``-1 - link_b`` for a self pair.
        sd: ``(R,)`` signed distance, negative in penetration.
        normal: ``(R, 3)`` world unit normal: moving the robot point along it increases sd.
        point_robot: ``(R, 3)`` world closest point on the robot link.
        point_other: ``(R, 3)`` world closest point on the obstacle (or on link_b).
        alpha: ``(R,)`` share of waypoint t (1 for discrete rows; continuous rows give
            ``alpha`` to t and ``1 - alpha`` to t + 1).
        jac: ``(R, 2, n)``: d sd / d q_t and d sd / d q_{t+1} (second block zero for
            discrete rows).
        continuous: True when the rows come from ``rows(..., continuous=True)`` (swept
            segments t -> t + 1); tells `CollisionModel.distance` which pairs they are.
    """

    batch: Tensor
    time: Tensor
    link: Tensor
    other: Tensor
    sd: Tensor
    normal: Tensor
    point_robot: Tensor
    point_other: Tensor
    alpha: Tensor
    jac: Tensor
    continuous: bool = False

    def __len__(self) -> int:
        return self.sd.shape[0]

    @property
    def num_rows(self) -> int:
        """R, the number of rows."""
        return self.sd.shape[0]

    @property
    def is_self(self) -> Tensor:
        """``(R,)`` bool: rows of self-collision pairs."""
        return self.other < 0

    @property
    def other_link(self) -> Tensor:
        """``(R,)`` long: link_b for self pairs, -1 for obstacle rows."""
        return torch.where(self.other < 0, -1 - self.other, torch.full_like(self.other, -1))

    @classmethod
    def empty(cls, n: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None,
              continuous: bool = False) -> "CollisionRows":
        """No rows (R = 0) for a robot with ``n`` joints."""
        li = torch.zeros(0, dtype=torch.long, device=device)
        f = torch.zeros(0, dtype=dtype, device=device)
        v = torch.zeros(0, 3, dtype=dtype, device=device)
        return cls(li, li.clone(), li.clone(), li.clone(), f, v, v.clone(), v.clone(), f.clone(),
                   torch.zeros(0, 2, n, dtype=dtype, device=device), continuous)

    @classmethod
    def cat(cls, parts: list["CollisionRows"]) -> "CollisionRows":
        """Concatenate row sets (of one class, n, dtype, device and continuous flag).

        Tensor fields (subclasses' too) are concatenated; other fields must agree.
        """
        if len(parts) == 0:
            raise ValueError("parts: expected at least one CollisionRows, received an empty list")
        kind = type(parts[0])
        out = {}
        for f in fields(kind):
            vals = [getattr(p, f.name) for p in parts]
            if all(isinstance(v, Tensor) for v in vals):
                out[f.name] = torch.cat(vals, 0)
            elif all(v is None for v in vals):
                out[f.name] = None
            elif all(not isinstance(v, Tensor) and v == vals[0] for v in vals):
                out[f.name] = vals[0]
            else:
                raise ValueError(f"parts: field {f.name!r} differs between the row sets (e.g. discrete and continuous)")
        return kind(**out)

    def select(self, index: Tensor) -> "CollisionRows":
        """The rows picked by a bool mask ``(R,)`` or a LongTensor of row indices (same class)."""
        return type(self)(**{f.name: (getattr(self, f.name)[index] if isinstance(getattr(self, f.name), Tensor)
                                      else getattr(self, f.name)) for f in fields(self)})

    def sort(self) -> "CollisionRows":
        """Rows ordered by (batch, time, link, other): a deterministic order for comparisons."""
        if self.num_rows == 0:
            return self
        big = int(max(self.link.max().item(), self.other.abs().max().item(), self.time.max().item())) + 2
        key = ((self.batch * big + self.time) * big + self.link) * (2 * big) + (self.other + big)
        return self.select(torch.argsort(key))


class CollisionModel(nn.Module):
    """Base class of the collision backends (an ``nn.Module``: ``.to()`` moves its buffers).

    Subclasses implement `rows` and `distance`; `check_inputs` does the shared checks.
    """

    def __init__(self, robot: nn.Module) -> None:
        super().__init__()
        self.robot = robot

    def rows(self, traj: Tensor, world: World, d_max: float, continuous: bool = False,
             self_collision: bool = True, d_self_max: float | None = None) -> CollisionRows:
        """All pairs with signed distance below ``d_max``, with their linearization.

        Args:
            traj: ``(B, T, n)`` joint trajectories.
            world: a World of batch size B (or 1: shared by all problems).
            d_max: rows are kept where ``sd < d_max`` (pass ``d_safe + d_check``).
            continuous: rows for the swept volume of each segment ``(t, t + 1)``
                (T - 1 segments) instead of the waypoints.
            self_collision: add the robot's self-collision pairs.
            d_self_max: self-collision rows are kept where ``sd < d_self_max`` instead (pass
                ``d_self + d_check`` when self pairs have their own margin); default ``d_max``.

        Returns:
            `CollisionRows` (values detached from the autograd graph).
        """
        raise NotImplementedError

    def distance(self, traj: Tensor, world: World, rows: CollisionRows) -> Tensor:
        """``(R,)`` signed distances of the pairs in ``rows``, differentiable in ``traj`` and in
        ``world.position``/``quaternion``/``size``.

        Args:
            traj: ``(B, T, n)``, the same batch the rows were made from (or a perturbation).
            world: a World of batch size B (or 1).
            rows: rows returned by `rows` of the same backend.
        """
        raise NotImplementedError

    def prepare(self, world: World) -> None:
        """Build once what every query on ``world`` and its sub-batches shares (called by the
        planner on a call's world, under no_grad); nothing by default."""

    def check_inputs(self, traj: Tensor, world: World, d_max: float | None = None) -> World:
        """Check ``traj`` and ``world``; return the world expanded to the batch if it had B = 1."""
        if not isinstance(traj, Tensor):
            raise TypeError(f"traj: expected a torch.Tensor (B, T, n), received {type(traj).__name__}")
        n = int(getattr(self.robot, "n", traj.shape[-1] if traj.dim() else 0))
        if traj.dim() != 3 or traj.shape[-1] != n:
            raise ValueError(f"traj: expected shape (B, T, {n}), received {tuple(traj.shape)}")
        if not traj.is_floating_point():
            raise TypeError(f"traj: expected a floating dtype, received {traj.dtype}")
        if not isinstance(world, World):
            raise TypeError(f"world: expected a torchtraj.World, received {type(world).__name__}")
        B = traj.shape[0]
        if world.batch_size == 1 and B != 1:
            world = world.expand(B)
        if world.batch_size != B:
            raise ValueError(f"world: expected batch_size {B} (traj's B) or 1, received {world.batch_size}")
        if world.dtype != traj.dtype or world.device != traj.device:
            raise TypeError(f"world: expected dtype {traj.dtype} on {traj.device} like traj, received "
                            f"{world.dtype} on {world.device} (use world.to(traj))")
        if d_max is not None and not (float(d_max) == float(d_max)):
            raise ValueError(f"d_max: expected a number, received {d_max}")
        return world


def _load(module: str, name: str) -> Callable[..., CollisionModel]:
    def factory(robot, **options):
        cls = getattr(importlib.import_module(module), name)
        return cls(robot, **options)

    return factory


COLLISION_BACKENDS: dict[str, Callable[..., CollisionModel]] = {
    "spheres": _load("torchtraj.collision.spheres", "SphereCollisionModel"),
    "fcl": _load("torchtraj.collision.fcl_backend", "FCLCollisionModel"),
}


def make_collision_model(robot: nn.Module, backend: str = "spheres", **options) -> CollisionModel:
    """The collision model ``backend`` for ``robot``.

    Args:
        robot: a `torchtraj.robot.Robot`.
        backend: ``"spheres"`` (batched torch, CPU/CUDA) or ``"fcl"`` (python-fcl, exact
            convex hulls).
        **options: passed to the backend's constructor.

    Raises:
        ValueError: unknown backend name (the message lists the valid names).
    """
    if backend not in COLLISION_BACKENDS:
        raise ValueError(f"backend: expected one of {sorted(COLLISION_BACKENDS)}, received {backend!r}")
    return COLLISION_BACKENDS[backend](robot, **options)
