"""``python -m torchtraj.distributed PROBLEMS OUT_DIR [options]``: `plan_many` from a shell.

PROBLEMS: ``mbm`` or ``mbm:box,cage`` (bundled), a ``.npz`` problem shard, or a folder of
MotionBenchMaker YAML files. Planner arguments as ``--set key=value`` (values parsed as JSON,
else kept as strings; ``settings.max_iter=20`` sets an `SCOSettings` field), or a whole config
as ``--config config.json``. Prints the end summary (problems/s, success rate).
"""
from __future__ import annotations

import argparse
import json
import sys

from torchtraj.distributed.config import normalize_config
from torchtraj.distributed.problems import load_problems
from torchtraj.distributed.run import _joint_names, plan_many


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def build_config(args) -> dict:
    cfg = {}
    if args.config:
        with open(args.config, encoding="utf-8") as f:
            cfg = json.load(f)
    if args.robot:
        cfg["robot"] = args.robot
    cfg.setdefault("planner", {})
    for item in args.set or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set: expected key=value, received {item!r}")
        *path, last = key.split(".")
        node = cfg["planner"]
        for part in path:
            node = node.setdefault(part, {})
        node[last] = _value(value)
    if args.threads:
        cfg["threads"] = args.threads
    if args.dtype:
        cfg["dtype"] = args.dtype
    return cfg


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m torchtraj.distributed", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("problems", help="mbm | mbm:<family,...> | problems.npz | folder of MBM YAML files")
    p.add_argument("out_dir", help="output folder (manifest.json + shard-NNNNNN.npz); rerun to resume")
    p.add_argument("--robot", default=None, help="bundled robot name (default panda)")
    p.add_argument("--config", default=None, help="a JSON planner config (see torchtraj.distributed.config)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="a Planner argument, e.g. n_steps=12")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray)")
    p.add_argument("--num-workers", type=int, default=None, help="batches in flight (default: CPUs / threads)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: all)")
    p.add_argument("--threads", type=int, default=None, help="torch threads per worker (default 1)")
    p.add_argument("--dtype", choices=("float32", "float64"), default=None)
    p.add_argument("--max-retries", type=int, default=3)
    p.add_argument("--overwrite", action="store_true", help="delete shards of another config in OUT_DIR")
    p.add_argument("--first", type=int, default=None, help="plan only the first N problems of the set")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    config = build_config(args)
    problems = args.problems
    if args.first is not None:
        pset = load_problems(problems, joint_names=_joint_names(normalize_config(config), problems))
        problems = pset.select(range(min(args.first, len(pset))))
    summary = plan_many(problems, config, args.out_dir, batch_size=args.batch_size,
                        address=args.address, num_workers=args.num_workers, num_cpus=args.num_cpus,
                        max_retries=args.max_retries, progress=not args.no_progress, overwrite=args.overwrite)
    print(summary)
    for b, msg in summary.failed_batches:
        print(f"batch {b} failed: {msg}", file=sys.stderr)
    return 1 if summary.failed_batches else 0


if __name__ == "__main__":
    sys.exit(main())
