"""`Robot`: batched forward kinematics and point Jacobians of any URDF robot, as an `nn.Module`.

Notation (used in shape comments):
    B... : any batch shape of `q`        n : movable (planned) joints
    L    : links (all frames of the tree) P : (link, point) pairs

pytorch-kinematics parses the URDF once; the hot path here is a flat, vectorized tensor program
over the frame tree (one batched 4x4 product per frame; the local motions of all planned joints
computed at once; the transforms of frames no planned joint moves cached per dtype and device), and
the Jacobian of any set of points fixed on links comes from the same FK in one broadcasted cross
product, `J[:, j] = z_j x (p - o_j)` for revolute and `z_j` for prismatic ancestors j of the link.
"""
from __future__ import annotations

import math
import os

import numpy as np
import torch
from torch import nn

from torchtraj.kinematics.urdf import CollisionShape, RobotDescription, group_joints, parse_srdf, parse_urdf

__all__ = ["Robot", "CollisionShape", "LIMIT_TOL"]

_KIND = {"fixed": 0, "revolute": 1, "prismatic": 2}

# Slack (rad or m) on the joint limits, the one value used by every limit test: the start/goal
# checks (`Robot.within_limits`, `validate_states`), the exact validator (`validate`) and
# `Robot.clamp_to_limits`. Why 1e-5: MotionBenchMaker writes goals of -pi against URDF limits of
# -3.14159 (2.65e-6 outside); a float32 robot rounds a limit by up to 1.2e-7 * |limit| (4e-7 at pi);
# 1e-5 rad is 0.01 mm at a 1 m lever, far below the collision margins.
LIMIT_TOL = 1e-5

# buffers in the robot's dtype that keep a float64 copy, so `.to(float32).to(float64)` is lossless
_MASTERED = ("_offset", "_axis", "_hold", "lower", "upper")


class Robot(nn.Module):
    """A robot from a URDF: batched FK of all links, point Jacobians, limits, collision geometry.

    Build it with `Robot.from_urdf(path, srdf=None)`. All tensors are registered buffers, so
    `robot.to(torch.float64)` / `robot.to("cuda")` move everything. Inputs must match the robot's
    dtype and device (a clear `TypeError` otherwise: convert with `robot.to(q.dtype)`).

    Attributes:
        n: number of planned joints.
        joint_names: planned joints, in URDF order unless `joint_names=` chose them.
        link_names: all links, in URDF declaration order; `link_poses` uses this order.
        lower, upper: (n,) joint limits (±inf for continuous joints).
        collision_shapes: per link index, a list of `CollisionShape` (link frame).
        collision_links: indices of links that have collision geometry.
        disabled_pairs: set of frozenset link-name pairs never checked for self-collision (SRDF).
        self_collision_pairs: (S, 2) long, link-index pairs that are checked.
    """

    def __init__(self, desc: RobotDescription, joint_names=None, fixed_positions=None, disabled_pairs=None):
        super().__init__()
        self.name = desc.name
        self.group = None  # the SRDF planning group, when `from_urdf(group=...)` chose the joints
        frames = desc.frames
        movable = desc.movable
        if joint_names is None:
            joint_names = list(movable)
        else:
            if isinstance(joint_names, str) or not all(isinstance(j, str) for j in joint_names):
                raise TypeError(f"joint_names: expected a list of joint names (str), received {joint_names!r}")
            joint_names = list(joint_names)
            unknown = [j for j in joint_names if j not in movable]
            if unknown:
                raise ValueError(f"joint_names: {unknown} are not movable joints of the urdf; movable joints: {movable}")
            dup = sorted({j for j in joint_names if joint_names.count(j) > 1})
            if dup:
                raise ValueError(f"joint_names: {dup} listed more than once; expected each joint once")
        if fixed_positions is not None and not isinstance(fixed_positions, dict):
            raise TypeError(f"fixed_positions: expected a dict joint name -> value, received {type(fixed_positions).__name__}")
        fixed_positions = dict(fixed_positions or {})
        spec = {f.name: f for f in frames if f.kind != "fixed"}
        for j, v in fixed_positions.items():
            if j not in movable:
                raise ValueError(f"fixed_positions: {j!r} is not a movable joint; movable joints: {movable}")
            if j in joint_names:
                raise ValueError(f"fixed_positions: {j!r} is a planned joint (in joint_names); only joints not "
                                 "planned can be held at a value")
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise TypeError(f"fixed_positions[{j!r}]: expected a number, received {v!r}") from None
            if not math.isfinite(v):
                raise ValueError(f"fixed_positions[{j!r}]: expected a finite value, received {v}")
            if not spec[j].lower - LIMIT_TOL <= v <= spec[j].upper + LIMIT_TOL:
                raise ValueError(f"fixed_positions[{j!r}] = {v} is outside the joint's limits "
                                 f"[{spec[j].lower}, {spec[j].upper}]")
        self.joint_names = joint_names
        self.n = len(joint_names)
        if self.n == 0:
            raise ValueError("the robot has no movable joints to plan for")

        # frames in topological order -> link_names in URDF order via a permutation
        frame_of_link = {f.child: i for i, f in enumerate(frames)}
        self.link_names = [name for name in desc.link_order if name in frame_of_link]
        self._link_index = {name: i for i, name in enumerate(self.link_names)}
        L = len(frames)
        parent = [f.parent for f in frames]
        kind = [_KIND[f.kind] for f in frames]
        qidx = []  # for each frame: index into q, or -1 (fixed frame or held joint)
        hold = []  # value for held movable joints
        for f in frames:
            if f.kind != "fixed" and f.name in joint_names:
                qidx.append(joint_names.index(f.name))
                hold.append(0.0)
            else:
                qidx.append(-1)
                # held joints: the given value (checked above), else 0 moved into the limits
                v = float(fixed_positions.get(f.name, min(max(0.0, f.lower), f.upper)))
                hold.append(v if f.kind != "fixed" else 0.0)
        self._parent = parent
        self._frame_of_q = [0] * self.n  # frame index of each planned joint
        for i, k in enumerate(qidx):
            if k >= 0:
                self._frame_of_q[k] = i
        # ancestor mask: frame i is moved by planned joint k
        anc = np.zeros((L, self.n), dtype=bool)
        for i in range(L):
            j = i
            while j >= 0:
                if qidx[j] >= 0:
                    anc[i, qidx[j]] = True
                j = parent[j]
        perm = [frame_of_link[name] for name in self.link_names]
        f64 = torch.float64
        self.register_buffer("_offset", torch.tensor(np.stack([f.offset for f in frames]), dtype=f64))  # (L, 4, 4)
        self.register_buffer("_axis", torch.tensor(np.stack([f.axis for f in frames]), dtype=f64))  # (L, 3)
        self.register_buffer("_hold", torch.tensor(hold, dtype=f64))  # (L,)
        self.register_buffer("_kind", torch.tensor(kind), persistent=False)  # (L,)
        self.register_buffer("_qidx", torch.tensor(qidx), persistent=False)  # (L,)
        self.register_buffer("_perm", torch.tensor(perm), persistent=False)  # (L,) link -> frame
        self.register_buffer("_anc_links", torch.tensor(anc[perm]), persistent=False)  # (L, n) link_names order
        self.register_buffer("_fq", torch.tensor(self._frame_of_q), persistent=False)  # (n,) frame of joint
        rev_q = [kind[self._frame_of_q[k]] == 1 for k in range(self.n)]
        self.register_buffer("_revolute_q", torch.tensor(rev_q), persistent=False)  # (n,)
        lo = [frames[self._frame_of_q[k]].lower for k in range(self.n)]
        hi = [frames[self._frame_of_q[k]].upper for k in range(self.n)]
        self.register_buffer("lower", torch.tensor(lo, dtype=f64))
        self.register_buffer("upper", torch.tensor(hi, dtype=f64))

        # collision geometry, in link_names order
        self.collision_shapes: list[list[CollisionShape]] = [desc.collision.get(name, []) for name in self.link_names]
        self.collision_links = [i for i, s in enumerate(self.collision_shapes) if s]
        self.disabled_pairs = set(disabled_pairs) if disabled_pairs is not None else self._adjacent_pairs()
        pairs = []
        for a_i, a in enumerate(self.collision_links):
            for b in self.collision_links[a_i + 1 :]:
                if frozenset((self.link_names[a], self.link_names[b])) not in self.disabled_pairs:
                    if not (anc[perm[a]] == anc[perm[b]]).all():  # rigidly attached links cannot collide
                        pairs.append((a, b))
        self.register_buffer("self_collision_pairs", torch.tensor(pairs, dtype=torch.long).reshape(-1, 2),
                             persistent=False)  # (S, 2)
        # float64 copies of the float buffers (non-persistent: the state_dict holds each value once)
        for k in _MASTERED:
            self.register_buffer(k + "_f64", self._buffers[k].clone(), persistent=False)
        self.to(torch.float32)

    # nn.Module conventions. The float buffers live in the robot's dtype; each keeps a float64
    # copy ("<name>_f64") so that `.to(float32).to(float64)` gives back the URDF's float64 values.
    # The working buffer is the truth: before any conversion, a buffer that no longer equals its
    # copy rounded to its dtype (edited in place, or loaded by `load_state_dict`) overwrites the copy.
    def _sync_f64(self) -> None:
        for k in _MASTERED:
            work, copy = self._buffers[k], self._buffers[k + "_f64"]
            if work.shape != copy.shape or not torch.equal(work, copy.to(device=work.device, dtype=work.dtype)):
                self._buffers[k + "_f64"] = work.detach().to(torch.float64).clone()

    def _apply(self, fn, recurse=True):
        self._sync_f64()
        copies = {k: self._buffers[k + "_f64"] for k in _MASTERED}
        super()._apply(fn, recurse)
        ref = self._buffers["_offset"]
        for k, c in copies.items():
            c = c.to(device=ref.device)  # float64 kept whatever fn did to the dtype
            self._buffers[k + "_f64"] = c
            self._buffers[k] = c.to(dtype=ref.dtype)
        return self

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)
        for k in _MASTERED:  # the loaded values at their own precision (a float64 state into a float32 robot)
            v = state_dict.get(prefix + k)
            if isinstance(v, torch.Tensor) and v.shape == self._buffers[k].shape:
                self._buffers[k + "_f64"] = v.detach().to(device=self._buffers[k].device, dtype=torch.float64).clone()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_urdf(cls, path, srdf=None, joint_names=None, fixed_positions=None, package_dirs=None, load_geometry=True,
                  group=None, decompose=True):
        """Load a robot from a URDF file (meshes resolved relative to it, `package://` included).

        Args:
            path: URDF file.
            srdf: optional SRDF file; its `disable_collisions` pairs are never checked for
                self-collision (entries naming links the URDF lacks: a warning, skipped). Without
                one, directly connected links are not checked.
            joint_names: the joints to plan for, in this order (default: the SRDF `group`'s
                joints, else all movable joints in URDF order). Other movable joints are held at
                `fixed_positions` (default 0, moved into their limits).
            fixed_positions: mapping joint name -> value for joints not planned (finite, within
                the joint's limits, not a planned joint).
            package_dirs: mapping package name -> folder for `package://` URIs.
            load_geometry: load collision meshes (False: kinematics only).
            group: an SRDF planning group (e.g. ``"manipulator"``): its joints are planned, in the
                group's order (needs `srdf`; exclusive with `joint_names`).
            decompose: concave closed meshes become their convex pieces (CoACD, cached on disk;
                see `torchtraj.kinematics.convex`); False: one convex hull per mesh.

        Returns:
            a float32 `Robot` on the CPU; use `.to(...)` for other dtypes and devices.

        Raises:
            FileNotFoundError: a missing URDF, SRDF or mesh.
            ValueError: a URDF that is not a tree of supported joints with finite origins and
                valid limits, an unknown group, bad joint_names or fixed_positions.
        """
        for name, v in (("path", path), ("srdf", srdf)):
            if not (isinstance(v, (str, os.PathLike)) or (name == "srdf" and v is None)):
                raise TypeError(f"{name}: expected a file path (str or os.PathLike), received {type(v).__name__}")
        if package_dirs is not None and not (isinstance(package_dirs, dict)
                                             and all(isinstance(k, str) for k in package_dirs)):
            raise TypeError(f"package_dirs: expected a dict package name -> folder, received {package_dirs!r}")
        if group is not None and not isinstance(group, str):
            raise TypeError(f"group: expected an SRDF group name (str), received {type(group).__name__}")
        if group is not None and srdf is None:
            raise ValueError(f"group: {group!r} needs the srdf that defines it (srdf=None)")
        if group is not None and joint_names is not None:
            raise ValueError("group and joint_names: pass one of them, not both")
        desc = parse_urdf(str(path), package_dirs=package_dirs, load_geometry=load_geometry, decompose=decompose)
        disabled = None
        if srdf is not None:
            info = parse_srdf(str(srdf), [f.child for f in desc.frames], [f.name for f in desc.frames if f.name])
            disabled = info.disabled_pairs
            if group is not None:
                joint_names = group_joints(info, desc, group)
        robot = cls(desc, joint_names=joint_names, fixed_positions=fixed_positions, disabled_pairs=disabled)
        robot.group = group
        return robot

    def _adjacent_pairs(self) -> set:
        """Pairs of collision links connected through one joint (the nearest collision ancestor)."""
        out = set()
        child_frames = self._perm.tolist()
        link_of_frame = {f: i for i, f in enumerate(child_frames)}
        has_geom = set(self.collision_links)
        for li in self.collision_links:
            f = self._parent[child_frames[li]]
            while f >= 0 and link_of_frame[f] not in has_geom:
                f = self._parent[f]
            if f >= 0:
                out.add(frozenset((self.link_names[li], self.link_names[link_of_frame[f]])))
        return out

    # ------------------------------------------------------------------ properties
    @property
    def dtype(self) -> torch.dtype:
        return self._offset.dtype

    @property
    def device(self) -> torch.device:
        return self._offset.device

    @property
    def num_links(self) -> int:
        return len(self.link_names)

    def link_index(self, name) -> int:
        """Index of a link in `link_names` (ints pass through, checked)."""
        if isinstance(name, (int, np.integer)):
            if not 0 <= int(name) < self.num_links:
                raise ValueError(f"link index {name} out of range [0, {self.num_links})")
            return int(name)
        if name not in self._link_index:
            raise ValueError(f"link {name!r} is not a link of robot {self.name!r}; links: {self.link_names}")
        return self._link_index[name]

    def link_indices(self, links) -> torch.Tensor:
        """A (P,) long tensor of link indices from names or ints."""
        if isinstance(links, torch.Tensor):
            if links.dtype not in (torch.int32, torch.int64) or links.dim() != 1:
                raise TypeError(f"links must be a 1-D integer tensor, got dtype {links.dtype} shape {tuple(links.shape)}")
            if links.numel() and (int(links.min()) < 0 or int(links.max()) >= self.num_links):
                raise ValueError(f"links: indices must lie in [0, {self.num_links}), got range [{int(links.min())}, {int(links.max())}]")
            return links.long()
        if isinstance(links, (str, int)):
            links = [links]
        return torch.tensor([self.link_index(x) for x in links], dtype=torch.long)

    # ------------------------------------------------------------------ checks
    def check_q(self, q, name: str = "q") -> torch.Tensor:
        """Validate a configuration tensor `(..., n)`: type, dtype, device, shape, finiteness."""
        if not isinstance(q, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor of shape (..., {self.n}), got {type(q).__name__}")
        if not q.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got dtype {q.dtype}")
        if q.dtype != self.dtype:
            raise TypeError(
                f"{name} has dtype {q.dtype} but the robot is {self.dtype}; call robot.to({q.dtype}) "
                f"or convert {name} with .to({self.dtype})"
            )
        if q.device != self.device:
            raise TypeError(f"{name} is on {q.device} but the robot is on {self.device}; call robot.to({name}.device)")
        if q.dim() == 0 or q.shape[-1] != self.n:
            raise ValueError(f"{name} must have shape (..., {self.n}) for joints {self.joint_names}, got {tuple(q.shape)}")
        if not torch.isfinite(q).all():
            raise ValueError(f"{name} contains NaN or Inf")
        return q

    # ------------------------------------------------------------------ kinematics
    def _fk_tables(self) -> dict:
        """Constants of the FK program in the robot's current dtype and device, built once per buffer
        state (a `.to()` or an in-place edit of `_axis`, `_offset`, `_hold` builds them again).

        The key holds the buffers themselves (identity, so no id is reused while cached) and their
        in-place version counters.
        """
        bufs = (self._axis, self._offset, self._hold, self._qidx, self._kind, self._perm, self._fq)
        try:
            key = (bufs, tuple(b._version for b in bufs))
        except RuntimeError:  # inference tensors keep no version counter: no cache
            key = None
        hit = self.__dict__.get("_fk_cache")
        if key is not None and hit is not None and all(a is b for a, b in zip(hit[0][0], bufs)) and hit[0][1] == key[1]:
            return hit[1]
        # constants of the robot (its geometry is not differentiated), plain tensors even when the first
        # call runs in inference mode
        with torch.inference_mode(False), torch.no_grad():
            tab = self._build_fk_tables()
        if key is not None:
            self.__dict__["_fk_cache"] = (key, tab)
        return tab

    def _build_fk_tables(self) -> dict:
        dt, dev = self._offset.dtype, self._offset.device
        ax, kind, qidx = self._axis, self._kind, self._qidx
        L = ax.shape[0]
        K = torch.zeros(L, 3, 3, dtype=dt, device=dev)
        K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -ax[:, 2], ax[:, 1], -ax[:, 0]
        K = K - K.transpose(-1, -2)  # (L, 3, 3) skew(axis)
        bottom = torch.zeros(L, 1, 4, dtype=dt, device=dev)
        bottom[..., 3] = 1
        fq = self._fq
        tab = {
            "moving": qidx >= 0,  # (L,) frames of planned joints
            "qsel": qidx.clamp(min=0),  # (L,) their joint (0 elsewhere, masked)
            "rev": (kind == 1).to(dt),  # (L,)
            "pri": (kind == 2).to(dt),
            "K": K,
            "KK": K @ K,  # (L, 3, 3)
            "eye": torch.eye(3, dtype=dt, device=dev),
            "bottom": bottom,  # (L, 1, 4) the rows [0, 0, 0, 1]
            "axis_q": self._axis[fq][..., None],  # (n, 3, 1) joint axes of the planned joints (local)
            "perm": None if self._perm.tolist() == list(range(L)) else self._perm,
        }
        # frames that no planned joint moves (fixed and held joints) have constant local transforms,
        # and those whose ancestors are all such frames constant poses: both computed here once,
        # with the same products as the per-configuration ones (a batched product gives each
        # matrix the same value whatever its batch)
        moving = [int(k) >= 0 for k in qidx.tolist()]
        tab["moving_frames"] = torch.tensor([i for i, m in enumerate(moving) if m], dtype=torch.long, device=dev)
        mf = tab["moving_frames"]
        tab["sub"] = tuple(x.index_select(0, mf) for x in (tab["rev"], tab["pri"], tab["K"], tab["KK"], ax,
                                                             self._offset, tab["bottom"]))
        local0 = self._local_of(torch.zeros(1, self.n, dtype=dt, device=dev), tab, False)[0]  # (L, 4, 4)
        const, pose0 = [], []
        for i, p in enumerate(self._parent):
            const.append(not moving[i] and (p < 0 or const[p]))
            pose0.append(local0[i] if p < 0 else torch.bmm(pose0[p][None], local0[i][None])[0])
        tab["local0"], tab["pose0"], tab["static"], tab["const"] = local0, pose0, [not m for m in moving], const
        tab["qsel_moving"] = tab["qsel"].index_select(0, mf)
        return tab

    def _local_of(self, q: torch.Tensor, tab: dict, moving_only: bool) -> torch.Tensor:
        """Local transforms `(Bf, F, 4, 4)` at `q (Bf, n)` of all frames or (``moving_only``) of the F
        frames of planned joints (`_fk_tables()["moving_frames"]`, in topological order): joint
        origin times joint motion, the rotation about each joint axis in closed form (Rodrigues,
        ``I + s K + (1 - c) K^2`` with the skew matrices K of the axes from `_fk_tables`)."""
        if not moving_only:
            theta = torch.where(tab["moving"], q.index_select(-1, tab["qsel"]), self._hold)  # (Bf, L)
            rev, pri, K, KK, ax, off, bottom = (tab["rev"], tab["pri"], tab["K"], tab["KK"], self._axis, self._offset,
                                                tab["bottom"])
        else:  # planned joints only: their angle is q's
            theta = q.index_select(-1, tab["qsel_moving"])  # (Bf, F)
            rev, pri, K, KK, ax, off, bottom = tab["sub"]
        th = theta * rev
        c, s = torch.cos(th), torch.sin(th)  # (Bf, F)
        R = tab["eye"] + s[..., None, None] * K + (1 - c)[..., None, None] * KK  # (Bf, F, 3, 3)
        t = (theta * pri)[..., None] * ax  # (Bf, F, 3)
        motion = torch.cat([torch.cat([R, t[..., None]], dim=-1), bottom.expand(q.shape[0], -1, -1, -1)], dim=-2)
        return off @ motion  # (Bf, F, 4, 4)

    def _frame_poses(self, q: torch.Tensor) -> torch.Tensor:
        """World poses of all frames in topological order `(..., L, 4, 4)`.

        pose_i = pose_parent(i) @ local_i, one batched 3-D product per frame over all
        configurations; the local transforms only of the frames that planned joints move (the
        others, and the poses of frames with no moving ancestor, are constants of `_fk_tables`):
        bitwise the values of the 4x4 products of the frame-by-frame program.
        """
        batch = q.shape[:-1]
        tab = self._fk_tables()
        qf = q.reshape(-1, q.shape[-1])  # (Bf, n)
        Bf = qf.shape[0]
        mov = iter(self._local_of(qf, tab, True).unbind(1))  # (Bf, 4, 4) views
        out = []
        for i, p in enumerate(self._parent):
            if tab["const"][i]:
                out.append(tab["pose0"][i].expand(Bf, 4, 4))
                continue
            loc = tab["local0"][i].expand(Bf, 4, 4) if tab["static"][i] else next(mov)
            out.append(loc if p < 0 else torch.bmm(out[p], loc))
        frames = torch.stack(out, 1)  # (Bf, L, 4, 4)
        return frames.reshape(batch + frames.shape[1:])

    def link_poses(self, q: torch.Tensor) -> torch.Tensor:
        """World poses of all links.

        Args:
            q: (..., n) joint positions (robot dtype and device).

        Returns:
            (..., L, 4, 4) homogeneous transforms in `link_names` order.
        """
        q = self.check_q(q)
        return self._link_order(self._frame_poses(q))

    def _link_order(self, frames: torch.Tensor) -> torch.Tensor:
        """Frame poses `(..., L, 4, 4)` from topological into `link_names` order (no copy where they agree)."""
        perm = self._fk_tables()["perm"]
        return frames if perm is None else frames[..., perm, :, :]

    def _joint_axes(self, frames: torch.Tensor):
        """World axis z_k and origin o_k of each planned joint `(..., n, 3)` from frame poses."""
        Tj = frames[..., self._fq, :, :]  # (..., n, 4, 4)
        z = (Tj[..., :3, :3] @ self._fk_tables()["axis_q"])[..., 0]  # (..., n, 3)
        o = Tj[..., :3, 3]  # (..., n, 3)
        return z, o

    def joint_frames(self, q: torch.Tensor):
        """Link poses and the world axis and origin of every planned joint, from one FK.

        With `revolute` and `moved_by`, any point Jacobian follows:
        `J[:, k] = moved_by[l, k] * (z_k x (p - o_k) if revolute[k] else z_k)`.

        Args:
            q: (..., n) joint positions.

        Returns:
            poses (..., L, 4, 4) in `link_names` order, z (..., n, 3), o (..., n, 3).
        """
        q = self.check_q(q)
        frames = self._frame_poses(q)
        z, o = self._joint_axes(frames)
        return self._link_order(frames), z, o

    @property
    def revolute(self) -> torch.Tensor:
        """(n,) bool: planned joint k is revolute (else prismatic)."""
        return self._revolute_q

    @property
    def moved_by(self) -> torch.Tensor:
        """(L, n) bool: link l (`link_names` order) is moved by planned joint k."""
        return self._anc_links

    def _point_jac(self, z, o, p, links) -> torch.Tensor:
        """Position Jacobians `(..., P, 3, n)` of world points p `(..., P, 3)` on `links`."""
        rev = self._revolute_q  # (n,)
        lever = p[..., :, None, :] - o[..., None, :, :]  # (..., P, n, 3)
        zz = z[..., None, :, :].expand_as(lever)  # (..., P, n, 3)
        col = torch.where(rev[:, None], torch.linalg.cross(zz, lever, dim=-1), zz)  # (..., P, n, 3)
        mask = self._anc_links[links]  # (P, n)
        col = col * mask[..., None].to(p.dtype)
        return col.transpose(-1, -2)  # (..., P, 3, n)

    def kinematics(self, q: torch.Tensor, links=None, points=None):
        """The hot path: link poses, and optionally world points and their Jacobians, from one FK.

        Args:
            q: (..., n) joint positions.
            links: (P,) link indices (or names) of the points.
            points: (P, 3) or (..., P, 3) points in those links' frames.

        Returns:
            poses (..., L, 4, 4); and if points are given also p_world (..., P, 3) and
            J (..., P, 3, n).
        """
        q = self.check_q(q)
        frames = self._frame_poses(q)  # (..., L, 4, 4) topological
        poses = self._link_order(frames)  # (..., L, 4, 4)
        if points is None:
            return poses
        links = self.link_indices(links).to(q.device)
        points = self._check_points(points, links, q)
        T = poses[..., links, :, :]  # (..., P, 4, 4)
        p = (T[..., :3, :3] @ points[..., None])[..., 0] + T[..., :3, 3]  # (..., P, 3)
        z, o = self._joint_axes(frames)
        return poses, p, self._point_jac(z, o, p, links)

    def _check_points(self, points, links, q) -> torch.Tensor:
        if not isinstance(points, torch.Tensor):
            raise TypeError(f"points must be a torch.Tensor of shape (P, 3), got {type(points).__name__}")
        if points.dtype != q.dtype or points.device != q.device:
            raise TypeError(f"points must match q's dtype/device ({q.dtype}, {q.device}), got ({points.dtype}, {points.device})")
        if points.dim() < 2 or points.shape[-1] != 3 or points.shape[-2] != links.shape[0]:
            raise ValueError(f"points must have shape (P, 3) with P = len(links) = {links.shape[0]}, got {tuple(points.shape)}")
        if not bool(torch.isfinite(points).all()):
            raise ValueError("points contains NaN or Inf; expected finite points in the link frames")
        return points

    def point_jacobians(self, q: torch.Tensor, links, points: torch.Tensor) -> torch.Tensor:
        """Position Jacobians of points fixed on links.

        Args:
            q: (..., n) joint positions.
            links: (P,) link indices or names.
            points: (P, 3) (or (..., P, 3)) points in the frames of those links.

        Returns:
            (..., P, 3, n): d p_world / d q.
        """
        return self.kinematics(q, links, points)[2]

    def link_jacobian(self, q: torch.Tensor, link) -> torch.Tensor:
        """Geometric Jacobian `(..., 6, n)` of a link frame: rows [linear velocity; angular velocity]."""
        return self.link_pose_and_jacobian(q, link)[1]

    def link_pose_and_jacobian(self, q: torch.Tensor, link):
        """World pose `(..., 4, 4)` and geometric Jacobian `(..., 6, n)` of one link, from one FK
        (the inner loop of `torchtraj.optim.ik`)."""
        q = self.check_q(q)
        li = self.link_index(link)
        frames = self._frame_poses(q)
        T = frames[..., int(self._perm[li]), :, :]  # (..., 4, 4)
        z, o = self._joint_axes(frames)
        p = T[..., None, :3, 3]  # (..., 1, 3)
        lin = self._point_jac(z, o, p, torch.tensor([li], device=q.device))[..., 0, :, :]  # (..., 3, n)
        rev = self._revolute_q & self._anc_links[li]  # (n,)
        ang = (z * rev[:, None].to(q.dtype)).transpose(-1, -2)  # (..., 3, n)
        return T, torch.cat([lin, ang], dim=-2)

    def within_limits(self, q: torch.Tensor, tol: float = LIMIT_TOL) -> torch.Tensor:
        """(...,) bool: every joint within [lower - tol, upper + tol] (the float64 limits).

        The test every limit check of torchtraj uses (start/goal checks, the validator), with the
        one tolerance `LIMIT_TOL` by default. The comparison is made in float64 against the
        URDF's float64 limits, so a float32 robot and a float64 robot agree.
        """
        q = self.check_q(q)
        self._sync_f64()
        if not float(tol) >= 0:
            raise ValueError(f"tol: expected a number >= 0, received {tol}")
        qd = q.detach().to(torch.float64)
        return ((qd >= self.lower_f64 - tol) & (qd <= self.upper_f64 + tol)).all(-1)

    def clamp_to_limits(self, q: torch.Tensor) -> torch.Tensor:
        """``q (..., n)`` moved into the joint limits, in q's dtype.

        The result passes `within_limits(q, tol=0)` in the robot's dtype: each limit is rounded
        toward the inside of the range when converted to q's dtype (a float32 -3.14159 rounds
        down, outside the float64 limit; its next float32 toward zero is used instead).
        """
        q = self.check_q(q)
        self._sync_f64()
        lo = self.lower_f64.to(q.dtype)
        hi = self.upper_f64.to(q.dtype)
        lo = torch.where(lo.double() < self.lower_f64, torch.nextafter(lo, torch.full_like(lo, math.inf)), lo)
        hi = torch.where(hi.double() > self.upper_f64, torch.nextafter(hi, torch.full_like(hi, -math.inf)), hi)
        return torch.minimum(torch.maximum(q, lo), hi)

    def random_configurations(self, count: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """(count, n) uniform samples within the joint limits (continuous joints in [-pi, pi])."""
        lo = torch.where(torch.isfinite(self.lower), self.lower, torch.full_like(self.lower, -math.pi))
        hi = torch.where(torch.isfinite(self.upper), self.upper, torch.full_like(self.upper, math.pi))
        u = torch.rand(count, self.n, generator=generator, dtype=self.dtype).to(self.device)
        return lo + u * (hi - lo)

    def extra_repr(self) -> str:
        return f"name={self.name!r}, n={self.n}, links={self.num_links}, dtype={self.dtype}"
