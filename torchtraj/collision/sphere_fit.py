"""Automatic sphere covers of a robot's link collision geometry (numpy, cached on disk).

For each collision shape of each link, `fit_link_spheres` covers the convex hull with
spheres so that the whole hull surface lies inside their union (every hull vertex
included), which makes every distance of the sphere model a lower bound of the distance of
the hull to any obstacle it does not swallow:

1. the hull triangles are subdivided until no edge is longer than ``resolution``;
2. candidate centers are points sampled uniformly inside the hull (seeded) plus copies of
   them pushed up the depth function toward the hull's medial core, each with its depth D
   (distance to the hull boundary); a candidate "covers" the surface points within
   ``D + max_protrusion``; a greedy set cover picks candidates until every surface point
   is covered (the slack grows by 1.3x while more than ``max_spheres`` are needed);
3. each small triangle then goes to the picked sphere that must grow least to hold it (a
   ball holding its three vertices holds the triangle) and each radius is the largest
   distance so assigned: the union holds the whole hull surface, exactly.

Primitive shapes are covered exactly (a sphere by itself; a box or cylinder through the
hull of its corners or of a circumscribed 24-gon prism). Fits are cached as ``.npz``
files keyed by a hash of the geometry and the settings (in the user cache folder; the
fit of the bundled Panda with the default settings ships in ``collision/fits/``).
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import numpy as np

from torchtraj.collision.shapes import closest_point_triangle, hull_planes

__all__ = ["SphereFit", "fit_hull_spheres", "fit_link_spheres", "protrusion"]

_VERSION = "2"


@dataclass
class SphereFit:
    """Spheres of a robot, in link frames.

    Attributes:
        centers: ``(S, 3)`` in the frame of their link.
        radii: ``(S,)``.
        links: ``(S,)`` robot link indices.
        protrusion_mean: ``(S,)`` mean distance by which the union's boundary near each
            sphere lies outside the hull (0 where inside).
        protrusion_max: ``(S,)`` largest such distance.
    """

    centers: np.ndarray
    radii: np.ndarray
    links: np.ndarray
    protrusion_mean: np.ndarray
    protrusion_max: np.ndarray

    def summary(self) -> dict:
        """Overall counts and tightness (metres)."""
        return {"spheres": int(self.radii.size), "links": int(np.unique(self.links).size),
                "protrusion_mean": float(self.protrusion_mean.mean()) if self.radii.size else 0.0,
                "protrusion_max": float(self.protrusion_max.max()) if self.radii.size else 0.0}


def _subdivide(v: np.ndarray, f: np.ndarray, resolution: float) -> np.ndarray:
    """Triangles ``(N, 3, 3)`` of the mesh split 4-ways until every edge <= resolution."""
    tri = v[f]  # (F, 3, 3)
    done = []
    for _ in range(12):
        e = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1).max(-1)  # (F,)
        big = e > resolution
        done.append(tri[~big])
        tri = tri[big]
        if tri.shape[0] == 0:
            break
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        tri = np.concatenate([np.stack(x, 1) for x in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    done.append(tri)
    return np.concatenate(done)


def _planes(v: np.ndarray) -> np.ndarray:

    return hull_planes(v)


def protrusion(centers: np.ndarray, radii: np.ndarray, planes, vertices,
               samples: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Per sphere mean and max distance of the union's boundary outside the hull (or outside the
    union of convex pieces: ``planes`` and ``vertices`` then lists, one entry per piece).

    The boundary is sampled with ``samples`` points per sphere (a Fibonacci sphere), points
    inside another sphere dropped; the outside distance is exact (closest point on the hull
    triangles; the nearest piece for a union).
    """
    if isinstance(vertices, (list, tuple)):
        per = [protrusion_points(centers, radii, pl, v, samples) for pl, v in zip(planes, vertices)]
        dist = np.min([d for d, _ in per], axis=0)  # (m, P) outside the nearest piece
        on_boundary = per[0][1]
        w = on_boundary.sum(1).clip(min=1)
        return (dist * on_boundary).sum(1) / w, dist.max(1)
    dist, on_boundary = protrusion_points(centers, radii, planes, vertices, samples)
    w = on_boundary.sum(1).clip(min=1)
    return (dist * on_boundary).sum(1) / w, dist.max(1)


def protrusion_points(centers, radii, planes, vertices, samples: int = 64):
    """``dist (m, P)``: outside distance to one convex hull of each boundary sample, and
    ``on_boundary (m, P)``: the sample lies on the union of the spheres' boundary."""
    i = np.arange(samples) + 0.5
    phi = np.arccos(1 - 2 * i / samples)
    th = np.pi * (1 + 5 ** 0.5) * i
    u = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)  # (P, 3)
    pts = centers[:, None] + radii[:, None, None] * u[None]  # (m, P, 3)
    d_other = np.linalg.norm(pts[:, :, None] - centers[None, None], axis=-1) - radii  # (m, P, m)
    for j in range(len(radii)):
        d_other[j, :, j] = np.inf
    on_boundary = (d_other >= -1e-9).all(-1) if len(radii) > 1 else np.ones(pts.shape[:2], bool)
    outside = (pts @ planes[:, :3].T - planes[:, 3]).max(-1) > 0  # (m, P)
    dist = np.zeros(pts.shape[:2])
    sel = on_boundary & outside
    if sel.any():
        import torch
        from scipy.spatial import ConvexHull

        tri = torch.from_numpy(vertices[ConvexHull(vertices).simplices])  # (F, 3, 3)
        q = torch.from_numpy(pts[sel])[:, None]  # (Q, 1, 3)
        cp = closest_point_triangle(q, tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])  # (Q, F, 3)
        dist[sel] = (cp - q).norm(dim=-1).min(1).values.numpy()
    return dist, on_boundary


def fit_hull_spheres(vertices, max_protrusion: float = 0.01, max_spheres: int = 16,
                     resolution: float = 0.01, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Spheres covering the convex hull of ``vertices (V, 3)`` (see the module doc), or the union
    of convex pieces (``vertices`` a list of ``(V_i, 3)``: a decomposed link mesh).

    For a union, the surface to cover is the union's boundary: the pieces' subdivided hull
    triangles less those inside another piece (all three vertices inside a convex piece: the
    whole triangle is), and a candidate's depth is its largest depth inside any piece (a lower
    bound of its distance to the union's boundary, so the cover test stays conservative). The
    radii are then set exactly as for one hull, so the spheres hold the union's whole boundary.

    Returns:
        centers ``(m, 3)``, radii ``(m,)``, protrusion mean ``(m,)`` and max ``(m,)``.
    """
    from scipy.spatial import ConvexHull

    union = isinstance(vertices, (list, tuple))
    pieces = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in (vertices if union else [vertices])]
    plist = [_planes(p) for p in pieces]
    parts = []
    for i, p in enumerate(pieces):
        t = _subdivide(p, ConvexHull(p).simplices, resolution)  # (N_i, 3, 3)
        for j, pl in enumerate(plist):  # drop triangles inside another piece (not on the union's boundary)
            if j != i and len(t):
                inside = ((t.reshape(-1, 3) @ pl[:, :3].T - pl[:, 3]).max(-1) < -1e-9).reshape(-1, 3).all(1)
                t = t[~inside]
        parts.append(t)
    tri = np.concatenate(parts)  # (N, 3, 3)
    v = np.concatenate(pieces)
    planes = plist[0]
    surf, inv = np.unique(np.round(tri.reshape(-1, 3), 12), axis=0, return_inverse=True)  # (U, 3)
    tri_ids = inv.reshape(-1, 3)  # (N, 3)
    rng = np.random.default_rng(seed)
    lo, hi = v.min(0), v.max(0)
    box = rng.uniform(lo, hi, size=(30000, 3))

    def depth_of(x):  # (C,) largest depth inside any piece; (C,) the piece that gives it
        d = np.stack([-(x @ pl[:, :3].T - pl[:, 3]).max(-1) for pl in plist])  # (pieces, C)
        return d.max(0), d.argmax(0)

    depth, _ = depth_of(box)  # distance to the boundary inside
    cand, cdepth = box[depth > 0][:1500], depth[depth > 0][:1500]
    if cand.shape[0] == 0:
        cand, cdepth = v.mean(0, keepdims=True), np.zeros(1)
    else:  # add copies pushed up the depth function, toward the hull's medial core
        x, dx = cand.copy(), cdepth.copy()
        for it in range(25):
            _, which = depth_of(x)
            step = np.empty_like(x)
            for k, pl in enumerate(plist):  # step away from the nearest face of the deepest piece
                sel = which == k
                if sel.any():
                    val = x[sel] @ pl[:, :3].T - pl[:, 3]  # (C_k, F)
                    step[sel] = pl[val.argmax(1), :3]
            step *= (0.5 * dx * 0.9 ** it + 1e-4)[:, None]
            y = x - step
            dy, _ = depth_of(y)
            up = dy > dx
            x[up], dx[up] = y[up], dy[up]
        cand, cdepth = np.concatenate([cand, x]), np.concatenate([cdepth, dx])
    from scipy.spatial.distance import cdist

    dist = cdist(cand, surf)  # (C, U)
    eps = float(max_protrusion)
    for _ in range(20):
        cover = dist <= (cdepth + eps)[:, None]  # (C, U)
        cover_f = cover.astype(np.float32)
        left = np.ones(surf.shape[0], bool)
        picked = []
        while left.any() and len(picked) <= max_spheres:
            gain = cover_f @ left.astype(np.float32)  # (C,) newly covered points
            i = int(gain.argmax())
            if gain[i] == 0:  # points no candidate covers: take the nearest candidate to one of them
                i = int(dist[:, np.flatnonzero(left)[0]].argmin())
                cover[i, np.flatnonzero(left)[0]] = True
                cover_f[i, np.flatnonzero(left)[0]] = 1.0
            picked.append(i)
            left &= ~cover[i]
        if not left.any() and len(picked) <= max_spheres:
            break
        eps *= 1.3
    c = cand[picked]  # (m, 3)
    r0 = cdepth[picked] + eps
    need = dist[picked][:, tri_ids].max(-1).T  # (N, m): radius that holds each small triangle
    a = (need - r0).argmin(1)
    r = np.array([need[a == i, i].max() if (a == i).any() else 0.0 for i in range(len(picked))])
    keep = r > 0
    c, r = c[keep], r[keep]
    pm, px = protrusion(c, r, plist, pieces) if union else protrusion(c, r, planes, v)
    return c, r, pm, px


def _shape_hull(shape) -> np.ndarray:
    """Hull vertices (V, 3) in the link frame that contain the collision shape exactly."""
    kind, o, s = shape.kind, np.asarray(shape.origin, float), np.asarray(shape.size, float).ravel()
    if kind == "box":
        local = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * s[:3]
    elif kind == "cylinder":
        n = 24
        ang = 2 * np.pi * np.arange(n) / n
        rr = s[0] / np.cos(np.pi / n)  # circumscribed polygon
        ring = np.stack([rr * np.cos(ang), rr * np.sin(ang)], 1)
        local = np.concatenate([np.c_[ring, np.full(n, -s[1])], np.c_[ring, np.full(n, s[1])]])
    else:
        return np.asarray(shape.vertices, float)
    return local @ o[:3, :3].T + o[:3, 3]


def _cache_path(cache_dir: str, key: str) -> str:
    return os.path.join(cache_dir, f"spheres-{key}.npz")


def fit_link_spheres(robot, max_protrusion: float = 0.01, max_spheres: int = 24, resolution: float = 0.015,
                     seed: int = 0, cache_dir: str | None = None, cache: bool = True,
                     progress: bool | None = None) -> SphereFit:
    """Fit (or load from the cache) spheres for every collision link of ``robot``.

    Args:
        robot: a `torchtraj.robot.Robot` (uses ``collision_links`` and ``collision_shapes``).
        max_protrusion: slack (m) of the greedy cover: a candidate center at depth D inside the
            hull covers surface points within D + max_protrusion (grown by 1.3x until the
            cover needs at most max_spheres spheres).
        max_spheres: most spheres per collision shape.
        resolution: longest triangle edge (m) in the covering test.
        seed: seed of the sampling.
        cache_dir: folder of the cache (default ``$TORCHTRAJ_CACHE_DIR`` or
            ``~/.cache/torchtraj``).
        cache: read and write the cache.
        progress: show a tqdm progress bar over the shapes while fitting (None: only on a
            terminal; a cached fit shows nothing).

    The convex pieces of a decomposed link mesh (`torchtraj.kinematics.convex`) are covered as
    one union (`fit_hull_spheres` of the list), so the spheres follow the decomposition rather
    than the link's single hull.
    """
    if not max_protrusion > 0:
        raise ValueError(f"max_protrusion: expected > 0, received {max_protrusion}")
    if int(max_spheres) < 1:
        raise ValueError(f"max_spheres: expected >= 1, received {max_spheres}")
    shapes = [(li, sh) for li in robot.collision_links for sh in robot.collision_shapes[li]]
    h = hashlib.sha1(f"{_VERSION}|{max_protrusion}|{max_spheres}|{resolution}|{seed}".encode())
    for li, sh in shapes:
        h.update(f"{li}|{sh.kind}|".encode())
        h.update(np.ascontiguousarray(_shape_hull(sh), dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(sh.size, dtype=np.float64).tobytes())
    # the convex pieces of one decomposed mesh ("file#k" sources, `torchtraj.kinematics.convex`)
    # are covered together, as one union: at most max_spheres per mesh, not per piece (the sphere
    # model pads every link to its largest sphere count, so per-piece covers cost ~8x)
    groups: list[tuple[int, list]] = []
    for li, sh in shapes:
        base = sh.source.split("#")[0] if "#" in sh.source else None
        if base is not None and groups and groups[-1][0] == li and groups[-1][1][0].source.split("#")[0] == base:
            groups[-1][1].append(sh)
        else:
            groups.append((li, [sh]))
    if any(len(g) > 1 for _, g in groups):
        h.update(b"|union-of-pieces")  # robots without pieces keep their keys (the bundled Panda fit)
    key = h.hexdigest()[:20]
    folder = cache_dir or os.environ.get("TORCHTRAJ_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "torchtraj")
    path = _cache_path(folder, key)
    bundled = _cache_path(os.path.join(os.path.dirname(os.path.abspath(__file__)), "fits"), key)
    if cache and not os.path.exists(path) and os.path.exists(bundled):
        path = bundled  # a fit shipped with the package (the bundled Panda)
    if cache and os.path.exists(path):
        try:
            with np.load(path) as z:
                return SphereFit(z["centers"], z["radii"], z["links"], z["protrusion_mean"], z["protrusion_max"])
        except (OSError, KeyError, ValueError):
            pass  # a damaged cache entry is refitted below
    parts = []
    try:  # tqdm is optional: without it the fit runs silently
        from tqdm.auto import tqdm
    except ImportError:
        def tqdm(it, **_):
            return it
    bar = tqdm(groups, desc=f"sphere fit of {getattr(robot, 'name', 'robot')} (cached after)", unit="shape",
               disable=None if progress is None else not progress, leave=False)
    for li, group in bar:
        sh = group[0]
        if len(group) > 1:
            c, r, pm, px = fit_hull_spheres([_shape_hull(g) for g in group], max_protrusion, max_spheres, resolution, seed)
        elif sh.kind == "sphere":
            o = np.asarray(sh.origin, float)
            c, r = o[None, :3, 3], np.asarray(sh.size, float).ravel()[:1]
            pm, px = np.zeros(1), np.zeros(1)
        else:
            c, r, pm, px = fit_hull_spheres(_shape_hull(sh), max_protrusion, max_spheres, resolution, seed)
        parts.append((c, r, np.full(len(r), li), pm, px))
    fit = SphereFit(*(np.concatenate([p[i] for p in parts]) if parts else np.zeros((0, 3) if i == 0 else (0,))
                      for i in range(5)))
    fit.links = fit.links.astype(np.int64)
    if cache:
        try:
            os.makedirs(folder, exist_ok=True)
            tmp = path + f".{os.getpid()}.tmp.npz"
            np.savez(tmp, centers=fit.centers, radii=fit.radii, links=fit.links,
                     protrusion_mean=fit.protrusion_mean, protrusion_max=fit.protrusion_max)
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only home: the fit still works, uncached
    return fit
