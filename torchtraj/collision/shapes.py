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
    "primitive_params",
    "sd_params",
    "scaled_planes",
    "sd_segment",
    "sd_segment_params",
    "hull_planes",
    "segment_closest_to_origin",
    "closest_point_triangle",
    "sum3",
]

_BOX, _SPHERE, _CYLINDER, _CAPSULE, _MESH = 0, 1, 2, 3, 4
_SEARCH_POINTS = 1 << 12  # points tested per round of `_dyadic_search` (see there)


_SUM3_MIN = 1 << 12  # from this many sums on, `sum3` adds the components (below, one sum op dispatches faster)


def sum3(x: Tensor) -> Tensor:
    """``x.sum(-1)`` over a last axis of length 3, with the same values.

    Torch's reduction over a short last axis runs a slow strided kernel (3-4x the time of the
    three-operand sum on 3e5 rows, measured float32 and float64), while ``x0 + x1 + x2`` is two
    vectorized adds; both add in the same order ``(x0 + x1) + x2``, so the values are bitwise
    equal (tests/test_spheres.py checks it), and so are all derivatives.
    """
    if x.shape[-1] != 3 or x.numel() < 3 * _SUM3_MIN:
        return x.sum(-1)
    return x[..., 0] + x[..., 1] + x[..., 2]


def _norm(v: Tensor, tiny: float = 1e-30) -> Tensor:
    """Euclidean norm over the last axis with a gradient that stays finite at 0."""
    return torch.sqrt(sum3(v * v).clamp_min(tiny))  # (...)


def _sign(x: Tensor) -> Tensor:
    return torch.where(x >= 0, 1.0, -1.0).to(x.dtype)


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
    val = sum3(n * p.unsqueeze(-2)) - d  # (..., F)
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


def primitive_params(kind: Tensor, size: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Parameters of the one formula `sd_params` evaluates for every primitive kind.

    Box, sphere and capsule are all "rounded boxes", ``sd = sd_box(p, half) - rad``: a box has
    ``rad = 0``, a sphere ``half = 0``, a capsule ``half = (0, 0, h)``. A cylinder is a box in
    the reduced coordinates ``(rho, 0, z)`` (``rho = |p_xy|``) with ``half = (r, BIG, h)``: the
    2-D distance of `sd_cylinder`. So one pass over all points, whatever their kinds, replaces
    one pass per kind (masking by kind instead of splitting); MESH slots get zeros here.

    Args:
        kind: ``(...)`` long, ``ObstacleKind`` values.
        size: ``(..., 3)`` World-convention sizes.

    Returns:
        half ``(..., 3)``, rad ``(...)``, cyl ``(...)`` bool.
    """
    box, sph = kind == _BOX, kind == _SPHERE
    cyl, cap = kind == _CYLINDER, kind == _CAPSULE
    s0, s1, s2 = size.unbind(-1)
    zero = torch.zeros_like(s0)
    big = torch.full_like(s0, _big(size.dtype))
    hx = torch.where(box | cyl, s0, zero)
    hy = torch.where(box, s1, torch.where(cyl, big, zero))
    hz = torch.where(box, s2, torch.where(cyl | cap, s1, zero))
    rad = torch.where(sph | cap, s0, zero)
    return torch.stack([hx, hy, hz], -1), rad, cyl


def _big(dtype: torch.dtype) -> float:
    """A half extent that never wins a max and whose clamped excess is exactly 0."""
    return float(torch.finfo(dtype).max) ** 0.5


def sd_params(p: Tensor, half: Tensor, rad: Tensor, cyl: Tensor, planes: Tensor | None = None,
              mesh: Tensor | None = None, normal: bool = True,
              cylinders: bool | None = None) -> tuple[Tensor, Tensor | None]:
    """Signed distance and local normal of local points, all kinds in one pass (`primitive_params`).

    Equal to `sd_box`/`sd_sphere`/`sd_cylinder`/`sd_capsule` up to rounding (the same
    operations on the same numbers: ``s * |p| = p``, ``(-z) - h = -(z + h)``).

    Args:
        p: ``(..., 3)`` local points.
        half, rad, cyl: from `primitive_params` (broadcast with p).
        planes: optional ``(..., F, 4)`` hull planes, already scaled (`sd_convex` without
            scale), used where ``mesh`` is True; rows of other kinds must hold finite values
            (padding ``(0, 0, 0, d)``).
        mesh: ``(...)`` bool, the points of MESH slots (needed with planes).
        normal: False returns ``(sd, None)`` (about half the arithmetic).
        cylinders: whether any point is of a cylinder (None: ``cyl.any()``, one host sync);
            False skips the reduced coordinates.

    Returns:
        sd ``(...)`` and unit normal ``(..., 3)`` (or None).
    """
    if cylinders is None:
        cylinders = bool(cyl.any())
    if cylinders:
        x, y, z = p.unbind(-1)  # (...)
        rho = torch.sqrt((x * x + y * y).clamp_min(1e-30))  # (...) cylinder radial coordinate
        pr = torch.stack([torch.where(cyl, rho, x), torch.where(cyl, 0.0, y).to(p.dtype), z], -1)  # (..., 3)
    else:
        pr = p
    q = pr.abs() - half  # (..., 3) per-axis excess
    qpos = q.clamp_min(0)
    out = _norm(qpos)  # (...)
    qmax, imax = q.max(-1)
    outside = qmax > 0
    sd = torch.where(outside, out, qmax) - rad
    n = None
    if normal:
        n_in = torch.zeros_like(q).scatter_(-1, imax.unsqueeze(-1), 1.0)  # (..., 3) one-hot of the nearest face
        # the sign of pr on a magnitude (_sign(0) = +1; only a -0.0 coordinate, whose component
        # is 0 anyway, could tell copysign from _sign)
        n = torch.copysign(torch.where(outside.unsqueeze(-1), qpos / out.unsqueeze(-1), n_in), pr)
        if cylinders:  # the radial component back onto the xy direction
            n0 = n[..., 0]
            n = torch.where(cyl.unsqueeze(-1), torch.stack([n0 * (x / rho), n0 * (y / rho), n[..., 2]], -1), n)
    if planes is not None:
        if mesh is None:
            raise ValueError("mesh: expected a bool mask (...) of MESH points with planes, received None")
        sd_m, n_m = sd_convex(p, planes)
        sd = torch.where(mesh, sd_m, sd)
        if normal:
            n = torch.where(mesh.unsqueeze(-1), n_m, n)
    return sd, n


def scaled_planes(planes: Tensor, scale: Tensor) -> Tensor:
    """Hull planes ``(..., F, 4)`` of a polytope scaled per axis by ``scale (..., 3)`` (unit normals)."""
    m = planes[..., :3] / scale.unsqueeze(-2)  # (..., F, 3)
    length = torch.sqrt((m * m).sum(-1).clamp_min(1e-30))  # (..., F)
    return torch.cat([m / length.unsqueeze(-1), (planes[..., 3] / length).unsqueeze(-1)], -1)


def sd_primitive(p: Tensor, kind: Tensor, size: Tensor, planes: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Signed distance of local points to the primitive ``kind`` (World kinds) of ``size``.

    All kinds in one pass (`sd_params`): a fixed number of tensor operations whatever the
    mix of kinds.

    Args:
        p: ``(..., 3)`` local points.
        kind: ``(...)`` long, ``ObstacleKind`` values (broadcast with p).
        size: ``(..., 3)`` World-convention sizes (the per-axis scale of MESH hulls).
        planes: ``(..., F, 4)`` hull planes, needed only where kind is MESH.

    Returns:
        sd ``(...)`` and local unit normal ``(..., 3)``.
    """
    half, rad, cyl = primitive_params(kind, size)
    mesh = None
    if planes is not None:
        mesh = kind == _MESH
        # other kinds' sizes may hold zeros: scale their (unused) planes by 1 so no NaN reaches a gradient
        scale = torch.where(mesh.unsqueeze(-1), size, torch.ones_like(size))
        planes = scaled_planes(planes, scale)
    elif bool((kind == _MESH).any()):
        raise ValueError("planes: expected hull planes (..., F, 4) for MESH obstacles, received None")
    return sd_params(p, half, rad, cyl, planes, mesh)


def _dyadic_search(up_at, a: Tensor, d: Tensor, iterations: int) -> Tensor:
    """The bisection of `sd_segment` in a few wide steps; returns the final midpoint s.

    Bisection on the sign of a monotone test (``up_at(s)``: sd increasing at s) visits only
    dyadic points, and after ``k`` steps it holds the dyadic interval of width ``2**-k`` whose
    right end is the first point of the grid ``j 2**-k`` where the test is True. Testing the
    ``2**b - 1`` interior points of the current interval at once finds that interval's next
    ``b`` bits in one step: the same points, the same tests, the same answer as ``k`` single
    steps (exact in floating point: dyadic numbers of <= 24 bits). Each round tests as many
    bits as keep ``N (2**b - 1) <= _SEARCH_POINTS`` points (at most 7 bits): few, wide rounds
    when few segments are searched (eager dispatch dominates), single steps when many are
    (arithmetic dominates).
    """
    lo = torch.zeros(a.shape[:-1], dtype=a.dtype, device=a.device)  # (...)
    N = max(1, lo.numel())
    per = 1
    while per < 7 and N * ((1 << (per + 1)) - 1) <= _SEARCH_POINTS:
        per += 1
    width, left = 1.0, int(iterations)
    while left > 0:
        bits = min(per, left)
        left -= bits
        G = 1 << bits
        width /= G
        k = torch.arange(1, G, dtype=a.dtype, device=a.device) * width  # (G-1,)
        mid = lo.unsqueeze(-1) + k  # (..., G-1)
        up = up_at(mid)  # (..., G-1) bool
        # index of the first True (G - 1 when none): the interval [lo + j w, lo + (j+1) w]
        up = torch.cat([up, torch.ones_like(up[..., :1])], -1)
        lo = lo + up.to(torch.uint8).argmax(-1).to(a.dtype) * width
    return lo + width / 2


def sd_segment_params(a: Tensor, b: Tensor, half: Tensor, rad: Tensor, cyl: Tensor, planes: Tensor | None = None,
                      mesh: Tensor | None = None, iterations: int = 18,
                      cylinders: bool | None = None, exact: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """`sd_segment` with the per-point parameters of `sd_params` (shapes ``(N, 3)``, ``(N,)``,
    planes ``(N, F, 4)``; ``cylinders`` as there). ``exact``: the closest point refined by Newton
    and differentiated through the implicit function theorem (`_exact_closest`)."""
    if cylinders is None:
        cylinders = bool(cyl.any())
    with torch.no_grad():
        d = b - a  # (N, 3)
        ex = (lambda t: t.unsqueeze(1))  # a column for the tested points of each segment

        def up_at(mid):  # (N, G) -> (N, G) bool: sd increasing at a + mid d
            pts = ex(a) + mid.unsqueeze(-1) * ex(d)  # (N, G, 3)
            _, n = sd_params(pts, ex(half), ex(rad), ex(cyl), None if planes is None else ex(planes),
                             None if mesh is None else ex(mesh), cylinders=cylinders)
            return sum3(n * ex(d)) > 0

        s = _dyadic_search(up_at, a, d, iterations)  # (N,)
        # the end points may be better than the interior estimate (flat or monotone cases)
        cand = torch.stack([torch.zeros_like(s), s, torch.ones_like(s)], -1)  # (N, 3)
        pts = ex(a) + cand.unsqueeze(-1) * ex(d)  # (N, 3, 3)
        sdc, _ = sd_params(pts, ex(half), ex(rad), ex(cyl), None if planes is None else ex(planes),
                           None if mesh is None else ex(mesh), normal=False, cylinders=cylinders)
        s = torch.gather(cand, -1, sdc.argmin(-1, keepdim=True)).squeeze(-1)
    if exact:
        s = _exact_closest(a, b, s, half, rad, cyl, planes, mesh, cylinders)
    sd, n = sd_params(a + s.unsqueeze(-1) * (b - a), half, rad, cyl, planes, mesh, cylinders=cylinders)
    return sd, s.detach(), n


def _exact_closest(a: Tensor, b: Tensor, s: Tensor, half, rad, cyl, planes, mesh, cylinders, steps: int = 4) -> Tensor:
    """The closest point of each swept point to round-off, differentiable (implicit function).

    Along the segment ``p(s) = a + s (b - a)`` the point sd is convex, so its minimizer solves
    ``phi(s) = n(p(s)) . (b - a) = 0`` (n the unit normal, the gradient of sd) at an interior s.
    Newton on phi from the bisection's estimate (``phi_s = (b - a)^T Hess_sd (b - a) > 0``)
    finds s* to round-off in a few steps. The implicit function theorem then gives
    ``ds*/dx = -phi_x / phi_s`` for everything x the segment and the shape depend on; written as
    ``s(x) = s* - (phi(x, s*) - phi(x*, s*)) / phi_s`` it carries exactly that first derivative
    (and the second derivative of sd(p(s(x))) it implies) into autograd. The envelope theorem
    alone (sd evaluated at a fixed s*) gives the right gradient but drops the closest point's
    curvature from the Hessian, which the adjoint needs; and a bisection's s is quantized to
    ``2**-iterations`` of the segment, off by up to 6e-5 relative in each row's derivative
    (measured on the MotionBenchMaker Panda problems at the Planner defaults). End points and
    flat directions (phi_s ~ 0) keep the bisection's s.
    """
    d0, a0 = (b - a).detach(), a.detach()
    inner = (s > 0) & (s < 1)

    def phi(s_, a_, d_, keep_graph, shape=(half, rad, cyl, planes, mesh)):
        with torch.enable_grad():
            s_ = s_.detach().requires_grad_(True) if not keep_graph else s_
            _, n = sd_params(a_ + s_.unsqueeze(-1) * d_, *shape, cylinders=cylinders)
            g = sum3(n * d_)
            if keep_graph:
                return g, None
            h = torch.autograd.grad(g.sum(), s_, allow_unused=True)[0]
            return g.detach(), (torch.zeros_like(g) if h is None else h.detach())

    for _ in range(steps):
        g, h = phi(s, a0, d0, False)
        ok = inner & (h > 1e-12)
        s = torch.where(ok, (s - g / h.clamp_min(1e-12)).clamp(0.0, 1.0), s)
    _, h = phi(s, a0, d0, False)
    ok = inner & (h > 1e-12) & (s > 0) & (s < 1)
    if not torch.is_grad_enabled():
        return s
    fin = lambda t: t if t is None or not t.requires_grad else _FiniteGrad.apply(t)  # noqa: E731
    shape = tuple(fin(t) for t in (half, rad, cyl, planes, mesh))
    g, _ = phi(s.detach(), fin(a), fin(b - a), True, shape)  # a graph to a, b and the shape's parameters
    return torch.where(ok, s.detach() - (g - g.detach()) / h.clamp_min(1e-12), s.detach())


class _FiniteGrad(torch.autograd.Function):
    """Identity whose backward zeroes non-finite entries (differentiably, so it holds at every
    order). The implicit derivative of the closest point needs third derivatives of the point sd;
    its piecewise formulas (`sd_params`: branches selected by `torch.where`) give 0 * inf = NaN in
    the branches not taken, which are zero contributions."""

    @staticmethod
    def forward(ctx, x):
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        return _FiniteGrad.apply(torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0))


def sd_segment(a: Tensor, b: Tensor, kind: Tensor, size: Tensor, planes: Tensor | None = None,
               iterations: int = 18) -> tuple[Tensor, Tensor, Tensor]:
    """Smallest point signed distance along segments ``a + s (b - a)``, ``s in [0, 1]``.

    The point sd of a convex set is convex along a line, so bisection on the sign of
    ``normal . (b - a)`` finds the minimizer to ``2**-iterations`` of the segment (run as
    `_dyadic_search`: the same result in a few wide steps). The search runs without
    gradient; the returned sd is evaluated at the found point with gradient (the envelope
    theorem makes that the derivative of the minimum).

    Args:
        a, b: ``(..., 3)`` local segment end points.
        kind, size, planes: as in `sd_primitive`.
        iterations: bisection steps.

    Returns:
        sd ``(...)``, parameter s ``(...)`` (0 at a, 1 at b), local normal ``(..., 3)``.
    """
    shape = torch.broadcast_shapes(a.shape[:-1], b.shape[:-1], kind.shape, size.shape[:-1])
    a, b = a.expand(shape + (3,)).reshape(-1, 3), b.expand(shape + (3,)).reshape(-1, 3)
    kind, size = kind.expand(shape).reshape(-1), size.expand(shape + (3,)).reshape(-1, 3)
    half, rad, cyl = primitive_params(kind, size)
    mesh = None
    if planes is not None:
        planes = planes.expand(shape + planes.shape[-2:]).reshape((-1,) + planes.shape[-2:])
        mesh = kind == _MESH
        planes = scaled_planes(planes, torch.where(mesh.unsqueeze(-1), size, torch.ones_like(size)))
    sd, s, n = sd_segment_params(a, b, half, rad, cyl, planes, mesh, iterations)
    return sd.reshape(shape), s.reshape(shape), n.reshape(shape + (3,))


def segment_closest_to_origin(d0: Tensor, d1: Tensor) -> Tensor:
    """Parameter ``s in [0, 1]`` of the point of segment ``d0 + s (d1 - d0)`` closest to 0.

    Used for pairs of moving spheres: with linear motion of both centers the difference of
    centers moves on a segment, so this gives the exact time of closest approach.
    """
    e = d1 - d0  # (..., 3)
    ee = sum3(e * e)
    moving = ee > 1e-20  # no relative motion: s = 0, with a finite (zero) derivative
    s = -sum3(d0 * e) / torch.where(moving, ee, torch.ones_like(ee))
    return torch.where(moving, s, torch.zeros_like(s)).clamp(0, 1)  # (...)


def _unique_planes(planes: np.ndarray) -> np.ndarray:
    """Merge coplanar facets of triangulated faces (equal rounded planes)."""
    _, keep = np.unique(np.round(planes, 9), axis=0, return_index=True)
    return planes[np.sort(keep)]


def _fan(u: np.ndarray, count: int) -> np.ndarray:
    """``count`` unit vectors evenly around the circle perpendicular to unit ``u (3,)``."""
    e1 = np.linalg.svd(u[None])[2][1]  # (3,) any unit vector perpendicular to u
    e2 = np.cross(u, e1)
    th = 2 * np.pi * np.arange(count) / count
    return np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2  # (count, 3)


def _directions() -> np.ndarray:
    """The 26 unit directions of a cube's faces, edges and corners."""
    g = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1) if (x, y, z) != (0, 0, 0)], float)
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def hull_planes(vertices: np.ndarray) -> np.ndarray:
    """Unit half-spaces ``(F, 4)`` ``[n, d]`` with ``n . x <= d`` of the convex hull of ``vertices (V, 3)``.

    Degenerate point sets (Qhull: "initial simplex is flat") get the half-spaces of the
    lower-dimensional hull they span, so that `sd_convex` stays a lower bound of the true
    distance that is exact where it is for full hulls:

    - flat (rank 2): the 2-D hull's edges as planes perpendicular to the polygon plus the
      polygon's two faces: exact above and below the polygon, a lower bound elsewhere;
    - a segment (rank 1): its two end caps and 16 planes through it around the axis: beside
      the segment the distance is underestimated by at most ``1 - cos(pi / 16)`` (1.9%),
      beyond its ends (where caps and fan meet, as at a box edge) by at most 1 - 1/sqrt(2);
    - a point (rank 0): 26 planes through it (a cube's faces, edges and corners): the
      distance is underestimated by at most 1 - cos(27.6 deg) (11%, measured on 2e5 random
      directions).
    """
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if v.shape[0] < 4:
        raise ValueError(f"vertices: expected at least 4 points for a convex hull, received {v.shape[0]}")
    if not np.isfinite(v).all():
        raise ValueError("vertices: expected finite coordinates")
    c = v.mean(0)
    _, sv, vt = np.linalg.svd(v - c, full_matrices=False)  # principal directions of the points
    tol = 1e-9 * max(1.0, float(np.abs(v).max()))
    rank = int((sv > tol).sum())
    if rank == 3:
        try:
            eq = ConvexHull(v).equations  # (F, 4): n . x + c <= 0
        except QhullError:  # nearly flat: a joggled hull is within ~1e-11 of the points
            eq = ConvexHull(v, qhull_options="QJ").equations
        return _unique_planes(np.concatenate([eq[:, :3], -eq[:, 3:]], 1))
    if rank == 2:
        e = vt[:2]  # (2, 3) basis of the polygon plane
        try:
            eq2 = ConvexHull((v - c) @ e.T).equations  # (F, 3): m . y + off <= 0
        except QhullError:
            rank = 1
        else:
            n = eq2[:, :2] @ e  # (F, 3) in-plane outward normals
            w = vt[2]  # the polygon's normal
            planes = np.concatenate([np.concatenate([n, (n @ c - eq2[:, 2])[:, None]], 1),
                                     [[*w, float((v @ w).max())]], [[*(-w), float((-v @ w).max())]]])
            return _unique_planes(planes)
    if rank == 1:
        u = vt[0]
        t = v @ u  # (V,) positions along the segment
        fan = _fan(u, 16)
        planes = np.concatenate([[[*u, float(t.max())]], [[*(-u), float(-t.min())]],
                                 np.concatenate([fan, (fan @ c)[:, None]], 1)])
        return planes
    dirs = _directions()
    return np.concatenate([dirs, (dirs @ c)[:, None]], 1)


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
