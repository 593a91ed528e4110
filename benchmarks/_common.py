"""What every benchmark shares: the command line (--out, --quick, --repeats, --seed) and a JSON
file that records the machine it ran on (cores, load average, versions).

Run a benchmark as a module from the repository root: ``python -m benchmarks.<name> [--quick]``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

from torch.utils._python_dispatch import TorchDispatchMode

from torchtraj.distributed import versions


def add_common_args(parser: argparse.ArgumentParser, default_out: str, repeats: int | None = None) -> None:
    """--out (JSON path), --quick (a smoke run, written under the temp folder unless --out is given),
    --seed and, where the benchmark repeats timings, --repeats."""
    parser.add_argument("--out", default=None, help=f"JSON output (default {default_out}; --quick: a temp file)")
    parser.add_argument("--quick", action="store_true", help="a small smoke run")
    parser.add_argument("--seed", type=int, default=0)
    if repeats is not None:
        parser.add_argument("--repeats", type=int, default=repeats, help="timing repeats (median reported)")
    parser.set_defaults(_default_out=default_out)


def output_path(args: argparse.Namespace) -> str:
    if args.out:
        return args.out
    if args.quick:
        import tempfile

        return os.path.join(tempfile.gettempdir(), os.path.basename(args._default_out))
    return args._default_out


def machine_info() -> dict:
    """Cores, load average, thread settings and package versions at the time of the run."""
    import torch

    return {
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "torch_threads": torch.get_num_threads(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "versions": versions(),  # the same record as the distributed runs' manifests
    }


def write_json(data: dict, path_or_args) -> str:
    """Write `data` as indented JSON (to a path, or to `output_path(args)`); returns the path."""
    path = output_path(path_or_args) if isinstance(path_or_args, argparse.Namespace) else path_or_args
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(data, f, indent=1, default=str)
    print(f"wrote {path}")
    return path


class OpCounter(TorchDispatchMode):
    """Counts the aten operations dispatched inside the context (``with OpCounter() as c: ...; c.ops``)."""

    def __init__(self):
        super().__init__()
        self.ops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops += 1
        return func(*args, **(kwargs or {}))
