"""Kinematics benchmark: torchtraj.Robot against pytorch-kinematics, side by side in one run.

Workload per call: world poses of all Panda links plus the position Jacobian of one point on
each moving link (12 links), for a batch of B configurations on the CPU.

- torchtraj: one `robot.kinematics(q, links, points)` call.
- pytorch-kinematics: `chain.forward_kinematics(q)` (all frames) plus, per link,
  `SerialChain(link).jacobian(q, locations=point)` (its API gives one end frame per chain).

Both outputs are compared (float64: chains parsed in float64, see `torchtraj.kinematics.urdf.pk_chain_float64`).

Usage: python benchmarks/kinematics.py [--repeats 20] [--json benchmarks/results/kinematics.json]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from torchtraj.kinematics.robots import PANDA_URDF, panda
from torchtraj.kinematics.urdf import pk_chain_float64, quiet_parse


def _time_pair(fa, fb, repeats: int):
    """Median times of two functions, measured interleaved so that machine load hits both alike."""
    fa(), fb()  # warm up
    ta, tb = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fa()
        t1 = time.perf_counter()
        fb()
        t2 = time.perf_counter()
        ta.append(t1 - t0)
        tb.append(t2 - t1)
    return statistics.median(ta), statistics.median(tb)


def main() -> None:
    import pytorch_kinematics as pk

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 4096])
    ap.add_argument("--json", default=os.path.join(os.path.dirname(__file__), "results", "kinematics.json"))
    args = ap.parse_args()

    base = panda(load_geometry=False)
    chain64 = pk_chain_float64(PANDA_URDF)
    with open(PANDA_URDF, "rb") as f, quiet_parse():  # no `Unknown tag "material"` noise
        chain32 = pk.build_chain_from_urdf(f.read())
    rows = []
    print(f"{'dtype':8s} {'B':>5s} {'torchtraj ms':>13s} {'pk ms':>9s} {'speedup':>8s} {'max |diff|':>11s}")
    for dtype in (torch.float32, torch.float64):
        robot = base.to(dtype)
        chain = chain64 if dtype == torch.float64 else chain32.to(dtype=dtype)
        links = [i for i, name in enumerate(robot.link_names) if robot._anc_links[i].any()]
        names = [robot.link_names[i] for i in links]
        serial = [pk.SerialChain(chain, name, dtype=dtype) for name in names]
        g = torch.Generator().manual_seed(0)
        points = (torch.rand(len(links), 3, generator=g, dtype=torch.float64) * 0.1).to(dtype)
        link_t = torch.tensor(links)
        for B in args.batches:
            q = robot.random_configurations(B, torch.Generator().manual_seed(B))

            def ours():
                return robot.kinematics(q, link_t, points)

            def theirs():
                fk = chain.forward_kinematics(q)
                jac = [s.jacobian(q[:, : s.n_joints], locations=points[i : i + 1]) for i, s in enumerate(serial)]
                return fk, jac

            with torch.no_grad():
                t_ours, t_pk = _time_pair(ours, theirs, args.repeats)
                poses, _, J = ours()
                fk, jac = theirs()
            diff = max((poses[:, i] - fk[n].get_matrix()).abs().max().item() for i, n in enumerate(robot.link_names))
            diff = max([diff] + [(J[:, k, :, : s.n_joints] - jac[k][:, :3]).abs().max().item() for k, s in enumerate(serial)])
            rows.append(dict(dtype=str(dtype).replace("torch.", ""), B=B, torchtraj_ms=1e3 * t_ours, pk_ms=1e3 * t_pk,
                             speedup=t_pk / t_ours, max_abs_diff=diff))
            r = rows[-1]
            print(f"{r['dtype']:8s} {B:5d} {r['torchtraj_ms']:13.3f} {r['pk_ms']:9.3f} {r['speedup']:7.1f}x {diff:11.2e}")
    os.makedirs(os.path.dirname(args.json), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(dict(threads=torch.get_num_threads(), rows=rows), f, indent=1)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
