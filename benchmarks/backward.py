"""Backward-pass benchmark: time of ``loss.backward()`` against the planner's forward, and the
memory the autograd graph holds for the adjoint and the unrolled backward as iterations grow.

Problems: the Panda swings its base joint past a sphere placed on the straight line's hand path
(each problem of the batch with its own random start, goal and obstacle offsets), planner
defaults (TrajOpt's SCO settings, spheres collision) in float64.

Table 1 (per batch size B): forward seconds with grad enabled, backward seconds, their ratio
(target <= 0.1), the forward without grad (what the adjoint's forward adds), gradient statuses.
Table 2 (B = 1, max_iter = 2 ... 40, tolerances kept tight so every iteration runs): bytes of
the tensors saved for backward during the forward (what stays alive until ``backward``) and during
the backward itself, for ``backward="adjoint"`` and ``backward="unroll"``.

Run: ``python benchmarks/backward.py`` (about 10 minutes on 2 busy cores), ``--quick`` for a
smaller run. Writes benchmarks/results/backward.json. ``--compact-fk-prototype`` measures with a
prototype of a proposed change to the spheres backend (see `install_compact_fk_prototype`) and
writes benchmarks/results/backward_compact_fk_prototype.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

import torch

import torchtraj
from torchtraj._backward.adjoint import AdjointSettings, GradientStatus
from torchtraj.kinematics.robots import panda
from torchtraj.optim.qp import QPSettings
from torchtraj.optim.sco import SCOSettings

START = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
GOAL = [1.2, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
OBSTACLE = [0.42, 0.29, 0.38]


def make_batch(B: int, seed: int = 0):
    """start, goal (B, 7), world (B) with random offsets; float64."""
    g = torch.Generator().manual_seed(seed)
    start = torch.tensor([START] * B, dtype=torch.float64) + 0.05 * torch.randn(B, 7, generator=g, dtype=torch.float64)
    goal = torch.tensor([GOAL] * B, dtype=torch.float64) + 0.05 * torch.randn(B, 7, generator=g, dtype=torch.float64)
    worlds = []
    for b in range(B):
        pos = torch.tensor(OBSTACLE, dtype=torch.float64) + 0.02 * torch.randn(3, generator=g, dtype=torch.float64)
        worlds.append(torchtraj.World.from_obstacles([{"kind": "sphere", "size": [0.08], "position": pos.tolist()}],
                                                     dtype=torch.float64))
    return start, goal, torchtraj.World.stack(worlds)


def install_compact_fk_prototype() -> None:
    """PROTOTYPE of a proposed library change, not library behaviour: SphereCollisionModel.distance
    computing the spheres (forward kinematics) only at the configurations its rows reference.
    The library computes them at every waypoint of the (sub-stepped) trajectory, and the backward
    pass differentiates that twice per Hessian-vector product. Gradients are unchanged (same
    values at the referenced configurations)."""
    from torchtraj.collision import spheres

    original = spheres.SphereCollisionModel.distance

    def distance(self, traj, world, rows):
        B, T, n = traj.shape
        if rows.num_rows == 0:
            return original(self, traj, world, rows)
        bt = rows.batch * T + rows.time
        need = (torch.cat([bt, bt + 1]) if rows.continuous else bt).clamp(max=B * T - 1)
        u = torch.unique(need)
        full = self._spheres

        def only_needed(q, jacobian):
            c_u, a, b = full(q[u], jacobian)
            return c_u.new_zeros((q.shape[0],) + c_u.shape[1:]).index_put((u,), c_u), a, b

        self._spheres = only_needed
        try:
            return original(self, traj, world, rows)
        finally:
            del self._spheres

    spheres.SphereCollisionModel.distance = distance


class SavedBytes:
    """Bytes of the distinct storages saved for backward while the context is open."""

    def __init__(self):
        self.seen = {}

    def pack(self, t):
        try:
            s = t.untyped_storage()
            self.seen[s.data_ptr()] = s.nbytes()
        except (RuntimeError, NotImplementedError):
            pass
        return t

    @property
    def total(self) -> int:
        return int(sum(self.seen.values()))


def timing_row(robot, B: int, n_steps: int, repeats: int) -> dict:
    planner = torchtraj.Planner(robot, n_steps=n_steps, collision="spheres", d_safe=0.02)
    start, goal, world = make_batch(B)
    fwd, bwd, nograd, statuses = [], [], [], None
    for _ in range(repeats):
        with torch.no_grad():
            t0 = time.perf_counter()
            planner(start, goal, world)
            nograd.append(time.perf_counter() - t0)
        s = start.clone().requires_grad_(True)
        pos = world.position.clone().requires_grad_(True)
        w = dataclasses.replace(world, position=pos)
        planner.zero_grad()
        t0 = time.perf_counter()
        res = planner(s, goal, w)
        t1 = time.perf_counter()
        ((res.traj - res.traj.detach().mean(1, keepdim=True)) ** 2).sum().backward()
        t2 = time.perf_counter()
        fwd.append(t1 - t0)
        bwd.append(t2 - t1)
        statuses = {GradientStatus(int(k)).name: int(v) for k, v in zip(*torch.unique(res.gradient, return_counts=True))}
        active = sum(int(((r.value.abs() < 1e-4) & (m > 1e-7)).sum()) for r, m in zip(res.sco.rows, res.sco.multipliers))
    f, b = statistics.median(fwd), statistics.median(bwd)
    return {"B": B, "n_steps": n_steps, "forward_s": f, "backward_s": b, "ratio": b / f,
            "forward_no_grad_s": statistics.median(nograd), "gradient_status": statuses, "active_rows": active,
            "iterations_mean": float(res.iterations.double().mean())}


def memory_row(robot, mode: str, max_iter: int, n_steps: int, B: int = 1) -> dict:
    settings = SCOSettings(max_iter=max_iter, min_approx_improve=1e-12, min_trust_box_size=1e-9,
                           qp=QPSettings(backend="dense", eps_abs=1e-9, num_threads=1))
    planner = torchtraj.Planner(robot, n_steps=n_steps, collision="spheres", d_safe=0.02, settings=settings,
                                backward=mode)
    planner.adjoint_settings = AdjointSettings(unconverged="adjoint")  # differentiate every iteration count
    start, goal, world = make_batch(B, seed=1)
    s = start.clone().requires_grad_(True)
    fw, bw = SavedBytes(), SavedBytes()
    t0 = time.perf_counter()
    with torch.autograd.graph.saved_tensors_hooks(fw.pack, lambda t: t):
        res = planner(s, goal, world)
    t1 = time.perf_counter()
    with torch.autograd.graph.saved_tensors_hooks(bw.pack, lambda t: t):
        (res.traj ** 2).sum().backward()
    t2 = time.perf_counter()
    return {"mode": mode, "max_iter": max_iter, "iterations_mean": float(res.iterations.double().mean()),
            "graph_bytes_forward": fw.total, "graph_bytes_backward": bw.total, "forward_s": t1 - t0,
            "backward_s": t2 - t1}


def main(batches=(1, 16, 64), iters=(2, 5, 10, 20, 40), n_steps: int = 16, repeats: int = 2,
         out: str | None = None, compact_fk_prototype: bool = False) -> dict:
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    if compact_fk_prototype:
        install_compact_fk_prototype()
    robot = panda().to(torch.float64)
    timing = []
    for B in batches:
        row = timing_row(robot, B, n_steps, repeats)
        timing.append(row)
        print(f"B={B:3d} forward {row['forward_s']:.3f}s backward {row['backward_s']:.3f}s ratio {row['ratio']:.3f} "
              f"(no-grad forward {row['forward_no_grad_s']:.3f}s) status {row['gradient_status']} "
              f"active rows {row['active_rows']}", flush=True)
    memory = []
    for it in iters:
        for mode in ("adjoint", "unroll"):
            row = memory_row(robot, mode, it, n_steps)
            memory.append(row)
            print(f"max_iter={it:3d} {mode:8s} iterations {row['iterations_mean']:.1f} graph kept after forward "
                  f"{row['graph_bytes_forward'] / 1e6:.2f} MB, saved in backward {row['graph_bytes_backward'] / 1e6:.2f} MB, "
                  f"backward {row['backward_s']:.3f}s", flush=True)
    result = {"machine": platform.processor() or platform.machine(), "torch": torch.__version__,
              "threads": torch.get_num_threads(), "compact_fk_prototype": compact_fk_prototype,
              "timing": timing, "memory": memory}
    name = "backward_compact_fk_prototype.json" if compact_fk_prototype else "backward.json"
    out = out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", name)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="B = 1, 4 and max_iter = 2, 10 only")
    ap.add_argument("--n-steps", type=int, default=16)
    ap.add_argument("--out", default=None)
    ap.add_argument("--batches", type=int, nargs="*", default=[1, 16, 64])
    ap.add_argument("--iters", type=int, nargs="*", default=[2, 5, 10, 20, 40])
    ap.add_argument("--compact-fk-prototype", action="store_true",
                    help="measure with the PROTOTYPE of a proposed change to SphereCollisionModel.distance")
    a = ap.parse_args()
    if a.quick:
        main(batches=(1, 4), iters=(2, 10), n_steps=a.n_steps, repeats=1, out=a.out,
             compact_fk_prototype=a.compact_fk_prototype)
    else:
        main(batches=a.batches, iters=a.iters, n_steps=a.n_steps, out=a.out, compact_fk_prototype=a.compact_fk_prototype)
