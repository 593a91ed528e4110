"""Does the sphere cover's over-estimate limit a robot's MotionBenchMaker problems?

For each problem (one robot, some families, one half), around its start and its goal:

- the free fraction of ``--samples`` random configurations at joint-space distance r (each of
  ``--radii``) from the end pose, clamped to the joint limits, under three checks: the sphere
  model as the roadmap uses it (obstacle pairs below ``d_obs`` = -1 cm or self pairs below
  ``d_self`` = -2 cm collide: `roadmap.free_states`), the same without self pairs, and the exact
  validator (`validate_states`, fcl on the link meshes' hulls or their convex pieces). A sphere
  free fraction well under the exact one means the cover closes space that the meshes leave free;
- whether the lazy PRM of the planner (`roadmap_paths`, default settings) finds a path on the
  sphere model, and whether it does without self pairs (``d_self`` = -1 m) or with obstacle
  penetration of 3 cm allowed (``d_obs`` = -0.03): if it finds none even then, what blocks the
  problem is not the cover's few millimetres but the free space itself (a search problem); and
  whether it does without its approach chains (``approach_steps`` = 0, `roadmap.approach_nodes`).

    OMP_NUM_THREADS=1 python -m benchmarks.cover_tightness --robot fetch --families bookshelf_small cage --per-family 3

Prints a table per family and writes a JSON (``--out``, default
benchmarks/results/cover_tightness_<robot>.json).
"""
from __future__ import annotations

import argparse
import json
import time
import warnings

import torch

import torchtraj
from benchmarks._common import machine_info
from torchtraj.collision.spheres import SphereCollisionModel
from torchtraj.collision.validate import validate_states
from torchtraj.data.mbm import load_mbm_problems, mbm_families, stack_problems
from torchtraj.optim.problem import Problem
from torchtraj.optim.roadmap import RoadmapSettings, free_states, roadmap_paths

VARIANTS = {"default": {}, "no self pairs": {"d_self": -1.0}, "d_obs -3 cm": {"d_obs": -0.03},
            "no approach chains": {"approach_steps": 0}}


def free_fractions(robot, model, world, q0: torch.Tensor, radius: float, samples: int, gen: torch.Generator):
    """Free fractions ``(B,)`` around ``q0 (B, n)`` at joint distance ``radius``: sphere model as
    the roadmap checks it, the same without self pairs, and the exact validator."""
    lo, hi = robot.lower.to(q0), robot.upper.to(q0)
    d = torch.randn(q0.shape[0], samples, robot.n, generator=gen, dtype=q0.dtype)
    q = (q0[:, None] + radius * d / d.norm(dim=-1, keepdim=True)).clamp(lo, hi)  # (B, S, n)
    cfg = RoadmapSettings()
    sphere = free_states(model, world, q, cfg.d_obs, cfg.d_self).double().mean(1)
    no_self = free_states(model, world, q, cfg.d_obs, -1.0).double().mean(1)
    exact = torch.stack([validate_states(robot, world, q[:, k]) for k in range(samples)], 1).double().mean(1)
    return sphere, no_self, exact


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="fetch", choices=["panda", "ur5", "fetch"])
    ap.add_argument("--families", nargs="*", default=None)
    ap.add_argument("--per-family", type=int, default=3)
    ap.add_argument("--half", default="first", choices=["first", "second"])
    ap.add_argument("--radii", type=float, nargs="*", default=[0.1, 0.2, 0.4])
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        robot = getattr(torchtraj.robots, args.robot)().to(torch.float64)
    model = SphereCollisionModel(robot)
    fams = args.families or mbm_families(args.robot)
    gen = torch.Generator().manual_seed(args.seed)
    out = {"settings": vars(args), "machine": machine_info(), "families": {}}
    print("| family | problem | end | r | sphere free | no self | exact free |")
    print("|---|---|---|---|---|---|---|")
    found_rows = []
    for fam in fams:
        probs = [p for p in load_mbm_problems(fam, joint_names=robot.joint_names, robot=args.robot, dtype=torch.float64)
                 if (p.index < 50) == (args.half == "first")][:args.per_family]
        world, s, g = stack_problems(probs)
        res = {"problems": [p.name for p in probs], "free": [], "roadmap_found": {}}
        for end, q0 in (("start", s), ("goal", g)):
            for r in args.radii:
                sp, ns, ex = free_fractions(robot, model, world, q0, r, args.samples, gen)
                for i, p in enumerate(probs):
                    res["free"].append({"problem": p.name, "end": end, "r": r, "sphere": float(sp[i]),
                                        "no_self": float(ns[i]), "exact": float(ex[i])})
                    print(f"| {fam} | {p.index} | {end} | {r} | {sp[i]:.2f} | {ns[i]:.2f} | {ex[i]:.2f} |")
        prob = Problem(robot, s, g, None, world, 12)
        for name, change in VARIANTS.items():
            t0 = time.perf_counter()
            found = roadmap_paths(prob, model, seed=args.seed, settings=RoadmapSettings(**change)).found
            res["roadmap_found"][name] = {"found": [bool(x) for x in found], "s": time.perf_counter() - t0}
        found_rows.append((fam, len(probs), {k: sum(v["found"]) for k, v in res["roadmap_found"].items()}))
        out["families"][fam] = res
    print("\n| family | problems | " + " | ".join(f"roadmap found ({k})" for k in VARIANTS) + " |")
    print("|---|---|" + "---|" * len(VARIANTS))
    for fam, n, f in found_rows:
        print(f"| {fam} | {n} | " + " | ".join(str(f[k]) for k in VARIANTS) + " |")
    path = args.out or f"benchmarks/results/cover_tightness_{args.robot}.json"
    with open(path, "w") as fh:
        json.dump(out, fh, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
