"""Baseline planners that `benchmarks/mbm.py` runs side by side with torchtraj.

- `plan_rrtconnect`: OMPL's RRTConnect (PyPI ``ompl==2.0.1``) with any Python state checker
  (the benchmark passes torchtraj's exact validator), see `ompl_rrtconnect`.
- `plan_tesseract_trajopt` / `TesseractTrajOpt`: Tesseract's TrajOpt (PyPI
  ``tesseract-robotics==0.5.1``) on the bundled Panda among a MoveIt PlanningScene's
  primitives, see `tesseract_trajopt`.

Both return a `BaselineResult`. Neither optional dependency is imported here: each is imported
when its planner is first called, and a missing one raises ImportError with the pip line.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    # results
    "BaselineResult",
    "path_length",
    # OMPL
    "plan_rrtconnect",
    "link_point_lipschitz",
    # Tesseract
    "plan_tesseract_trajopt",
    "TesseractTrajOpt",
    "scene_primitives",
]


@dataclass
class BaselineResult:
    """What one baseline planner call gives back (one problem, numpy, float64).

    Attributes:
        success: the planner's own verdict (OMPL: an exact solution was found and simplified
            within the budget; Tesseract: TrajOpt met all its constraints). The benchmark
            re-validates `path` with the exact validator; this flag is never the final word.
        time_s: wall time of the planning call itself (setup of the problem included, loading
            the robot excluded), in seconds.
        path: (m, n) joint-space waypoints from start to goal (empty (0, n) on failure).
        path_length: sum of the Euclidean joint-space lengths of the segments of `path`, rad.
        status: a short machine-readable reason ("exact_solution", "timeout", ...).
        info: planner-specific counters (validity checks, iterations, messages).
    """

    success: bool
    time_s: float
    path: np.ndarray
    path_length: float
    status: str = ""
    info: dict = field(default_factory=dict)


def path_length(path) -> float:
    """Joint-space length of a path `(m, n)`: the sum of the segments' Euclidean norms (rad)."""
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2:
        raise ValueError(f"path: expected shape (m, n), received {p.shape}")
    if p.shape[0] < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def __getattr__(name):  # lazy: importing the package needs neither ompl nor tesseract
    if name in ("plan_rrtconnect", "link_point_lipschitz"):
        from benchmarks.baselines import ompl_rrtconnect

        return getattr(ompl_rrtconnect, name)
    if name in ("plan_tesseract_trajopt", "TesseractTrajOpt", "scene_primitives"):
        from benchmarks.baselines import tesseract_trajopt

        return getattr(tesseract_trajopt, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
