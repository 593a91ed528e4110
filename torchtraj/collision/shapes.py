"""Batched torch signed distances of points, spheres and capsules (swept spheres) to primitives.

Every function works on points already in the obstacle's local frame (use `to_local`) and
returns the signed distance (negative inside) and the local outward unit normal (the
direction in which moving the point increases the distance). All are plain torch, so they
run on any device and are differentiable with respect to the points and the sizes (and,
through `to_local`, the obstacle position and quaternion).

Shapes, in their local frame:

- box: half extents ``(hx, hy, hz)``; exact.
- sphere: radius r; exact.
- cylinder: radius r, half length h along z; exact.
- capsule: radius r, segment from ``-h`` to ``h`` along z; exact.
- convex mesh: half-spaces ``n_f . x <= d_f`` of its hull (`hull_planes`), scaled per
  axis by ``size``. Inside, ``max_f (n_f . x - d_f)`` is the exact signed distance; outside it
  is exact where the closest feature is a face and a lower bound (never more clearance than
  the truth) where it is an edge or a vertex: conservative for collision checking.

A sphere of radius rho has ``sd = sd_point(center) - rho``. A capsule (the sphere swept
from a to b) has ``sd = min_s sd_point(a + s (b - a)) - rho``; the point sd of a convex set
is convex along a segment, so `sd_segment` finds the minimizer by bisection on the sign of
the directional derivative.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "to_local",
    "sd_box",
    "sd_sphere",
    "sd_cylinder",
    "sd_capsule",
    "sd_convex",
    "sd_primitive",
    "sd_of_kind",
    "sd_segment",
    "hull_planes",
    "segment_closest_to_origin",
    "closest_point_triangle",
]

_BOX, _SPHERE, _CYLINDER, _CAPSULE, _MESH = 0, 1, 2, 3, 4


def _norm(v: Tensor, tiny: float = 1e-30) -> Tensor:
    """Euclidean norm over the last axis with a gradient that stays finite at 0."""
    return torch.sqrt((v * v).sum(-1).clamp_min(tiny))  # (...)


def _sign(x: Tensor) -> Tensor:
    return torch.where(x >= 0, torch.ones_like(x), -torch.ones_like(x))


def to_local(points: Tensor, rotation: Tensor, position: Tensor) -> Tensor:
    """World points to an obstacle frame: ``R^T (p - t)``.

    Args:
        points: ``(..., 3)`` world points.
        rotation: ``(..., 3, 3)`` obstacle rotation (broadcast with points).
        position: ``(..., 3)`` obstacle position.

    Returns:
        ``(..., 3)`` local points.
    """
    d = points - position  # (..., 3)
    return (rotation.transpose(-1, -2) @ d.unsqueeze(-1)).squeeze(-1)  # (..., 3)


def sd_box(p: Tensor, half: Tensor) -> tuple[Tensor, Tensor]:
    """Signed distance of local points to an axis-aligned box.

    Args:
        p: ``(..., 3)`` local points.
        half: ``(..., 3)`` half extents (broadcast with p).

    Returns:
        sd ``(...)`` and unit normal ``(..., 3)``.
    """
    s = _sign(p)  # (..., 3)
    q = p.abs() - half  # (..., 3)
    qpos = q.clamp_min(0)  # (..., 3)
    out = _norm(qpos)  # (...)
    qmax, imax = q.max(-1)  # (...)
    outside = qmax > 0
    sd = torch.where(outside, out, qmax)  # (...)
    n_out = s * qpos / out.unsqueeze(-1)  # (..., 3)
    n_in = s * torch.nn.functional.one_hot(imax, 3).to(p.dtype)  # (..., 3)
    return sd, torch.where(outside.unsqueeze(-1), n_out, n_in)


def sd_sphere(p: Tensor, radius: Tensor) -> tuple[Tensor, Tensor]:
    """Signed distance of local points to a sphere at the origin (``radius (...)``)."""
    r = _norm(p)  # (...)
    n = p / r.unsqueeze(-1)  # (..., 3)
    return r - radius, n


def _sd_rect2(d0: Tensor, d1: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """2-D box distance from per-axis excesses; returns sd and the two normal weights."""
    a, b = d0.clamp_min(0), d1.clamp_min(0)
    out = torch.sqrt((a * a + b * b).clamp_min(1e-30))
    outside = (d0 > 0) | (d1 > 0)
    sd = torch.where(outside, out, torch.maximum(d0, d1))
    w0 = torch.where(outside, a / out, (d0 >= d1).to(d0.dtype))
    w1 = torch.where(outside, b / out, (d0 < d1).to(d0.dtype))
    return sd, w0, w1


def sd_cylinder(p: Tensor, radius: Tensor, half_length: Tensor) -> tuple[Tensor, Tensor]:
    """Signed distance of local points to a solid cylinder along z (exact, with caps)."""
    xy = p[..., :2]  # (..., 2)
    rho = _norm(xy)  # (...)
    u = xy / rho.unsqueeze(-1)  # (..., 2) radial direction (any unit vector on the axis)
    sd, w0, w1 = _sd_rect2(rho - radius, p[..., 2].abs() - half_length)
    n = torch.cat([w0.unsqueeze(-1) * u, (w1 * _sign(p[..., 2])).unsqueeze(-1)], -1)  # (..., 3)
    return sd, n


def sd_capsule(p: Tensor, radius: Tensor, half_length: Tensor) -> tuple[Tensor, Tensor]:
    """Signed distance of local points to a capsule: the segment ``z in [-h, h]`` inflated by r."""
    z = torch.maximum(torch.minimum(p[..., 2], half_length), -half_length)  # (...)
    v = torch.cat([p[..., :2], (p[..., 2] - z).unsqueeze(-1)], -1)  # (..., 3)
    r = _norm(v)
    return r - radius, v / r.unsqueeze(-1)


def sd_convex(p: Tensor, planes: Tensor, scale: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Half-space signed distance of local points to a convex polytope (see module doc).

    Args:
        p: ``(..., 3)`` local points.
        planes: ``(..., F, 4)`` unit normals and offsets ``(n, d)`` of ``n . x <= d``;
            padding planes ``(0, 0, 0, d)`` with a large d never win.
        scale: optional ``(..., 3)`` per-axis scale of the polytope.

    Returns:
        sd ``(...)`` and unit normal ``(..., 3)`` of the supporting face.
    """
    n, d = planes[..., :3], planes[..., 3]  # (..., F, 3), (..., F)
    if scale is not None:
        m = n / scale.unsqueeze(-2)  # (..., F, 3) normals of the scaled polytope, unnormalized
        length = torch.sqrt((m * m).sum(-1).clamp_min(1e-30))  # (..., F)
        n = m / length.unsqueeze(-1)
        d = d / length
    val = (n * p.unsqueeze(-2)).sum(-1) - d  # (..., F)
    sd, i = val.max(-1)  # (...)
    normal = torch.gather(n.expand(val.shape + (3,)), -2, i[..., None, None].expand(i.shape + (1, 3))).squeeze(-2)
    return sd, normal


def sd_of_kind(kind: int, p: Tensor, size: Tensor, planes: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """`sd_primitive` for points that are all of one ``kind`` (an int): no split, no select."""
    if kind == _BOX:
        return sd_box(p, size)
    if kind == _SPHERE:
        return sd_sphere(p, size[..., 0])
    if kind == _CYLINDER:
        return sd_cylinder(p, size[..., 0], size[..., 1])
    if kind == _CAPSULE:
        return sd_capsule(p, size[..., 0], size[..., 1])
    if kind == _MESH:
        if planes is None:
            raise ValueError("planes: expected hull planes (..., F, 4) for MESH obstacles, received None")
        return sd_convex(p, planes, size)
    raise ValueError(f"kind: expected values in 0..4 (ObstacleKind), received {kind}")


def sd_primitive(p: Tensor, kind: Tensor, size: Tensor, planes: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Signed distance of local points to the primitive ``kind`` (World kinds) of ``size``.

    Each kind's formula runs only on the points of that kind (split by index), so mixed
    worlds cost what their parts cost.

    Args:
        p: ``(..., 3)`` local points.
        kind: ``(...)`` long, ``ObstacleKind`` values (broadcast with p).
        size: ``(..., 3)`` World-convention sizes.
        planes: ``(..., F, 4)`` hull planes, needed only where kind is MESH.

    Returns:
        sd ``(...)`` and local unit normal ``(..., 3)``.
    """
    shape = torch.broadcast_shapes(p.shape[:-1], kind.shape, size.shape[:-1])
    N = 1
    for d in shape:
        N *= d
    pf = p.expand(shape + (3,)).reshape(N, 3)
    kf = kind.expand(shape).reshape(N)
    sf = size.expand(shape + (3,)).reshape(N, 3)
    plf = None if planes is None else planes.expand(shape + planes.shape[-2:]).reshape((N,) + planes.shape[-2:])
    present = torch.bincount(kf, minlength=5).nonzero().squeeze(1).tolist() if N > 0 else [_BOX]
    if len(present) == 1:
        sd, n = sd_of_kind(int(present[0]), pf, sf, plf)
        return sd.reshape(shape), n.reshape(shape + (3,))
    sd = pf.new_zeros(N)
    n = pf.new_zeros(N, 3)
    for k in present:
        idx = (kf == k).nonzero().squeeze(1)
        s_k, n_k = sd_of_kind(int(k), pf.index_select(0, idx), sf.index_select(0, idx),
                           None if plf is None else plf.index_select(0, idx))
        sd = sd.index_copy(0, idx, s_k)
        n = n.index_copy(0, idx, n_k)
    return sd.reshape(shape), n.reshape(shape + (3,))


def sd_segment(a: Tensor, b: Tensor, kind: Tensor, size: Tensor, planes: Tensor | None = None,
               iterations: int = 18) -> tuple[Tensor, Tensor, Tensor]:
    """Smallest point signed distance along segments ``a + s (b - a)``, ``s in [0, 1]``.

    The point sd of a convex set is convex along a line, so bisection on the sign of
    ``normal . (b - a)`` finds the minimizer to ``2**-iterations`` of the segment. The
    search runs without gradient; the returned sd is evaluated at the found point with
    gradient (the envelope theorem makes that the derivative of the minimum).

    Args:
        a, b: ``(..., 3)`` local segment end points.
        kind, size, planes: as in `sd_primitive`.
        iterations: bisection steps.

    Returns:
        sd ``(...)``, parameter s ``(...)`` (0 at a, 1 at b), local normal ``(..., 3)``.
    """
    with torch.no_grad():
        d = b - a  # (..., 3)
        lo = torch.zeros(a.shape[:-1], dtype=a.dtype, device=a.device)
        hi = torch.ones_like(lo)
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            _, n = sd_primitive(a + mid.unsqueeze(-1) * d, kind, size, planes)
            up = (n * d).sum(-1) > 0  # sd increasing at mid: the minimum lies below
            hi = torch.where(up, mid, hi)
            lo = torch.where(up, lo, mid)
        s = 0.5 * (lo + hi)
        # the end points may be better than the interior estimate (flat or monotone cases)
        cand = torch.stack([torch.zeros_like(s), s, torch.ones_like(s)], -1)  # (..., 3)
        pts = a.unsqueeze(-2) + cand.unsqueeze(-1) * d.unsqueeze(-2)  # (..., 3, 3)
        sdc, _ = sd_primitive(pts, kind.unsqueeze(-1), size.unsqueeze(-2),
                              None if planes is None else planes.unsqueeze(-3))
        s = torch.gather(cand, -1, sdc.argmin(-1, keepdim=True)).squeeze(-1)
    sd, n = sd_primitive(a + s.unsqueeze(-1) * (b - a), kind, size, planes)
    return sd, s, n


def segment_closest_to_origin(d0: Tensor, d1: Tensor) -> Tensor:
    """Parameter ``s in [0, 1]`` of the point of segment ``d0 + s (d1 - d0)`` closest to 0.

    Used for pairs of moving spheres: with linear motion of both centers the difference of
    centers moves on a segment, so this gives the exact time of closest approach.
    """
    e = d1 - d0  # (..., 3)
    ee = (e * e).sum(-1)
    return (-(d0 * e).sum(-1) / ee.clamp_min(1e-30)).clamp(0, 1)  # (...)


def hull_planes(vertices: np.ndarray) -> np.ndarray:
    """Unit half-spaces ``(F, 4)`` ``[n, d]`` with ``n . x <= d`` of the convex hull of ``vertices (V, 3)``."""
    from scipy.spatial import ConvexHull

    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if v.shape[0] < 4:
        raise ValueError(f"vertices: expected at least 4 points for a convex hull, received {v.shape[0]}")
    eq = ConvexHull(v).equations  # (F, 4): n . x + c <= 0
    planes = np.concatenate([eq[:, :3], -eq[:, 3:]], 1)
    # merge coplanar facets of triangulated faces
    key = np.round(planes, 9)
    _, keep = np.unique(key, axis=0, return_index=True)
    return planes[np.sort(keep)]


def closest_point_triangle(p: Tensor, a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """Closest points on triangles ``(a, b, c)`` to points p (Ericson, Real-Time Collision Detection 5.1.5).

    Args:
        p, a, b, c: ``(..., 3)``, broadcast together.

    Returns:
        ``(..., 3)`` closest points.
    """
    p, a, b, c = torch.broadcast_tensors(p, a, b, c)
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    tiny = 1e-30
    denom = (va + vb + vc)
    denom = torch.where(denom.abs() < tiny, torch.full_like(denom, tiny), denom)
    v = vb / denom
    w = vc / denom
    out = a + ab * v.unsqueeze(-1) + ac * w.unsqueeze(-1)  # face region
    # edge regions
    e_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6)).clamp_min(tiny)
    out = torch.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)).unsqueeze(-1), b + (c - b) * e_bc.unsqueeze(-1), out)
    e_ac = d2 / (d2 - d6).clamp_min(tiny)
    out = torch.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0)).unsqueeze(-1), a + ac * e_ac.unsqueeze(-1), out)
    e_ab = d1 / (d1 - d3).clamp_min(tiny)
    out = torch.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0)).unsqueeze(-1), a + ab * e_ab.unsqueeze(-1), out)
    # vertex regions
    out = torch.where(((d6 >= 0) & (d5 <= d6)).unsqueeze(-1), c, out)
    out = torch.where(((d3 >= 0) & (d4 <= d3)).unsqueeze(-1), b, out)
    out = torch.where(((d1 <= 0) & (d2 <= 0)).unsqueeze(-1), a, out)
    return out
