"""Convex decomposition of non-convex collision meshes (CoACD), computed once and cached on disk.

TrajOpt's signed distance (and python-fcl's GJK/EPA) need convex bodies. One convex hull per
link is exact for convex meshes but makes valid folded poses collide where a link is concave
(the UR5 forearm's hull fills the elbow's notch, in which wrist_2 sits 5.6-14 mm away). Such a
mesh is replaced by a few convex pieces whose union holds the mesh: CoACD (Wei et al., "Approximate
convex decomposition for 3D meshes with collision-aware concavity and tree search", SIGGRAPH 2022),
from PyPI as ``coacd``.

Which meshes: a closed (watertight) mesh whose convex hull exceeds its volume by more than
``CONCAVITY`` (10 %) and reaches more than ``GAP`` (15 mm) away from the mesh somewhere (a notch
deeper than the planner's 1 cm safety distance; shallower ones are within the collision margins
anyway). On the UR5 that picks base (hull gap 18 mm), upper arm (37 mm) and forearm (39 mm); the
wrists (9 mm) and the Robotiq finger links (7-12 mm, 7-8 pieces each, which would multiply the
shapes of the hand by 8) keep their hulls. An open mesh has no volume to compare and no inside
for CoACD, so it keeps its hull (a cover of it either way).

Cache: one ``.npz`` per (mesh vertices and faces after scale, settings), keyed by a SHA-1 of
them, in ``$TORCHTRAJ_CACHE_DIR/convex`` (default ``~/.cache/torchtraj/convex``); the pieces of
the bundled robots ship in ``kinematics/robots/convex/`` so that loading them needs neither CoACD
nor its run time.
"""
from __future__ import annotations

import hashlib
import os
import warnings

import numpy as np

__all__ = ["CONCAVITY", "GAP", "COACD_SETTINGS", "hull_gap", "is_concave", "convex_pieces"]

CONCAVITY = 0.10  # decompose when hull volume > (1 + CONCAVITY) * mesh volume ...
GAP = 0.015  # ... and the hull surface lies more than GAP (m) from the mesh somewhere

# CoACD settings: concavity threshold 0.05 (its default), at most 8 pieces, each decimated to
# at most 256 vertices (its default; 64 left mesh points up to 3 mm outside the pieces of the UR5 forearm, 256 none), the MCTS search shortened
# from its defaults (150 iterations, 20 nodes) since the robot meshes are small.
COACD_SETTINGS = dict(threshold=0.05, max_convex_hull=8, preprocess_mode="off", mcts_iterations=60,
                      mcts_nodes=15, resolution=1000, decimate=True, max_ch_vertex=256, seed=0)
_VERSION = "1"
_BUNDLED = os.path.join(os.path.dirname(os.path.abspath(__file__)), "robots", "convex")


def _cache_folder() -> str:
    root = os.environ.get("TORCHTRAJ_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "torchtraj")
    return os.path.join(root, "convex")


def hull_gap(mesh, samples: int = 4000) -> float:
    """Largest distance (m) from the convex hull's surface to the mesh's surface (seeded samples;
    the nearest of a dense even sample of the mesh, so exact to about its spacing, ~1 mm)."""
    import trimesh
    from scipy.spatial import cKDTree

    pts, _ = trimesh.sample.sample_surface(mesh.convex_hull, samples, seed=0)
    dense, _ = trimesh.sample.sample_surface(mesh, 10 * samples, seed=0)
    d, _ = cKDTree(np.concatenate([dense, mesh.vertices])).query(pts)
    return float(d.max())


def is_concave(mesh) -> bool:
    """True for a closed trimesh mesh whose hull exceeds it by more than CONCAVITY in volume and
    by more than GAP in distance (see the module doc)."""
    if not mesh.is_watertight or not mesh.is_volume:
        return False
    vol = float(abs(mesh.volume))
    return vol > 0 and float(mesh.convex_hull.volume) > (1 + CONCAVITY) * vol and hull_gap(mesh) > GAP


def _key(vertices: np.ndarray, faces: np.ndarray) -> str:
    h = hashlib.sha1(f"{_VERSION}|{sorted(COACD_SETTINGS.items())}".encode())
    h.update(np.ascontiguousarray(vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    return h.hexdigest()[:20]


def _load(path: str):
    """Cached pieces; ``[]`` for a cached "keep the hull" verdict; None for a damaged file."""
    try:
        with np.load(path) as z:
            v, counts = z["vertices"], z["counts"]
    except (OSError, KeyError, ValueError):
        return None
    return np.split(v, np.cumsum(counts)[:-1]) if len(counts) else []


def _save(key: str, pieces: list[np.ndarray]) -> None:
    folder = _cache_folder()
    try:
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, f"convex-{key}.npz")
        tmp = path + f".{os.getpid()}.tmp.npz"
        v = np.concatenate(pieces) if pieces else np.zeros((0, 3))
        np.savez_compressed(tmp, vertices=v, counts=np.array([len(p) for p in pieces], dtype=np.int64))
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only home: the result still works, uncached


def convex_pieces(vertices: np.ndarray, faces: np.ndarray, name: str = "mesh", cache: bool = True) -> list[np.ndarray] | None:
    """Vertices of the convex pieces of a mesh (list of ``(V_i, 3)``), or None to keep its hull.

    The verdict (`is_concave`) and the pieces (CoACD) are cached on disk (see the module doc).

    Args:
        vertices: ``(V, 3)`` mesh vertices (scale applied, in the mesh frame).
        faces: ``(F, 3)`` triangles.
        name: what to call the mesh in a warning.
        cache: read and write the on-disk cache.

    Returns:
        the pieces; None for a mesh that keeps its single hull (convex enough, open, or concave
        while CoACD is not installed: a warning says so).
    """
    import trimesh

    key = _key(vertices, faces)
    for folder in (_cache_folder(), _BUNDLED) if cache else ():
        path = os.path.join(folder, f"convex-{key}.npz")
        if os.path.exists(path):
            pieces = _load(path)
            if pieces is not None:
                return pieces or None
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
    if not is_concave(mesh):
        if cache:
            _save(key, [])
        return None
    try:
        import coacd
    except ImportError:
        warnings.warn(f"collision mesh {name!r} is not convex and no cached decomposition exists; "
                      "`pip install coacd` to decompose it (one convex hull is used instead, which "
                      "can make valid poses collide)", stacklevel=3)
        return None
    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces), **COACD_SETTINGS)
    pieces = [np.asarray(v, dtype=np.float64) for v, _ in parts if len(v) >= 4]
    if cache:
        _save(key, pieces)
    return pieces or None
